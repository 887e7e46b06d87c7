"""``score_trajectories``: the PDM-like score of N candidate trajectories against one scene.

PDMS = NC * DAC * (5 EP + 5 TTC + 2 C) / 12 (NAVSIM v1's PDM score, ``docs/metrics.md``); DDC and LK (NAVSIM
v2) are computed and returned beside it but do not enter it. Without a map DAC, DDC and LK are absent -- NaN
in the arrays, None in :meth:`ScoreResult.as_dicts`, never 1 -- and PDMS is NC * (5 EP + 5 TTC + 2 C) / 12,
flagged by ``has_map=False``. :func:`score_scenes` scores several scenes of one map in one call (the same
results, bit for bit, as one :func:`score_trajectories` call per scene), and :func:`raw_progress_of_scenes`
measures their raw progress alone (e.g. of each scene's logged drive) likewise.

Ego progress (EP), spelled out because it confuses NAVSIM users: the raw progress of a candidate is how far
its footprint centre advances along a reference path (the lane centerline ahead of the ego when the map has
lanes, else the path of ``reference_poses`` -- e.g. the logged future --, else the ego's x axis), clipped at
0. EP divides it by a normaliser: by default the largest raw progress among the candidates *without* a
multiplicative infraction (NC * DAC > 0, each weighted by that product), which is what NAVSIM does -- but
NAVSIM's pool is only {PDM-Closed's trajectory, the submission}, so a single candidate's EP there is relative
to the PDM-Closed planner. Pass ``ep_normaliser_m`` to fix the normaliser yourself (the logged progress, a
PDM-Closed progress, ...). When the normaliser is 5 m or less every candidate gets EP = 1 (NAVSIM's
``progress_distance_threshold``). The raw progress and the normaliser used are both returned.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from d3moe_logs.contract import TRAJ_STEPS
from d3moe_logs.geometry import local_to_global_se2
from d3moe_logs.maps import MapData
from d3moe_logs.records import EgoState
from d3moe_logs.scoring import metrics
from d3moe_logs.scoring.constants import (
    COMFORT_WEIGHT,
    EGO_REAR_AXLE_TO_CENTER_M,
    PROGRESS_DISTANCE_THRESHOLD_M,
    PROGRESS_WEIGHT,
    TTC_WEIGHT,
)
from d3moe_logs.scoring.forecast import AgentForecast, ScorerMode
from d3moe_logs.scoring.map_areas import EgoAreas, ego_areas_of_scenes
from d3moe_logs.scoring.paths import (
    Polyline,
    lane_reference_paths_in_ego_frame,
    pose_lines,
    pose_path,
    straight_path,
)
from d3moe_logs.scoring.simulate import SimulatedStates, simulate, simulate_scenes

log = logging.getLogger(__name__)

SCORE_KEYS = ("nc", "dac", "ddc", "lk", "ep", "ttc", "c", "pdms", "progress_m")


@dataclass(frozen=True, eq=False)
class ScoreResult:
    """Scores of N candidates; every array is (N,) float64, NaN where a subscore is absent (no map)."""

    nc: np.ndarray  # no at-fault collision: 1, 0.5 (static object) or 0
    dac: np.ndarray  # drivable area compliance: 1 or 0; NaN without drivable-area polygons
    ddc: np.ndarray  # driving direction compliance: 1, 0.5 or 0; NaN without lanes
    lk: np.ndarray  # lane keeping: 1 or 0; NaN without a lane centerline near the ego
    ep: np.ndarray  # ego progress in [0, 1]
    ttc: np.ndarray  # time to collision within bound: 1 or 0
    comfort: np.ndarray  # all six comfort bounds held: 1 or 0
    pdms: np.ndarray  # NC * DAC * (5 EP + 5 TTC + 2 C) / 12 (DAC left out when absent)
    progress_m: np.ndarray  # raw progress along the reference path, >= 0
    ep_normaliser_m: float  # the progress EP was divided by (EP = 1 for all when <= 5 m)
    has_map: bool  # False: DAC/DDC/LK are absent and PDMS is map-less
    progress_reference: str  # the path progress was measured along: lane | reference_poses | straight
    mode: ScorerMode  # where the agents' future came from

    def __len__(self) -> int:
        return int(self.pdms.shape[0])

    def as_dicts(self) -> list[dict[str, float | None]]:
        """One dict per candidate with keys ``SCORE_KEYS``; absent subscores are None."""
        return [self.as_dict(i) for i in range(len(self))]

    def as_dict(self, i: int) -> dict[str, float | None]:
        """Candidate ``i``'s scores, keys ``SCORE_KEYS``; absent subscores are None."""
        cols = (
            self.nc,
            self.dac,
            self.ddc,
            self.lk,
            self.ep,
            self.ttc,
            self.comfort,
            self.pdms,
            self.progress_m,
        )
        values = (float(c[i]) for c in cols)
        return {k: (None if math.isnan(v) else v) for k, v in zip(SCORE_KEYS, values)}


_Reference = tuple[Polyline, Polyline | None, str]  # progress path, LK's lane centerline (or None), its name

_REFERENCE_MEMO_KEY = "scoring.reference_path"
_REFERENCE_MEMO_SIZE = 64  # the style pool asks twice per keyframe: the logged progress, then scoring
_REFERENCE_MEMO_NO_MAP: dict[object, _Reference] = {}


def _reference_paths(
    map_data: MapData | None, world_poses: np.ndarray, reference_poses: Sequence[np.ndarray | None]
) -> list[_Reference]:
    """Per scene -- its ego at ``world_poses[k]`` ((S, 3)) with ``reference_poses[k]`` --, the path progress
    is measured along, the lane centerline for LK (or None) and the path's name, in the ego frame. The last
    few answers are kept (in the map's cache; without a map, here); the others are found together."""
    memo = _REFERENCE_MEMO_NO_MAP if map_data is None else map_data._cache.setdefault(_REFERENCE_MEMO_KEY, {})
    keys = []
    for pose, ref in zip(np.asarray(world_poses, dtype=np.float64), reference_poses):
        r = None if ref is None else np.asarray(ref, dtype=np.float64)
        keys.append((pose.shape, pose.tobytes(), None if r is None else (r.shape, r.tobytes())))
    found = {key: memo[key] for key in keys if key in memo}
    todo = list({key: k for k, key in enumerate(keys) if key not in found}.values())  # each query once
    if todo:
        answers = _find_reference_paths(map_data, world_poses[todo], [reference_poses[k] for k in todo])
        for k, answer in zip(todo, answers):
            found[keys[k]] = memo[keys[k]] = answer
        while len(memo) > _REFERENCE_MEMO_SIZE:
            memo.pop(next(iter(memo)))
    return [found[key] for key in keys]


def _find_reference_paths(
    map_data: MapData | None, world_poses: np.ndarray, reference_poses: Sequence[np.ndarray | None]
) -> list[_Reference]:
    """:func:`_reference_paths`, not kept: the lane centerline ahead of the ego when the map has lanes, else
    the path of the reference poses, else the ego's x axis."""
    refs = [None if r is None else np.asarray(r, dtype=np.float64).reshape(-1, 3) for r in reference_poses]
    lanes: list[Polyline | None] = [None] * len(refs)
    if map_data is not None and map_data.lanes:
        # the reference poses in the world guide the lane choice where they make a path (as pose_path would)
        with_ref = [(k, r) for k, r in enumerate(refs) if r is not None]
        lines = pose_lines([r for _, r in with_ref], point_offset_m=EGO_REAR_AXLE_TO_CENTER_M)
        ref_world: list[np.ndarray | None] = [None] * len(refs)
        for (k, r), line in zip(with_ref, lines):
            if line is not None:
                ref_world[k] = local_to_global_se2(world_poses[k], r)[:, :2]
        lanes = lane_reference_paths_in_ego_frame(map_data, world_poses, ref_world)
        if any(lane is None for lane in lanes):
            log.debug("no lane under the ego; progress falls back to the reference poses")
    out: list[_Reference] = []
    for lane, ref in zip(lanes, refs):
        if lane is not None:
            out.append((lane, lane, "lane"))
            continue
        ref_path = None if ref is None else pose_path(ref, point_offset_m=EGO_REAR_AXLE_TO_CENTER_M)
        if ref_path is not None:
            out.append((ref_path, None, "reference_poses"))
        else:
            out.append((straight_path(), None, "straight"))
    return out


def score_trajectories(
    candidates: np.ndarray,
    ego: EgoState,
    forecast: AgentForecast,
    *,
    map: MapData | None = None,  # (shadows the builtin: the converters' keyword)
    world_pose_se2: np.ndarray | None = None,
    reference_poses: np.ndarray | None = None,
    ep_normaliser_m: float | None = None,
) -> ScoreResult:
    """Score (N, 8, 3) ego-frame candidates (x, y, heading at 0.5 s, current pose excluded).

    ``ego``: the current state (its velocity and acceleration seed the simulation). ``forecast``: the agents
    over the 41 states (:func:`~d3moe_logs.scoring.forecast.causal_forecast` or ``oracle_forecast``). ``map``:
    world frame; ``world_pose_se2`` places the ego in it (default: ``ego.world_pose_se2``).
    ``reference_poses``: (8, 3) ego-frame poses of the reference drive (the logged future) for progress when
    no lane centerline is found. ``ep_normaliser_m``: see the module docstring. Vectorised over candidates and
    agents.
    """
    scene = ScoringScene(candidates, ego, forecast, world_pose_se2, reference_poses, ep_normaliser_m)
    return score_scenes([scene], map=map)[0]


@dataclass(frozen=True, eq=False)
class ScoringScene:
    """One scene's arguments of :func:`score_trajectories` (all but the map), and which candidates to score."""

    candidates: np.ndarray  # (N, 8, 3) or (8, 3)
    ego: EgoState
    forecast: AgentForecast
    world_pose_se2: np.ndarray | None = None
    reference_poses: np.ndarray | None = None
    ep_normaliser_m: float | None = None
    rows: np.ndarray | None = None  # (R,) increasing indices of the candidates to score; None: all


def _stacked_forecast(forecasts: Sequence[AgentForecast]) -> AgentForecast:
    """The agents of several forecasts in one (the first forecast's mode)."""
    if len(forecasts) == 1:
        return forecasts[0]
    return AgentForecast(
        boxes=np.concatenate([f.boxes for f in forecasts]),
        velocities_mps=np.concatenate([f.velocities_mps for f in forecasts]),
        valid=np.concatenate([f.valid for f in forecasts]),
        names=tuple(n for f in forecasts for n in f.names),
        track_ids=tuple(t for f in forecasts for t in f.track_ids),
        mode=forecasts[0].mode,
        is_vehicle=np.concatenate([f.is_vehicle for f in forecasts]),
        is_static=np.concatenate([f.is_static for f in forecasts]),
    )


def _distinct_rows(states: SimulatedStates, scene_of_row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the first row of each distinct (scene, states) in row order, the index among those of every row's
    twin). Rows are compared bit for bit on what the subscores other than comfort read: x, y, heading and
    speed."""
    columns = (states.x_m, states.y_m, states.heading_rad, states.speed_mps)
    bits = np.concatenate(
        [scene_of_row.astype(np.int64)[:, None], *(np.ascontiguousarray(c).view(np.int64) for c in columns)],
        axis=1,
    )  # (N, 1 + 4 T): a row's scene and the bits of its states, compared as one opaque value below
    rows = bits.view(np.dtype((np.void, bits.shape[1] * bits.itemsize))).reshape(-1)
    _, twin = np.unique(rows, return_inverse=True)  # (N,) each row's class of identical rows
    twin = twin.reshape(-1)
    first = np.full(int(twin.max(initial=-1)) + 1, len(rows))
    np.minimum.at(first, twin, np.arange(len(rows)))  # each class's first row
    keep = np.sort(first)
    return keep, np.searchsorted(keep, first[twin])


def score_scenes(
    scenes: Sequence[ScoringScene],
    *,
    map: MapData | None = None,  # (shadows the builtin: the converters' keyword)
) -> list[ScoreResult]:
    """:func:`score_trajectories` of several scenes on one map at once, one result per scene, each exactly
    (bit for bit) the one its scene gets alone. Scoring the candidates of many keyframes of a log together
    saves most of the per-call cost when each has only a few dozen candidates; candidates of a scene that
    simulate to the same states are scored once.

    A scene's ``rows`` scores only those of its candidates (its result holds R candidates, in that order).
    All of them still take their places in the simulation's matrix products -- where a row's states round in
    the last bit depends on how many rows share its BLAS call (``simulate.blockwise_matmul``) -- so the others
    only need the right shape (any placeholder will do). Each scored candidate then gets exactly what it gets when all are scored, except
    for two things that look at the scored candidates together: the default EP normaliser (pass
    ``ep_normaliser_m``), and whether the scene has lanes nearby at all: DDC is absent (NaN) for every
    candidate when no lane lies near the scored ones, even if one lies near the others.
    """
    cands = []
    for sc in scenes:
        cand = np.asarray(sc.candidates, dtype=np.float64)
        if cand.ndim == 2:
            cand = cand[None]
        if cand.ndim != 3 or cand.shape[1:] != (TRAJ_STEPS, 3):
            raise ValueError(f"candidates must have shape (N, {TRAJ_STEPS}, 3), got {cand.shape}")
        if sc.rows is not None:
            r = np.asarray(sc.rows)
            if r.ndim != 1 or (len(r) and (r[0] < 0 or r[-1] >= len(cand) or (np.diff(r) <= 0).any())):
                raise ValueError(f"rows must be increasing indices of the {len(cand)} candidates")
        cands.append(cand)
    if not scenes:
        return []
    row_start = np.concatenate([[0], np.cumsum([len(c) for c in cands])]).astype(np.int64)
    agent_start = np.concatenate([[0], np.cumsum([len(sc.forecast) for sc in scenes])]).astype(np.int64)
    layout = metrics.SceneLayout(row_start, agent_start)
    has_map = map is not None and not map.is_empty
    world_poses = [
        sc.ego.world_pose_se2
        if sc.world_pose_se2 is None
        else np.asarray(sc.world_pose_se2, dtype=np.float64)
        for sc in scenes
    ]
    map_used = map if has_map else None
    n_total = int(row_start[-1])

    pools = row_start  # every candidate takes its place in the simulation's row-count dependent products ...
    scored = None  # ... but only the scored ones (when not all) are simulated
    if any(sc.rows is not None for sc in scenes):
        picked = [
            np.arange(len(c)) if sc.rows is None else np.asarray(sc.rows, dtype=np.int64)
            for sc, c in zip(scenes, cands)
        ]
        scored = np.concatenate([start + p for start, p in zip(row_start[:-1].tolist(), picked)])
        row_start = np.concatenate([[0], np.cumsum([len(p) for p in picked])]).astype(np.int64)
        layout = metrics.SceneLayout(row_start, agent_start)
        n_total = int(row_start[-1])
    states = simulate_scenes(np.concatenate(cands), [sc.ego for sc in scenes], pools, scored)
    comfort_all = metrics.comfort(states, metrics.SceneLayout(pools, agent_start), scored)  # (such products)
    # the other subscores are functions of a row's states (and its scene): candidates that simulate to the
    # same states (a time gap with no lead, ...) are scored once, then every row reads its first twin's scores
    keep, twin_of = _distinct_rows(states, layout.scene_of_row)
    starts = row_start  # the distinct rows of scene k: starts[k]:starts[k + 1]
    if len(keep) < n_total:
        states = states.rows(keep)
        starts = np.searchsorted(keep, row_start).astype(np.int64)
        layout = metrics.SceneLayout(starts, agent_start)
    forecast = _stacked_forecast([sc.forecast for sc in scenes])
    areas: EgoAreas | None = None
    if map_used is not None and n_total > 0:
        areas = ego_areas_of_scenes(states, map_used, np.stack(world_poses), starts)
    ignored = metrics.initially_overlapping(states, forecast)
    nc_all, _ = metrics.no_at_fault_collision(states, forecast, areas, ignored, layout)
    ttc_all = metrics.time_to_collision(states, forecast, areas, ignored, layout)
    centres = states.centers()
    nan = np.full(len(states), np.nan)
    dac_all, ddc_all, lk_all = nan, nan.copy(), nan.copy()
    if areas is not None:
        if areas.has_drivable:
            dac_all = metrics.drivable_area_compliance(areas)
        if areas.has_lanes:
            ddc_all = metrics.driving_direction_compliance(states, areas)
    references = _reference_paths(map_used, np.stack(world_poses), [sc.reference_poses for sc in scenes])
    progress_all = metrics.progress_of_scenes(centres, [path for path, _, _ in references], starts)
    if areas is not None:
        ddc_all[~areas.scene_has_lanes[layout.scene_of_row]] = np.nan
        lane_paths = [lane_path for _, lane_path, _ in references]  # what each scene's lane keeping measures
        lk_all = metrics.lane_keeping_of_scenes(centres, lane_paths, areas.center_in_intersection, starts)
    nc_all, ttc_all, dac_all, ddc_all, lk_all, progress_all = (
        a[twin_of] for a in (nc_all, ttc_all, dac_all, ddc_all, lk_all, progress_all)
    )

    multiplier = nc_all * np.where(np.isnan(dac_all), 1.0, dac_all)
    # EP's normaliser per scene: given, else the largest progress weighted by the multiplier (0 without rows)
    given = [sc.ep_normaliser_m for sc in scenes]
    normalisers = np.array([0.0 if g is None else float(g) for g in given])
    sizes = np.diff(row_start)
    default = np.array([g is None for g in given]) & (sizes > 0)
    if default.any():
        best = np.maximum.reduceat(progress_all * multiplier, row_start[:-1][sizes > 0])  # (scenes with rows)
        normalisers[default] = best[default[sizes > 0]]
    normaliser_of_row = np.repeat(normalisers, sizes)
    ep_all = np.ones(n_total)
    measured = normaliser_of_row > PROGRESS_DISTANCE_THRESHOLD_M  # else EP is 1
    ep_all[measured] = np.clip(progress_all[measured] / normaliser_of_row[measured], 0.0, 1.0)
    weights = PROGRESS_WEIGHT + TTC_WEIGHT + COMFORT_WEIGHT
    weighted = PROGRESS_WEIGHT * ep_all + TTC_WEIGHT * ttc_all + COMFORT_WEIGHT * comfort_all
    pdms_all = multiplier * weighted / weights
    out = []
    for k, sc in enumerate(scenes):
        rows = slice(int(row_start[k]), int(row_start[k + 1]))
        out.append(
            ScoreResult(
                nc=nc_all[rows],
                dac=dac_all[rows],
                ddc=ddc_all[rows],
                lk=lk_all[rows],
                ep=ep_all[rows],
                ttc=ttc_all[rows],
                comfort=comfort_all[rows],
                pdms=pdms_all[rows],
                progress_m=progress_all[rows],
                ep_normaliser_m=float(normalisers[k]),
                has_map=has_map,
                progress_reference=references[k][2],
                mode=sc.forecast.mode,
            )
        )
    return out


def raw_progress(
    candidates: np.ndarray,
    ego: EgoState,
    *,
    map: MapData | None = None,  # (shadows the builtin: the converters' keyword)
    world_pose_se2: np.ndarray | None = None,
    reference_poses: np.ndarray | None = None,
) -> np.ndarray:
    """(N,) the raw progress in m that :func:`score_trajectories` reports as ``progress_m`` (same arguments),
    without the other subscores: e.g. the logged drive's progress, to pass as ``ep_normaliser_m``."""
    cand = np.asarray(candidates, dtype=np.float64)
    if cand.ndim == 2:
        cand = cand[None]
    return raw_progress_of_states(
        simulate(cand, ego), ego, map=map, world_pose_se2=world_pose_se2, reference_poses=reference_poses
    )


def raw_progress_of_states(
    states: SimulatedStates,
    ego: EgoState,
    *,
    map: MapData | None = None,  # (shadows the builtin: the converters' keyword)
    world_pose_se2: np.ndarray | None = None,
    reference_poses: np.ndarray | None = None,
) -> np.ndarray:
    """:func:`raw_progress` of candidates already simulated (``simulate(candidates, ego)``)."""
    world_pose = (
        ego.world_pose_se2 if world_pose_se2 is None else np.asarray(world_pose_se2, dtype=np.float64)
    )
    return raw_progress_of_scenes(
        states, world_pose.reshape(1, 3), [reference_poses], np.array([0, len(states)]), map=map
    )


def raw_progress_of_scenes(
    states: SimulatedStates,
    world_poses_se2: np.ndarray,
    reference_poses: Sequence[np.ndarray | None],
    row_start: np.ndarray,
    *,
    map: MapData | None = None,  # (shadows the builtin: the converters' keyword)
) -> np.ndarray:
    """:func:`raw_progress_of_states` of the candidates of several scenes at once, bit for bit: scene k owns
    the rows ``row_start[k]:row_start[k + 1]`` of ``states`` (simulated from its ego), its ego at
    ``world_poses_se2[k]`` ((S, 3)) with the reference poses ``reference_poses[k]`` (or None)."""
    return raw_progress_of_centres(states.centers(), world_poses_se2, reference_poses, row_start, map=map)


def raw_progress_of_centres(
    centres: np.ndarray,
    world_poses_se2: np.ndarray,
    reference_poses: Sequence[np.ndarray | None],
    row_start: np.ndarray,
    *,
    map: MapData | None = None,  # (shadows the builtin: the converters' keyword)
) -> np.ndarray:
    """:func:`raw_progress_of_scenes` from the states' (N, T, 2) footprint centres (``states.centers()``)."""
    map_used = map if map is not None and not map.is_empty else None
    poses = np.asarray(world_poses_se2, dtype=np.float64).reshape(-1, 3)
    references = _reference_paths(map_used, poses, reference_poses)
    return metrics.progress_of_scenes(centres, [path for path, _, _ in references], row_start)
