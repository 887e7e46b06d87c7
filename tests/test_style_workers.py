"""Style pools from worker processes, chunk by chunk, equal one call over the whole log."""

from __future__ import annotations

from pathlib import Path

import pytest

from d3moe_converters.navsim import NavsimSource
from d3moe_converters.navsim.mapping import frame_to_contract
from d3moe_logs.logbuild import log_extent
from d3moe_logs.maps import load_map
from d3moe_logs.records import Agents, encode
from d3moe_logs.style_workers import ComfortTally, StylePoolWorkers
from d3moe_logs.styles import style_pools_for_sequence
from d3moe_logs.synth import SynthConfig, write_navsim_world


@pytest.mark.parametrize(("workers", "one_by_one"), [(1, False), (2, False), (2, True), (1, True)])
def test_pools_from_workers_equal_one_call(tmp_path: Path, workers: int, one_by_one: bool) -> None:
    """All keyframes at once, or one by one (each chunk started when its keyframes and the 8 after are in)."""
    rep = write_navsim_world(tmp_path, SynthConfig(logs=1, frames=30, seed=4, cameras=("CAM_F0",), image_size=(64, 36)))
    name = rep.log_names[0]
    frames = [frame_to_contract(f) for f in NavsimSource(tmp_path, "synth").load_frames(name)]
    m = load_map(tmp_path / "maps" / f"{name}.geojson").crop(log_extent(frames))
    egos = [f.ego for f in frames]
    agents = [f.agents if f.agents is not None else Agents.empty(f.log_time_ns) for f in frames]
    want = style_pools_for_sequence(egos, agents, map=m)
    if not one_by_one:
        with StylePoolWorkers(egos, agents, map=m, workers=workers, chunk=7) as pools:  # chunks cut mid-log
            got = pools.all()
    else:
        with StylePoolWorkers(egos[:3], agents[:3], map=m, workers=workers, chunk=7, total=len(egos)) as pools:
            with pytest.raises(RuntimeError, match="not added yet"):
                pools.get(0)  # keyframes 0-6 need the 8 after them: 15 in
            got = []
            for i in range(3, len(egos)):
                pools.add(egos[i], agents[i])
                if i == 14:
                    got += [pools.get(k) for k in range(7)]  # the first chunk, while the others are to come
            got += [pools.get(k) for k in range(7, len(egos))]
            with pytest.raises(ValueError, match="more than"):
                pools.add(egos[0], agents[0])
    assert sum(p is not None for p in want) == len(frames) - 8
    assert [None if p is None else encode(p) for p in got] == [None if p is None else encode(p) for p in want]


def test_comfort_tally_counts_kept_trajectories_that_fail_comfort() -> None:
    import numpy as np

    from d3moe_logs.contract import Style
    from d3moe_logs.records import StylePool, StyleTrajectory

    def pool(failing: set[Style]) -> StylePool:
        trajs = tuple(StyleTrajectory(s, np.zeros((8, 3)), {}, "logged", scores={"c": 0.0 if s in failing else 1.0}) for s in Style)
        return StylePool(0, "t", trajs)  # type: ignore[arg-type]

    tally = ComfortTally()
    for p in (pool(set()), None, pool({Style.AGGRESSIVE, Style.NORMAL}), pool({Style.AGGRESSIVE, Style.CONSERVATIVE})):
        tally.add(p)
    note = tally.note()
    assert note is not None and "aggressive in 2 and conservative in 1 of 3 keyframes" in note
    assert note.endswith("the logged drive fails them in 1")
    quiet = ComfortTally()
    quiet.add(pool({Style.NORMAL}))  # the logged drive alone: nothing was kept that the pool made
    assert quiet.note() is None
