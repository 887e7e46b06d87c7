"""Style pools from worker processes, chunk by chunk, equal one call over the whole log."""

from __future__ import annotations

from pathlib import Path

import pytest

from d3moe_converters.navsim import NavsimSource
from d3moe_converters.navsim.mapping import frame_to_contract
from d3moe_logs.logbuild import log_extent
from d3moe_logs.maps import load_map
from d3moe_logs.records import Agents, encode
from d3moe_logs.style_workers import StylePoolWorkers
from d3moe_logs.styles import style_pools_for_sequence
from d3moe_logs.synth import SynthConfig, write_navsim_world


@pytest.mark.parametrize("workers", [1, 2])
def test_pools_from_workers_equal_one_call(tmp_path: Path, workers: int) -> None:
    rep = write_navsim_world(tmp_path, SynthConfig(logs=1, frames=30, seed=4, cameras=("CAM_F0",), image_size=(64, 36)))
    name = rep.log_names[0]
    frames = [frame_to_contract(f) for f in NavsimSource(tmp_path, "synth").load_frames(name)]
    m = load_map(tmp_path / "maps" / f"{name}.geojson").crop(log_extent(frames))
    egos = [f.ego for f in frames]
    agents = [f.agents if f.agents is not None else Agents.empty(f.log_time_ns) for f in frames]
    want = style_pools_for_sequence(egos, agents, map=m)
    with StylePoolWorkers(egos, agents, map=m, workers=workers, chunk=7) as pools:  # chunks cut mid-log
        got = pools.all()
    assert sum(p is not None for p in want) == len(frames) - 8
    assert [None if p is None else encode(p) for p in got] == [None if p is None else encode(p) for p in want]
