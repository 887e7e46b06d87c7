"""d3moe-logs: MCAP log tooling for the D3-MoE style-controllable diffusion MoE driving planner."""

from __future__ import annotations

__version__ = "0.1.0"
