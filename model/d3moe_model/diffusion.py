"""The diffusion process, kept apart from the network: DDPM schedule, noising, and a DDIM sampler.

The network predicts x0 (the clean normalised trajectory increments) directly. Training noises x0 at a
uniformly drawn t: x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps. Sampling runs N deterministic DDIM steps
(eta = 0, Song et al. 2021) at "trailing" timesteps (Lin et al. 2024, table 2): t_i = round(T - i T / N) - 1,
so with T = 1000 and N = 2 the steps are 999 and 499 and the first step starts from pure noise.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from d3moe_model.config import ModelConfig

DenoiseFn = Callable[
    [torch.Tensor, torch.Tensor], torch.Tensor
]  # (x_t (R, 8, 3), t (R,)) -> x0_hat (R, 8, 3)


def cosine_alphas_bar(num_steps: int, s: float = 0.008, max_beta: float = 0.999) -> torch.Tensor:
    """(T,) cumulative alpha products of the cosine schedule (Nichol & Dhariwal 2021, eq. 17)."""

    def f(t: float) -> float:
        return math.cos((t / num_steps + s) / (1.0 + s) * math.pi / 2.0) ** 2

    betas = torch.tensor(
        [min(1.0 - f(i + 1) / f(i), max_beta) for i in range(num_steps)], dtype=torch.float64
    )  # (T,)
    return torch.cumprod(1.0 - betas, dim=0)


def linear_alphas_bar(num_steps: int) -> torch.Tensor:
    """(T,) cumulative alpha products of the linear schedule (Ho et al. 2020), scaled to T steps."""
    scale = 1000.0 / num_steps
    betas = torch.linspace(scale * 1e-4, scale * 0.02, num_steps, dtype=torch.float64)  # (T,)
    return torch.cumprod(1.0 - betas, dim=0)


class GaussianDiffusion:
    def __init__(self, num_steps: int = 1000, schedule: str = "cosine") -> None:
        if schedule == "cosine":
            self.alphas_bar = cosine_alphas_bar(num_steps)
        elif schedule == "linear":
            self.alphas_bar = linear_alphas_bar(num_steps)
        else:
            raise ValueError(f"unknown beta schedule {schedule!r}")
        self.num_steps = num_steps

    @classmethod
    def from_config(cls, config: ModelConfig) -> GaussianDiffusion:
        return cls(config.diffusion_steps, config.beta_schedule)

    def _abar(self, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        return self.alphas_bar.to(like.device)[t].to(like.dtype)[:, None, None]  # (R, 1, 1)

    def sample_timesteps(self, n: int, *, generator: torch.Generator | None = None) -> torch.Tensor:
        """(n,) int64 timesteps drawn uniformly from [0, T) on the CPU (move them to the device)."""
        return torch.randint(0, self.num_steps, (n,), generator=generator)

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """x_t (R, 8, 3) of clean x0 (R, 8, 3) at timesteps t (R,)."""
        ab = self._abar(t, x0)  # (R, 1, 1)
        return ab.sqrt() * x0 + (1.0 - ab).sqrt() * noise

    def ddim_timesteps(self, steps: int) -> list[int]:
        """Trailing spacing, descending: steps=2 -> [T-1, T/2-1]."""
        if not 1 <= steps <= self.num_steps:
            raise ValueError(f"steps must be in [1, {self.num_steps}], got {steps}")
        return [int(round(self.num_steps - i * self.num_steps / steps)) - 1 for i in range(steps)]

    def ddim_step(self, x_t: torch.Tensor, x0_hat: torch.Tensor, t: int, t_next: int) -> torch.Tensor:
        """Deterministic DDIM update from t to t_next < t given the x0 prediction."""
        ab_t = float(self.alphas_bar[t])
        ab_next = float(self.alphas_bar[t_next])
        eps = (x_t - math.sqrt(ab_t) * x0_hat) / math.sqrt(1.0 - ab_t)  # (R, 8, 3)
        return math.sqrt(ab_next) * x0_hat + math.sqrt(1.0 - ab_next) * eps

    def sample(self, denoise: DenoiseFn, noise: torch.Tensor, *, steps: int = 2) -> torch.Tensor:
        """x0 (R, 8, 3) from pure noise (R, 8, 3) with ``steps`` DDIM steps; the last x0 prediction is returned."""
        timesteps = self.ddim_timesteps(steps)
        x = noise
        x0_hat = noise
        for i, t in enumerate(timesteps):
            t_batch = torch.full((x.shape[0],), t, dtype=torch.long, device=x.device)  # (R,)
            x0_hat = denoise(x, t_batch)  # (R, 8, 3)
            if i + 1 < len(timesteps):
                x = self.ddim_step(x, x0_hat, t, timesteps[i + 1])
        return x0_hat
