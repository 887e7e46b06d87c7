"""Normalisation statistics fitted on the training set; they travel in the checkpoint's JSON header.

The trajectory representation (model/README.md, "Trajectory representation"): a (8, 3) ego-frame trajectory
becomes per-step increments in the keyframe's ego frame,
    d_k = p_k - p_{k-1}   (p_0 = the current pose = 0; the heading increment wrapped to (-pi, pi]),
normalised per coordinate: n_k = (d_k - step_mean) / step_std. Diffusion runs on n (R, 8, 3); the
lateral experts predict its (dy, dtheta) channels, the longitudinal ones dx. Reassembly back to poses is
a cumulative sum of the de-normalised increments: linear, hence differentiable and exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from d3moe_logs.planner_api import EGO_HISTORY_DIM

# Lower bounds on the fitted spreads, in the data's units: a style that never turns must not make the
# normalised dy channel blow up its noise.
EGO_STD_FLOOR = (0.1, 0.1, 0.01, 0.1, 0.1, 0.1, 0.1)  # x m, y m, heading rad, vx, vy m/s, ax, ay m/s^2
STEP_STD_FLOOR = (0.05, 0.05, 0.005)  # dx m, dy m, dtheta rad per 0.5 s step
POSE_SCALE_FLOOR = (0.5, 0.5, 0.05)  # x m, y m, heading rad


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.mod(a + np.pi, 2.0 * np.pi) - np.pi


def poses_to_increments_np(poses: np.ndarray) -> np.ndarray:
    """(..., 8, 3) poses -> (..., 8, 3) per-step increments (heading increments wrapped)."""
    p = np.asarray(poses, dtype=np.float64)
    prev = np.concatenate([np.zeros_like(p[..., :1, :]), p[..., :-1, :]], axis=-2)
    d = p - prev
    d[..., 2] = _wrap(d[..., 2])
    return d


@dataclass(frozen=True)
class Normalization:
    """Per-column statistics of the inputs and targets (all tuples of floats, JSON-ready)."""

    ego_mean: tuple[float, ...]  # (7,) per EgoHistoryColumn, pooled over the four history frames
    ego_std: tuple[float, ...]  # (7,)
    step_mean: tuple[float, ...]  # (3,) mean increment (dx, dy, dtheta) per 0.5 s step
    step_std: tuple[float, ...]  # (3,)
    pose_scale: tuple[float, ...]  # (3,) RMS of (x, y, heading) over all waypoints: L_traj's units

    def __post_init__(self) -> None:
        for name, n in (
            ("ego_mean", 7),
            ("ego_std", 7),
            ("step_mean", 3),
            ("step_std", 3),
            ("pose_scale", 3),
        ):
            v = getattr(self, name)
            if len(v) != n or not all(math.isfinite(x) for x in v):
                raise ValueError(f"normalization.{name} must be {n} finite floats, got {v}")
        for name in ("ego_std", "step_std", "pose_scale"):
            if min(getattr(self, name)) <= 0:
                raise ValueError(f"normalization.{name} must be positive")

    @classmethod
    def identity(cls) -> Normalization:
        """No-op statistics (for a freshly built model before any data is seen)."""
        return cls((0.0,) * 7, (1.0,) * 7, (0.0,) * 3, (1.0,) * 3, (1.0,) * 3)

    @classmethod
    def fit(cls, ego_history: np.ndarray, targets: np.ndarray, target_valid: np.ndarray) -> Normalization:
        """From (N, 4, 7) histories, (N, 3, 8, 3) style targets and their (N, 3) validity."""
        ego = np.asarray(ego_history, dtype=np.float64).reshape(-1, EGO_HISTORY_DIM)  # (4 N, 7)
        valid = np.asarray(target_valid, dtype=bool)
        poses = np.asarray(targets, dtype=np.float64)[valid]  # (M, 8, 3)
        if ego.shape[0] == 0 or poses.shape[0] == 0:
            raise ValueError("cannot fit normalisation on an empty training set")
        steps = poses_to_increments_np(poses).reshape(-1, 3)  # (8 M, 3)
        flat = poses.reshape(-1, 3)
        return cls(
            ego_mean=tuple(float(x) for x in ego.mean(axis=0)),
            ego_std=tuple(float(x) for x in np.maximum(ego.std(axis=0), EGO_STD_FLOOR)),
            step_mean=tuple(float(x) for x in steps.mean(axis=0)),
            step_std=tuple(float(x) for x in np.maximum(steps.std(axis=0), STEP_STD_FLOOR)),
            pose_scale=tuple(float(x) for x in np.maximum(np.sqrt((flat**2).mean(axis=0)), POSE_SCALE_FLOOR)),
        )

    def to_dict(self) -> dict[str, list[float]]:
        return {
            k: list(getattr(self, k)) for k in ("ego_mean", "ego_std", "step_mean", "step_std", "pose_scale")
        }

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> Normalization:
        try:
            return cls(**{k: tuple(float(x) for x in raw[k]) for k in cls.__dataclass_fields__})
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed normalization record: {exc}") from None


# --- torch side (buffers live on the network, see D3MoE.set_normalization) ---


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Wrap to (-pi, pi] through atan2, differentiable everywhere."""
    return torch.atan2(torch.sin(a), torch.cos(a))


def poses_to_increments(poses: torch.Tensor) -> torch.Tensor:
    """(R, 8, 3) poses -> (R, 8, 3) per-step increments, heading increments wrapped."""
    prev = torch.cat([torch.zeros_like(poses[:, :1]), poses[:, :-1]], dim=1)  # (R, 8, 3)
    d = poses - prev
    return torch.cat([d[..., :2], wrap_angle(d[..., 2:])], dim=-1)  # (R, 8, 3)
