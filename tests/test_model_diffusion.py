"""The diffusion process: schedules, trailing DDIM timesteps, noising, and the sampler's algebra."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from d3moe_model.diffusion import GaussianDiffusion  # noqa: E402
from d3moe_model.inference import scene_noise  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_cpu_thread")  # conftest.py


@pytest.mark.parametrize("schedule", ["cosine", "linear"])
def test_schedules_decrease_from_clean_to_pure_noise(schedule: str) -> None:
    d = GaussianDiffusion(1000, schedule)
    ab = d.alphas_bar
    assert ab.shape == (1000,)
    assert torch.all(ab[1:] < ab[:-1])
    assert ab[0] > 0.99 and ab[-1] < 1e-3


def test_trailing_timesteps_start_from_the_last_step() -> None:
    d = GaussianDiffusion(1000)
    assert d.ddim_timesteps(1) == [999]
    assert d.ddim_timesteps(2) == [999, 499]
    assert d.ddim_timesteps(3) == [999, 666, 332]
    assert GaussianDiffusion(100).ddim_timesteps(4) == [99, 74, 49, 24]
    with pytest.raises(ValueError):
        d.ddim_timesteps(0)


def test_q_sample_interpolates_signal_and_noise() -> None:
    d = GaussianDiffusion(1000)
    x0 = torch.ones(2, 8, 3)
    noise = torch.full((2, 8, 3), -1.0)
    x = d.q_sample(x0, torch.tensor([0, 999]), noise)
    ab0, ab1 = float(d.alphas_bar[0]), float(d.alphas_bar[999])
    assert torch.allclose(x[0], torch.full((8, 3), ab0**0.5 - (1 - ab0) ** 0.5))
    assert torch.allclose(x[1], torch.full((8, 3), ab1**0.5 - (1 - ab1) ** 0.5))


def test_sampler_with_an_oracle_denoiser_returns_its_x0() -> None:
    d = GaussianDiffusion(1000)
    target = torch.randn(3, 8, 3)
    seen: list[int] = []

    def oracle(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        seen.append(int(t[0]))
        return target

    out = d.sample(oracle, torch.randn(3, 8, 3), steps=3)
    assert torch.equal(out, target)
    assert seen == [999, 666, 332]


def test_ddim_step_keeps_the_noise_direction() -> None:
    d = GaussianDiffusion(1000)
    x0 = torch.randn(4, 8, 3)
    eps = torch.randn(4, 8, 3)
    x_t = d.q_sample(x0, torch.full((4,), 999), eps)
    x_next = d.ddim_step(x_t, x0, 999, 499)
    expected = d.q_sample(x0, torch.full((4,), 499), eps)
    assert torch.allclose(x_next, expected, atol=1e-5)


def test_scene_noise_is_shared_by_styles_and_seeded() -> None:
    a = scene_noise(2, 3, 8, generator=torch.Generator().manual_seed(1), device=torch.device("cpu"))
    b = scene_noise(2, 3, 8, generator=torch.Generator().manual_seed(1), device=torch.device("cpu"))
    assert a.shape == (6, 8, 3) and torch.equal(a, b)
    assert torch.equal(a[0], a[1]) and torch.equal(a[1], a[2])
    assert not torch.equal(a[0], a[3])
