"""Planner latency per keyframe on this machine: 3 styles x {1, 2, 3} DDIM steps, dense vs grouped dispatch.

For each preset it prints the parameter counts (total, and active for one row: shared parts plus one lateral
and one longitudinal expert), the scene encoder's time (backbone + FPN + tokens), and the end-to-end latency
of one keyframe (batch 1, the three styles folded into one pass) for each step count and dispatch mode,
all measured side by side in one run. Weights are seeded random (d3moe_model.testing.random_model), so
the router spreads rows over several experts as a trained one does.

    python benchmarks/planner.py                      # tiny and small, CPU
    python benchmarks/planner.py --presets paper --reps 2
    python benchmarks/planner.py --device cuda --presets tiny small paper
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from d3moe_model.config import PRESETS
from d3moe_model.diffusion import GaussianDiffusion
from d3moe_model.inference import generate
from d3moe_model.testing import random_inputs, random_model


def timed(fn: Callable[[], object], *, reps: int, device: torch.device) -> float:
    """Median wall time of ``fn`` in seconds, after one warm-up call."""
    fn()
    out = []
    for _ in range(reps):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def bench(preset: str, *, reps: int, batch: int, device: torch.device) -> None:
    cfg = PRESETS[preset]
    model = random_model(cfg).to(device)
    diffusion = GaussianDiffusion.from_config(cfg)
    images, ego, cmd = (x.to(device) for x in random_inputs(cfg, batch))
    counts = model.parameter_counts()
    with torch.inference_mode():
        scene_s = timed(lambda: model.encode_scene(images), reps=reps, device=device)
        latency: dict[tuple[str, int], float] = {}
        for steps in (1, 2, 3):
            for dispatch in ("dense", "grouped"):

                def run(steps: int = steps, dispatch: str = dispatch) -> object:
                    gen = torch.Generator().manual_seed(0)
                    return generate(
                        model, diffusion, images, ego, cmd, steps=steps, generator=gen, dispatch=dispatch
                    )

                latency[(dispatch, steps)] = timed(run, reps=reps, device=device) / batch
        g = generate(model, diffusion, images, ego, cmd)
    n_lat = len(set(g.lateral_expert.flatten().tolist()))
    n_lon = len(set(g.longitudinal_expert.flatten().tolist()))
    h, w = cfg.input_hw
    print(
        f"\n{preset}: input {h}x{w} ({cfg.camera_mode}), d_model {cfg.d_model}, {cfg.expert_blocks} DiT blocks/expert"
    )
    print(
        f"  parameters: total {counts['total'] / 1e6:.2f} M, active per row {counts['active_per_row'] / 1e6:.2f} M, "
        f"backbone+FPN {counts['backbone_fpn'] / 1e6:.2f} M"
    )
    print(f"  scene encoding (backbone+FPN+tokens): {1e3 * scene_s / batch:.1f} ms per keyframe")
    print(f"  experts used by the router in this batch: {n_lat} lateral, {n_lon} longitudinal")
    print("  steps | dense ms | grouped ms | dense/grouped | scene share (grouped)")
    for steps in (1, 2, 3):
        d, gr = latency[("dense", steps)], latency[("grouped", steps)]
        print(
            f"  {steps:5d} | {1e3 * d:8.1f} | {1e3 * gr:10.1f} | {d / gr:13.2f} | {100 * scene_s / batch / gr:6.0f} %"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["tiny", "small"], choices=list(PRESETS))
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument(
        "--batch", type=int, default=1, help="keyframes per call (latency is reported per keyframe)"
    )
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch's default)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(
        f"torch {torch.__version__}, device {device}, {torch.get_num_threads()} CPU threads, batch {args.batch}"
    )
    for preset in args.presets:
        bench(preset, reps=args.reps, batch=args.batch, device=device)


if __name__ == "__main__":
    main()
