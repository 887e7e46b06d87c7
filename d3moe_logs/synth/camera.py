"""nuPlan-like calibration of the synthetic car: eight cameras on the roof and a merged lidar frame.

Figures (approximate, from published OpenScene/nuPlan logs): every nuPlan camera is 1920x1080 with
fx = fy ~ 1545 px and principal point ~ (960, 560) -- a ~64 degree horizontal field of view; cameras sit on
the roof rack ~1.6-1.8 m above the ground, F0 facing forward, L0/R0 ~55 degrees out, L1/R1 sideways, L2/R2
~125 degrees out and B0 backwards. The merged point cloud's frame (``lidar``) is axis-aligned with the ego
frame (x forward, y left, z up) and sits on the roof above the rear half of the car.

The synthetic images are rendered with an ideal pinhole, so the stored distortion is zero (real nuPlan logs
carry a strong radial distortion; a consumer that undistorts gets the same pixels back). Intrinsics scale
with the image size: ``fx * width / 1920``, ``fy * height / 1080``.

Frames: the ego frame's origin is the rear axle on the ground. ``ego_from_camera`` maps optical-frame points
(x right, y down, z forward) into the ego frame; ``lidar_from_camera`` (NAVSIM's ``sensor2lidar_*``) into the
lidar frame; ``EGO_FROM_LIDAR`` is NAVSIM's ``lidar2ego_*``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from d3moe_logs.contract import CAMERAS
from d3moe_logs.geometry import se3, se3_inverse

NUPLAN_IMAGE_WH = (1920, 1080)
NUPLAN_FX_PX = 1545.0
NUPLAN_CX_PX, NUPLAN_CY_PX = 960.0, 560.0

LIDAR_IN_EGO_M = (1.5, 0.0, 1.9)
EGO_FROM_LIDAR = se3(np.eye(3), np.array(LIDAR_IN_EGO_M))

# camera -> (x, y, z) in the ego frame (m), yaw (deg, left positive), pitch (deg, down positive)
CAMERA_MOUNTS: dict[str, tuple[float, float, float, float, float]] = {
    "CAM_F0": (2.00, 0.00, 1.75, 0.0, 1.0),
    "CAM_L0": (1.90, 0.70, 1.72, 55.0, 3.0),
    "CAM_L1": (1.30, 0.90, 1.70, 90.0, 3.0),
    "CAM_L2": (0.50, 0.80, 1.70, 125.0, 3.0),
    "CAM_R0": (1.90, -0.70, 1.72, -55.0, 3.0),
    "CAM_R1": (1.30, -0.90, 1.70, -90.0, 3.0),
    "CAM_R2": (0.50, -0.80, 1.70, -125.0, 3.0),
    "CAM_B0": (-0.50, 0.00, 1.72, 180.0, 3.0),
}


@dataclass(frozen=True, eq=False)
class CameraCalibration:
    name: str
    width: int
    height: int
    intrinsic: np.ndarray  # (3, 3)
    distortion: np.ndarray  # (5,) k1, k2, p1, p2, k3 (zero: ideal pinhole)
    ego_from_camera: np.ndarray  # (4, 4)

    @property
    def lidar_from_camera(self) -> np.ndarray:
        """(4, 4) NAVSIM's sensor2lidar."""
        return se3_inverse(EGO_FROM_LIDAR) @ self.ego_from_camera


def ego_from_optical(
    yaw_rad: float, pitch_down_rad: float, position_m: tuple[float, float, float]
) -> np.ndarray:
    """(4, 4) pose of an optical frame (x right, y down, z forward) looking along ``yaw``, tilted down."""
    cy, sy, cp, sp = math.cos(yaw_rad), math.sin(yaw_rad), math.cos(pitch_down_rad), math.sin(pitch_down_rad)
    z_axis = np.array([cy * cp, sy * cp, -sp])  # forward
    x_axis = np.array([sy, -cy, 0.0])  # right
    y_axis = np.cross(z_axis, x_axis)  # down
    return se3(np.stack([x_axis, y_axis, z_axis], axis=1), np.array(position_m))


def nuplan_like_cameras(image_size: tuple[int, int]) -> dict[str, CameraCalibration]:
    """All eight cameras for images of ``image_size`` (width, height), in ``contract.CAMERAS`` order."""
    w, h = image_size
    sx, sy = w / NUPLAN_IMAGE_WH[0], h / NUPLAN_IMAGE_WH[1]
    k = np.array(
        [
            [NUPLAN_FX_PX * sx, 0.0, NUPLAN_CX_PX * sx],
            [0.0, NUPLAN_FX_PX * sy, NUPLAN_CY_PX * sy],
            [0.0, 0.0, 1.0],
        ]
    )
    out = {}
    for name in CAMERAS:
        x, y, z, yaw, pitch = CAMERA_MOUNTS[name]
        pose = ego_from_optical(math.radians(yaw), math.radians(pitch), (x, y, z))
        out[name] = CameraCalibration(name, w, h, k.copy(), np.zeros(5), pose)
    return out
