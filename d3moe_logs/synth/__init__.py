"""The synthetic NAVSIM world: procedural roads, traffic and a driven ego, rendered by pinhole cameras.

It is the project's built-in default data and the training set of the built-in planner checkpoint.

- :class:`SynthConfig` -- what to generate;
- :func:`generate_log` -- one log in memory (:class:`SynthLog`: map, ego, road users, calibration, and
  ``render(frame_idx, camera)`` for camera images), independent of any file format;
- :func:`write_navsim_world` -- logs written in the NAVSIM / OpenScene layout (:class:`SynthReport`).

Modules: ``roads`` (road network and map), ``traffic`` (IDM drivers), ``world`` (a log), ``camera``
(calibration), ``render`` (rasteriser), ``navsim`` (the writer).
"""

from __future__ import annotations

from d3moe_logs.synth.config import SynthConfig
from d3moe_logs.synth.navsim import SynthReport, navsim_frames, write_navsim_world
from d3moe_logs.synth.world import AgentsFrame, EgoTrack, SynthLog, Track, driving_command, generate_log

__all__ = [
    "AgentsFrame",
    "EgoTrack",
    "SynthConfig",
    "SynthLog",
    "SynthReport",
    "Track",
    "driving_command",
    "generate_log",
    "navsim_frames",
    "write_navsim_world",
]
