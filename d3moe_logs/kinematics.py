"""Kinematic features of ego-frame trajectories, shared by the style pool, routing labels and evaluation.

A trajectory is (..., 8, 3) of (x, y, heading) at 0.5 s, the current pose (the origin) excluded.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from d3moe_logs.contract import TRAJ_DT_S


class Feature(IntEnum):
    """Columns of a (..., 4) feature array (DESIGN section 4, routing labels)."""

    NET_HEADING_CHANGE_RAD = 0  # heading of the last pose (counter-clockwise positive = left)
    MAX_LATERAL_M = 1  # the lateral offset of largest magnitude, signed (left positive)
    MEAN_SPEED_MPS = 2
    MEAN_ACCEL_MPS2 = 3  # mean longitudinal acceleration over the horizon


FEATURE_NAMES = tuple(f.name.lower() for f in Feature)


def with_origin(poses: np.ndarray) -> np.ndarray:
    """(..., K+1, 3): the trajectory with the current pose (0, 0, 0) prepended."""
    p = np.asarray(poses, dtype=np.float64)
    zero = np.zeros(p.shape[:-2] + (1, 3))
    return np.concatenate([zero, p], axis=-2)


def segment_speeds(poses: np.ndarray, dt_s: float = TRAJ_DT_S) -> np.ndarray:
    """(..., K) mean speed over each 0.5 s segment, origin included."""
    full = with_origin(poses)
    return np.linalg.norm(np.diff(full[..., :2], axis=-2), axis=-1) / dt_s


def trajectory_features(poses: np.ndarray, dt_s: float = TRAJ_DT_S) -> np.ndarray:
    """(..., 4) features of (..., K, 3) trajectories, columns per :class:`Feature`."""
    p = np.asarray(poses, dtype=np.float64)
    speeds = segment_speeds(p, dt_s)  # (..., K)
    lat = p[..., 1]
    idx = np.argmax(np.abs(lat), axis=-1)
    max_lat = np.take_along_axis(lat, idx[..., None], axis=-1)[..., 0]
    horizon_s = dt_s * (speeds.shape[-1] - 1)
    mean_acc = (speeds[..., -1] - speeds[..., 0]) / horizon_s
    return np.stack([p[..., -1, 2], max_lat, speeds.mean(axis=-1), mean_acc], axis=-1)


def features_dict(poses: np.ndarray) -> dict[str, float]:
    """The features of one (K, 3) trajectory by name."""
    f = trajectory_features(poses)
    return {name: float(f[i]) for i, name in enumerate(FEATURE_NAMES)}
