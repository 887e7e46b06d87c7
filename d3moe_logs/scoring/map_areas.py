"""Where the ego's footprint is on the map at every simulated state: NAVSIM's ``EgoAreaIndex`` flags.

NAVSIM (``pdm_planner/scoring/pdm_scorer.py::_calculate_ego_area``) tests the four footprint corners and the
centre against the map polygons:

- *non-drivable area*: a corner lies in no drivable polygon (roadblocks, intersections, drivable and car-park
  areas);
- *multiple lanes*: more than one lane polygon holds a corner and no single lane holds all four;
- *oncoming traffic*: the centre lies in no lane of the route.

Here the drivable area is the union of the map's drivable polygons, its lanes (centerline buffered by half the
lane width, flat ends) and its intersections. Our maps carry no route, so "a lane of the route" becomes "a
lane whose direction at that point is within 90 degrees of the ego's heading": a footprint centre outside
every lane that runs the ego's way is in oncoming traffic, as in NAVSIM. Points exactly on a polygon's
boundary count as inside. Geometry is indexed once per :class:`~d3moe_logs.maps.MapData` and cached.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np

from d3moe_logs.geometry import wrap_angle
from d3moe_logs.maps import MapData
from d3moe_logs.scoring.constants import EGO_CIRCUMRADIUS_M
from d3moe_logs.scoring.paths import LaneIndex, Polyline, SegmentGrid, lane_index
from d3moe_logs.scoring.simulate import SimulatedStates, footprint_corners

_ALIGNED_RAD = np.pi / 2.0
# cells of the map's lane grid: smaller than a lane's half width, so a footprint centre meets fewer segments
# that are out of its reach (registering each segment in more cells is paid once per map)
_LANE_GRID_CELL_M = 1.0


@dataclass(frozen=True, eq=False)
class MapGeometry:
    """Shapely geometry of one map (world frame), prepared for point queries, and its lane index."""

    drivable: Any | None  # union of drivable areas, lane polygons and intersections
    drivable_core: (
        Any | None
    )  # the drivable area shrunk by the ego's circumradius: a centre in it has all corners in
    intersections: Any | None  # union of intersection polygons and lanes flagged in_intersection
    lanes: LaneIndex
    lane_grid: SegmentGrid  # the lanes' centerlines, each with its half width as radius
    lane_of_line: np.ndarray  # (G,) the lane (index in ``lanes``) of each of the grid's lines


_GEOMETRY: weakref.WeakKeyDictionary[MapData, MapGeometry] = weakref.WeakKeyDictionary()


def map_geometry(map_data: MapData) -> MapGeometry:
    geom = _GEOMETRY.get(map_data)
    if geom is not None:
        return geom
    import shapely
    from shapely.geometry import LineString
    from shapely.geometry import Polygon as SPolygon
    from shapely.ops import unary_union

    index = lane_index(map_data)
    lane_polys: list[Any] = []
    inter_lanes: list[Any] = []
    for lane, line in zip(index.lanes, index.lines):
        if line is None:
            continue
        poly = LineString(line.points).buffer(lane.width_m / 2.0, cap_style="flat")
        lane_polys.append(poly)
        if lane.in_intersection:
            inter_lanes.append(poly)
    drivable_parts = [
        SPolygon(p.exterior, list(p.holes)).buffer(0) for p in map_data.drivable if len(p.exterior) >= 3
    ]
    inter_parts = [SPolygon(p.exterior).buffer(0) for p in map_data.intersections if len(p.exterior) >= 3]
    all_drivable = drivable_parts + lane_polys + inter_parts
    drivable = unary_union(all_drivable) if all_drivable else None
    core = drivable.buffer(-EGO_CIRCUMRADIUS_M - 1e-3) if drivable is not None else None
    intersections = unary_union(inter_parts + inter_lanes) if (inter_parts or inter_lanes) else None
    for g in (drivable, core, intersections):
        if g is not None:
            shapely.prepare(g)
    lane_of_line = np.array([i for i, line in enumerate(index.lines) if line is not None], dtype=np.int64)
    grid = SegmentGrid(
        [index.lines[i] for i in lane_of_line],  # type: ignore[misc]
        [index.lanes[i].width_m / 2.0 for i in lane_of_line],
        cell_m=_LANE_GRID_CELL_M,
    )
    geom = MapGeometry(drivable, core, intersections, index, grid, lane_of_line)
    _GEOMETRY[map_data] = geom
    return geom


class EgoAreas:
    """Per candidate and state (N, 41): where the footprint is. ``has_*`` say which map layers exist nearby.

    ``non_drivable``, ``oncoming`` and the intersection flags are computed for every state (DAC, DDC and lane
    keeping need them all). "In multiple lanes" only matters where a collision or a TTC hit is being judged,
    so it is computed on demand for those (candidate, state) pairs by :meth:`multiple_lanes_at`.

    The candidates may belong to several scenes (:func:`ego_areas_of_scenes`): then ``world_pose_se2`` is
    (N, 3), one pose per candidate, ``lane_lines`` (S, G), one row of nearby lanes per scene, ``scene_of_row``
    (N,) says which, and ``scene_has_lanes`` (S,) which scenes have lanes nearby (``has_lanes``: any).
    """

    def __init__(
        self,
        *,
        non_drivable: np.ndarray,
        oncoming: np.ndarray,
        center_in_intersection: np.ndarray,
        rear_in_intersection: np.ndarray | None,
        has_drivable: bool,
        has_lanes: bool,
        states: SimulatedStates,
        world_pose_se2: np.ndarray,
        lanes: tuple[tuple[Polyline, float], ...],
        lane_grid: SegmentGrid | None = None,
        lane_lines: np.ndarray | None = None,
        intersections: Any | None = None,
        scene_of_row: np.ndarray | None = None,
        scene_has_lanes: np.ndarray | None = None,
    ) -> None:
        self.non_drivable = non_drivable
        self.oncoming = oncoming
        self.center_in_intersection = center_in_intersection
        self._rear_in_intersection = rear_in_intersection  # None: computed when asked
        self._intersections = intersections  # (the geometry to ask, then)
        self.has_drivable = has_drivable
        self.has_lanes = has_lanes
        self.scene_has_lanes = np.array([has_lanes]) if scene_has_lanes is None else scene_has_lanes
        self._states = states
        self._pose = world_pose_se2  # (3,), or (N, 3) with scene_of_row
        self._scene_of_row = scene_of_row
        self._lanes = lanes  # nearby lane centerlines (world) with their half widths
        if lane_grid is None or lane_lines is None:  # index the given lanes themselves
            lane_grid = SegmentGrid([line for line, _ in lanes], [w for _, w in lanes])
            lane_lines = np.ones(len(lanes), dtype=bool)
        self._grid = lane_grid  # a grid holding (at least) those lanes ...
        self._grid_lines = lane_lines  # ... (G,) bool: its lines that are among them (or (S, G) per scene)

    def _pose_of(self, n_idx: np.ndarray) -> np.ndarray:
        """The world pose of candidates ``n_idx`` ((3,) when all share one, else (P, 3))."""
        return self._pose if self._scene_of_row is None else self._pose[n_idx]

    @property
    def rear_in_intersection(self) -> np.ndarray:
        """(N, T) bool: the rear axle in an intersection (TTC's "in an intersection")."""
        if self._rear_in_intersection is None:
            st = self._states
            pose = self._pose if self._scene_of_row is None else self._pose[:, None]
            rears = _to_world(pose, np.stack([st.x_m, st.y_m], axis=-1))
            self._rear_in_intersection = (
                _in_geometry(self._intersections, rears)
                if self._intersections is not None
                else np.zeros(st.x_m.shape, dtype=bool)
            )
        return self._rear_in_intersection

    def rear_in_intersection_at(self, n_idx: np.ndarray, t_idx: np.ndarray) -> np.ndarray:
        """(P,) bool: :attr:`rear_in_intersection` at these (candidate, state) pairs only."""
        if self._rear_in_intersection is not None or self._intersections is None:
            return self.rear_in_intersection[n_idx, t_idx]
        st = self._states
        rears = _to_world(
            self._pose_of(n_idx), np.stack([st.x_m[n_idx, t_idx], st.y_m[n_idx, t_idx]], axis=-1)
        )
        return _in_geometry(self._intersections, rears)

    def multiple_lanes_at(self, n_idx: np.ndarray, t_idx: np.ndarray | int) -> np.ndarray:
        """(P,) bool: at these (candidate, state) pairs, more than one lane holds a corner and none holds
        all four."""
        n_arr = np.asarray(n_idx, dtype=np.int64)
        t_arr = np.broadcast_to(np.asarray(t_idx, dtype=np.int64), n_arr.shape)
        st = self._states
        pose = self._pose_of(n_arr)
        corners = _to_world(
            pose if pose.ndim == 1 else pose[:, None],
            footprint_corners(st.x_m[n_arr, t_arr], st.y_m[n_arr, t_arr], st.heading_rad[n_arr, t_arr]),
        )  # (P, 4, 2)
        p = len(n_arr)
        if p == 0:
            return np.zeros(0, dtype=bool)
        mask_of_corner = None if self._scene_of_row is None else np.repeat(self._scene_of_row[n_arr], 4)
        q, seg, _ = self._grid.near(
            corners.reshape(-1, 2), flat_ends=True, line_mask=self._grid_lines, mask_of_point=mask_of_corner
        )
        n_lines = max(1, self._grid.n_lines)
        corner_line = np.unique(q * n_lines + self._grid.line_of[seg])  # (corner, lane) inside
        corner, line = np.divmod(corner_line, n_lines)
        row_line, n_in = np.unique((corner // 4) * n_lines + line, return_counts=True)  # corners per lane
        row = row_line // n_lines
        with_corner = np.bincount(row, minlength=p)  # lanes holding at least one corner
        with_all = np.bincount(row[n_in == 4], minlength=p) > 0  # a lane holding all four
        return (with_corner > 1) & ~with_all

    def multiple_lanes(self) -> np.ndarray:
        """(N, T) bool for every state (the full array; the metrics use :meth:`multiple_lanes_at`)."""
        n, t = self._states.x_m.shape
        nn, tt = np.meshgrid(np.arange(n), np.arange(t), indexing="ij")
        return self.multiple_lanes_at(nn.ravel(), tt.ravel()).reshape(n, t)


def _in_geometry(geom: Any, points: np.ndarray) -> np.ndarray:
    import shapely

    flat = points.reshape(-1, 2)
    inside = shapely.intersects_xy(geom, flat[:, 0], flat[:, 1])
    return np.asarray(inside, dtype=bool).reshape(points.shape[:-1])


def _to_world(pose: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(..., 2) ego-frame points in the world: ``pose`` (3,), or (..., 3) broadcasting against the points."""
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    out = np.empty_like(xy)
    out[..., 0] = pose[..., 0] + c * xy[..., 0] - s * xy[..., 1]
    out[..., 1] = pose[..., 1] + s * xy[..., 0] + c * xy[..., 1]
    return out


def ego_areas(states: SimulatedStates, map_data: MapData, world_pose_se2: np.ndarray) -> EgoAreas:
    """The area flags of every state of every candidate (see the module docstring)."""
    pose = np.asarray(world_pose_se2, dtype=np.float64).reshape(1, 3)
    return ego_areas_of_scenes(states, map_data, pose, np.array([0, len(states)]))


def ego_areas_of_scenes(
    states: SimulatedStates, map_data: MapData, world_poses_se2: np.ndarray, row_start: np.ndarray
) -> EgoAreas:
    """:func:`ego_areas` of the candidates of several scenes on one map, stacked: scene k owns rows
    ``row_start[k]:row_start[k + 1]`` and has the ego at ``world_poses_se2[k]`` ((S, 3)). Each candidate's
    flags are those of its scene scored alone."""
    geom = map_geometry(map_data)
    poses = np.asarray(world_poses_se2, dtype=np.float64).reshape(-1, 3)
    single = len(poses) == 1
    scene_of_row = np.repeat(np.arange(len(poses)), np.diff(row_start))
    pose_of_row = poses[0] if single else poses[scene_of_row]  # (3,) or (N, 3)
    pose_rt = pose_of_row if single else pose_of_row[:, None]  # broadcasting over the states
    centres = _to_world(pose_rt, states.centers())  # (N, T, 2)
    heading_w = states.heading_rad + pose_rt[..., 2]
    shape = states.x_m.shape

    non_drivable = np.zeros(shape, dtype=bool)
    if geom.drivable is not None:
        # corners are tested only where the centre is not deep inside (within the circumradius of an edge)
        edge = (
            ~_in_geometry(geom.drivable_core, centres)
            if geom.drivable_core is not None
            else np.ones(shape, bool)
        )
        if edge.any():
            pose_edge = pose_of_row if single else pose_of_row[np.nonzero(edge)[0]][:, None]
            corners = _to_world(
                pose_edge, footprint_corners(states.x_m[edge], states.y_m[edge], states.heading_rad[edge])
            )
            non_drivable[edge] = ~_in_geometry(geom.drivable, corners).all(axis=-1)
    if geom.intersections is not None:
        centre_inter = _in_geometry(geom.intersections, centres)
    else:
        centre_inter = np.zeros(shape, dtype=bool)

    # the lanes near each scene's centres
    bounds = np.full((len(poses), 4), np.nan)  # (S, 4) xmin, ymin, xmax, ymax; NaN (near nothing): no rows
    for k, (r0, r1) in enumerate(zip(row_start[:-1].tolist(), row_start[1:].tolist())):
        if r1 > r0:
            scene_centres = centres[r0:r1].reshape(-1, 2)
            bounds[k, :2] = scene_centres.min(axis=0) - EGO_CIRCUMRADIUS_M
            bounds[k, 2:] = scene_centres.max(axis=0) + EGO_CIRCUMRADIUS_M
    near_mask = geom.lanes.near_mask(bounds)  # (S, L)
    has_line = np.array([line is not None for line in geom.lanes.lines], dtype=bool)
    scene_has_lanes = (near_mask & has_line).any(axis=1)  # (S,)
    grid_lines = near_mask[:, geom.lane_of_line]  # (S, G) the grid's lines among each scene's nearby lanes
    in_aligned_lane = np.zeros(shape, dtype=bool)
    if scene_has_lanes.any():
        # per (centre, lane) holding it: the lane's direction at its nearest segment. (Every lane holding a
        # centre is among its scene's nearby lanes -- their boxes are grown by the circumradius -- so the
        # whole grid is asked.)
        p_idx, _, seg = geom.lane_grid.nearest_per_line(centres.reshape(-1, 2), flat_ends=True)
        lane_heading = geom.lane_grid.heading[seg]
        aligned = np.abs(wrap_angle(heading_w.reshape(-1)[p_idx] - lane_heading)) < _ALIGNED_RAD
        in_aligned_lane.reshape(-1)[p_idx[aligned]] = True
    lanes: list[tuple[Polyline, float]] = []
    if single:
        for i in np.flatnonzero(near_mask[0]):
            line = geom.lanes.lines[int(i)]
            if line is not None:
                lanes.append((line, geom.lanes.lanes[int(i)].width_m / 2.0))
    oncoming = ~in_aligned_lane & scene_has_lanes[scene_of_row][:, None]
    return EgoAreas(
        non_drivable=np.asarray(non_drivable, dtype=bool),
        oncoming=oncoming,
        center_in_intersection=centre_inter,
        rear_in_intersection=None,  # computed for the pairs TTC asks about
        has_drivable=geom.drivable is not None,
        has_lanes=bool(scene_has_lanes.any()),
        states=states,
        world_pose_se2=pose_of_row,
        lanes=tuple(lanes),
        lane_grid=geom.lane_grid,
        lane_lines=grid_lines[0] if single else grid_lines,
        intersections=geom.intersections,
        scene_of_row=None if single else scene_of_row,
        scene_has_lanes=scene_has_lanes,
    )
