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
from d3moe_logs.geometry import global_to_local_se2, local_to_global_se2, wrap_angle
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

    # track id -> list of (time, x, y, yaw, vx, vy) in the current ego frame; first sighting's size and class
    samples: dict[str, list[np.ndarray]] = {}
    first: dict[str, tuple[float, float, str]] = {}
    order: list[str] = []
    for k, (time_s, pose_k, agents_k) in enumerate(frames):
        if len(agents_k) == 0:
            continue
        b = agents_k.boxes
        local_k = np.stack([b[:, BoxColumn.X], b[:, BoxColumn.Y], b[:, BoxColumn.YAW]], axis=-1)
        in_now = global_to_local_se2(origin, local_to_global_se2(pose_k, local_k))  # (A_k, 3)
        dyaw = float(pose_k[2] - origin[2])
        c, s = np.cos(dyaw), np.sin(dyaw)
        v = np.nan_to_num(agents_k.velocities_mps[:, :2])
        v_now = np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], axis=-1)
        seen: set[str] = set()
        for i, raw_id in enumerate(agents_k.track_ids):
            tid = raw_id if raw_id else f"\x00untracked:{k}:{i}"
            if tid in seen:
                log.debug("track %r appears twice at keyframe %d; keeping the first box", tid, k)
                continue
            seen.add(tid)
            if tid not in samples:
                samples[tid] = []
                first[tid] = (float(b[i, BoxColumn.LENGTH]), float(b[i, BoxColumn.WIDTH]), agents_k.names[i])
                order.append(tid)
            samples[tid].append(np.array([time_s, *in_now[i], *v_now[i]]))

    t = _times_s()
    n = len(order)
    boxes = np.zeros((n, SIM_STEPS, len(ForecastColumn)))
    velocities = np.zeros((n, SIM_STEPS, 2))
    valid = np.zeros((n, SIM_STEPS), dtype=bool)
    names: list[str] = []
    for a, tid in enumerate(order):
        arr = np.stack(samples[tid])  # (S, 6)
        arr = arr[np.argsort(arr[:, 0], kind="stable")]
        times = arr[:, 0]
        eps = 1e-6
        valid[a] = (t >= times[0] - eps) & (t <= times[-1] + eps)
        yaw = np.unwrap(arr[:, 3])
        for col, values in (
            (ForecastColumn.X, arr[:, 1]),
            (ForecastColumn.Y, arr[:, 2]),
            (ForecastColumn.YAW, yaw),
        ):
            boxes[a, :, col] = np.interp(t, times, values)
        boxes[a, :, ForecastColumn.YAW] = wrap_angle(boxes[a, :, ForecastColumn.YAW])
        velocities[a, :, 0] = np.interp(t, times, arr[:, 4])
        velocities[a, :, 1] = np.interp(t, times, arr[:, 5])
        length, width, name = first[tid]
        boxes[a, :, ForecastColumn.LENGTH] = length
        boxes[a, :, ForecastColumn.WIDTH] = width
        names.append(name)
    track_ids = tuple("" if tid.startswith("\x00untracked:") else tid for tid in order)
    static = np.array([is_static_class(nm) for nm in names], dtype=bool)
    velocities[static] = 0.0  # static objects do not move (their logged jitter is not motion)
    return AgentForecast.build(boxes, velocities, valid, names, track_ids, ScorerMode.ORACLE)


__all__ = [
    "AgentForecast",
    "ForecastColumn",
    "ScorerMode",
    "causal_forecast",
    "is_static_class",
    "oracle_forecast",
]
