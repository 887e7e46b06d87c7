"""End-to-end sampling: images, history and command in; three style trajectories and the routing out.

The scene is encoded once (backbone, FPN tokens, state fusion, routing, then each chosen expert's visual
keys/values) and reused by the three styles and every DDIM step; only the experts run per step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from d3moe_logs.errors import ConfigError
from d3moe_model.diffusion import GaussianDiffusion
from d3moe_model.network import D3MoE
from d3moe_model.normalization import wrap_angle


@dataclass(frozen=True, eq=False)
class Generation:
    poses: torch.Tensor  # (B, 3, 8, 3) (x, y, heading) in the keyframe's ego frame, heading wrapped
    lateral_probs: torch.Tensor  # (B, 3, 5)
    longitudinal_probs: torch.Tensor  # (B, 3, 3)
    lateral_expert: torch.Tensor  # (B, 3) int64, the experts that ran
    longitudinal_expert: torch.Tensor  # (B, 3) int64


def check_force_experts(model: D3MoE, force_experts: tuple[int, int] | None) -> None:
    if force_experts is None:
        return
    lat, lon = force_experts
    n_lat, n_lon = model.config.n_lateral_experts, model.config.n_longitudinal_experts
    if not (0 <= lat < n_lat and 0 <= lon < n_lon):
        raise ConfigError(
            f"force_experts {force_experts} out of range: lateral < {n_lat}, longitudinal < {n_lon}"
        )


def scene_noise(
    batch_size: int,
    n_styles: int,
    n_waypoints: int,
    *,
    generator: torch.Generator | None,
    device: torch.device,
) -> torch.Tensor:
    """(R, 8, 3) standard normal noise, one draw per scene shared by its styles; drawn on the CPU so a seed
    gives the same trajectories on any device."""
    noise = torch.randn((batch_size, n_waypoints, 3), generator=generator)  # (B, 8, 3)
    return noise.repeat_interleave(n_styles, dim=0).to(device)  # (R, 8, 3)


def generate(
    model: D3MoE,
    diffusion: GaussianDiffusion,
    images: torch.Tensor,
    ego_history: torch.Tensor,
    command: torch.Tensor,
    *,
    steps: int = 2,
    generator: torch.Generator | None = None,
    force_experts: tuple[int, int] | None = None,
    dispatch: str = "grouped",
) -> Generation:
    """images (B, ncam, H, W, 3) uint8, ego_history (B, 4, 7), command (B, 4), all on the model's device."""
    check_force_experts(model, force_experts)
    b = images.shape[0]
    n_styles = model.config.n_styles
    scene = model.encode_scene(images)
    state = model.encode_state(scene, ego_history, command)
    lat_probs = state.lateral_logits.softmax(dim=-1)  # (R, 5)
    lon_probs = state.longitudinal_logits.softmax(dim=-1)  # (R, 3)
    if force_experts is None:
        lat_idx = lat_probs.argmax(dim=-1)  # (R,)
        lon_idx = lon_probs.argmax(dim=-1)  # (R,)
    else:
        lat_idx = torch.full_like(lat_probs[:, 0], force_experts[0], dtype=torch.long)
        lon_idx = torch.full_like(lon_probs[:, 0], force_experts[1], dtype=torch.long)
    memory = model.memory(scene)
    noise = scene_noise(b, n_styles, model.config.n_waypoints, generator=generator, device=images.device)

    def denoise(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return model.denoise(x_t, t, state, memory, lat_idx, lon_idx, dispatch=dispatch).x0

    x0 = diffusion.sample(denoise, noise, steps=steps)  # (R, 8, 3)
    poses = model.reassemble(x0)  # (R, 8, 3)
    poses = torch.cat([poses[..., :2], wrap_angle(poses[..., 2:])], dim=-1)
    return Generation(
        poses=poses.view(b, n_styles, *poses.shape[1:]),
        lateral_probs=lat_probs.view(b, n_styles, -1),
        longitudinal_probs=lon_probs.view(b, n_styles, -1),
        lateral_expert=lat_idx.view(b, n_styles),
        longitudinal_expert=lon_idx.view(b, n_styles),
    )
