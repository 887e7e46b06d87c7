"""Polylines (arc length, projection, sampling) and the reference path the progress metric measures along.

NAVSIM measures progress, lane keeping and (through the route) driving direction against the centerline of the
route's lanes (``pdm_planner/utils/pdm_path.py::PDMPath``, built by the metric cache from the route plan). Our
maps carry lanes with successors but no route, so :func:`lane_reference_path` follows the ego's own lane
forward through its successors, choosing at each fork the successor closest to the logged future when one is
given, else the straightest one.
"""

from __future__ import annotations

import logging
import weakref
from dataclasses import dataclass

import numpy as np

from d3moe_logs.geometry import transform_points_2d, wrap_angle
from d3moe_logs.maps import Lane, MapData
from d3moe_logs.scoring.constants import (
    EGO_REAR_AXLE_TO_CENTER_M,
    LANE_SEARCH_LATERAL_MARGIN_M,
    LANE_SEARCH_MAX_HEADING_RAD,
    PATH_BACK_EXTENSION_M,
    PATH_FORWARD_EXTENSION_M,
    REFERENCE_LANE_LENGTH_M,
)

log = logging.getLogger(__name__)

_MIN_SEGMENT_M = 1e-6
_CHUNK_ELEMENTS = 1 << 21  # points x segments evaluated at once by Polyline.project
_PROJECT_MARGIN_M = (
    50.0  # Polyline.project first searches the segments this close to the points' bounding box
)
_DENSE_NEAR_ELEMENTS = 1 << 17  # project_near handles fewer points x segments than this in one dense pass


class SortedPoints:
    """(..., 2) query points with their sort orders along x and y, computed once and shared by many
    polylines."""

    def __init__(self, points: np.ndarray) -> None:
        pts = np.asarray(points, dtype=np.float64)
        self.shape = pts.shape[:-1]
        self.flat = pts.reshape(-1, 2)
        self._orders: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._bounds: tuple[np.ndarray, np.ndarray] | None = None

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(min corner, max corner) of the points' bounding box."""
        if self._bounds is None:
            self._bounds = (self.flat.min(axis=0), self.flat.max(axis=0))
        return self._bounds

    def order(self, axis: int) -> tuple[np.ndarray, np.ndarray]:
        """(indices sorting the points along ``axis``, the (P, 2) points in that order)."""
        if axis not in self._orders:
            order = np.argsort(self.flat[:, axis])
            self._orders[axis] = (order, np.ascontiguousarray(self.flat[order]))
        return self._orders[axis]


@dataclass(frozen=True, eq=False)
class Polyline:
    """An open 2-D polyline with at least two distinct points."""

    points: np.ndarray  # (M, 2) float64, consecutive duplicates removed
    cumulative_m: np.ndarray  # (M,) arc length at each point, starting at 0

    @classmethod
    def from_points(cls, points: np.ndarray) -> Polyline | None:
        """The polyline through ``points`` (consecutive duplicates dropped), or None if shorter than 1 mm."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts) < 2:
            return None
        keep = np.ones(len(pts), dtype=bool)
        keep[1:] = np.linalg.norm(np.diff(pts, axis=0), axis=1) > _MIN_SEGMENT_M
        pts = pts[keep]
        if len(pts) < 2:
            return None
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        if cum[-1] < 1e-3:
            return None
        return cls(pts, cum)

    @property
    def length_m(self) -> float:
        return float(self.cumulative_m[-1])

    @property
    def segment_headings(self) -> np.ndarray:
        d = np.diff(self.points, axis=0)
        return np.arctan2(d[:, 1], d[:, 0])

    def extended(self, *, back_m: float = 0.0, forward_m: float = 0.0) -> Polyline:
        """Straight extensions before the first and after the last point, along the end segments."""
        pts = self.points
        parts = []
        if back_m > 0:
            d = pts[0] - pts[1]
            parts.append(pts[0] + d / np.linalg.norm(d) * back_m)
        parts_pts = [np.asarray(parts).reshape(-1, 2), pts]
        if forward_m > 0:
            d = pts[-1] - pts[-2]
            parts_pts.append((pts[-1] + d / np.linalg.norm(d) * forward_m)[None])
        out = Polyline.from_points(np.concatenate(parts_pts))
        assert out is not None
        return out

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest point on the polyline of each of (..., 2) ``points``.

        Returns (arc length (...), signed lateral offset (...) -- left of the direction positive --, the
        heading of the segment the point projects onto (...)). Vectorised over points and segments, in chunks;
        only the segments near the points' bounding box are searched first, and the (rare) points left farther
        from them than that margin are searched again against every segment, so the answer is exact.
        """
        pts = np.asarray(points, dtype=np.float64)
        shape = pts.shape[:-1]
        flat = pts.reshape(-1, 2)
        n_seg = len(self.points) - 1
        s_out = np.zeros(len(flat))
        lat_out = np.zeros(len(flat))
        seg_out = np.zeros(len(flat), dtype=np.int64)
        if len(flat) == 0:
            return s_out.reshape(shape), lat_out.reshape(shape), np.zeros(shape)
        lo_xy = flat.min(axis=0) - _PROJECT_MARGIN_M
        hi_xy = flat.max(axis=0) + _PROJECT_MARGIN_M
        seg_lo = np.minimum(self.points[:-1], self.points[1:])
        seg_hi = np.maximum(self.points[:-1], self.points[1:])
        near = np.flatnonzero(np.all((seg_hi >= lo_xy) & (seg_lo <= hi_xy), axis=1))
        if len(near) == 0 or len(near) == n_seg:
            self._project_into(flat, np.arange(n_seg), s_out, lat_out, seg_out)
            return s_out.reshape(shape), lat_out.reshape(shape), self.segment_headings[seg_out].reshape(shape)
        dist = self._project_into(flat, near, s_out, lat_out, seg_out)
        again = np.flatnonzero(dist > _PROJECT_MARGIN_M)
        if len(again):
            s2, lat2, seg2 = np.zeros(len(again)), np.zeros(len(again)), np.zeros(len(again), dtype=np.int64)
            self._project_into(flat[again], np.arange(n_seg), s2, lat2, seg2)
            s_out[again], lat_out[again], seg_out[again] = s2, lat2, seg2
        return s_out.reshape(shape), lat_out.reshape(shape), self.segment_headings[seg_out].reshape(shape)

    def _project_into(
        self, flat: np.ndarray, segs: np.ndarray, s_out: np.ndarray, lat_out: np.ndarray, seg_out: np.ndarray
    ) -> np.ndarray:
        """Project (P, 2) points onto the segments ``segs``; fills the outputs, returns the distances (P,)."""
        a = self.points[segs]  # (S, 2)
        d = self.points[segs + 1] - a
        seg_len2 = np.einsum("sk,sk->s", d, d)
        dist_out = np.empty(len(flat))
        step = max(1, _CHUNK_ELEMENTS // max(1, len(a)))
        for lo in range(0, len(flat), step):
            p = flat[lo : lo + step]  # (P, 2)
            rel = p[:, None, :] - a[None, :, :]  # (P, S, 2)
            u = np.clip(np.einsum("psk,sk->ps", rel, d) / seg_len2, 0.0, 1.0)
            off = rel - u[..., None] * d[None]
            dist2 = np.einsum("psk,psk->ps", off, off)
            best = np.argmin(dist2, axis=1)
            rows = np.arange(len(p))
            ub = u[rows, best]
            s_out[lo : lo + step] = self.cumulative_m[segs[best]] + ub * np.sqrt(seg_len2[best])
            ob = off[rows, best]
            db = d[best]
            cross = db[:, 0] * ob[:, 1] - db[:, 1] * ob[:, 0]
            dist = np.sqrt(dist2[rows, best])
            lat_out[lo : lo + step] = np.sign(cross) * dist
            seg_out[lo : lo + step] = segs[best]
            dist_out[lo : lo + step] = dist
        return dist_out

    def project_near(
        self, points: np.ndarray | SortedPoints, radius_m: float, *, flat_ends: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Like :meth:`project`, but only for points within ``radius_m`` of the polyline.

        Returns (found (...) bool, arc length, heading of the nearest segment); arc length and heading are
        meaningful where found. With ``flat_ends`` a point beyond either end (projecting before the first or
        after the last point) is not found, which makes "found" a test for lying inside the polyline buffered
        by ``radius_m`` with flat caps (how a lane's polygon is drawn from its centerline). Much cheaper than
        :meth:`project` for many points: the points are sorted once along the polyline's longer extent and
        each segment only looks at the points in its own slab (pass a :class:`SortedPoints` to share the
        sort).
        """
        sp = points if isinstance(points, SortedPoints) else SortedPoints(points)
        shape = sp.shape
        n_pts = len(sp.flat)
        nothing = (np.zeros(shape, dtype=bool), np.zeros(shape), np.zeros(shape))
        if n_pts == 0:
            return nothing
        # only segments within the radius of the points' bounding box can hold a point
        lo_xy, hi_xy = sp.bounds()
        seg_lo = np.minimum(self.points[:-1], self.points[1:]) - radius_m
        seg_hi = np.maximum(self.points[:-1], self.points[1:]) + radius_m
        segs = np.flatnonzero(np.all((seg_hi >= lo_xy) & (seg_lo <= hi_xy), axis=1))
        if len(segs) == 0:
            return nothing
        last = len(self.points) - 2
        if n_pts * len(segs) <= _DENSE_NEAR_ELEMENTS:
            return self._project_near_dense(sp, segs, radius_m, flat_ends)
        extent = self.points.max(axis=0) - self.points.min(axis=0)
        ax = 0 if extent[0] >= extent[1] else 1
        other = 1 - ax
        order, pts = sp.order(ax)  # work in sorted order; slabs along the sort axis are contiguous slices
        key = pts[:, ax]
        found = np.zeros(n_pts, dtype=bool)
        s_sorted = np.zeros(n_pts)
        seg_sorted = np.zeros(n_pts, dtype=np.int64)
        best = np.full(n_pts, radius_m * radius_m)
        d_all = np.diff(self.points, axis=0)
        len2_all = np.einsum("sk,sk->s", d_all, d_all)
        for i in segs:
            a, b = self.points[i], self.points[i + 1]
            lo, hi = np.searchsorted(key, [min(a[ax], b[ax]) - radius_m, max(a[ax], b[ax]) + radius_m])
            if lo >= hi:
                continue
            slab = pts[lo:hi, other]
            keep = (slab >= min(a[other], b[other]) - radius_m) & (slab <= max(a[other], b[other]) + radius_m)
            idx = np.flatnonzero(keep) + lo
            if len(idx) == 0:
                continue
            d = d_all[i]
            rel = pts[idx] - a
            u_raw = (rel @ d) / len2_all[i]
            u = np.clip(u_raw, 0.0, 1.0)
            off = rel - u[:, None] * d
            dist2 = np.einsum("pk,pk->p", off, off)
            ok = dist2 <= best[idx]
            if flat_ends:
                if i == 0:
                    ok &= u_raw >= 0.0
                if i == last:
                    ok &= u_raw <= 1.0
            if not ok.any():
                continue
            sel = idx[ok]
            best[sel] = dist2[ok]
            found[sel] = True
            s_sorted[sel] = self.cumulative_m[i] + u[ok] * np.sqrt(len2_all[i])
            seg_sorted[sel] = i
        out_found = np.empty(n_pts, dtype=bool)
        out_s = np.empty(n_pts)
        out_seg = np.empty(n_pts, dtype=np.int64)
        out_found[order], out_s[order], out_seg[order] = found, s_sorted, seg_sorted
        heading = self.segment_headings[out_seg]
        return out_found.reshape(shape), out_s.reshape(shape), heading.reshape(shape)

    def _project_near_dense(
        self, sp: SortedPoints, segs: np.ndarray, radius_m: float, flat_ends: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`project_near` for few points: every point against every segment ``segs`` in one pass."""
        p = sp.flat
        a = self.points[segs]
        d = self.points[segs + 1] - a
        len2 = np.einsum("sk,sk->s", d, d)
        rel = p[:, None, :] - a[None]  # (P, S, 2)
        u_raw = np.einsum("psk,sk->ps", rel, d) / len2
        u = np.clip(u_raw, 0.0, 1.0)
        off = rel - u[..., None] * d[None]
        dist2 = np.einsum("psk,psk->ps", off, off)
        if flat_ends:
            last = len(self.points) - 2
            dist2 = np.where((segs[None] == 0) & (u_raw < 0.0), np.inf, dist2)
            dist2 = np.where((segs[None] == last) & (u_raw > 1.0), np.inf, dist2)
        best = np.argmin(dist2, axis=1)
        rows = np.arange(len(p))
        found = dist2[rows, best] <= radius_m * radius_m
        s_val = np.where(found, self.cumulative_m[segs[best]] + u[rows, best] * np.sqrt(len2[best]), 0.0)
        heading = self.segment_headings[segs[best]]
        return found.reshape(sp.shape), s_val.reshape(sp.shape), heading.reshape(sp.shape)

    def interpolate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (..., 2) and segment headings (...) at arc lengths ``s`` (clipped to the polyline)."""
        sq = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length_m)
        x = np.interp(sq, self.cumulative_m, self.points[:, 0])
        y = np.interp(sq, self.cumulative_m, self.points[:, 1])
        seg = np.clip(np.searchsorted(self.cumulative_m, sq, side="right") - 1, 0, len(self.points) - 2)
        return np.stack([x, y], axis=-1), self.segment_headings[seg]

    def to_frame(self, origin_se2: np.ndarray) -> Polyline:
        """The same polyline expressed in the SE(2) frame ``origin_se2`` (world -> ego)."""
        out = Polyline.from_points(transform_points_2d(origin_se2, self.points))
        assert out is not None
        return out


def straight_path() -> Polyline:
    """The ego's x axis, from behind the ego to far ahead: the reference when nothing better is known."""
    out = Polyline.from_points(np.array([[-PATH_BACK_EXTENSION_M, 0.0], [PATH_FORWARD_EXTENSION_M, 0.0]]))
    assert out is not None
    return out


def pose_path(poses: np.ndarray, *, point_offset_m: float = 0.0) -> Polyline | None:
    """The path of an ego-frame (K, 3) trajectory with the origin prepended, each point moved
    ``point_offset_m`` along its heading (the footprint centre for the rear axle's 1.461 m), extended at
    both ends."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    full = np.concatenate([np.zeros((1, 3)), p], axis=0)
    pts = full[:, :2] + point_offset_m * np.stack([np.cos(full[:, 2]), np.sin(full[:, 2])], axis=-1)
    line = Polyline.from_points(pts)
    if line is None or line.length_m < 0.5:
        return None
    return line.extended(back_m=PATH_BACK_EXTENSION_M, forward_m=PATH_FORWARD_EXTENSION_M)


# -- lanes ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class LaneIndex:
    """Per-map lane lookup: bounding boxes, polylines, ids (built once per MapData and cached)."""

    lanes: tuple[Lane, ...]
    lines: tuple[Polyline | None, ...]
    bounds: np.ndarray  # (L, 4) xmin, ymin, xmax, ymax (world)
    by_id: dict[str, int]

    def near(self, bbox: tuple[float, float, float, float], margin_m: float = 0.0) -> np.ndarray:
        """Indices of lanes whose bounding box (grown by half the lane width + margin) touches ``bbox``."""
        if len(self.lanes) == 0:
            return np.zeros(0, dtype=np.int64)
        widths = np.array([lane.width_m for lane in self.lanes]) / 2.0 + margin_m
        b = self.bounds
        hit = (
            (b[:, 2] + widths >= bbox[0])
            & (b[:, 0] - widths <= bbox[2])
            & (b[:, 3] + widths >= bbox[1])
            & (b[:, 1] - widths <= bbox[3])
        )
        return np.flatnonzero(hit)


_LANE_INDEX: weakref.WeakKeyDictionary[MapData, LaneIndex] = weakref.WeakKeyDictionary()


def lane_index(map_data: MapData) -> LaneIndex:
    idx = _LANE_INDEX.get(map_data)
    if idx is None:
        lines = tuple(Polyline.from_points(lane.centerline) for lane in map_data.lanes)
        bounds = np.array(
            [
                [*lane.centerline.min(axis=0), *lane.centerline.max(axis=0)]
                if len(lane.centerline)
                else [np.inf] * 4
                for lane in map_data.lanes
            ],
            dtype=np.float64,
        ).reshape(-1, 4)
        idx = LaneIndex(map_data.lanes, lines, bounds, {lane.id: i for i, lane in enumerate(map_data.lanes)})
        _LANE_INDEX[map_data] = idx
    return idx


def _ego_lane(index: LaneIndex, point: np.ndarray, heading: float) -> int | None:
    best: tuple[float, float, int] | None = None
    for i in index.near((point[0], point[1], point[0], point[1]), margin_m=LANE_SEARCH_LATERAL_MARGIN_M):
        line = index.lines[i]
        if line is None:
            continue
        s, lat, seg_heading = line.project(point[None])
        dh = abs(float(wrap_angle(heading - seg_heading[0])))
        if (
            abs(lat[0]) > index.lanes[i].width_m / 2.0 + LANE_SEARCH_LATERAL_MARGIN_M
            or dh > LANE_SEARCH_MAX_HEADING_RAD
        ):
            continue
        key = (abs(float(lat[0])), dh, int(i))
        if best is None or key < best:
            best = key
    return None if best is None else best[2]


def _pick_successor(
    index: LaneIndex, current: int, options: list[int], reference_xy: np.ndarray | None
) -> int:
    if len(options) == 1:
        return options[0]
    if reference_xy is not None and len(reference_xy):
        costs = []
        for j in options:
            line = index.lines[j]
            if line is None:
                costs.append(np.inf)
                continue
            _, lat, _ = line.project(reference_xy)
            costs.append(float(np.mean(np.abs(lat))))
        return options[int(np.argmin(costs))]
    cur = index.lines[current]
    end_heading = float(cur.segment_headings[-1]) if cur is not None else 0.0
    turns = []
    for j in options:
        line = index.lines[j]
        turns.append(
            np.inf if line is None else abs(float(wrap_angle(line.segment_headings[0] - end_heading)))
        )
    return options[int(np.argmin(turns))]


def lane_reference_path(
    map_data: MapData, world_pose_se2: np.ndarray, *, reference_world_xy: np.ndarray | None = None
) -> tuple[Polyline, tuple[str, ...]] | None:
    """The centerline of the ego's lane and its successors ahead (world frame), and the lane ids it follows.

    The ego's lane: the lane whose centerline passes within half its width (+0.75 m) of the ego's footprint
    centre with a direction within 60 degrees of the ego's heading, the closest such. None if there is none.
    """
    index = lane_index(map_data)
    x, y, h = (float(v) for v in np.asarray(world_pose_se2, dtype=np.float64))
    centre = np.array([x + EGO_REAR_AXLE_TO_CENTER_M * np.cos(h), y + EGO_REAR_AXLE_TO_CENTER_M * np.sin(h)])
    start = _ego_lane(index, centre, h)
    if start is None:
        return None
    first_line = index.lines[start]
    assert first_line is not None
    s0, _, _ = first_line.project(centre[None])
    chain = [start]
    pieces = [first_line.points]
    ahead = first_line.length_m - float(s0[0])
    remaining_ref = reference_world_xy
    while ahead < REFERENCE_LANE_LENGTH_M:
        current = chain[-1]
        options = [
            index.by_id[sid]
            for sid in index.lanes[current].successors
            if sid in index.by_id
            and index.by_id[sid] not in chain
            and index.lines[index.by_id[sid]] is not None
        ]
        if not options:
            break
        if remaining_ref is not None and len(remaining_ref):
            cur_line = index.lines[current]
            assert cur_line is not None
            s_ref, _, _ = cur_line.project(remaining_ref)
            remaining_ref = remaining_ref[s_ref >= cur_line.length_m - 1e-6]
        nxt = _pick_successor(index, current, options, remaining_ref)
        line = index.lines[nxt]
        assert line is not None
        chain.append(nxt)
        pieces.append(line.points)
        ahead += line.length_m
    path = Polyline.from_points(np.concatenate(pieces))
    if path is None:
        return None
    path = path.extended(back_m=PATH_BACK_EXTENSION_M, forward_m=PATH_FORWARD_EXTENSION_M)
    return path, tuple(index.lanes[i].id for i in chain)
