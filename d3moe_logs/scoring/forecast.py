"""Agent forecasts over the scorer's 41 states: what the other road users do while the ego drives a candidate.

Two builders, one per :class:`ScorerMode`:

- :func:`causal_forecast` -- the current frame only, every dynamic agent at constant velocity, static objects
  in place. This is what a deployed selector could know (NAVSIM's PDM-Closed planner forecasts the same way,
  ``pdm_planner/observation/pdm_observation.py::PDMObservation.update``).
- :func:`oracle_forecast` -- the logged future: the boxes of the next keyframes, each given in its own ego
  frame, moved into the current ego frame and interpolated to 10 Hz per track id, as NAVSIM's metric cache
  does (``navsim/planning/metric_caching/metric_cache_processor.py::_interpolate_gt_observation`` with
  ``metric_caching_utils.py::StateInterpolator``: linear in x, y, unwrapped heading and velocity; a track
  exists from its first to its last sighting, box size of its first sighting).

Agent velocities in :class:`~d3moe_logs.records.Agents` are read as ground velocities expressed in the ego
frame of their keyframe (NAVSIM's annotations), so moving them between frames is a rotation only.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum, StrEnum

import numpy as np

from d3moe_logs.contract import BoxColumn
from d3moe_logs.geometry import wrap_angle
from d3moe_logs.records import Agents, EgoState
from d3moe_logs.scoring.constants import AGENT_CLASSES, SIM_DT_S, SIM_STEPS, STATIC_CLASSES

log = logging.getLogger(__name__)


class ScorerMode(StrEnum):
    """Where the agents' future comes from."""

    ORACLE = "oracle"  # the logged future (the paper's Best-of-Three)
    CAUSAL = "causal"  # the current frame at constant velocity (what a deployed selector could use)


class ForecastColumn(IntEnum):
    """Columns of the (A, 41, 5) forecast box array, in the keyframe's ego frame."""

    X = 0  # box centre
    Y = 1
    YAW = 2
    LENGTH = 3
    WIDTH = 4


@dataclass(frozen=True, eq=False)
class AgentForecast:
    """A agents over the 41 simulation states (0 to 4 s at 10 Hz) in the keyframe's ego frame."""

    boxes: np.ndarray  # (A, 41, 5) float64, columns per ForecastColumn
    velocities_mps: np.ndarray  # (A, 41, 2) float64 ground velocity (vx, vy) in the keyframe's ego frame
    valid: np.ndarray  # (A, 41) bool: the agent exists at that state
    names: tuple[str, ...]  # nuPlan class names (vehicle, pedestrian, bicycle, traffic_cone, barrier, ...)
    track_ids: tuple[str, ...]
    mode: ScorerMode
    is_vehicle: np.ndarray  # (A,) bool: class "vehicle"
    is_static: np.ndarray  # (A,) bool: a static object (never moves; an at-fault collision scores 0.5, not 0)

    def __post_init__(self) -> None:
        a = len(self.names)
        boxes = np.asarray(self.boxes, dtype=np.float64).reshape(a, SIM_STEPS, len(ForecastColumn))
        vel = np.asarray(self.velocities_mps, dtype=np.float64).reshape(a, SIM_STEPS, 2)
        valid = np.asarray(self.valid, dtype=bool).reshape(a, SIM_STEPS)
        veh = np.asarray(self.is_vehicle, dtype=bool).reshape(a)
        static = np.asarray(self.is_static, dtype=bool).reshape(a)
        if len(self.track_ids) != a:
            raise ValueError(f"AgentForecast: {a} names but {len(self.track_ids)} track ids")
        for name, value in (("boxes", boxes), ("velocities_mps", vel), ("valid", valid)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "is_vehicle", veh)
        object.__setattr__(self, "is_static", static)

    def __len__(self) -> int:
        return len(self.names)

    @classmethod
    def build(
        cls,
        boxes: np.ndarray,
        velocities_mps: np.ndarray,
        valid: np.ndarray,
        names: Sequence[str],
        track_ids: Sequence[str],
        mode: ScorerMode,
    ) -> AgentForecast:
        """A forecast whose class flags are derived from the class names."""
        names_t = tuple(names)
        return cls(
            boxes=boxes,
            velocities_mps=velocities_mps,
            valid=valid,
            names=names_t,
            track_ids=tuple(track_ids),
            mode=mode,
            is_vehicle=np.array([n == "vehicle" for n in names_t], dtype=bool),
            is_static=np.array([is_static_class(n) for n in names_t], dtype=bool),
        )

    @classmethod
    def empty(cls, mode: ScorerMode = ScorerMode.CAUSAL) -> AgentForecast:
        boxes = np.zeros((0, SIM_STEPS, len(ForecastColumn)))
        return cls.build(boxes, np.zeros((0, SIM_STEPS, 2)), np.zeros((0, SIM_STEPS)), (), (), mode)

    @property
    def speeds_mps(self) -> np.ndarray:
        """(A, 41) speed of each agent at each state."""
        return np.hypot(self.velocities_mps[..., 0], self.velocities_mps[..., 1])


def is_static_class(name: str) -> bool:
    """A nuPlan static object class (cone, barrier, construction sign, generic object). Unknown classes are
    agents."""
    n = name.strip().lower()
    return n in STATIC_CLASSES and n not in AGENT_CLASSES


def _times_s() -> np.ndarray:
    return np.arange(SIM_STEPS, dtype=np.float64) * SIM_DT_S


def causal_forecast(agents: Agents) -> AgentForecast:
    """The current frame rolled out at constant velocity (static objects stay put), all valid for 4 s."""
    n = len(agents)
    t = _times_s()  # (41,)
    b = agents.boxes  # (A, 7)
    static = np.array([is_static_class(nm) for nm in agents.names], dtype=bool)
    vel = np.nan_to_num(agents.velocities_mps[:, :2])  # (A, 2)
    vel[static] = 0.0
    boxes = np.empty((n, SIM_STEPS, len(ForecastColumn)))
    boxes[..., ForecastColumn.X] = b[:, None, BoxColumn.X] + vel[:, None, 0] * t[None, :]
    boxes[..., ForecastColumn.Y] = b[:, None, BoxColumn.Y] + vel[:, None, 1] * t[None, :]
    boxes[..., ForecastColumn.YAW] = b[:, None, BoxColumn.YAW]
    boxes[..., ForecastColumn.LENGTH] = b[:, None, BoxColumn.LENGTH]
    boxes[..., ForecastColumn.WIDTH] = b[:, None, BoxColumn.WIDTH]
    velocities = np.broadcast_to(vel[:, None, :], (n, SIM_STEPS, 2)).copy()
    return AgentForecast.build(
        boxes,
        velocities,
        np.ones((n, SIM_STEPS), dtype=bool),
        agents.names,
        agents.track_ids,
        ScorerMode.CAUSAL,
    )


def oracle_forecast(
    agents_now: Agents, ego_now: EgoState, future: Sequence[tuple[EgoState, Agents]]
) -> AgentForecast:
    """The logged boxes of ``agents_now`` and the ``future`` keyframes, in ``ego_now``'s frame at 10 Hz.

    Each future keyframe's boxes are in that keyframe's own ego frame; they are moved through ``world`` into
    the current ego frame. Per track id the sightings are interpolated linearly (x, y, unwrapped yaw,
    velocity) at the 41 states; a track is valid only between its first and last sighting, so one that
    disappears is invalid after its last sighting and one that appears late is invalid before. Agents with an
    empty track id cannot be followed and count as single sightings.

    Differs from NAVSIM in one corner: NAVSIM keeps a track seen exactly once at that pose for the whole
    horizon; here a single sighting is valid at its own time step only (a car leaving the sensor range does
    not become a parked car for 4 s).
    """
    origin = ego_now.world_pose_se2
    t0 = int(ego_now.timestamp_ns)
    frames: list[tuple[float, np.ndarray, Agents]] = [(0.0, origin, agents_now)]
    for ego_k, agents_k in future:
        frames.append(((int(ego_k.timestamp_ns) - t0) * 1e-9, ego_k.world_pose_se2, agents_k))

    # every sighting as a row (time, x, y, yaw, vx, vy) in the current ego frame, with its track's index;
    # tracks are numbered in order of first sighting, which also gives their size and class
    kept: list[tuple[int, np.ndarray, float, np.ndarray]] = []  # (frame, rows kept, time, pose)
    track_of_row: list[int] = []
    index: dict[str, int] = {}
    order: list[str] = []
    first: list[tuple[float, float, str]] = []
    for k, (time_s, pose_k, agents_k) in enumerate(frames):
        if len(agents_k) == 0:
            continue
        b = agents_k.boxes
        seen: set[str] = set()
        keep: list[int] = []
        for i, raw_id in enumerate(agents_k.track_ids):
            tid = raw_id if raw_id else f"\x00untracked:{k}:{i}"
            if tid in seen:
                log.debug("track %r appears twice at keyframe %d; keeping the first box", tid, k)
                continue
            seen.add(tid)
            if tid not in index:
                index[tid] = len(order)
                order.append(tid)
                first.append((float(b[i, BoxColumn.LENGTH]), float(b[i, BoxColumn.WIDTH]), agents_k.names[i]))
            keep.append(i)
            track_of_row.append(index[tid])
        kept.append((k, np.asarray(keep, dtype=np.int64), time_s, np.asarray(pose_k, dtype=np.float64)))

    t = _times_s()
    n = len(order)
    boxes = np.zeros((n, SIM_STEPS, len(ForecastColumn)))
    velocities = np.zeros((n, SIM_STEPS, 2))
    valid = np.zeros((n, SIM_STEPS), dtype=bool)
    if n:
        samples = _sightings_in_frame(
            origin, [(frames[k][2], keep, t_k, pose) for k, keep, t_k, pose in kept]
        )
        track = np.asarray(track_of_row, dtype=np.int64)
        srt = np.lexsort((samples[:, 0], track))  # by track, then time (stable: frame order breaks ties)
        samples, track = samples[srt], track[srt]
        count = np.bincount(track, minlength=n)
        start = np.cumsum(count) - count
        slot = np.arange(len(track)) - start[track]
        # (n, S) per track, padded with its last sample (zero steps: nothing to unwrap or interpolate)
        pad = np.repeat((start + count - 1)[:, None], int(count.max()), axis=1)
        pad[track, slot] = np.arange(len(track))
        per_track = samples[pad]  # (n, S, 6)
        per_track[..., 3] = np.unwrap(per_track[..., 3], axis=1)
        times = np.where(np.arange(pad.shape[1])[None] < count[:, None], per_track[..., 0], np.inf)
        eps = 1e-6
        t_last = per_track[np.arange(n), count - 1, 0]
        valid[:] = (t[None] >= per_track[:, :1, 0] - eps) & (t[None] <= t_last[:, None] + eps)
        values = _interp_rows(t, times, per_track[..., 1:], count)  # (n, 41, 5): x, y, yaw, vx, vy
        boxes[:, :, ForecastColumn.X] = values[..., 0]
        boxes[:, :, ForecastColumn.Y] = values[..., 1]
        boxes[:, :, ForecastColumn.YAW] = wrap_angle(values[..., 2])
        velocities[:] = values[..., 3:]
        boxes[:, :, ForecastColumn.LENGTH] = np.array([f[0] for f in first])[:, None]
        boxes[:, :, ForecastColumn.WIDTH] = np.array([f[1] for f in first])[:, None]
    names = [f[2] for f in first]
    track_ids = tuple("" if tid.startswith("\x00untracked:") else tid for tid in order)
    static = np.array([is_static_class(nm) for nm in names], dtype=bool)
    velocities[static] = 0.0  # static objects do not move (their logged jitter is not motion)
    return AgentForecast.build(boxes, velocities, valid, names, track_ids, ScorerMode.ORACLE)


def _sightings_in_frame(
    origin: np.ndarray, frames: Sequence[tuple[Agents, np.ndarray, float, np.ndarray]]
) -> np.ndarray:
    """(R, 6) rows (time, x, y, yaw, vx, vy) in ``origin``'s frame of the boxes ``rows`` of each frame's
    agents (given in the frame of ``pose``): :func:`local_to_global_se2` then :func:`global_to_local_se2`,
    with the same per-frame trigonometry, for every frame at once."""
    per_row: list[np.ndarray] = []
    for agents, keep, time_s, pose in frames:
        x0, y0, h0 = pose
        dyaw = float(pose[2] - origin[2])
        consts = [time_s, x0, y0, h0, np.cos(h0), np.sin(h0), np.cos(dyaw), np.sin(dyaw)]
        b = agents.boxes[keep]
        v = agents.velocities_mps[keep, :2]
        per_row.append(
            np.concatenate(
                [
                    np.broadcast_to(np.array(consts, dtype=np.float64), (len(keep), len(consts))),
                    b[:, [BoxColumn.X, BoxColumn.Y, BoxColumn.YAW]],
                    v,
                ],
                axis=1,
            )
        )
    r = np.concatenate(per_row)
    time_s, x0, y0, h0, c, s, cd, sd, px, py, ph, vx, vy = r.T
    wx = x0 + c * px - s * py  # local_to_global_se2
    wy = y0 + s * px + c * py
    wh = wrap_angle(ph + h0)
    ox, oy, oh = np.asarray(origin, dtype=np.float64)
    oc, os_ = np.cos(oh), np.sin(oh)
    dx, dy = wx - ox, wy - oy  # global_to_local_se2
    vx, vy = np.nan_to_num(vx), np.nan_to_num(vy)
    return np.stack(
        [
            time_s,
            oc * dx + os_ * dy,
            -os_ * dx + oc * dy,
            wrap_angle(wh - oh),
            cd * vx - sd * vy,
            sd * vx + cd * vy,
        ],
        axis=-1,
    )


def _interp_rows(x: np.ndarray, xp: np.ndarray, fp: np.ndarray, count: np.ndarray) -> np.ndarray:
    """(n, len(x), C): ``np.interp(x, xp[a, :count[a]], fp[a, :count[a], c])`` for every row a and column c
    at once, with numpy's own arithmetic (the same cases, the same rounding). ``xp`` (n, S) sorted, padded
    with +inf; ``fp`` (n, S, C)."""
    n, width = xp.shape
    j = np.sum(xp[:, None, :] <= x[None, :, None], axis=2) - 1  # (n, X) last sample at or before x
    rows = np.arange(n)[:, None]
    j0 = np.clip(j, 0, width - 1)
    j1 = np.minimum(j0 + 1, width - 1)
    x0, x1 = xp[rows, j0][..., None], xp[rows, j1][..., None]  # (n, X, 1)
    y0, y1 = fp[rows, j0], fp[rows, j1]  # (n, X, C)
    xx = x[None, :, None]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        out = (y1 - y0) / (x1 - x0) * (xx - x0) + y0
    out = np.where(x0 == xx, y0, out)
    last = (count - 1)[:, None]
    out = np.where((j >= last)[..., None], fp[rows, last], out)
    out = np.where((j < 0)[..., None], fp[:, :1], out)
    for a, col in zip(*np.nonzero(np.isnan(out).any(axis=1))):  # numpy retries the other end on a NaN
        out[a, :, col] = np.interp(x, xp[a, : count[a]], fp[a, : count[a], col])
    return out


__all__ = [
    "AgentForecast",
    "ForecastColumn",
    "ScorerMode",
    "causal_forecast",
    "is_static_class",
    "oracle_forecast",
]
