"""Planar polylines with exact headings: building (straights, arcs), offsetting, smoothing, projection.

A pose array is ``(M, 3)`` of ``(x, y, heading)`` in the world frame, heading counter-clockwise. Road geometry
is built from straights and circular arcs whose headings are exact, so parallel offsets (lanes, kerbs,
markings) are exact concentric arcs too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SAMPLE_STEP_M = 0.5  # spacing of reference-line samples


def straight(start: np.ndarray, length_m: float, *, step_m: float = SAMPLE_STEP_M) -> np.ndarray:
    """(M, 3) poses of a straight of ``length_m`` from pose ``start`` (3,), start included."""
    x, y, h = (float(v) for v in start)
    n = max(1, math.ceil(length_m / step_m))
    s = np.linspace(0.0, length_m, n + 1)
    return np.stack([x + s * math.cos(h), y + s * math.sin(h), np.full_like(s, h)], axis=1)


def arc(start: np.ndarray, radius_m: float, angle_rad: float, *, step_m: float = SAMPLE_STEP_M) -> np.ndarray:
    """(M, 3) poses of a circular arc from pose ``start``; ``angle_rad`` > 0 turns left (counter-clockwise)."""
    x, y, h = (float(v) for v in start)
    sign = 1.0 if angle_rad >= 0 else -1.0
    cx, cy = x - sign * radius_m * math.sin(h), y + sign * radius_m * math.cos(h)
    n = max(2, math.ceil(abs(angle_rad) * radius_m / step_m))
    a = np.linspace(0.0, angle_rad, n + 1)
    hh = h + a
    px = cx + sign * radius_m * np.sin(hh)
    py = cy - sign * radius_m * np.cos(hh)
    return np.stack([px, py, hh], axis=1)


def offset(poses: np.ndarray, offset_m: float) -> np.ndarray:
    """(M, 3) poses shifted ``offset_m`` to the left (negative: right) of their heading."""
    out = np.array(poses, dtype=np.float64, copy=True)
    out[:, 0] -= offset_m * np.sin(poses[:, 2])
    out[:, 1] += offset_m * np.cos(poses[:, 2])
    return out


def reverse(poses: np.ndarray) -> np.ndarray:
    """The same line driven the other way."""
    out = np.array(poses[::-1], dtype=np.float64, copy=True)
    out[:, 2] += math.pi
    return out


def concat(pieces: list[np.ndarray]) -> np.ndarray:
    """Join pose arrays end to start, dropping each duplicated joint sample."""
    parts = [pieces[0]] + [
        p[1:] if np.allclose(p[0, :2], prev[-1, :2], atol=1e-6) else p for prev, p in zip(pieces, pieces[1:])
    ]
    return np.concatenate(parts)


def _smooth_1d(v: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    half = len(kernel) // 2
    left = v[0] + (v[0] - v[1 : half + 1][::-1])  # point reflection keeps straights straight at the ends
    right = v[-1] + (v[-1] - v[-half - 1 : -1][::-1])
    return np.convolve(np.concatenate([left, v, right]), kernel, mode="valid")


@dataclass(frozen=True, eq=False)
class Path:
    """A drivable line: samples with arclength, position, heading (unwrapped) and curvature.

    Built from a pose array; ``smooth_sigma_m`` > 0 low-passes the positions (a Gaussian over arclength)
    so curvature ramps up instead of jumping where a straight meets an arc, as a driver's line does.
    """

    s: np.ndarray  # (M,) arclength in metres from the first sample
    xy: np.ndarray  # (M, 2) world position
    heading: np.ndarray  # (M,) unwrapped heading, rad
    curvature: np.ndarray  # (M,) 1/m, left positive

    @classmethod
    def from_poses(cls, poses: np.ndarray, *, smooth_sigma_m: float = 0.0) -> Path:
        xy = np.asarray(poses[:, :2], dtype=np.float64)
        if smooth_sigma_m > 0 and len(xy) > 8:
            step = float(np.median(np.linalg.norm(np.diff(xy, axis=0), axis=1)))
            half = min(int(math.ceil(3.0 * smooth_sigma_m / step)), (len(xy) - 2) // 2)
            k = np.exp(-0.5 * (np.arange(-half, half + 1) * step / smooth_sigma_m) ** 2)
            k /= k.sum()
            xy = np.stack([_smooth_1d(xy[:, 0], k), _smooth_1d(xy[:, 1], k)], axis=1)
            d = np.diff(xy, axis=0)
            seg_h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
            heading = np.empty(len(xy))
            heading[1:-1] = 0.5 * (seg_h[1:] + seg_h[:-1])
            heading[0], heading[-1] = seg_h[0], seg_h[-1]
        else:
            heading = np.unwrap(np.asarray(poses[:, 2], dtype=np.float64))
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        curvature = np.gradient(heading, s) if len(s) > 2 else np.zeros(len(s))
        return cls(s=s, xy=xy, heading=heading, curvature=curvature)

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def pose_at(self, s: np.ndarray | float) -> np.ndarray:
        """(..., 3) (x, y, heading) at arclength ``s`` (clamped to the path)."""
        q = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length_m)
        return np.stack(
            [
                np.interp(q, self.s, self.xy[:, 0]),
                np.interp(q, self.s, self.xy[:, 1]),
                np.interp(q, self.s, self.heading),
            ],
            axis=-1,
        )

    def curvature_at(self, s: np.ndarray | float) -> np.ndarray:
        return np.interp(np.asarray(s, dtype=np.float64), self.s, self.curvature)

    def project(
        self, points: np.ndarray, *, s_min: float = -np.inf, s_max: float = np.inf
    ) -> tuple[np.ndarray, np.ndarray]:
        """Arclength and signed lateral offset (left positive) of points (N, 2) on the path within [s_min, s_max]."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        i0 = int(np.searchsorted(self.s, s_min, side="left")) if np.isfinite(s_min) else 0
        i1 = int(np.searchsorted(self.s, s_max, side="right")) if np.isfinite(s_max) else len(self.s)
        i0, i1 = max(0, min(i0, len(self.s) - 1)), max(i0 + 1, min(i1, len(self.s)))
        sub = self.xy[i0:i1]
        d2 = ((pts[:, None, :] - sub[None, :, :]) ** 2).sum(-1)  # (N, W)
        j = i0 + np.argmin(d2, axis=1)
        h = self.heading[j]
        dx, dy = pts[:, 0] - self.xy[j, 0], pts[:, 1] - self.xy[j, 1]
        along = np.cos(h) * dx + np.sin(h) * dy
        lateral = -np.sin(h) * dx + np.cos(h) * dy
        return self.s[j] + along, lateral
