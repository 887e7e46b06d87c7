"""d3moe_model: the torch D3-MoE planner — backbone, router, DiT experts, diffusion, training, checkpoints.

The public entry points:
- ``config.get_preset`` / ``config.PRESETS`` and ``network.D3MoE``: the network;
- ``diffusion.GaussianDiffusion`` and ``inference.generate``: sampling;
- ``train.train`` and ``train.evaluate``: training and validation over any ``data.KeyframeSource``;
- ``checkpoint.save_checkpoint`` / ``load_checkpoint``: safetensors + JSON, never pickle;
- ``planner.TorchPlanner``: the ``d3moe_logs.planner_api.Planner`` implementation.
Submodules are imported on use; importing this package imports nothing heavy.
"""

from __future__ import annotations

from d3moe_model._version import __version__

__all__ = ["__version__"]
