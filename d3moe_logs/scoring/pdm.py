"""``score_trajectories``: the PDM-like score of N candidate trajectories against one scene.

PDMS = NC * DAC * (5 EP + 5 TTC + 2 C) / 12 (NAVSIM v1's PDM score, ``docs/metrics.md``); DDC and LK (NAVSIM
v2) are computed and returned beside it but do not enter it. Without a map DAC, DDC and LK are absent -- NaN
in the arrays, None in :meth:`ScoreResult.as_dicts`, never 1 -- and PDMS is NC * (5 EP + 5 TTC + 2 C) / 12,
flagged by ``has_map=False``.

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
from d3moe_logs.scoring.map_areas import EgoAreas, ego_areas
from d3moe_logs.scoring.paths import (
    Polyline,
    lane_reference_path_in_ego_frame,
    pose_line,
    pose_path,
    straight_path,
)
from d3moe_logs.scoring.simulate import simulate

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


def _reference_path(
    map_data: MapData | None, world_pose: np.ndarray, reference_poses: np.ndarray | None
) -> tuple[Polyline, Polyline | None, str]:
    """Progress path, the lane centerline for LK (or None), the path's name (ego frame)."""
    if map_data is not None and map_data.lanes:
        ref_world = None
        if reference_poses is not None:
            p = np.asarray(reference_poses, dtype=np.float64).reshape(-1, 3)
            if pose_line(p, point_offset_m=EGO_REAR_AXLE_TO_CENTER_M) is not None:  # as pose_path
                ref_world = local_to_global_se2(world_pose, p)[:, :2]
        lane_path = lane_reference_path_in_ego_frame(map_data, world_pose, reference_world_xy=ref_world)
        if lane_path is not None:
            return lane_path, lane_path, "lane"
        log.debug("no lane under the ego; progress falls back to the reference poses")
    ref_path = (
        None
        if reference_poses is None
        else pose_path(reference_poses, point_offset_m=EGO_REAR_AXLE_TO_CENTER_M)
    )
    if ref_path is not None:
        return ref_path, None, "reference_poses"
    return straight_path(), None, "straight"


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
    cand = np.asarray(candidates, dtype=np.float64)
    if cand.ndim == 2:
        cand = cand[None]
    if cand.ndim != 3 or cand.shape[1:] != (TRAJ_STEPS, 3):
        raise ValueError(f"candidates must have shape (N, {TRAJ_STEPS}, 3), got {cand.shape}")
    n = cand.shape[0]
    has_map = map is not None and not map.is_empty
    world_pose = (
        ego.world_pose_se2 if world_pose_se2 is None else np.asarray(world_pose_se2, dtype=np.float64)
    )
    map_used = map if has_map else None

    states = simulate(cand, ego)
    areas: EgoAreas | None = None
    if map_used is not None and n > 0:
        areas = ego_areas(states, map_used, world_pose)
    ignored = metrics.initially_overlapping(states, forecast)
    nc, _ = metrics.no_at_fault_collision(states, forecast, areas, ignored)
    ttc = metrics.time_to_collision(states, forecast, areas, ignored)
    comfort = metrics.comfort(states)

    path, lane_path, path_name = _reference_path(map_used, world_pose, reference_poses)
    progress = metrics.progress_along(states, path)

    nan = np.full(n, np.nan)
    dac, ddc, lk = nan, nan.copy(), nan.copy()
    if areas is not None:
        if areas.has_drivable:
            dac = metrics.drivable_area_compliance(areas)
        if areas.has_lanes:
            ddc = metrics.driving_direction_compliance(states, areas)
        if lane_path is not None:
            lk = metrics.lane_keeping(states, lane_path, areas)

    multiplier = nc * np.where(np.isnan(dac), 1.0, dac)
    if ep_normaliser_m is None:
        normaliser = float(np.max(progress * multiplier)) if n else 0.0
    else:
        normaliser = float(ep_normaliser_m)
    if normaliser > PROGRESS_DISTANCE_THRESHOLD_M:
        ep = np.clip(progress / normaliser, 0.0, 1.0)
    else:
        ep = np.ones(n)
    weights = PROGRESS_WEIGHT + TTC_WEIGHT + COMFORT_WEIGHT
    pdms = multiplier * (PROGRESS_WEIGHT * ep + TTC_WEIGHT * ttc + COMFORT_WEIGHT * comfort) / weights
    return ScoreResult(
        nc=nc,
        dac=dac,
        ddc=ddc,
        lk=lk,
        ep=ep,
        ttc=ttc,
        comfort=comfort,
        pdms=pdms,
        progress_m=progress,
        ep_normaliser_m=normaliser,
        has_map=has_map,
        progress_reference=path_name,
        mode=forecast.mode,
    )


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
    world_pose = (
        ego.world_pose_se2 if world_pose_se2 is None else np.asarray(world_pose_se2, dtype=np.float64)
    )
    map_used = map if map is not None and not map.is_empty else None
    path, _, _ = _reference_path(map_used, world_pose, reference_poses)
    return metrics.progress_along(simulate(cand, ego), path)
