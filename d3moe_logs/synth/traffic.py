"""Road users of a synthetic log: lane-following vehicles (IDM), the ego among them, and kinematic others.

Longitudinal model: the Intelligent Driver Model (Treiber, Hennecke, Helbing 2000) with

- a desired speed that follows the road: ``min(limit * speed_factor, curve speed)`` where the curve speed
  keeps ``v^2 * |kappa| <= a_lat_max`` and ``v * |kappa| <= yaw_rate_max``, propagated backwards so a driver
  slows *before* a curve or a lower limit at ``b_plan`` (``v(s)^2 <= v(s')^2 + 2 b_plan (s' - s)``);
- obstacles: the vehicle ahead on the same path, stop lines (all-way stops, red or yellow lights a driver
  can still stop for at ``commit_decel``, held side roads, a vehicle's own pauses), and for the ego any other
  road user that stands in its path;
- bounds: the acceleration is clipped to ``[brake_min, accel_max]`` and its rate to ``jerk_max``. The ego's
  bounds are NAVSIM's comfort bounds, so everything it does is physically feasible and comfortable.

Vehicles in one lane group are simulated together; groups that do not interact with the ego are simulated
first and their tracks handed to the ego's group as obstacles. Nothing reacts to the ego except the vehicles
behind it in its own lane.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from d3moe_logs.synth.paths import Path
from d3moe_logs.synth.roads import Light, LightCycle

SIM_DT_S = 0.1


@dataclass(frozen=True)
class Driver:
    """IDM parameters and habits of one driver."""

    speed_factor: float  # desired speed = speed_factor * speed limit (before curves)
    a_max: float  # IDM maximum acceleration, m/s^2
    b_comf: float  # IDM comfortable deceleration, m/s^2
    headway_s: float  # desired time gap
    gap_min_m: float  # standstill gap to the vehicle ahead
    a_lat_max: float  # curve speed bound, m/s^2
    yaw_rate_max: float = 0.8  # curve speed bound, rad/s
    b_plan: float = 1.2  # deceleration planned ahead of curves and lower limits, m/s^2
    max_speed_mps: float = 40.0
    brake_min: float = -6.0  # hardest braking, m/s^2 (negative)
    accel_max: float = 3.0
    jerk_max: float = 10.0  # m/s^3
    commit_decel: float = 3.0  # at a yellow light: stop if this deceleration suffices, else go on
    stop_wait_s: float = 1.5  # standing time at a stop sign


class StopKind:
    STOP = "stop"  # all-way stop sign: stop at the line, wait, go
    LIGHT = "light"  # traffic light
    HOLD = "hold"  # never released (a side road's queue; the end of a path)
    PAUSE = "pause"  # the vehicle's own stop (a delivery, a pick-up): stop there, wait, go


@dataclass(frozen=True)
class Stop:
    s_m: float  # where the front of the vehicle must stay behind, on the path
    kind: str
    light: LightCycle | None = None
    wait_s: float = 0.0  # PAUSE: standing time (STOP uses the driver's stop_wait_s)


@dataclass
class Vehicle:
    """A vehicle on a path, its state during simulation, and afterwards its track (per simulation step)."""

    token: str
    name: str  # nuPlan class: vehicle | bicycle
    size_lwh: tuple[float, float, float]
    color_rgb: tuple[int, int, int]
    driver: Driver
    s_m: float  # reference point's arclength (box centre; the ego: rear axle)
    v_mps: float
    front_m: float  # reference point to front bumper
    rear_m: float  # reference point to rear bumper
    stops: list[Stop] = field(default_factory=list)
    is_ego: bool = False
    # filled by simulate_group: (T,) arrays
    s_track: np.ndarray = field(default_factory=lambda: np.zeros(0))
    v_track: np.ndarray = field(default_factory=lambda: np.zeros(0))
    a_track: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass(frozen=True, eq=False)
class Obstacles:
    """Other road users as the ego's lane sees them: per simulation step, positions and velocities."""

    xy: np.ndarray  # (T, K, 2) world
    velocity_xy: np.ndarray  # (T, K, 2) world
    half_length_m: np.ndarray  # (K,)
    half_width_m: np.ndarray  # (K,)
    valid: np.ndarray  # (T, K) bool


def speed_profile(path: Path, limits_mps: np.ndarray, drv: Driver) -> np.ndarray:
    """(M,) desired speed along the path's samples for this driver (see the module docstring)."""
    kappa = np.maximum(np.abs(path.curvature), 1e-4)
    v_curve = np.minimum(np.sqrt(drv.a_lat_max / kappa), drv.yaw_rate_max / kappa)
    v = np.minimum(np.minimum(limits_mps * drv.speed_factor, drv.max_speed_mps), v_curve)
    q = v**2 + 2.0 * drv.b_plan * path.s
    q_ahead = np.minimum.accumulate(q[::-1])[::-1]
    return np.sqrt(np.maximum(q_ahead - 2.0 * drv.b_plan * path.s, 0.0)).clip(min=0.5)


def _idm(v: float, gap: float, dv: float, drv: Driver, s0: float) -> float:
    """IDM acceleration towards one obstacle ``gap`` metres ahead closing at ``dv`` m/s."""
    s_star = s0 + max(0.0, v * drv.headway_s + v * dv / (2.0 * math.sqrt(drv.a_max * drv.b_comf)))
    return -drv.a_max * (s_star / max(gap, 0.05)) ** 2


def _free(v: float, v0: float, drv: Driver) -> float:
    if v <= v0:
        return drv.a_max * (1.0 - (v / v0) ** 4)
    return -min(drv.b_comf, 2.0 * (v - v0))  # above the desired speed: settle back at up to b_comf


@dataclass
class _StopState:
    index: int = 0
    waited_s: float = 0.0
    released: bool = False  # STOP / PAUSE: waited long enough
    decided: str = ""  # LIGHT: "stop" or "go" for the current yellow/red phase


def simulate_group(
    path: Path,
    limits_mps: np.ndarray,
    vehicles: list[Vehicle],
    steps: int,
    *,
    dt_s: float = SIM_DT_S,
    obstacles: Obstacles | None = None,
) -> None:
    """Run the vehicles of one path for ``steps`` steps; fills each vehicle's ``s/v/a_track`` (steps,)."""
    order = sorted(range(len(vehicles)), key=lambda i: vehicles[i].s_m)
    veh = [vehicles[i] for i in order]
    n = len(veh)
    if n == 0:
        return
    profiles = np.stack([speed_profile(path, limits_mps, v.driver) for v in veh])  # (n, M)
    rows = np.arange(n)
    s = [float(x.s_m) for x in veh]
    v = [float(x.v_mps) for x in veh]
    a = [0.0] * n
    tracks = np.zeros((steps, 3, n))  # s, v, a
    states = [_StopState() for _ in veh]
    stops = [sorted(x.stops, key=lambda st: st.s_m) for x in veh]
    rears = [x.rear_m for x in veh]
    length = path.length_m
    for step in range(steps):
        t = step * dt_s
        tracks[step] = (s, v, a)
        if step == steps - 1:
            break
        # the desired speed one second ahead, so the driver anticipates; linear interpolation per vehicle
        preview = np.minimum(np.maximum(np.add(s, v), path.s[0]), path.s[-1])
        j = np.minimum(np.maximum(np.searchsorted(path.s, preview), 1), len(path.s) - 1)
        w = (preview - path.s[j - 1]) / np.maximum(path.s[j] - path.s[j - 1], 1e-9)
        v0_all = (profiles[rows, j - 1] * (1.0 - w) + profiles[rows, j] * w).tolist()
        new_a = [0.0] * n
        for i in range(n):
            x, drv = veh[i], veh[i].driver
            vi, v0 = v[i], v0_all[i]
            free = _free(vi, v0, drv)
            acc = free
            front = s[i] + x.front_m
            if i + 1 < n and s[i + 1] - rears[i + 1] <= length:  # the vehicle ahead, while it is on the path
                acc += _idm(vi, s[i + 1] - rears[i + 1] - front, vi - v[i + 1], drv, drv.gap_min_m)
            stop_gap = _stop_gap(stops[i], states[i], front, vi, t, dt_s, drv)
            if stop_gap is not None:
                acc = min(acc, free + _idm(vi, stop_gap, vi, drv, 1.0))
            if x.is_ego and obstacles is not None:
                for gap, v_obs in _obstacles_ahead(path, obstacles, step, s[i], x, front):
                    acc = min(acc, free + _idm(vi, gap, vi - v_obs, drv, drv.gap_min_m))
            acc = min(max(acc, drv.brake_min), drv.accel_max)
            acc = min(max(acc, a[i] - drv.jerk_max * dt_s), a[i] + drv.jerk_max * dt_s)
            if vi <= 1e-6 and acc < 0.0:
                acc = 0.0  # standing: no braking force shows up as acceleration
            v_new = vi + acc * dt_s
            if v_new < 0.0:  # it comes to a stop within the step
                acc, v_new = -vi / dt_s, 0.0
            new_a[i] = acc
            s[i] += 0.5 * (vi + v_new) * dt_s
            v[i] = v_new
        a = new_a
    for k, x in enumerate(veh):
        x.s_track, x.v_track, x.a_track = (
            tracks[:, 0, k].copy(),
            tracks[:, 1, k].copy(),
            tracks[:, 2, k].copy(),
        )


def _stop_gap(
    stops: list[Stop], st: _StopState, front: float, v: float, t: float, dt: float, drv: Driver
) -> float | None:
    """Distance to the stop line the vehicle must currently respect, or None."""
    while st.index < len(stops) and front > stops[st.index].s_m + 0.5:
        st.index += 1
        st.waited_s, st.released, st.decided = 0.0, False, ""
    if st.index >= len(stops):
        return None
    stop = stops[st.index]
    gap = stop.s_m - front
    if gap > 120.0:
        return None
    if stop.kind == StopKind.HOLD:
        return gap
    if stop.kind in (StopKind.STOP, StopKind.PAUSE):
        if st.released:
            return None
        if v < 0.3 and gap < 3.0:
            st.waited_s += dt
            if st.waited_s >= (stop.wait_s if stop.kind == StopKind.PAUSE else drv.stop_wait_s):
                st.released = True
                return None
        return gap
    assert stop.light is not None
    if stop.light.state(t) == Light.GREEN:
        st.decided = ""
        return None
    if not st.decided:
        need = v * v / (2.0 * max(gap, 0.1))
        st.decided = "go" if gap < 0.0 or need > drv.commit_decel else "stop"
    return gap if st.decided == "stop" else None


def _obstacles_ahead(
    path: Path, obs: Obstacles, step: int, s_ref: float, ego: Vehicle, front: float
) -> list[tuple[float, float]]:
    """(gap, speed along the path) of other road users standing in the ego's path within 70 m."""
    pose = path.pose_at(s_ref)
    valid = obs.valid[step]
    d = obs.xy[step] - pose[:2]
    near = valid & (np.einsum("ij,ij->i", d, d) < 75.0**2)
    if not near.any():
        return []
    idx = np.flatnonzero(near)
    s_o, lat = path.project(obs.xy[step, idx], s_min=s_ref - 5.0, s_max=s_ref + 80.0)
    out = []
    half_w = 0.5 * ego.size_lwh[1]
    for j, so, lo in zip(idx, s_o, lat):
        gap = so - obs.half_length_m[j] - front
        if gap < -1.0 or gap > 70.0 or abs(lo) > half_w + obs.half_width_m[j] + 0.4:
            continue
        h = float(np.interp(so, path.s, path.heading))
        v_along = float(obs.velocity_xy[step, j, 0] * math.cos(h) + obs.velocity_xy[step, j, 1] * math.sin(h))
        out.append((max(gap, 0.05), v_along))
    return out
