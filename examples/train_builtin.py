"""Train the built-in checkpoint shipped in ``d3moe_model/builtin/`` from our own synthetic world.

Reproducible from seeds on 2 CPU cores: synthesize 32 logs x 100 frames (seeds 0..), convert them with the
style pool, train the tiny preset at 64x128 for the given epochs, and copy the best checkpoint into the
package. The demo and eval use held-out worlds (seed 1000 and up), never seen in training.

Run (about 45 min on 2 CPU cores):
  python examples/train_builtin.py --work /tmp/builtin
  python examples/train_builtin.py --work /tmp/builtin --epochs 1 --no-install     # a quick smoke run
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

BUILTIN_DIR = Path(__file__).resolve().parents[1] / "model" / "d3moe_model" / "builtin"
IMAGE_HW = (64, 128)  # the tiny preset's backbone at a quarter of its default pixels: trains on 2 CPU cores


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, required=True, help="folder for the world, logs and runs")
    ap.add_argument("--logs", type=int, default=32)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--no-install", action="store_true", help="do not copy the result into the package")
    args = ap.parse_args()

    from d3moe_converters.navsim import convert_navsim
    from d3moe_logs.dataset import KeyframeIndex, McapKeyframeSource
    from d3moe_logs.synth import SynthConfig, write_navsim_world
    from d3moe_model.config import get_preset
    from d3moe_model.train import train

    world, logs = args.work / "train_world", args.work / "train_logs"
    t0 = time.perf_counter()
    if not (world / "navsim_logs").is_dir():
        write_navsim_world(world, SynthConfig(logs=args.logs, frames=args.frames, seed=args.seed, image_size=(512, 288)))
    if not logs.is_dir():
        for r in convert_navsim(world, "synth", logs, workers=2):
            if not r.ok:
                raise SystemExit(f"conversion failed: {r.log_name}: {r.error}")
    print(f"data ready in {time.perf_counter() - t0:.0f} s")
    config = get_preset("tiny", image_hw=IMAGE_HW)
    paths = sorted(logs.glob("*.mcap"))
    full = KeyframeIndex.build(paths, cameras=config.cameras)
    tr, va = full.split_by_log(0.1, seed=args.seed)
    src_tr = McapKeyframeSource(tr, cameras=config.cameras, image_hw=config.image_hw)
    src_va = McapKeyframeSource(va, cameras=config.cameras, image_hw=config.image_hw)
    print(f"{len(tr)} training / {len(va)} validation keyframes")

    def on_val(rep: object) -> None:
        print(rep.to_dict(), flush=True)  # type: ignore[attr-defined]

    report = train(
        src_tr,
        src_va,
        preset=config,
        out_dir=args.work / "run",
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        on_validation=on_val,
        provenance={"script": "examples/train_builtin.py", "logs": args.logs, "frames": args.frames, "seed": args.seed},
    )
    best = report.best_dir or report.last_dir
    print(f"best epoch {report.best_epoch} (mean val ADE {report.best_mean_ade_m}); {time.perf_counter() - t0:.0f} s in all")
    if not args.no_install:
        if BUILTIN_DIR.exists():
            shutil.rmtree(BUILTIN_DIR)
        shutil.copytree(best, BUILTIN_DIR, ignore=shutil.ignore_patterns("optimizer.safetensors", "training_state.json"))
        print(f"installed into {BUILTIN_DIR}: {sorted(p.name for p in BUILTIN_DIR.iterdir())}")


if __name__ == "__main__":
    main()
