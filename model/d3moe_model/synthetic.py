"""A synthetic in-memory :class:`~d3moe_model.data.KeyframeSource` for tests, benchmarks and smoke runs.

Each keyframe is an ego car on a constant-curvature path: the history, the driving command and a drawn
road in the camera images all follow from the curvature and speed, and the three style targets are the
same path driven faster (aggressive), as logged (normal) and slower (conservative). Everything a target
depends on is visible in the inputs, so a model can fit it; nothing is read from disk.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from d3moe_logs.contract import HISTORY_FRAMES, TRAJ_DT_S, TRAJ_STEPS, DrivingCommand
from d3moe_logs.planner_api import EGO_HISTORY_DIM, EgoHistoryColumn
from d3moe_model.config import CAMERA_MODES

# (speed scale, acceleration offset m/s^2) per style, contract.Style order.
STYLE_PROFILES = ((1.2, 0.6), (1.0, 0.0), (0.8, -0.6))
CAMERA_YAW_OFFSET = {"CAM_L0": -0.35, "CAM_F0": 0.0, "CAM_R0": 0.35}  # road shift across stitched images


def arc_poses(times_s: np.ndarray, speed0: float, accel: float, curvature: float) -> np.ndarray:
    """(n, 3) poses at ``times_s`` of a car starting at the origin with the given speed profile on an arc.

    Distance s(t) = v0 t + a t^2 / 2, clipped once the car stops; heading = curvature * s.
    """
    t = np.asarray(times_s, dtype=np.float64)
    if accel < 0:
        t_stop = speed0 / -accel
        tc = np.minimum(t, t_stop) if t_stop > 0 else np.zeros_like(t)
    else:
        tc = t
    s = speed0 * tc + 0.5 * accel * tc**2  # (n,)
    heading = curvature * s
    if abs(curvature) < 1e-9:
        x, y = s, np.zeros_like(s)
    else:
        x = np.sin(heading) / curvature
        y = (1.0 - np.cos(heading)) / curvature
    return np.stack([x, y, heading], axis=-1)


class SyntheticKeyframeSource:
    """``n`` seeded synthetic keyframes with images for ``cameras`` at ``image_hw``."""

    def __init__(
        self,
        n: int,
        *,
        image_hw: tuple[int, int] = (128, 256),
        camera_mode: str = "front",
        seed: int = 0,
        invalid_fraction: float = 0.0,
    ) -> None:
        self.n = n
        self.image_hw = image_hw
        self.cameras = CAMERA_MODES[camera_mode]
        self.seed = seed
        self.invalid_fraction = invalid_fraction
        self._params = [self._draw(i) for i in range(n)]

    def __len__(self) -> int:
        return self.n

    def _draw(self, i: int) -> dict[str, float]:
        rng = np.random.default_rng([self.seed, i])
        radius_choice = rng.choice([-20.0, -40.0, 0.0, 0.0, 40.0, 20.0]) * rng.uniform(0.8, 1.5)
        curvature = 0.0 if radius_choice == 0 else 1.0 / float(radius_choice)
        return {
            "speed": float(rng.uniform(4.0, 12.0)),
            "accel": float(rng.uniform(-0.8, 0.8)),
            "curvature": curvature,
            "invalid": float(rng.uniform() < self.invalid_fraction),
            "texture": float(rng.uniform()),
        }

    def _history(self, p: dict[str, float]) -> np.ndarray:
        times = -TRAJ_DT_S * np.arange(HISTORY_FRAMES - 1, -1, -1)  # (-1.5, -1.0, -0.5, 0.0)
        # Past speed is the current speed minus the acceleration, so the profile is continuous.
        v_past = p["speed"] + p["accel"] * times
        poses = arc_poses(times, p["speed"], p["accel"], p["curvature"])  # (4, 3)
        out = np.zeros((HISTORY_FRAMES, EGO_HISTORY_DIM), dtype=np.float32)
        out[:, EgoHistoryColumn.X : EgoHistoryColumn.HEADING + 1] = poses
        out[:, EgoHistoryColumn.VX] = v_past
        out[:, EgoHistoryColumn.AX] = p["accel"]
        out[:, EgoHistoryColumn.AY] = v_past**2 * p["curvature"]
        return out

    def _command(self, p: dict[str, float]) -> np.ndarray:
        cmd = np.zeros(4, dtype=np.float32)
        if p["curvature"] > 0.01:
            cmd[DrivingCommand.LEFT] = 1.0
        elif p["curvature"] < -0.01:
            cmd[DrivingCommand.RIGHT] = 1.0
        else:
            cmd[DrivingCommand.STRAIGHT] = 1.0
        return cmd

    def _targets(self, p: dict[str, float]) -> np.ndarray:
        times = TRAJ_DT_S * np.arange(1, TRAJ_STEPS + 1)
        return np.stack(
            [
                arc_poses(times, p["speed"] * scale, p["accel"] + offset, p["curvature"])
                for scale, offset in STYLE_PROFILES
            ]
        ).astype(np.float32)  # (3, 8, 3)

    def _image(self, p: dict[str, float], camera: str) -> np.ndarray:
        h, w = self.image_hw
        horizon = h // 3
        rows = np.arange(h)[:, None].astype(np.float64)
        cols = np.arange(w)[None, :].astype(np.float64)
        img = np.empty((h, w, 3), dtype=np.float64)
        sky = np.clip(1.0 - rows / horizon, 0.0, 1.0)
        img[..., 0] = 120 + 60 * sky
        img[..., 1] = 150 + 50 * sky
        img[..., 2] = 200 + 40 * sky
        depth = np.clip((rows - horizon) / (h - horizon), 1e-3, 1.0)  # 0 at the horizon, 1 at the bottom
        centre = w * (0.5 - CAMERA_YAW_OFFSET[camera]) - p["curvature"] * 900.0 * (1.0 - depth) ** 2 * w / 256
        half_width = 0.05 * w + 0.45 * w * depth
        on_road = (np.abs(cols - centre) < half_width) & (rows > horizon)
        grey = 90 + 30 * p["texture"]
        img[on_road] = grey
        # Dashed centre line whose dash phase moves with speed.
        phase = (1.0 / depth) * 4.0 + p["speed"]
        dash = (np.abs(cols - centre) < 0.01 * w + 1) & (np.sin(phase) > 0) & (rows > horizon + 2)
        img[dash] = 240
        # Grass beside the road.
        grass = (~on_road) & (rows > horizon)
        img[grass] = (70, 130 + 40 * p["texture"], 60)
        return np.clip(img, 0, 255).astype(np.uint8)

    def sample(self, i: int) -> dict[str, Any]:
        if not 0 <= i < self.n:
            raise IndexError(i)
        p = self._params[i]
        valid = np.ones(3, dtype=bool)
        if p["invalid"]:
            valid[2] = False
        return {
            "images": {cam: self._image(p, cam) for cam in self.cameras},
            "ego_history": self._history(p),
            "command": self._command(p),
            "targets": self._targets(p),
            "target_valid": valid,
        }

    def fit_arrays(self) -> dict[str, np.ndarray]:
        """The fitting arrays without rendering any image (the optional KeyframeSource fast path)."""
        return {
            "ego_history": np.stack([self._history(p) for p in self._params]),
            "targets": np.stack([self._targets(p) for p in self._params]),
            "target_valid": np.stack([np.array([True, True, not p["invalid"]]) for p in self._params]),
        }
