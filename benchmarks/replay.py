"""Replay end to end beside pure planner inference on the same keyframes, in one run (tiny built-in preset).

Prints per-keyframe milliseconds for: the planner alone (inputs prepared beforehand), the whole replay
(read + decode + plan + score + select + copy + write), and their ratio (target <= 1.2), plus keyframes/s.

Run: python benchmarks/replay.py [--logs 2 --frames 60 --batch 16]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from d3moe_converters.navsim import convert_navsim
from d3moe_logs.dataset import LogKeyframes
from d3moe_logs.reader import LogReader
from d3moe_logs.replay import ReplayOptions, _batch_inputs, replay_log
from d3moe_logs.synth import SynthConfig, write_navsim_world
from d3moe_model.builtin import resolve_checkpoint
from d3moe_model.planner import TorchPlanner


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=int, default=2)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=2)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="d3moe-bench-replay-"))
    write_navsim_world(work / "world", SynthConfig(logs=args.logs, frames=args.frames, seed=2000, image_size=(512, 288)))
    logs = [Path(r.output) for r in convert_navsim(work / "world", "synth", work / "logs") if r.output]
    planner = TorchPlanner.from_checkpoint(resolve_checkpoint("builtin"))
    options = ReplayOptions(batch=args.batch, steps=args.steps)
    pure_s, n_pure = 0.0, 0
    for log in logs:  # inputs prepared first, then only planner.plan is timed
        lk = LogKeyframes.read(log)
        kis = [i for i in range(len(lk.times_ns)) if lk.eligibility(i, planner.cameras, need_pool=False) is None]
        with LogReader(log) as r:
            batches = [_batch_inputs(r, lk, kis[i : i + args.batch], planner) for i in range(0, len(kis), args.batch)]
        for b in batches:
            t0 = time.perf_counter()
            planner.plan(b, steps=args.steps, seed=0)
            pure_s += time.perf_counter() - t0
            n_pure += len(b)
    total_s, n_total = 0.0, 0
    for log in logs:
        t0 = time.perf_counter()
        rep = replay_log(log, work / "out" / f"{log.stem}.replay.mcap", planner, options)
        total_s += time.perf_counter() - t0
        n_total += rep.planned
    pure_ms, e2e_ms = 1000 * pure_s / n_pure, 1000 * total_s / n_total
    print(f"{n_total} keyframes, preset {planner.model.config.name}, {args.steps} DDIM steps, batch {args.batch}")
    print(f"  planner alone        {pure_ms:8.1f} ms/keyframe")
    print(f"  replay end to end    {e2e_ms:8.1f} ms/keyframe   ({n_total / total_s:.1f} keyframes/s)")
    print(f"  ratio replay/planner {e2e_ms / pure_ms:8.2f}   (target <= 1.2)")


if __name__ == "__main__":
    main()
