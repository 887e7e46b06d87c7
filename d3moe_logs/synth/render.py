"""A small pinhole rasteriser for the synthetic world: flat ground layers and shaded boxes, with OpenCV.

Everything lies on or stands on the ground plane ``z = 0`` of ``world``. A frame is drawn in painter's order:
a sky gradient, a grass plane, then each ground layer (sidewalks, asphalt, markings) as filled polygons, then
boxes (road users and scenery) far to near, each showing the faces that point at the camera. Polygons are
clipped against the camera's near plane in 3-D before projection (Sutherland-Hodgman on one plane), so
geometry beside and behind the camera never folds into the image. Images are BGR uint8 (OpenCV's order).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

NEAR_M = 0.3  # near clipping plane
FAR_GROUND_M = 230.0  # ground polygons farther than this (bounding circle) are skipped
FAR_BOX_M = 180.0
GRASS_HALF_M = 1500.0
_SHIFT = 2  # sub-pixel bits for cv2.fillPoly
_SCALE = float(1 << _SHIFT)
_MIN_PX = 0.75  # polygons smaller than this in both directions are not drawn


@dataclass(frozen=True, eq=False)
class GroundLayer:
    """Polygons of one colour on the ground, with bounding circles for culling."""

    color_bgr: tuple[int, int, int]
    vertices: np.ndarray  # (V, 2) world, all polygons concatenated
    starts: np.ndarray  # (P + 1,) polygon p is vertices[starts[p]:starts[p + 1]]
    centers: np.ndarray  # (P, 2)
    radii: np.ndarray  # (P,)
    polygon_of_vertex: np.ndarray  # (V,) int
    disjoint: bool = False  # no two polygons overlap: drawn with one cv2.fillPoly call (even-odd rule)

    @classmethod
    def from_polygons(
        cls, color_bgr: tuple[int, int, int], polygons: list[np.ndarray], *, disjoint: bool = False
    ) -> GroundLayer:
        polys = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polygons if len(p) >= 3]
        if not polys:
            z = np.zeros((0, 2))
            return cls(
                color_bgr,
                z,
                np.zeros(1, dtype=np.int64),
                z,
                np.zeros(0),
                np.zeros(0, dtype=np.int64),
                disjoint,
            )
        sizes = np.array([len(p) for p in polys])
        verts = np.concatenate(polys)
        starts = np.concatenate([[0], np.cumsum(sizes)])
        mins = np.array([p.min(axis=0) for p in polys])
        maxs = np.array([p.max(axis=0) for p in polys])
        centers = 0.5 * (mins + maxs)
        radii = 0.5 * np.linalg.norm(maxs - mins, axis=1)
        pov = np.repeat(np.arange(len(polys)), sizes)
        return cls(color_bgr, verts, starts, centers, radii, pov, disjoint)


@dataclass(frozen=True, eq=False)
class Boxes:
    """N upright boxes standing at ``z_bottom``; ``emissive`` ones are drawn unshaded (lamps)."""

    xyz_bottom: np.ndarray  # (N, 3) world: centre of the footprint, height of the bottom face
    lwh: np.ndarray  # (N, 3)
    yaw: np.ndarray  # (N,)
    color_bgr: np.ndarray  # (N, 3) uint8
    emissive: np.ndarray  # (N,) bool
    group: np.ndarray  # (N,) int: boxes of one object share a group and are depth-sorted together

    @classmethod
    def empty(cls) -> Boxes:
        z = np.zeros((0, 3))
        return cls(
            z,
            z,
            np.zeros(0),
            np.zeros((0, 3), dtype=np.uint8),
            np.zeros(0, dtype=bool),
            np.zeros(0, dtype=np.int64),
        )

    @classmethod
    def concat(cls, parts: list[Boxes]) -> Boxes:
        parts = [p for p in parts if len(p.yaw)]
        if not parts:
            return cls.empty()
        offset, groups = 0, []
        for p in parts:
            groups.append(p.group + offset)
            offset += int(p.group.max()) + 1
        return cls(
            np.concatenate([p.xyz_bottom for p in parts]),
            np.concatenate([p.lwh for p in parts]),
            np.concatenate([p.yaw for p in parts]),
            np.concatenate([p.color_bgr for p in parts]),
            np.concatenate([p.emissive for p in parts]),
            np.concatenate(groups),
        )


@dataclass(frozen=True)
class Palette:
    """Colours (BGR) and light of one log."""

    sky_top: tuple[int, int, int]
    sky_horizon: tuple[int, int, int]
    grass: tuple[int, int, int]
    sidewalk: tuple[int, int, int]
    asphalt: tuple[int, int, int]
    white: tuple[int, int, int]
    yellow: tuple[int, int, int]
    sun_dir: tuple[float, float, float]  # unit vector towards the sun, world
    ambient: float = 0.55


def sample_palette(rng: np.random.Generator) -> Palette:
    def jitter(rgb: tuple[int, int, int], amount: float) -> tuple[int, int, int]:
        f = 1.0 + rng.uniform(-amount, amount)
        r, g, b = (int(np.clip(c * f + rng.uniform(-8, 8), 0, 255)) for c in rgb)
        return (b, g, r)

    az, el = rng.uniform(0.0, 2.0 * math.pi), rng.uniform(0.35, 1.1)
    sun = (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))
    grass = [(96, 128, 62), (118, 134, 70), (84, 112, 60), (130, 124, 84)][int(rng.integers(4))]
    return Palette(
        sky_top=jitter((92, 142, 206), 0.1),
        sky_horizon=jitter((196, 214, 230), 0.05),
        grass=jitter(grass, 0.12),
        sidewalk=jitter((168, 164, 156), 0.1),
        asphalt=jitter((78, 80, 84), 0.18),
        white=jitter((232, 232, 228), 0.04),
        yellow=jitter((226, 184, 52), 0.05),
        sun_dir=sun,
        ambient=float(rng.uniform(0.45, 0.62)),
    )


def clip_near(points_cam: np.ndarray, near: float = NEAR_M) -> np.ndarray:
    """Clip a polygon (n, 3) in camera coordinates to ``z >= near`` (Sutherland-Hodgman, one plane)."""
    z = points_cam[:, 2]
    inside = z >= near
    if inside.all():
        return points_cam
    if not inside.any():
        return points_cam[:0]
    nxt = np.concatenate([points_cam[1:], points_cam[:1]])
    zn = nxt[:, 2]
    cross = inside != (zn >= near)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(cross, (near - z) / (zn - z), 0.0)
    hit = points_cam + t[:, None] * (nxt - points_cam)
    out = np.empty((2 * len(z), 3))
    keep = np.empty(2 * len(z), dtype=bool)
    out[0::2], keep[0::2] = points_cam, inside
    out[1::2], keep[1::2] = hit, cross
    return out[keep]


@dataclass
class Renderer:
    """Draws one camera view of a static ground plus per-frame boxes."""

    layers: list[GroundLayer]
    palette: Palette
    _sky: dict[tuple[int, int, int], np.ndarray] = field(default_factory=dict)

    def _sky_image(self, width: int, height: int, horizon_row: float) -> np.ndarray:
        key = (width, height, int(round(horizon_row)))
        if key not in self._sky:
            rows = np.arange(height, dtype=np.float64)
            f = (
                np.clip(rows / max(horizon_row, 1.0), 0.0, 1.0)[:, None] ** 1.5
            )  # 0 at the top, 1 at the horizon
            top, hor = (
                np.array(self.palette.sky_top, dtype=np.float64),
                np.array(self.palette.sky_horizon, dtype=np.float64),
            )
            col = (top[None] * (1 - f) + hor[None] * f).astype(np.uint8)  # (H, 3)
            self._sky[key] = np.ascontiguousarray(np.broadcast_to(col[:, None, :], (height, width, 3)))
            if len(self._sky) > 16:
                self._sky.pop(next(iter(self._sky)))
        return self._sky[key].copy()

    def render(
        self,
        intrinsic: np.ndarray,
        size_wh: tuple[int, int],
        world_from_camera: np.ndarray,
        boxes: Boxes,
    ) -> np.ndarray:
        """(H, W, 3) uint8 BGR image of the scene seen by a pinhole camera (optical frame: x right, y down)."""
        w, h = size_wh
        r_wc = world_from_camera[:3, :3]
        cam_pos = world_from_camera[:3, 3]
        r_cw = r_wc.T
        t_cw = -r_cw @ cam_pos
        fx, fy, cx, cy = intrinsic[0, 0], intrinsic[1, 1], intrinsic[0, 2], intrinsic[1, 2]
        look = r_wc[:, 2]
        # the horizon row on the optical axis' column (for the sky gradient only)
        horizontal = np.array([look[0], look[1], 0.0])
        if np.linalg.norm(horizontal) > 1e-6:
            pc = r_cw @ (horizontal / np.linalg.norm(horizontal))
            horizon = cy + fy * pc[1] / max(pc[2], 1e-6)
        else:
            horizon = h / 2.0
        img = self._sky_image(w, h, float(np.clip(horizon, 1.0, 4.0 * h)))

        def project(p_cam: np.ndarray) -> np.ndarray:
            z = np.maximum(p_cam[..., 2], 1e-3)
            return np.stack([fx * p_cam[..., 0] / z + cx, fy * p_cam[..., 1] / z + cy], axis=-1)

        def to_fixed(uv: np.ndarray) -> np.ndarray:
            return np.ascontiguousarray(np.rint(np.clip(uv * _SCALE, -(2.0**28), 2.0**28)), dtype=np.int32)

        def fill(p_cam: np.ndarray, color: tuple[int, int, int]) -> None:
            poly = clip_near(p_cam)
            if len(poly) < 3:
                return
            uv = project(poly)
            if uv[:, 0].max() < 0 or uv[:, 0].min() > w or uv[:, 1].max() < 0 or uv[:, 1].min() > h:
                return
            cv2.fillPoly(img, [to_fixed(uv)], color, lineType=cv2.LINE_8, shift=_SHIFT)

        # grass: a large square around the camera
        g = GRASS_HALF_M
        square = np.array([[g, g, 0.0], [-g, g, 0.0], [-g, -g, 0.0], [g, -g, 0.0]])
        square[:, :2] += cam_pos[:2]
        fill(square @ r_cw.T + t_cw, self.palette.grass)

        fwd = look[:2] / max(float(np.linalg.norm(look[:2])), 1e-9)
        for layer in self.layers:
            if len(layer.radii) == 0:
                continue
            rel = layer.centers - cam_pos[:2]
            dist = np.sqrt(np.einsum("ij,ij->i", rel, rel))
            keep = (dist - layer.radii < FAR_GROUND_M) & (rel @ fwd > -layer.radii - 5.0)
            if not keep.any():
                continue
            verts = layer.vertices[keep[layer.polygon_of_vertex]]
            p_cam = verts @ r_cw[:, :2].T + t_cw  # (V, 3): ground points have z = 0
            sizes = np.diff(layer.starts)[keep]
            bounds = np.concatenate([[0], np.cumsum(sizes)])
            first = bounds[:-1]
            zmin = np.minimum.reduceat(p_cam[:, 2], first)
            zmax = np.maximum.reduceat(p_cam[:, 2], first)
            uv = project(p_cam)
            umin, umax = np.minimum.reduceat(uv[:, 0], first), np.maximum.reduceat(uv[:, 0], first)
            vmin, vmax = np.minimum.reduceat(uv[:, 1], first), np.maximum.reduceat(uv[:, 1], first)
            in_front = zmin >= NEAR_M
            onscreen = (umax >= 0) & (umin <= w) & (vmax >= 0) & (vmin <= h)
            onscreen &= (umax - umin > _MIN_PX) | (vmax - vmin > _MIN_PX)
            fixed = to_fixed(uv)
            color = layer.color_bgr
            batch = []
            for p in np.flatnonzero(zmax >= NEAR_M):
                a, b = bounds[p], bounds[p + 1]
                if in_front[p]:
                    if onscreen[p]:
                        if layer.disjoint:
                            batch.append(fixed[a:b])
                        else:
                            cv2.fillPoly(img, [fixed[a:b]], color, lineType=cv2.LINE_8, shift=_SHIFT)
                else:
                    fill(p_cam[a:b], color)
            if batch:
                cv2.fillPoly(img, batch, color, lineType=cv2.LINE_8, shift=_SHIFT)

        self._draw_boxes(img, boxes, r_cw, t_cw, cam_pos, project, to_fixed, fill, (w, h))
        return img

    def _draw_boxes(
        self,
        img: np.ndarray,
        boxes: Boxes,
        r_cw: np.ndarray,
        t_cw: np.ndarray,
        cam_pos: np.ndarray,
        project: Callable[[np.ndarray], np.ndarray],
        to_fixed: Callable[[np.ndarray], np.ndarray],
        fill: Callable[[np.ndarray, tuple[int, int, int]], None],
        size_wh: tuple[int, int],
    ) -> None:
        n = len(boxes.yaw)
        if n == 0:
            return
        w, h = size_wh
        rel = boxes.xyz_bottom[:, :2] - cam_pos[:2]
        reach = 0.5 * np.linalg.norm(boxes.lwh[:, :2], axis=1)
        dist = np.sqrt(np.einsum("ij,ij->i", rel, rel))
        keep = np.flatnonzero(dist - reach < FAR_BOX_M)
        if len(keep) == 0:
            return
        c, s = np.cos(boxes.yaw[keep]), np.sin(boxes.yaw[keep])
        # corners (K, 8, 3) in world
        local = _UNIT[None] * boxes.lwh[keep][:, None, :]
        corners = np.empty_like(local)
        corners[..., 0] = (
            c[:, None] * local[..., 0] - s[:, None] * local[..., 1] + boxes.xyz_bottom[keep, 0, None]
        )
        corners[..., 1] = (
            s[:, None] * local[..., 0] + c[:, None] * local[..., 1] + boxes.xyz_bottom[keep, 1, None]
        )
        corners[..., 2] = local[..., 2] + boxes.xyz_bottom[keep, 2, None]
        p_cam = corners @ r_cw.T + t_cw  # (K, 8, 3)
        # face normals (K, 5, 3) and visibility: the camera on the outer side of the face's plane
        normals = np.zeros((len(keep), 5, 3))
        normals[:, 0, :2] = np.stack([c, s], 1)
        normals[:, 1, :2] = -normals[:, 0, :2]
        normals[:, 2, :2] = np.stack([-s, c], 1)
        normals[:, 3, :2] = -normals[:, 2, :2]
        normals[:, 4, 2] = 1.0
        anchor = corners[:, _FACE_ANCHOR, :]  # (K, 5, 3) a corner on each face
        visible = np.einsum("kfi,kfi->kf", normals, cam_pos - anchor) > 1e-6
        sun = np.asarray(self.palette.sun_dir)
        amb = self.palette.ambient
        shade = np.minimum(1.0, amb + (1.0 - amb) * np.maximum(0.0, normals @ sun))  # (K, 5)
        shade[boxes.emissive[keep]] = 1.0
        cols = (boxes.color_bgr[keep][:, None, :].astype(np.float64) * shade[..., None]).astype(
            np.int64
        )  # (K, 5, 3)
        face_cam = p_cam[:, _FACES, :]  # (K, 5, 4, 3)
        fz_min = face_cam[..., 2].min(axis=2)
        fz_max = face_cam[..., 2].max(axis=2)
        uv = project(face_cam)  # (K, 5, 4, 2)
        fixed = to_fixed(uv)
        umin, umax = uv[..., 0].min(2), uv[..., 0].max(2)
        vmin, vmax = uv[..., 1].min(2), uv[..., 1].max(2)
        on = (umax >= 0) & (umin <= w) & (vmax >= 0) & (vmin <= h)
        big = (umax - umin > _MIN_PX) | (vmax - vmin > _MIN_PX)
        draw = visible & (fz_max >= NEAR_M) & ((on & big) | (fz_min < NEAR_M))
        # painter's order: objects (groups) far to near by their nearest footprint point, then parts
        near_d = np.maximum(dist[keep] - reach[keep], 0.0)
        groups = boxes.group[keep]
        uniq, inv = np.unique(groups, return_inverse=True)
        gdepth = np.full(len(uniq), np.inf)
        np.minimum.at(gdepth, inv, near_d)
        order = np.lexsort((-near_d, groups, -gdepth[inv]))
        rows, faces = np.nonzero(draw[order])
        for k, f in zip(order[rows].tolist(), faces.tolist()):
            col = (int(cols[k, f, 0]), int(cols[k, f, 1]), int(cols[k, f, 2]))
            if fz_min[k, f] >= NEAR_M:
                cv2.fillConvexPoly(img, fixed[k, f], col, lineType=cv2.LINE_8, shift=_SHIFT)
            else:
                fill(face_cam[k, f], col)


_UNIT = np.array(
    [
        [0.5, 0.5, 0],
        [-0.5, 0.5, 0],
        [-0.5, -0.5, 0],
        [0.5, -0.5, 0],
        [0.5, 0.5, 1],
        [-0.5, 0.5, 1],
        [-0.5, -0.5, 1],
        [0.5, -0.5, 1],
    ]
)
_FACES = np.array(
    [(0, 3, 7, 4), (1, 5, 6, 2), (0, 4, 5, 1), (3, 2, 6, 7), (4, 7, 6, 5)]
)  # +x, -x, +y, -y, top
_FACE_ANCHOR = _FACES[:, 0]
