"""The PDM subscores, vectorised over candidates (and agents); loops run over the 41 states only.

Each function cites the NAVSIM method it re-implements (``pdm_planner/scoring/pdm_scorer.py`` unless noted)
and says where it differs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from functools import cached_property

import numpy as np

from d3moe_logs.scoring.constants import (
    ACCEL_SAVGOL,
    AHEAD_ANGLE_RAD,
    BEHIND_ANGLE_RAD,
    COLLISION_STOPPED_SPEED_MPS,
    COMFORT_DECIMALS,
    DRIVING_DIRECTION_COMPLIANCE_M,
    DRIVING_DIRECTION_HORIZON_S,
    DRIVING_DIRECTION_VIOLATION_M,
    EGO_CIRCUMRADIUS_M,
    EGO_FRONT_LENGTH_M,
    EGO_HALF_LENGTH_M,
    EGO_HALF_WIDTH_M,
    EGO_REAR_AXLE_TO_CENTER_M,
    JERK_SAVGOL,
    LANE_KEEPING_DEVIATION_M,
    LANE_KEEPING_WINDOW_S,
    MAX_ABS_LAT_ACCEL_MPS2,
    MAX_ABS_LON_JERK_MPS3,
    MAX_ABS_MAG_JERK_MPS3,
    MAX_ABS_YAW_ACCEL_RADPS2,
    MAX_ABS_YAW_RATE_RADPS,
    MAX_LON_ACCEL_MPS2,
    MIN_LON_ACCEL_MPS2,
    NC_SCORE_AGENT,
    NC_SCORE_STATIC,
    SIM_DT_S,
    TTC_HORIZON_S,
    TTC_PROJECTION_STRIDE,
    TTC_STOPPED_SPEED_MPS,
)
from d3moe_logs.scoring.forecast import AgentForecast, ForecastColumn
from d3moe_logs.scoring.map_areas import EgoAreas
from d3moe_logs.scoring.paths import Polyline, SegmentGrid
from d3moe_logs.scoring.savgol import savgol_matrix
from d3moe_logs.scoring.simulate import SimulatedStates, blockwise_matmul


# -- several scenes at once ----------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SceneLayout:
    """The scenes of candidates scored together: scene k owns the candidates (rows of the states)
    ``row_start[k]:row_start[k + 1]`` and the agents (of the stacked forecast) ``agent_start[k]:agent_start[k +
    1]``; a candidate only meets the agents of its own scene. Every metric gives each candidate exactly what
    it gets when its scene is scored alone."""

    row_start: np.ndarray  # (S + 1,) int64, starts at 0
    agent_start: np.ndarray  # (S + 1,) int64, starts at 0

    def __len__(self) -> int:
        return len(self.row_start) - 1

    @cached_property
    def scene_of_row(self) -> np.ndarray:
        """(N,) the scene of each candidate."""
        return np.repeat(np.arange(len(self)), np.diff(self.row_start))

    @cached_property
    def scene_of_agent(self) -> np.ndarray:
        """(A,) the scene of each agent."""
        return np.repeat(np.arange(len(self)), np.diff(self.agent_start))

    def own_agents(self) -> np.ndarray:
        """(N, A) bool: the agents of each candidate's scene."""
        return self.scene_of_row[:, None] == self.scene_of_agent[None, :]


# -- comfort -------------------------------------------------------------------------------------------------
class ComfortCheck(IntEnum):
    """Columns of the (N, 6) array of :func:`comfort_checks`, in NAVSIM's ``ego_is_comfortable`` order."""

    LON_ACCEL = 0
    LAT_ACCEL = 1
    JERK = 2
    LON_JERK = 3
    YAW_ACCEL = 4
    YAW_RATE = 5


def comfort_signals(
    states: SimulatedStates, layout: SceneLayout | None = None
) -> dict[ComfortCheck, np.ndarray]:
    """The six filtered (N, 41) signals NAVSIM bounds (``pdm_comfort_metrics.py``).

    Accelerations are taken at the footprint centre as NAVSIM does, but with the rigid-body shift done right:
    ``a_c = a_r + alpha x r - omega^2 r`` (r = 1.461 m forward) -- NAVSIM's ``get_acceleration_shifted`` adds
    ``r (omega^2 + alpha)`` to both components, and its bicycle model has no lateral acceleration at all, so
    its lateral-acceleration bound only ever sees the logged initial state. Here the lateral acceleration is
    the real centripetal one, so that bound is live. Filters, windows and the 8-decimal rounding are NAVSIM's.
    """
    n_t = states.x_m.shape[1]
    smooth = savgol_matrix(n_t, *ACCEL_SAVGOL).T
    deriv = savgol_matrix(n_t, *JERK_SAVGOL, deriv=1, delta=SIM_DT_S).T
    blocks = None if layout is None else layout.row_start

    def filtered(x: np.ndarray, m: np.ndarray) -> np.ndarray:
        return np.round(blockwise_matmul(x, m, blocks), COMFORT_DECIMALS)

    omega, alpha = states.yaw_rate_radps, states.yaw_accel_radps2
    d = EGO_REAR_AXLE_TO_CENTER_M
    lon_c = filtered(states.lon_accel_mps2 - omega**2 * d, smooth)
    lat_c = filtered(states.lat_accel_mps2 + alpha * d, smooth)
    mag = filtered(np.hypot(states.lon_accel_mps2, states.lat_accel_mps2), smooth)
    return {
        ComfortCheck.LON_ACCEL: lon_c,
        ComfortCheck.LAT_ACCEL: lat_c,
        ComfortCheck.JERK: filtered(mag, deriv),
        ComfortCheck.LON_JERK: filtered(lon_c, deriv),
        ComfortCheck.YAW_ACCEL: np.round(alpha, COMFORT_DECIMALS),
        ComfortCheck.YAW_RATE: np.round(omega, COMFORT_DECIMALS),
    }


_BOUNDS: dict[ComfortCheck, tuple[float, float]] = {
    ComfortCheck.LON_ACCEL: (MIN_LON_ACCEL_MPS2, MAX_LON_ACCEL_MPS2),
    ComfortCheck.LAT_ACCEL: (-MAX_ABS_LAT_ACCEL_MPS2, MAX_ABS_LAT_ACCEL_MPS2),
    ComfortCheck.JERK: (-MAX_ABS_MAG_JERK_MPS3, MAX_ABS_MAG_JERK_MPS3),
    ComfortCheck.LON_JERK: (-MAX_ABS_LON_JERK_MPS3, MAX_ABS_LON_JERK_MPS3),
    ComfortCheck.YAW_ACCEL: (-MAX_ABS_YAW_ACCEL_RADPS2, MAX_ABS_YAW_ACCEL_RADPS2),
    ComfortCheck.YAW_RATE: (-MAX_ABS_YAW_RATE_RADPS, MAX_ABS_YAW_RATE_RADPS),
}


def comfort_checks(states: SimulatedStates, layout: SceneLayout | None = None) -> np.ndarray:
    """(N, 6) bool: each bound held (strictly, as NAVSIM's ``_within_bound``) over all 41 states."""
    signals = comfort_signals(states, layout)
    out = np.zeros((len(states), len(ComfortCheck)), dtype=bool)
    for check, (lo, hi) in _BOUNDS.items():
        v = signals[check]
        out[:, check] = np.all((v > lo) & (v < hi), axis=-1)
    return out


def comfort(states: SimulatedStates, layout: SceneLayout | None = None) -> np.ndarray:
    """(N,) 1.0 where all six bounds hold, else 0.0 (NAVSIM v1's C)."""
    return np.asarray(comfort_checks(states, layout).all(axis=-1), dtype=np.float64)


# -- oriented boxes ------------------------------------------------------------------------------------------
_Num = np.ndarray | float


def boxes_overlap(
    ax: _Num, ay: _Num, ah: _Num, a_half_len: _Num, a_half_wid: _Num,
    bx: _Num, by: _Num, bh: _Num, b_half_len: _Num, b_half_wid: _Num,
) -> np.ndarray:  # fmt: skip
    """Whether oriented rectangles A and B intersect (touching counts), by the separating axis theorem.

    All arguments broadcast: centres, headings, half-lengths (along the heading) and half-widths. A degenerate
    rectangle (zero half-length) is a segment, which is how the front-bumper test uses it. Two rectangles are
    disjoint exactly when the centre distance projected on one of the four edge normals exceeds the sum of the
    projected half-extents.
    """
    dx, dy = np.subtract(bx, ax), np.subtract(by, ay)
    ca, sa = np.cos(ah), np.sin(ah)
    cb, sb = np.cos(bh), np.sin(bh)
    c = np.abs(ca * cb + sa * sb)  # |cos(bh - ah)|
    s = np.abs(sa * cb - ca * sb)  # |sin(bh - ah)|
    eps = 1e-9
    sep = np.abs(dx * ca + dy * sa) > a_half_len + b_half_len * c + b_half_wid * s + eps
    sep |= np.abs(-dx * sa + dy * ca) > a_half_wid + b_half_len * s + b_half_wid * c + eps
    sep |= np.abs(dx * cb + dy * sb) > b_half_len + a_half_len * c + a_half_wid * s + eps
    sep |= np.abs(-dx * sb + dy * cb) > b_half_wid + a_half_len * s + a_half_wid * c + eps
    return np.asarray(~sep, dtype=bool)


def _relative_cos(
    rear_x: np.ndarray, rear_y: np.ndarray, heading: np.ndarray, px: np.ndarray, py: np.ndarray
) -> np.ndarray:
    """cos of the angle between the ego heading and the rear-axle -> point vector; NaN when they coincide.

    nuplan ``idm/utils.py::get_agent_relative_angle`` (arccos of this); NaN makes both "ahead" and "behind"
    false, as nuplan's division by a zero norm does.
    """
    dx, dy = px - rear_x, py - rear_y
    norm = np.hypot(dx, dy)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = (np.cos(heading) * dx + np.sin(heading) * dy) / norm
    return np.where(norm > 1e-9, cos, np.nan)


_COS_AHEAD = float(np.cos(AHEAD_ANGLE_RAD))
_COS_BEHIND = float(np.cos(BEHIND_ANGLE_RAD))


_PAIR_BUDGET = 1 << 21  # candidates x agents x states tested in one vectorised broad-phase pass


class _PairFinder:
    """Finds the (candidate, agent, state) triples whose footprints intersect, for many states at once.

    Broad phase, scene by scene: agents nowhere near the candidates' bounding box at a state are dropped, then
    bounding circles in float32; the separating-axis test runs in float64 on the surviving triples only.
    Invalid agent states are moved to infinity, so they need no mask.
    """

    def __init__(self, forecast: AgentForecast, layout: SceneLayout | None = None) -> None:
        b = forecast.boxes  # (A, T, 5)
        self.boxes = b
        self.half_len = b[..., ForecastColumn.LENGTH] / 2.0  # (A, T)
        self.half_wid = b[..., ForecastColumn.WIDTH] / 2.0
        self.reach = EGO_CIRCUMRADIUS_M + np.hypot(self.half_len, self.half_wid)
        self.reach2 = (self.reach**2).astype(np.float32)
        self.bx = np.where(forecast.valid, b[..., ForecastColumn.X], np.inf).astype(np.float32)
        self.by = np.where(forecast.valid, b[..., ForecastColumn.Y], np.inf).astype(np.float32)
        self.layout = layout

    def pairs(
        self,
        cx: np.ndarray,
        cy: np.ndarray,
        h: np.ndarray,
        t_agent: np.ndarray,
        active: np.ndarray,
        rows: np.ndarray,
        usable: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Index arrays (candidates, agents, columns) of intersecting triples among the candidates ``rows``.

        ``cx, cy, h`` (N, J): the candidates' footprint centres and headings, column j tested against the
        agents at state ``t_agent[j]``; ``active`` (N, A) masks the pairs to consider, ``usable`` (N, J) the
        (candidate, column) cells. ``rows`` are sorted.
        """
        empty = np.zeros(0, dtype=np.int64)
        if len(rows) == 0 or len(t_agent) == 0:
            return empty, empty, empty
        if self.layout is None or len(self.layout) == 1:
            found = [self._near(cx, cy, t_agent, active, rows, usable, 0, len(self.boxes))]
        else:
            cut = np.searchsorted(rows, self.layout.row_start).tolist()
            agent_start = self.layout.agent_start.tolist()
            found = [
                self._near(cx, cy, t_agent, active, rows[cut[k] : cut[k + 1]], usable, a0, a1)
                for k, (a0, a1) in enumerate(zip(agent_start[:-1], agent_start[1:]))
                if cut[k + 1] > cut[k] and a1 > a0
            ]
        if not found:
            return empty, empty, empty
        n_idx, a_idx, j_idx = (np.concatenate(parts) for parts in zip(*found))
        t_idx = t_agent[j_idx]
        boxes = self.boxes[a_idx, t_idx]
        hit = boxes_overlap(
            cx[n_idx, j_idx], cy[n_idx, j_idx], h[n_idx, j_idx], EGO_HALF_LENGTH_M, EGO_HALF_WIDTH_M,
            boxes[:, ForecastColumn.X], boxes[:, ForecastColumn.Y], boxes[:, ForecastColumn.YAW],
            self.half_len[a_idx, t_idx], self.half_wid[a_idx, t_idx],
        )  # fmt: skip
        return n_idx[hit], a_idx[hit], j_idx[hit]

    def _near(
        self,
        cx: np.ndarray,
        cy: np.ndarray,
        t_agent: np.ndarray,
        active: np.ndarray,
        rows: np.ndarray,
        usable: np.ndarray | None,
        a0: int,
        a1: int,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The broad phase for candidates ``rows`` against agents ``a0:a1`` (one scene): the triples whose
        bounding circles meet."""
        empty = np.zeros(0, dtype=np.int64)
        px, py = cx[rows], cy[rows]  # (R, J)
        bx, by = self.bx[a0:a1, t_agent], self.by[a0:a1, t_agent]  # (A, J)
        reach = self.reach[a0:a1, t_agent]
        alive = (
            (bx >= px.min(axis=0) - reach)
            & (bx <= px.max(axis=0) + reach)
            & (by >= py.min(axis=0) - reach)
            & (by <= py.max(axis=0) + reach)
        )
        a_k, j_k = np.nonzero(alive)  # (K,) agent and column of each surviving (agent, column)
        if len(a_k) == 0:
            return empty, empty, empty
        b1 = px.astype(np.float32)[:, j_k] - bx[a_k, j_k][None]  # (R, K)
        np.square(b1, out=b1)
        b2 = py.astype(np.float32)[:, j_k] - by[a_k, j_k][None]
        np.square(b2, out=b2)
        b1 += b2
        a_k += a0
        m = b1 <= self.reach2[a_k, t_agent[j_k]][None]
        m &= active[rows][:, a_k]
        if usable is not None:
            m &= usable[rows][:, j_k]
        r_local, k_local = np.nonzero(m)
        return rows[r_local], a_k[k_local], j_k[k_local]


def _first_per_pair(n_idx: np.ndarray, a_idx: np.ndarray, j_idx: np.ndarray, n_agents: int) -> np.ndarray:
    """Indices of the earliest column's hit of each (candidate, agent) pair."""
    key = n_idx * n_agents + a_idx
    order = np.lexsort((j_idx, key))
    k = key[order]
    first = np.ones(len(k), dtype=bool)
    first[1:] = k[1:] != k[:-1]
    return order[first]


def _columns_per_chunk(rows: np.ndarray, n_agents: int, layout: SceneLayout | None) -> int:
    """How many states (columns) one broad-phase pass over the candidates ``rows`` takes, within
    :data:`_PAIR_BUDGET` (the broad phase runs scene by scene: its largest scene's candidates count)."""
    n_rows = (
        len(rows) if layout is None or len(rows) == 0 else int(np.bincount(layout.scene_of_row[rows]).max())
    )
    return max(1, _PAIR_BUDGET // max(1, n_rows * n_agents))


def initially_overlapping(states: SimulatedStates, forecast: AgentForecast) -> np.ndarray:
    """(A,) agents that overlap the ego's footprint at the current state (identical for every candidate).

    NAVSIM's closed-loop PDM observation ignores such tracks for the whole horizon
    (``observation/pdm_observation.py::update``, "save collided objects to ignore in the future"); the scorer
    does the same, so a detection box that already touches the ego does not zero every candidate alike.
    """
    a = len(forecast)
    if a == 0 or len(states) == 0:
        return np.zeros(a, dtype=bool)
    boxes = forecast.boxes[:, 0]
    hit = boxes_overlap(
        EGO_REAR_AXLE_TO_CENTER_M, 0.0, 0.0, EGO_HALF_LENGTH_M, EGO_HALF_WIDTH_M,
        boxes[:, ForecastColumn.X], boxes[:, ForecastColumn.Y], boxes[:, ForecastColumn.YAW],
        boxes[:, ForecastColumn.LENGTH] / 2.0, boxes[:, ForecastColumn.WIDTH] / 2.0,
    )  # fmt: skip
    return np.asarray(hit & forecast.valid[:, 0], dtype=bool)


# -- NC ------------------------------------------------------------------------------------------------------
def _pairs_to_consider(n: int, a: int, ignored: np.ndarray, layout: SceneLayout | None) -> np.ndarray:
    """(N, A) bool: the (candidate, agent) pairs of one scene, less the ``ignored`` agents."""
    active = np.ones((n, a), dtype=bool) if layout is None else layout.own_agents()
    active[:, ignored] = False
    return active


def _agents_per_scene(a: int, layout: SceneLayout | None) -> int:
    return a if layout is None else int(np.diff(layout.agent_start).max())


def no_at_fault_collision(
    states: SimulatedStates,
    forecast: AgentForecast,
    areas: EgoAreas | None,
    ignored: np.ndarray,
    layout: SceneLayout | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """NC per candidate (1, 0.5 or 0) and the first at-fault collision time in s (inf if none).

    ``_calculate_no_at_fault_collision`` with ``pdm_scorer_utils.py::get_collision_type``. Per overlapping
    (candidate, track) at each state, in this order: the ego stopped (<= 0.05 m/s) -> not at fault; the track
    stopped (a static class, or <= 0.05 m/s at that state) -> at fault; the track behind the ego (> 150
    degrees from the heading, seen from the rear axle) -> rear-end by the other agent, not at fault; the ego's
    front bumper touches it -> at fault; else lateral -> at fault when the ego straddles lanes or leaves the
    drivable area (with a map), always without a map. A track in a not-at-fault collision is ignored for that
    candidate from then on. At fault: 0 against vehicles, pedestrians and bicycles, 0.5 against static
    objects. NAVSIM reads the track's speed from its first sighting; here it is the speed at that state.

    Only the first overlap of each (candidate, track) pair can change anything -- an at-fault one scores the
    pair, a not-at-fault one ends it -- so the states are searched all at once (in chunks) and only each
    pair's first overlap is classified. With a ``layout`` the candidates and agents of several scenes are
    stacked (see :class:`SceneLayout`).
    """
    n, a = len(states), len(forecast)
    nc = np.ones(n)
    first_time = np.full(n, np.inf)
    if a == 0 or n == 0:
        return nc, first_time
    active = _pairs_to_consider(n, a, ignored, layout)  # False once a pair is ignored (initial, not-at-fault)
    a_scene = _agents_per_scene(a, layout)
    static = forecast.is_static
    speeds = forecast.speeds_mps
    pair_score = np.where(static, NC_SCORE_STATIC, NC_SCORE_AGENT)
    finder = _PairFinder(forecast, layout)
    centres = states.centers()
    cx, cy, h = centres[..., 0], centres[..., 1], states.heading_rad
    n_t = states.x_m.shape[1]
    t0 = 0
    while t0 < n_t:
        rows = np.flatnonzero(nc > NC_SCORE_AGENT)  # a candidate at the lowest score cannot change any more
        if len(rows) == 0:
            break
        ts = np.arange(t0, min(n_t, t0 + _columns_per_chunk(rows, a_scene, layout)))
        t0 = int(ts[-1]) + 1
        n_idx, a_idx, j_idx = finder.pairs(cx[:, ts], cy[:, ts], h[:, ts], ts, active, rows)
        if len(n_idx) == 0:
            continue
        first = _first_per_pair(n_idx, a_idx, j_idx, a)
        n_idx, a_idx, t = n_idx[first], a_idx[first], ts[j_idx[first]]
        boxes = forecast.boxes[a_idx, t]
        rx, ry, hh = states.x_m[n_idx, t], states.y_m[n_idx, t], h[n_idx, t]
        ego_stopped = states.speed_mps[n_idx, t] <= COLLISION_STOPPED_SPEED_MPS
        track_stopped = static[a_idx] | (speeds[a_idx, t] <= COLLISION_STOPPED_SPEED_MPS)
        rel = _relative_cos(rx, ry, hh, boxes[:, ForecastColumn.X], boxes[:, ForecastColumn.Y])
        behind = rel < _COS_BEHIND  # NaN compares false
        front_x = rx + EGO_FRONT_LENGTH_M * np.cos(hh)
        front_y = ry + EGO_FRONT_LENGTH_M * np.sin(hh)
        front = boxes_overlap(  # the front bumper as a zero-length box
            front_x, front_y, hh, 0.0, EGO_HALF_WIDTH_M,
            boxes[:, ForecastColumn.X], boxes[:, ForecastColumn.Y], boxes[:, ForecastColumn.YAW],
            boxes[:, ForecastColumn.LENGTH] / 2.0, boxes[:, ForecastColumn.WIDTH] / 2.0,
        )  # fmt: skip
        moving = ~ego_stopped & ~track_stopped
        lateral = moving & ~behind & ~front  # at fault only when the lateral collision counts
        lateral_counts = np.ones(len(n_idx), dtype=bool)
        if areas is not None:
            lateral_counts = areas.non_drivable[n_idx, t]
            ask = np.flatnonzero(lateral & ~lateral_counts)
            if len(ask):
                lateral_counts[ask] = areas.multiple_lanes_at(n_idx[ask], t[ask])
        at_fault = ~ego_stopped & (track_stopped | (moving & ~behind & (front | lateral_counts)))
        f_n, f_a = n_idx[at_fault], a_idx[at_fault]
        np.minimum.at(nc, f_n, pair_score[f_a])
        np.minimum.at(first_time, f_n, t[at_fault] * SIM_DT_S)
        active[n_idx[~at_fault], a_idx[~at_fault]] = False
    return nc, first_time


# -- TTC -----------------------------------------------------------------------------------------------------
def time_to_collision(
    states: SimulatedStates,
    forecast: AgentForecast,
    areas: EgoAreas | None,
    ignored: np.ndarray,
    layout: SceneLayout | None = None,
) -> np.ndarray:
    """TTC within bound per candidate (1 or 0), NAVSIM's ``_calculate_ttc``.

    At each state t up to 3.1 s the ego footprint is pushed ahead along its heading by speed x (0, 0.3, 0.6,
    0.9 s) and tested against the agents at t + that time. A hit counts when the ego moves (>= 5 mm/s) and the
    agent is ahead (within 30 degrees of the heading from the rear axle), or -- when the ego straddles lanes,
    leaves the drivable area or is in an intersection -- is not behind (150 degrees); other hits mark the
    track as ignored for that candidate (NAVSIM's ``temp_collided_track_ids``). Without a map only "ahead"
    counts. The (state, push) tests run in NAVSIM's order, all at once (in chunks): only each pair's first hit
    can matter -- it either fails the candidate or ends the pair. ``layout``: as for
    :func:`no_at_fault_collision`.
    """
    n, a = len(states), len(forecast)
    ttc = np.ones(n)
    if a == 0 or n == 0:
        return ttc
    n_t = states.x_m.shape[1]
    offsets = np.arange(0, int(round(TTC_HORIZON_S / SIM_DT_S)), TTC_PROJECTION_STRIDE)  # [0, 3, 6, 9]
    n_states = max(0, n_t - int(offsets.max()))
    t_of = np.repeat(np.arange(n_states), len(offsets))  # (J,) column j: state t_of[j] pushed by k_of[j]
    k_of = np.tile(offsets, n_states)
    active = _pairs_to_consider(n, a, ignored, layout)
    a_scene = _agents_per_scene(a, layout)
    moving = states.speed_mps >= TTC_STOPPED_SPEED_MPS
    finder = _PairFinder(forecast, layout)
    heading = states.heading_rad
    cos_h, sin_h = np.cos(heading), np.sin(heading)
    j0, n_cols = 0, len(t_of)
    while j0 < n_cols:
        rows = np.flatnonzero(ttc > 0.0)  # a candidate already at 0 is settled
        if len(rows) == 0:
            break
        js = np.arange(j0, min(n_cols, j0 + _columns_per_chunk(rows, a_scene, layout)))
        j0 = int(js[-1]) + 1
        t, k = t_of[js], k_of[js]
        push = states.speed_mps[:, t] * k * SIM_DT_S  # (N, J)
        cx = states.x_m[:, t] + (EGO_REAR_AXLE_TO_CENTER_M + push) * cos_h[:, t]
        cy = states.y_m[:, t] + (EGO_REAR_AXLE_TO_CENTER_M + push) * sin_h[:, t]
        n_idx, a_idx, j_idx = finder.pairs(cx, cy, heading[:, t], t + k, active, rows, moving[:, t])
        if len(n_idx) == 0:
            continue
        first = _first_per_pair(n_idx, a_idx, j_idx, a)
        n_idx, a_idx, j_idx = n_idx[first], a_idx[first], j_idx[first]
        tt = t[j_idx]
        boxes = forecast.boxes[a_idx, tt + k[j_idx]]
        rel = _relative_cos(
            states.x_m[n_idx, tt], states.y_m[n_idx, tt], heading[n_idx, tt],
            boxes[:, ForecastColumn.X], boxes[:, ForecastColumn.Y],
        )  # fmt: skip
        counts = rel > _COS_AHEAD
        if areas is not None:
            undecided = np.flatnonzero(~counts & ~(rel < _COS_BEHIND))
            if len(undecided):
                nu, tu = n_idx[undecided], tt[undecided]
                special = areas.non_drivable[nu, tu]
                special[~special] = areas.rear_in_intersection_at(nu[~special], tu[~special])
                ask = np.flatnonzero(~special)
                if len(ask):
                    special[ask] = areas.multiple_lanes_at(nu[ask], tu[ask])
                counts[undecided] = special
        ttc[n_idx[counts]] = 0.0
        active[n_idx[~counts], a_idx[~counts]] = False
    return ttc


# -- progress, lane keeping, direction, drivable area --------------------------------------------------------
def progress_along(states: SimulatedStates, path: Polyline) -> np.ndarray:
    """(N,) raw progress in m: arc length of the final minus the initial footprint centre projected on
    ``path``, clipped at 0 (``_calculate_progress``)."""
    return progress_of_centres(states.centers(), path)


def progress_of_centres(centres: np.ndarray, path: Polyline) -> np.ndarray:
    """:func:`progress_along` from the (N, T, 2) footprint centres."""
    ends = np.stack([centres[:, 0], centres[:, -1]], axis=1)  # (N, 2, 2)
    s, _, _ = path.project(ends)
    return np.clip(s[:, 1] - s[:, 0], 0.0, None)


def lane_keeping(states: SimulatedStates, centerline: Polyline, areas: EgoAreas) -> np.ndarray:
    """LK per candidate (1 or 0), NAVSIM v2's ``_calculate_lane_keeping`` (from Hydra-MDP++).

    Fails when the footprint centre stays more than 0.5 m from the reference centerline for 2 s (20
    consecutive states); states inside an intersection neither count nor reset the run.
    """
    return lane_keeping_of_centres(states.centers(), centerline, areas.center_in_intersection)


def lane_keeping_of_centres(centres: np.ndarray, centerline: Polyline, inside: np.ndarray) -> np.ndarray:
    """:func:`lane_keeping` from the (N, T, 2) footprint centres and (N, T) "in an intersection"."""
    return _lane_keeping_of_exceed(~centerline.near_mask(centres, LANE_KEEPING_DEVIATION_M), inside)


def lane_keeping_of_scenes(
    centres: np.ndarray, centerlines: Sequence[Polyline | None], inside: np.ndarray, row_start: np.ndarray
) -> np.ndarray:
    """:func:`lane_keeping_of_centres` of several scenes at once: scene k owns the rows ``row_start[k]:row_start[k
    + 1]`` of the (N, T, 2) centres and is kept to ``centerlines[k]`` (ego frame); NaN for the rows of a scene
    without one. The stretches of the centerlines near their scenes' centres share one grid, each seen by its
    own scene's centres only (:class:`~d3moe_logs.scoring.paths.SegmentGrid` groups)."""
    n, n_t = centres.shape[:2]
    out = np.full(n, np.nan)
    near = np.zeros((n, n_t), dtype=bool)
    stretches: list[Polyline] = []
    group_rows: list[np.ndarray] = []
    scored = np.zeros(n, dtype=bool)
    r = LANE_KEEPING_DEVIATION_M
    for k, line in enumerate(centerlines):
        r0, r1 = int(row_start[k]), int(row_start[k + 1])
        if line is None or r1 == r0:
            continue
        scored[r0:r1] = True
        # (the segments near the scene's centres, as Polyline.near_mask picks them: none farther can hold one)
        flat = centres[r0:r1].reshape(-1, 2)
        seg_lo, seg_hi = line.segment_boxes
        lo, hi = flat.min(axis=0), flat.max(axis=0)
        segs = np.flatnonzero(np.all((seg_hi + r >= lo) & (seg_lo - r <= hi), axis=1))
        if len(segs) == 0:
            continue
        first, last = int(segs[0]), int(segs[-1])
        stretches.append(Polyline(line.points[first : last + 2], line.cumulative_m[first : last + 2]))
        group_rows.append(np.arange(r0, r1))
    if stretches:
        grid = SegmentGrid(stretches, np.full(len(stretches), r), groups=np.arange(len(stretches)))
        rows = np.concatenate(group_rows)
        group = np.repeat(np.arange(len(stretches)), [len(g) * n_t for g in group_rows])
        p_idx, _, _ = grid.near(centres[rows].reshape(-1, 2), group_of_point=group)
        hit = np.zeros(len(rows) * n_t, dtype=bool)
        hit[p_idx] = True
        near[rows] = hit.reshape(len(rows), n_t)
    out[scored] = _lane_keeping_of_exceed(~near[scored], inside[scored])
    return out


def _lane_keeping_of_exceed(exceed: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """LK per row from the (N, T) "farther than 0.5 m from the centerline" and "in an intersection"."""
    need = int(np.ceil(LANE_KEEPING_WINDOW_S / SIM_DT_S - 1e-9))
    count = exceed & ~inside  # extends the run
    reset = ~exceed & ~inside  # ends it
    total = np.cumsum(count, axis=1)  # (N, T) states counted so far
    at_reset = np.maximum.accumulate(np.where(reset, total, 0), axis=1)  # ... up to the last reset
    failed = np.any(total - at_reset >= need, axis=1)
    return np.where(failed, 0.0, 1.0)


def driving_direction_compliance(states: SimulatedStates, areas: EgoAreas) -> np.ndarray:
    """DDC per candidate (1, 0.5, 0), ``_calculate_driving_direction_compliance``.

    The centre's distance travelled while in oncoming traffic (outside intersections), summed over every 1 s
    window; its maximum below 2 m gives 1, below 6 m 0.5, else 0.
    """
    centres = states.centers()
    step = np.zeros(states.x_m.shape)
    step[:, 1:] = np.linalg.norm(np.diff(centres, axis=1), axis=-1)
    step = np.where(areas.oncoming & ~areas.center_in_intersection, step, 0.0)
    horizon = int(round(DRIVING_DIRECTION_HORIZON_S / SIM_DT_S))
    cum = np.concatenate([np.zeros((len(states), 1)), np.cumsum(step, axis=1)], axis=1)
    idx = np.arange(states.x_m.shape[1])
    window = cum[:, idx + 1] - cum[:, np.maximum(0, idx - horizon)]  # sum over [t - horizon, t]
    worst = window.max(axis=1) if window.size else np.zeros(len(states))
    return np.where(
        worst < DRIVING_DIRECTION_COMPLIANCE_M, 1.0, np.where(worst < DRIVING_DIRECTION_VIOLATION_M, 0.5, 0.0)
    )


def drivable_area_compliance(areas: EgoAreas) -> np.ndarray:
    """DAC per candidate: 0 if any corner leaves the drivable area at any state
    (``_calculate_drivable_area_compliance``)."""
    return np.where(areas.non_drivable.any(axis=1), 0.0, 1.0)
