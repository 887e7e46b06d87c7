"""Pinhole projection of ego-frame points into a camera image: numpy only (no torch, no rerun).

Shared by the Rerun recording (2-D line strips over the camera image) and the OpenCV overlay, so what the
viewer shows and what the look-at-it check renders come from one code path.

Frames: ``ego`` is the rear axle (x forward, y left, z up), its ground plane is z = 0; the camera frame is
the optical frame (x right, y down, z forward). ``ego_from_camera`` (4, 4) maps camera points into ego.
Distortion is ignored (the calibration's D is not applied): trajectories are drawn with the ideal pinhole.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from d3moe_logs.foxglove import Transform
from d3moe_logs.geometry import quat_wxyz_to_matrix, se3, se3_inverse
from d3moe_logs.kinematics import with_origin

NEAR_M = 0.5  # points closer to the camera plane than this count as behind it


@dataclass(frozen=True, eq=False)
class CameraModel:
    """What projection needs of one camera at one keyframe."""

    name: str
    intrinsic: np.ndarray  # (3, 3) K, pixels
    ego_from_camera: np.ndarray  # (4, 4)
    width: int
    height: int


def matrix_from_transform(t: Transform) -> np.ndarray:
    """(4, 4) ``parent_from_child`` of a contract transform."""
    return se3(quat_wxyz_to_matrix(t.rotation_wxyz), np.asarray(t.translation, dtype=np.float64))


def camera_model(name: str, calibration: Any, ego_from_camera: Transform | np.ndarray) -> CameraModel:
    """A :class:`CameraModel` from a ``foxglove.CameraCalibration`` and the ``ego -> camera`` transform."""
    k = np.asarray(list(calibration.K), dtype=np.float64).reshape(3, 3)
    m = ego_from_camera if isinstance(ego_from_camera, np.ndarray) else matrix_from_transform(ego_from_camera)
    return CameraModel(name, k, np.asarray(m, dtype=np.float64), int(calibration.width), int(calibration.height))


def ground_points(poses: np.ndarray, *, include_origin: bool = True) -> np.ndarray:
    """(K(+1), 3) ground-plane points (x, y, 0) of a (K, 3) ego-frame trajectory; the origin prepended."""
    p = with_origin(poses) if include_origin else np.asarray(poses, dtype=np.float64)
    return np.column_stack([p[:, 0], p[:, 1], np.zeros(len(p))])


def project_ego_points(
    points_ego: np.ndarray,
    ego_from_camera: np.ndarray,
    intrinsic: np.ndarray,
    width: int,
    height: int,
    *,
    near_m: float = NEAR_M,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) of ego-frame points (N, 3), and a (N,) mask: in front of the camera and inside the image.

    Pixels of points behind the camera are NaN.
    """
    pts = np.asarray(points_ego, dtype=np.float64).reshape(-1, 3)
    cam = _to_camera(pts, ego_from_camera)  # (N, 3) optical frame
    z = cam[:, 2]
    in_front = z > near_m
    uv = np.full((len(pts), 2), np.nan)
    if in_front.any():
        uvw = cam[in_front] @ np.asarray(intrinsic, dtype=np.float64).T  # (M, 3)
        uv[in_front] = uvw[:, :2] / uvw[:, 2:3]
    with np.errstate(invalid="ignore"):
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= width) & (uv[:, 1] >= 0) & (uv[:, 1] <= height)
    return uv, in_front & inside


def project_polyline(
    points_ego: np.ndarray,
    ego_from_camera: np.ndarray,
    intrinsic: np.ndarray,
    *,
    near_m: float = NEAR_M,
) -> list[np.ndarray]:
    """A 3-D polyline (N, 3) in ego as 2-D pixel strips, clipped at the camera's near plane.

    A segment that crosses the near plane is cut where it crosses; the parts behind the camera are dropped,
    so one polyline can give zero, one or several strips (each (M, 2), M >= 2). Strips may leave the image
    rectangle: the drawing code clips at the image border.
    """
    cam = _to_camera(np.asarray(points_ego, dtype=np.float64).reshape(-1, 3), ego_from_camera)
    k = np.asarray(intrinsic, dtype=np.float64)
    strips: list[np.ndarray] = []
    current: list[np.ndarray] = []
    for i in range(len(cam)):
        p = cam[i]
        front = p[2] > near_m
        if i > 0:
            q = cam[i - 1]
            q_front = q[2] > near_m
            if front != q_front:  # the segment q -> p crosses the near plane: cut it there
                a = (near_m - q[2]) / (p[2] - q[2])
                cut = q + a * (p - q)
                current.append(cut)
                if q_front:  # leaving the visible side: the strip ends at the cut
                    strips.append(np.array(current))
                    current = []
        if front:
            current.append(p)
    if current:
        strips.append(np.array(current))
    out = []
    for s in strips:
        if len(s) < 2:
            continue
        uvw = s @ k.T
        out.append(uvw[:, :2] / uvw[:, 2:3])
    return out


def _to_camera(points_ego: np.ndarray, ego_from_camera: np.ndarray) -> np.ndarray:
    camera_from_ego = se3_inverse(np.asarray(ego_from_camera, dtype=np.float64))
    return points_ego @ camera_from_ego[:3, :3].T + camera_from_ego[:3, 3]
