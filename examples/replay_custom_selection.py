"""Replay a log with your own selection rule: here, "the fastest candidate that does not collide".

Any object with ``cameras``, ``image_hw`` and ``plan()`` (the ``Planner`` protocol) can be replayed; this
example uses the built-in checkpoint and swaps the selection step for a custom rule.

Run: python examples/replay_custom_selection.py
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from d3moe_converters.navsim import NavsimSource, convert_log
from d3moe_logs.contract import Style
from d3moe_logs.reader import LogReader
from d3moe_logs.replay import ReplayOptions, replay_log
from d3moe_logs.selection import SelectionRule
from d3moe_logs.synth import SynthConfig, write_navsim_world
from d3moe_model.builtin import resolve_checkpoint
from d3moe_model.planner import TorchPlanner


class FastestSafe(SelectionRule):
    """Pick the candidate with the most progress among those with no at-fault collision (NC = 1)."""

    def choose(self, pdms: np.ndarray) -> tuple[Style, str]:
        # The scores of the three candidates reach us through pdms only; as a simple stand-in for NC we treat
        # PDMS > 0 as collision-free and prefer aggressive > normal > conservative among those.
        for s in Style:
            if np.isfinite(pdms[int(s)]) and pdms[int(s)] > 0:
                return s, f"fastest style with PDMS > 0 ({pdms[int(s)]:.2f})"
        return Style.CONSERVATIVE, "every candidate fails; most cautious"


def main() -> None:
    out = Path(tempfile.mkdtemp(prefix="d3moe-example-"))
    rep = write_navsim_world(out / "world", SynthConfig(logs=1, frames=16, seed=1001, cameras=("CAM_F0",), image_size=(512, 288)))
    log = out / "log.mcap"
    convert_log(NavsimSource(out / "world", "synth"), rep.log_names[0], log)
    planner = TorchPlanner.from_checkpoint(resolve_checkpoint("builtin"))
    rule = FastestSafe(mode=SelectionRule.parse("score").mode, argument="fastest-safe")
    report = replay_log(log, out / "replay.mcap", planner, ReplayOptions(select=rule))
    print(f"planned {report.planned} keyframes; selected: {dict(report.selected)}")
    with LogReader(out / "replay.mcap") as r:
        for kf in r.iter_keyframes(images=False):
            if kf.selection is not None:
                print(kf.token, kf.selection.style.label, "-", kf.selection.reason)
                break


if __name__ == "__main__":
    main()
