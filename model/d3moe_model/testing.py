"""Helpers for tests and benchmarks: deterministic non-trivial weights and random inputs, torch-RNG free.

A freshly initialised D3MoE outputs a constant trajectory (its output heads and AdaLN gates start at zero),
so tests that must see every part of the network at work — the golden test, dense == grouped — first fill
all parameters from a seeded numpy generator. That fill does not depend on torch's initialisers, so the
golden values survive a torch upgrade that changes them.
"""

from __future__ import annotations

import numpy as np
import torch

from d3moe_model.config import ModelConfig
from d3moe_model.network import D3MoE
from d3moe_model.normalization import Normalization

# Plausible statistics of NAVSIM-like data: ~7 m/s, small turns.
EXAMPLE_NORMALIZATION = Normalization(
    ego_mean=(-4.0, 0.0, 0.0, 7.0, 0.0, 0.0, 0.0),
    ego_std=(4.0, 0.5, 0.05, 3.0, 0.2, 0.8, 0.5),
    step_mean=(3.5, 0.05, 0.005),
    step_std=(1.5, 0.2, 0.03),
    pose_scale=(15.0, 2.0, 0.2),
)


@torch.no_grad()
def fill_parameters(model: torch.nn.Module, seed: int = 0) -> None:
    """Overwrite every parameter: matrices ~ N(0, 1/fan_in), 1-D weights ~ 1 + N(0, 0.1^2), biases ~ N(0, 0.05^2)."""
    rng = np.random.default_rng(seed)
    for name, p in sorted(model.named_parameters()):
        shape = tuple(p.shape)
        if p.ndim >= 2:
            fan_in = int(np.prod(shape[1:]))
            value = rng.standard_normal(shape) / np.sqrt(fan_in)
        elif name.endswith("weight"):
            value = 1.0 + 0.1 * rng.standard_normal(shape)
        else:
            value = 0.05 * rng.standard_normal(shape)
        p.copy_(torch.from_numpy(value.astype(np.float32)))


def random_model(config: ModelConfig, seed: int = 0) -> D3MoE:
    """A D3MoE in eval mode with :func:`fill_parameters` weights and EXAMPLE_NORMALIZATION."""
    model = D3MoE(config, EXAMPLE_NORMALIZATION)
    fill_parameters(model, seed)
    return model.eval()


def random_inputs(
    config: ModelConfig, batch_size: int, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """images (B, ncam, H, W, 3) uint8, ego_history (B, 4, 7), command (B, 4) one-hot, all seeded numpy."""
    rng = np.random.default_rng(seed)
    h, w = config.image_hw
    images = rng.integers(0, 256, size=(batch_size, len(config.cameras), h, w, 3), dtype=np.uint8)
    ego = rng.standard_normal((batch_size, 4, 7)).astype(np.float32) * np.array(
        [4.0, 0.5, 0.05, 3.0, 0.2, 0.8, 0.5], dtype=np.float32
    ) + np.array([-4.0, 0.0, 0.0, 7.0, 0.0, 0.0, 0.0], dtype=np.float32)
    command = np.eye(4, dtype=np.float32)[rng.integers(0, 4, size=batch_size)]
    return torch.from_numpy(images), torch.from_numpy(ego), torch.from_numpy(command)
