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
from d3moe_model.inference import scene_noise
from d3moe_model.network import D3MoE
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


def plan(
    model: D3MoE,
    diffusion: GaussianDiffusion,
    inputs: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    *,
    steps: int,
    dispatch: str,
    spread: bool,
) -> torch.Tensor:
    """inference.generate, with the experts either the router's (spread=False) or three distinct ones per
    axis for the three styles of every scene (spread=True: the worst case for grouped dispatch)."""
    images, ego, cmd = inputs
    scene = model.encode_scene(images)
    state = model.encode_state(scene, ego, cmd)
    if spread:
        r = state.scene_of_row.shape[0]
        lat = (torch.arange(r, device=images.device) % 3) * 2  # experts 0, 2, 4
        lon = torch.arange(r, device=images.device) % 3  # experts 0, 1, 2
    else:
        lat, lon = state.lateral_logits.argmax(-1), state.longitudinal_logits.argmax(-1)
    memory = model.memory(scene)
    noise = scene_noise(
        images.shape[0], 3, 8, generator=torch.Generator().manual_seed(0), device=images.device
    )
    x0 = diffusion.sample(
        lambda x, t: model.denoise(x, t, state, memory, lat, lon, dispatch=dispatch).x0, noise, steps=steps
    )
    return model.reassemble(x0)


def bench(preset: str, *, reps: int, batch: int, device: torch.device) -> None:
    cfg = PRESETS[preset]
    model = random_model(cfg).to(device)
    diffusion = GaussianDiffusion.from_config(cfg)
    inputs = tuple(x.to(device) for x in random_inputs(cfg, batch))
    counts = model.parameter_counts()
    with torch.inference_mode():
        scene_s = timed(lambda: model.encode_scene(inputs[0]), reps=reps, device=device) / batch
        latency: dict[tuple[str, int, bool], float] = {}
        for spread in (False, True):
            for steps in (1, 2, 3):
                for dispatch in ("dense", "grouped"):

                    def run(steps: int = steps, dispatch: str = dispatch, spread: bool = spread) -> object:
                        return plan(model, diffusion, inputs, steps=steps, dispatch=dispatch, spread=spread)  # type: ignore[arg-type]

                    latency[(dispatch, steps, spread)] = timed(run, reps=reps, device=device) / batch
        state = model.encode_state(model.encode_scene(inputs[0]), inputs[1], inputs[2])
    n_lat = len(set(state.lateral_logits.argmax(-1).tolist()))
    n_lon = len(set(state.longitudinal_logits.argmax(-1).tolist()))
    h, w = cfg.input_hw
    print(
        f"\n{preset}: input {h}x{w} ({cfg.camera_mode}), d_model {cfg.d_model}, {cfg.expert_blocks} DiT blocks/expert"
    )
    print(
        f"  parameters: total {counts['total'] / 1e6:.2f} M, active per row {counts['active_per_row'] / 1e6:.2f} M, "
        f"backbone+FPN {counts['backbone_fpn'] / 1e6:.2f} M"
    )
    print(f"  scene encoding (backbone+FPN+tokens): {1e3 * scene_s:.1f} ms per keyframe")
    for spread in (False, True):
        who = (
            "3 distinct experts per axis (worst case for grouped)"
            if spread
            else f"router's choice ({n_lat} lateral, {n_lon} longitudinal experts)"
        )
        print(f"  experts: {who}")
        print("    steps | dense ms | grouped ms | dense/grouped | scene share (grouped)")
        for steps in (1, 2, 3):
            d, g = latency[("dense", steps, spread)], latency[("grouped", steps, spread)]
            print(
                f"    {steps:5d} | {1e3 * d:8.1f} | {1e3 * g:10.1f} | {d / g:13.2f} | {100 * scene_s / g:6.0f} %"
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
