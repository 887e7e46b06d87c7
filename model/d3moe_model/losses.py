"""The training objective (paper): L = L_traj + 10 L_route + 20 L_expert, with L_traj = 10 L1 + 5 L2.

- L_traj: L1 and squared error on the reassembled trajectory of the final x0 prediction, in units of the
  training set's per-coordinate pose RMS (``Normalization.pose_scale``), so x, y and heading weigh alike
  and the total stays O(1) whatever the speeds in the data.
- L_route: KL(soft label || router softmax), lateral plus longitudinal.
- L_expert: deep supervision, L1 of each supervised block's output head against the target components
  (lateral: dy, dtheta; longitudinal: dx) in the normalised increment space, weighted by the block weights
  (0.3, 0.65, 1.0 on the last three blocks, ModelConfig.block_loss_weights) and divided by their sum so the
  term's scale does not depend on the preset's depth.
Rows whose style target is not valid (``target_valid`` False) count in no term.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from d3moe_model.network import DenoiseOutput


@dataclass(frozen=True)
class LossWeights:
    traj_l1: float = 10.0
    traj_l2: float = 5.0
    route: float = 10.0
    expert: float = 20.0


@dataclass(frozen=True, eq=False)
class LossBreakdown:
    total: torch.Tensor  # () the optimised scalar
    traj: torch.Tensor  # () 10 L1 + 5 L2
    route: torch.Tensor  # () KL lateral + KL longitudinal
    expert: torch.Tensor  # () deep-supervised component L1

    def as_floats(self) -> dict[str, float]:
        return {k: float(getattr(self, k).detach()) for k in ("total", "traj", "route", "expert")}


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of x (R, ...) over the rows where mask (R,) is True (0 when none is)."""
    per_row = x.reshape(x.shape[0], -1).mean(dim=1)  # (R,)
    m = mask.to(per_row.dtype)
    return (per_row * m).sum() / m.sum().clamp(min=1.0)


def kl_to_router(soft: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """(R,) KL(soft || softmax(logits)) per row."""
    return (soft * (soft.clamp(min=1e-12).log() - F.log_softmax(logits, dim=-1))).sum(dim=-1)


def d3moe_loss(
    out: DenoiseOutput,
    *,
    x0_target: torch.Tensor,
    poses_pred: torch.Tensor,
    poses_target: torch.Tensor,
    pose_scale: torch.Tensor,
    lateral_logits: torch.Tensor,
    longitudinal_logits: torch.Tensor,
    lateral_soft: torch.Tensor,
    longitudinal_soft: torch.Tensor,
    valid: torch.Tensor,
    block_weights: tuple[float, ...],
    weights: LossWeights = LossWeights(),
) -> LossBreakdown:
    """All per-row inputs are (R, ...): x0_target (R, 8, 3) normalised increments; poses (R, 8, 3) in m/rad
    (heading unwrapped, as reassembled); soft labels (R, 5) / (R, 3); valid (R,) bool."""
    err = (poses_pred - poses_target) / pose_scale  # (R, 8, 3)
    l1 = _masked_mean(err.abs(), valid)
    l2 = _masked_mean(err.square(), valid)
    traj = weights.traj_l1 * l1 + weights.traj_l2 * l2

    route = _masked_mean(kl_to_router(lateral_soft, lateral_logits), valid) + _masked_mean(
        kl_to_router(longitudinal_soft, longitudinal_logits), valid
    )

    supervised = [w for w in block_weights if w > 0]
    if len(supervised) != len(out.lateral_preds) or len(supervised) != len(out.longitudinal_preds):
        raise ValueError("one block weight per output head is required")
    expert = x0_target.new_zeros(())
    for w, lat, lon in zip(supervised, out.lateral_preds, out.longitudinal_preds):
        comp = torch.cat(
            [(lon - x0_target[..., :1]).abs(), (lat - x0_target[..., 1:]).abs()], dim=-1
        )  # (R, 8, 3)
        expert = expert + w * _masked_mean(comp, valid)
    expert = expert / sum(supervised)

    total = traj + weights.route * route + weights.expert * expert
    return LossBreakdown(total=total, traj=traj, route=route, expert=expert)
