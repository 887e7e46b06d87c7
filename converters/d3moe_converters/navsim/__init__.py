"""NAVSIM / OpenScene logs (``navsim_logs/<split>/*.pkl`` + ``sensor_blobs/<split>/``) to d3moe MCAP."""

from __future__ import annotations

from d3moe_converters.navsim.convert import ConvertReport, convert_log, convert_navsim
from d3moe_converters.navsim.mapping import frame_to_contract
from d3moe_converters.navsim.source import NavsimSource
from d3moe_converters.navsim.unpickle import restricted_load, restricted_loads

__all__ = [
    "ConvertReport",
    "NavsimSource",
    "convert_log",
    "convert_navsim",
    "frame_to_contract",
    "restricted_load",
    "restricted_loads",
]
