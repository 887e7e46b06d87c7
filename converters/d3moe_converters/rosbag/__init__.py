"""ROS1 and ROS2 bags to d3moe MCAP logs (everything passed through), and a synthetic ROS bag writer.

The names below load on first use, so importing the CLI module (``d3moe-logs --help``) stays light.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from d3moe_converters.rosbag.convert import RosbagOptions, RosbagReport, convert_rosbag
    from d3moe_converters.rosbag.synth import SynthBagOptions, write_synth_bag

__all__ = ["RosbagOptions", "RosbagReport", "SynthBagOptions", "convert_rosbag", "write_synth_bag"]

_HOME = {
    "RosbagOptions": "convert",
    "RosbagReport": "convert",
    "convert_rosbag": "convert",
    "SynthBagOptions": "synth",
    "write_synth_bag": "synth",
}


def __getattr__(name: str) -> Any:
    if name in _HOME:
        import importlib

        return getattr(importlib.import_module(f"d3moe_converters.rosbag.{_HOME[name]}"), name)
    raise AttributeError(f"module 'd3moe_converters.rosbag' has no attribute {name!r}")
