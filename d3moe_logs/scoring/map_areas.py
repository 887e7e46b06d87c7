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
boundary count as inside. Geometry is indexed once per :class:`~d3moe_logs.maps.MapData` and cached, with
rasters that remember, cell by cell as the footprints reach them, where a cell alone settles a point's answer
(:class:`Area`, :class:`AlignedLanes`).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np

from d3moe_logs.geometry import wrap_angle
from d3moe_logs.maps import MapData
from d3moe_logs.scoring.constants import EGO_CIRCUMRADIUS_M
from d3moe_logs.scoring.paths import LaneIndex, Polyline, SegmentGrid, lane_index
from d3moe_logs.scoring.runs import first_of_runs, rows_of_runs
from d3moe_logs.scoring.simulate import SimulatedStates

_ALIGNED_RAD = np.pi / 2.0
# cells of the map's lane grid: smaller than a lane's half width, so a footprint centre meets fewer segments
# that are out of its reach (registering each segment in more cells is paid once per map)
_LANE_GRID_CELL_M = 1.0
# cells of an Area's raster: most of the footprint centres of a log fall in few cells, so the cells are
# classified as they are reached; a larger map gets larger cells
_AREA_CELL_M = 0.5
_AREA_MAX_CELLS = 1 << 22
_AREA_CELL_MARGIN_M = 1e-6  # a cell is classified grown by this: no rounding of a point puts it outside
_DISTANCE_MARGIN_M = 1e-6  # what AlignedLanes settles for a whole cell, it settles with these margins
_ANGLE_MARGIN_RAD = 1e-9


def _cells_of(
    points: np.ndarray, origin: np.ndarray, cell_m: float, n_cells: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(the (P, 2) points in a raster of ``n_cells`` square cells from ``origin``, their cells' x and y
    indices); a point's cell is ``floor((point - origin) / cell_m)`` (as SegmentGrid's)."""
    cx = np.floor((points[:, 0] - origin[0]) / cell_m)
    cy = np.floor((points[:, 1] - origin[1]) / cell_m)
    p = np.flatnonzero((cx >= 0) & (cx < n_cells[0]) & (cy >= 0) & (cy < n_cells[1]))
    return p, cx[p].astype(np.int64), cy[p].astype(np.int64)


class Area:
    """A shapely (multi)polygon prepared for many point queries: :meth:`contains` is
    ``shapely.intersects_xy`` (points on the boundary are inside), only faster.

    A raster of square cells over the area's bounds remembers which cells the area covers, which lie apart
    from it and which straddle its boundary; a cell is classified when a point first falls in it. Only the
    points in straddling cells are handed to shapely.
    """

    _UNKNOWN, _INSIDE, _OUTSIDE, _STRADDLING = 0, 1, 2, 3

    def __init__(self, geometry: Any) -> None:
        import shapely

        shapely.prepare(geometry)
        self.geometry = geometry
        x0, y0, x1, y1 = (0.0, 0.0, 0.0, 0.0) if geometry.is_empty else shapely.bounds(geometry).tolist()
        cell_m = max(_AREA_CELL_M, math.sqrt((x1 - x0 + 2.0) * (y1 - y0 + 2.0) / _AREA_MAX_CELLS))
        # one cell of margin around the bounds: a point outside the raster lies outside the area
        n_cells = (0, 0) if geometry.is_empty else (int((x1 - x0) / cell_m) + 3, int((y1 - y0) / cell_m) + 3)
        self._cell_m = cell_m
        self._origin = np.array([x0, y0]) - cell_m
        self._state = np.zeros(n_cells, dtype=np.int8)  # (X, Y) _UNKNOWN ... _STRADDLING

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(...) bool: which of the (..., 2) points lie in the area or on its boundary."""
        import shapely

        flat = points.reshape(-1, 2)
        out = np.zeros(len(flat), dtype=bool)
        in_raster, ix, iy = _cells_of(flat, self._origin, self._cell_m, self._state.shape)
        state = self._state[ix, iy]
        new = state == self._UNKNOWN
        if new.any():
            cx, cy = np.divmod(np.unique(ix[new] * self._state.shape[1] + iy[new]), self._state.shape[1])
            lo_x = self._origin[0] + cx * self._cell_m - _AREA_CELL_MARGIN_M
            lo_y = self._origin[1] + cy * self._cell_m - _AREA_CELL_MARGIN_M
            side = self._cell_m + 2.0 * _AREA_CELL_MARGIN_M
            boxes = shapely.box(lo_x, lo_y, lo_x + side, lo_y + side)
            self._state[cx, cy] = np.where(
                shapely.covers(self.geometry, boxes),
                self._INSIDE,
                np.where(shapely.disjoint(self.geometry, boxes), self._OUTSIDE, self._STRADDLING),
            )
            state = self._state[ix, iy]
        out[in_raster[state == self._INSIDE]] = True
        ask = in_raster[state == self._STRADDLING]
        if len(ask):
            out[ask] = shapely.intersects_xy(self.geometry, flat[ask, 0], flat[ask, 1])
        return out.reshape(points.shape[:-1])


class AlignedLanes:
    """Whether a point lies in a lane that runs within 90 degrees of a heading, for many (point, heading)
    pairs: what the lanes' grid says -- a lane holds the points within half its width of its centerline, flat
    ends, and runs the way of its segment nearest to the point -- bit for bit, the grid asked only for the
    points whose cell does not settle it.

    A cell settles it where none of the segments the grid keeps in it runs within 90 degrees of the heading
    (no), or all of them do and one of them alone holds the whole cell (yes): the grid tests a point against
    its cell's segments only. The spread of those segments' directions, and whether one holds the whole cell,
    are worked out for a cell when a point first falls in it, with margins no rounding can bridge.
    """

    def __init__(self, grid: SegmentGrid) -> None:
        self.grid = grid
        n = len(grid.cell_keys)  # the grid's cells that hold segments
        self._known = np.zeros(n, dtype=bool)
        self._mid = np.zeros(n)  # the middle of the cell's segment directions ...
        self._half = np.zeros(n)  # ... and half their spread
        self._held = np.zeros(n, dtype=bool)  # one segment holds every point of the cell

    def __call__(self, points: np.ndarray, heading_rad: np.ndarray) -> np.ndarray:
        """(P,) bool for the (P, 2) points (world frame) and their (P,) headings."""
        g = self.grid
        out = np.zeros(len(points), dtype=bool)
        if len(g.cell_keys) == 0:
            return out
        p, ix, iy = _cells_of(points, g.origin, g.cell_m, (int(g.n_cells[0]), int(g.n_cells[1])))
        key = ix * int(g.n_cells[1]) + iy
        cell = np.minimum(np.searchsorted(g.cell_keys, key), len(g.cell_keys) - 1)
        has = g.cell_keys[cell] == key  # (a point in a cell without segments is in no lane)
        p, cell = p[has], cell[has]
        new = np.unique(cell[~self._known[cell]])
        if len(new):
            self._learn(new)
        off = np.abs(wrap_angle(heading_rad[p] - self._mid[cell]))  # the directions are off by off -+ half
        yes = self._held[cell] & (off + self._half[cell] < _ALIGNED_RAD - _ANGLE_MARGIN_RAD)
        no = off - self._half[cell] > _ALIGNED_RAD + _ANGLE_MARGIN_RAD
        out[p[yes]] = True
        ask = p[~yes & ~no]
        if len(ask):
            q, _, seg = g.nearest_per_line(points[ask], flat_ends=True)
            aligned = np.abs(wrap_angle(heading_rad[ask[q]] - g.heading[seg])) < _ALIGNED_RAD
            out[ask[q[aligned]]] = True
        return out

    def _learn(self, cells: np.ndarray) -> None:
        """Work out the direction spread and "held whole" of the grid's cells ``cells`` (positions in its
        ``cell_keys``)."""
        g = self.grid
        count = g.cell_end[cells] - g.cell_start[cells]  # >= 1
        first = first_of_runs(count)
        cell_e = np.repeat(np.arange(len(cells)), count)  # element e: cell cell_e against segment seg
        seg = g.cell_segs[rows_of_runs(g.cell_start[cells], count)]
        heading = g.heading[seg]
        spread = wrap_angle(heading - heading[first][cell_e])  # from the cell's first segment's direction
        lo, hi = np.minimum.reduceat(spread, first), np.maximum.reduceat(spread, first)
        self._mid[cells] = heading[first] + (lo + hi) / 2.0
        self._half[cells] = (hi - lo) / 2.0
        # held whole by a segment: every corner of the cell (grown by the margin) within the lane's half width
        # less the margin, and inside a flat end by the margin -- both regions are convex
        cx, cy = np.divmod(g.cell_keys[cells], int(g.n_cells[1]))
        x0 = g.origin[0] + cx * g.cell_m - _DISTANCE_MARGIN_M
        y0 = g.origin[1] + cy * g.cell_m - _DISTANCE_MARGIN_M
        side = g.cell_m + 2.0 * _DISTANCE_MARGIN_M
        corner_x = (x0[:, None] + np.array([0.0, side, side, 0.0]))[cell_e]  # (E, 4)
        corner_y = (y0[:, None] + np.array([0.0, 0.0, side, side]))[cell_e]
        ax, ay = g.a[seg, 0][:, None], g.a[seg, 1][:, None]
        dx, dy = g.d[seg, 0][:, None], g.d[seg, 1][:, None]
        length = np.sqrt(g.len2[seg])[:, None]
        along = ((corner_x - ax) * dx + (corner_y - ay) * dy) / length  # (E, 4) m along the segment
        u = np.clip(along / length, 0.0, 1.0)
        dist = np.hypot(corner_x - ax - u * dx, corner_y - ay - u * dy)
        radius = np.sqrt(g.radius2[g.line_of[seg]])[:, None]
        holds = np.all(dist <= radius - _DISTANCE_MARGIN_M, axis=1)
        holds &= ~g.first[seg] | np.all(along >= _DISTANCE_MARGIN_M, axis=1)
        holds &= ~g.last[seg] | np.all(along <= length - _DISTANCE_MARGIN_M, axis=1)
        self._held[cells] = np.logical_or.reduceat(holds, first)
        self._known[cells] = True


@dataclass(frozen=True, eq=False)
class MapGeometry:
    """The areas of one map (world frame), prepared for point queries, and its lane index."""

    drivable: Area | None  # union of drivable areas, lane polygons and intersections
    drivable_core: Area | None  # the drivable area shrunk by the ego's circumradius: a centre in it has all
    # corners in
    intersections: Area | None  # union of intersection polygons and lanes flagged in_intersection
    lanes: LaneIndex
    lane_grid: SegmentGrid  # the lanes' centerlines, each with its half width as radius
    lane_of_line: np.ndarray  # (G,) the lane (index in ``lanes``) of each of the grid's lines
    aligned_lanes: AlignedLanes  # "in a lane running this way", from ``lane_grid``


_GEOMETRY: weakref.WeakKeyDictionary[MapData, MapGeometry] = weakref.WeakKeyDictionary()


def map_geometry(map_data: MapData) -> MapGeometry:
    geom = _GEOMETRY.get(map_data)
    if geom is not None:
        return geom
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
    lane_of_line = np.array([i for i, line in enumerate(index.lines) if line is not None], dtype=np.int64)
    grid = SegmentGrid(
        [index.lines[i] for i in lane_of_line],  # type: ignore[misc]
        [index.lanes[i].width_m / 2.0 for i in lane_of_line],
        cell_m=_LANE_GRID_CELL_M,
    )
    drivable_area, core_area, intersection_area = (
        None if g is None else Area(g) for g in (drivable, core, intersections)
    )
    geom = MapGeometry(
        drivable_area, core_area, intersection_area, index, grid, lane_of_line, AlignedLanes(grid)
    )
    _GEOMETRY[map_data] = geom
    return geom


class EgoAreas:
    """Per candidate and state (N, 41): where the footprint is. ``has_*`` say which map layers exist nearby.

    ``non_drivable``, ``oncoming`` and the intersection flags are computed for every state (DAC, DDC and lane
    keeping need them all); ``oncoming`` is False inside intersections, where DDC does not count the distance
    driven. "In multiple lanes" only matters where a collision or a TTC hit is being judged, so it is computed
    on demand for those (candidate, state) pairs by :meth:`multiple_lanes_at`.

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
        intersections: Area | None = None,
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
                self._intersections.contains(rears)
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
        return self._intersections.contains(rears)

    def multiple_lanes_at(self, n_idx: np.ndarray, t_idx: np.ndarray | int) -> np.ndarray:
        """(P,) bool: at these (candidate, state) pairs, more than one lane holds a corner and none holds
        all four."""
        n_arr = np.asarray(n_idx, dtype=np.int64)
        t_arr = np.broadcast_to(np.asarray(t_idx, dtype=np.int64), n_arr.shape)
        st = self._states
        pose = self._pose_of(n_arr)
        pose_of_corner = pose if pose.ndim == 1 else pose[:, None]
        corners = _to_world(pose_of_corner, st.corners((n_arr, t_arr)))  # (P, 4, 2)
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
            ~geom.drivable_core.contains(centres) if geom.drivable_core is not None else np.ones(shape, bool)
        )
        if edge.any():
            pose_edge = pose_of_row if single else pose_of_row[np.nonzero(edge)[0]][:, None]
            corners = _to_world(pose_edge, states.corners(edge))
            non_drivable[edge] = ~geom.drivable.contains(corners).all(axis=-1)
    if geom.intersections is not None:
        centre_inter = geom.intersections.contains(centres)
    else:
        centre_inter = np.zeros(shape, dtype=bool)

    # the lanes near each scene's centres
    bounds = np.full((len(poses), 4), np.nan)  # (S, 4) xmin, ymin, xmax, ymax; NaN (near nothing): no rows
    sizes = np.diff(row_start)
    if (sizes > 0).any():
        flat = centres.reshape(-1, 2)
        firsts = row_start[:-1][sizes > 0] * shape[1]
        bounds[sizes > 0, :2] = np.minimum.reduceat(flat, firsts, axis=0) - EGO_CIRCUMRADIUS_M
        bounds[sizes > 0, 2:] = np.maximum.reduceat(flat, firsts, axis=0) + EGO_CIRCUMRADIUS_M
    near_mask = geom.lanes.near_mask(bounds)  # (S, L)
    has_line = np.array([line is not None for line in geom.lanes.lines], dtype=bool)
    scene_has_lanes = (near_mask & has_line).any(axis=1)  # (S,)
    grid_lines = near_mask[:, geom.lane_of_line]  # (S, G) the grid's lines among each scene's nearby lanes
    # oncoming: outside intersections, in a scene with lanes nearby, the centre in no lane running its way
    oncoming = ~centre_inter & scene_has_lanes[scene_of_row][:, None]
    asked = np.flatnonzero(oncoming.reshape(-1))
    if len(asked):
        # (every lane holding a centre is among its scene's nearby lanes -- their boxes are grown by the
        # circumradius -- so the whole grid is asked)
        aligned = geom.aligned_lanes(centres.reshape(-1, 2)[asked], heading_w.reshape(-1)[asked])
        oncoming.reshape(-1)[asked[aligned]] = False
    lanes: list[tuple[Polyline, float]] = []
    if single:
        for i in np.flatnonzero(near_mask[0]):
            line = geom.lanes.lines[int(i)]
            if line is not None:
                lanes.append((line, geom.lanes.lanes[int(i)].width_m / 2.0))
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
