"""``build_recording``: a d3moe log as a Rerun recording (``.rrd``) with a blueprint, the styles compared over time.

Everything temporal goes through ``send_columns`` in batches of keyframes (one call per entity per batch), on
two timelines: ``log_time`` (timestamps, the MCAP log_time) and ``keyframe`` (the keyframe's index in the log).
Static things (colours, series names, the ego box, the map) are logged once. Entity paths:

- ``world`` (z up), ``world/map/{drivable,lanes,intersections}`` (line strips, world frame, static);
- ``world/ego``: ``world_from_ego`` per keyframe; ``world/ego/box`` (static), ``world/ego/agents`` (boxes),
  ``world/ego/style_pool/<style>`` (thin), ``world/ego/planner/<style>`` (thick, the selected one thicker);
- ``world/ego/camera``: ``ego_from_camera`` + Pinhole from the calibration; ``world/ego/camera/image`` (the
  JPEG bytes as an EncodedImage, not re-encoded); ``world/ego/camera/trajectories/{planner,style_pool}/<style>``
  (the trajectories on the ground plane projected with :func:`d3moe_logs.view.projection.project_polyline`);
- ``plots/speed_1s/{planner,pool}/<style>``, ``plots/speed_4s/...``, ``plots/ego/speed``, ``plots/pdms/...``,
  ``plots/subscores/{planner,pool}/<score>/<style>``, ``plots/routing/{lateral,longitudinal}/<style>`` (one
  scalar per routing class), ``plots/experts/{lateral,longitudinal}/<style>``, ``plots/selected/style_index``;
- ``selection/style`` (TextDocument), ``selection/log`` (TextLog: each selection and its reason).
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from d3moe_logs.contract import (
    LATERAL_CLASSES,
    LONGITUDINAL_CLASSES,
    STYLE_COLORS_RGB,
    TRAJ_DT_S,
    BoxColumn,
    Style,
)
from d3moe_logs.errors import ConfigError
from d3moe_logs.foxglove import Transform
from d3moe_logs.geometry import matrix_to_quat_wxyz
from d3moe_logs.kinematics import with_origin
from d3moe_logs.maps import MapData
from d3moe_logs.reader import Keyframe, LogReader
from d3moe_logs.view.projection import ground_points, matrix_from_transform, project_polyline

log = logging.getLogger(__name__)

TIMELINE_TIME = "log_time"
TIMELINE_KEYFRAME = "keyframe"

# Chrysler Pacifica (nuplan-devkit get_pacifica_parameters), as in d3moe_logs.markers.
EGO_LENGTH_M = 5.176
EGO_WIDTH_M = 2.297
EGO_HEIGHT_M = 1.8
EGO_REAR_AXLE_TO_CENTER_M = 1.461

AGENT_RGB = {"vehicle": (90, 160, 255), "pedestrian": (255, 120, 200), "bicycle": (120, 230, 120)}
STATIC_AGENT_RGB = (180, 180, 180)

# Line radii in UI points (Rerun reads negative radii as UI points, so they stay put when zooming).
POOL_RADIUS = -1.0
CANDIDATE_RADIUS = -2.5
SELECTED_RADIUS = -5.0
TRAJ_Z_M = 0.05  # BEV trajectories float slightly above the ground so the map lines do not hide them

SOURCES = ("planner", "pool")  # planner candidates, style pool
PDMS = "pdms"

ENT_EGO = "world/ego"
ENT_CAMERA = "world/ego/camera"
ENT_IMAGE = "world/ego/camera/image"
ENT_SELECTED_INDEX = "plots/selected/style_index"
ENT_SELECTED_TEXT = "selection/style"
ENT_SELECTION_LOG = "selection/log"
ENT_EGO_SPEED = "plots/ego/speed"


@dataclass(frozen=True)
class ViewReport:
    """What :func:`build_recording` wrote."""

    path: str  # the .rrd
    keyframes: int
    entities: int  # distinct entity paths written
    seconds: float  # wall time of the conversion
    camera: str | None  # the camera shown, or None
    images: int
    style_pool_keyframes: int
    candidate_keyframes: int
    selection_keyframes: int
    has_map: bool
    first_s: float  # first and last keyframe written, seconds from the log start
    last_s: float
    bytes_written: int

    @property
    def keyframes_per_s(self) -> float:
        return self.keyframes / self.seconds if self.seconds > 0 else float("inf")


# -- small pure helpers ---------------------------------------------------------------------------------
def speed_at(poses: np.ndarray, t_s: float, dt_s: float = TRAJ_DT_S) -> np.ndarray:
    """Speed (m/s) at time ``t_s`` along (..., K, 3) trajectories (the origin at t = 0), at the nearest pose
    time: a central difference of the positions inside the horizon (at 1 s: (p(1.5 s) - p(0.5 s)) / 1 s),
    one-sided at its ends (at 4 s: the mean speed over the last 0.5 s)."""
    full = with_origin(poses)[..., :2]  # (..., K+1, 2)
    last = full.shape[-2] - 1
    i = int(np.clip(round(t_s / dt_s), 0, last))
    lo, hi = max(i - 1, 0), min(i + 1, last)
    delta = full[..., hi, :] - full[..., lo, :]  # (..., 2)
    return np.asarray(np.hypot(delta[..., 0], delta[..., 1]) / ((hi - lo) * dt_s))


def _xyzw(wxyz: Sequence[float] | np.ndarray) -> list[float]:
    w, x, y, z = (float(v) for v in wxyz)
    return [x, y, z, w]


def _shade(rgb: tuple[int, int, int], i: int, n: int) -> tuple[int, int, int]:
    """The ``i``-th of ``n`` shades of a colour, from darker to lighter (routing classes of one style)."""
    f = -0.45 + 0.9 * (i / max(1, n - 1))  # -0.45 (darker) .. +0.45 (lighter)
    c = np.asarray(rgb, dtype=np.float64)
    out = c * (1 + f) if f < 0 else c + (255 - c) * f
    r, g, b = (int(round(v)) for v in np.clip(out, 0, 255))
    return (r, g, b)


def _media_type(fmt: str) -> str:
    f = fmt.lower().strip()
    return {"jpeg": "image/jpeg", "jpg": "image/jpeg", "png": "image/png"}.get(f, f if "/" in f else "image/jpeg")


def _ego_from(frame: str, transforms: dict[str, Transform], ego_frame: str) -> np.ndarray | None:
    """``ego_from_<frame>`` composed along the keyframe's transforms, or None if the chain misses ego."""
    m = np.eye(4)
    cur = frame
    for _ in range(16):
        if cur == ego_frame:
            return m
        t = transforms.get(cur)
        if t is None:
            return None
        m = matrix_from_transform(t) @ m
        cur = t.parent
    return None


def _closed(ring: np.ndarray, z: float) -> np.ndarray:
    r = np.asarray(ring, dtype=np.float64)
    r = np.concatenate([r, r[:1]])
    return np.column_stack([r[:, 0], r[:, 1], np.full(len(r), z)])


# -- column buffers -------------------------------------------------------------------------------------
@dataclass
class _Rows:
    """The rows of one entity in the current batch: times, keyframe indices, and per-row payloads."""

    kind: str
    times_ns: list[int] = field(default_factory=list)
    index: list[int] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)
    extra: list[Any] = field(default_factory=list)


class _Columns:
    """Buffers rows per entity and sends each entity's batch with one ``send_columns`` call."""

    def __init__(self, rec: rr.RecordingStream) -> None:
        self._rec = rec
        self._rows: dict[tuple[str, str], _Rows] = {}  # (entity path, kind): an entity may have several kinds
        self.entities: set[str] = set()

    def add(self, path: str, kind: str, kf: Keyframe, value: Any, extra: Any = None) -> None:
        rows = self._rows.get((path, kind))
        if rows is None:
            rows = self._rows[(path, kind)] = _Rows(kind)
        rows.times_ns.append(kf.log_time_ns)
        rows.index.append(kf.index)
        rows.values.append(value)
        rows.extra.append(extra)

    def flush(self) -> None:
        for (path, _), rows in self._rows.items():
            if not rows.times_ns:
                continue
            indexes = [
                rr.TimeColumn(TIMELINE_TIME, timestamp=np.asarray(rows.times_ns, dtype="datetime64[ns]")),
                rr.TimeColumn(TIMELINE_KEYFRAME, sequence=np.asarray(rows.index, dtype=np.int64)),
            ]
            if path not in self.entities:
                style = static_style(path)
                if style is not None:
                    self._rec.log(path, style, static=True)
                self.entities.add(path)
            self._rec.send_columns(path, indexes=indexes, columns=_component_columns(rows))
        self._rows.clear()


def _component_columns(rows: _Rows) -> list[Any]:
    k, v, n = rows.kind, rows.values, len(rows.values)
    if k == "scalar":
        return list(rr.Scalars.columns(scalars=np.asarray(v, dtype=np.float64)))
    if k == "scalars":  # several series in one entity (routing classes)
        lengths = [len(x) for x in v]
        return list(rr.Scalars.columns(scalars=np.concatenate(v).astype(np.float64)).partition(lengths))
    if k == "transform":  # value: (translation (3,), quaternion xyzw (4,))
        return list(
            rr.Transform3D.columns(
                translation=np.asarray([t for t, _ in v], dtype=np.float32),
                quaternion=np.asarray([q for _, q in v], dtype=np.float32),
            )
        )
    if k == "pinhole":  # value: (K (3, 3), (width, height))
        return list(
            rr.Pinhole.columns(
                image_from_camera=np.asarray([m for m, _ in v], dtype=np.float32),
                resolution=np.asarray([wh for _, wh in v], dtype=np.float32),
                image_plane_distance=np.full(n, 4.0, dtype=np.float32),
            )
        )
    if k == "image":  # value: bytes, extra: media type
        return list(rr.EncodedImage.columns(blob=list(v), media_type=list(rows.extra)))
    if k in ("strips2d", "strips3d"):  # value: list of (M, 2|3) strips, extra: radius
        archetype = rr.LineStrips2D if k == "strips2d" else rr.LineStrips3D
        lengths = [len(s) for s in v]
        flat = [s for strips in v for s in strips]
        strips_cols = archetype.columns(strips=flat).partition(lengths)
        radii_cols = archetype.columns(radii=np.asarray(rows.extra, dtype=np.float32))
        return [*strips_cols, *radii_cols]
    if k == "boxes":  # value: (centers, half_sizes, quaternions, colors)
        lengths = [len(b[0]) for b in v]
        cat = [np.concatenate([b[i] for b in v]) for i in range(4)]
        return list(
            rr.Boxes3D.columns(
                centers=cat[0].astype(np.float32),
                half_sizes=cat[1].astype(np.float32),
                quaternions=cat[2].astype(np.float32),
                colors=cat[3].astype(np.uint8),
            ).partition(lengths)
        )
    if k == "text_log":  # value: text, extra: colour
        return list(
            rr.TextLog.columns(
                text=list(v), level=["INFO"] * n, color=np.asarray(rows.extra, dtype=np.uint8).reshape(n, 3)
            )
        )
    if k == "text_doc":
        return list(rr.TextDocument.columns(text=list(v), media_type=["text/markdown"] * n))
    raise ValueError(f"unknown column kind {k!r}")


# -- the blueprint --------------------------------------------------------------------------------------
def blueprint(*, camera: str | None) -> rrb.Blueprint:
    """Camera view and BEV on the left; speed, PDMS, subscores, routing, selection on the right."""
    left: list[rrb.Container | rrb.View] = []
    if camera is not None:
        left.append(rrb.Spatial2DView(origin=ENT_CAMERA, name=f"camera {camera}"))
    left.append(
        rrb.Spatial3DView(
            origin=ENT_EGO,
            contents=["+ /world/**", f"- /{ENT_CAMERA}/trajectories/**"],
            name="bird's-eye view (follows the ego)",
            eye_controls=rrb.EyeControls3D(position=(-18.0, 0.0, 38.0), look_target=(14.0, 0.0, 0.0), eye_up=(0, 0, 1)),
            line_grid=rrb.LineGrid3D(visible=True, spacing=5.0),
        )
    )
    plots: list[rrb.Container | rrb.View] = [
        rrb.TimeSeriesView(origin="/plots/speed_1s", contents=["$origin/**", f"/{ENT_EGO_SPEED}"], name="speed at 1 s (m/s)"),
        rrb.TimeSeriesView(origin="/plots/speed_4s", contents=["$origin/**", f"/{ENT_EGO_SPEED}"], name="speed at 4 s (m/s)"),
        rrb.TimeSeriesView(origin="/plots/pdms", name="PDMS", axis_y=rrb.ScalarAxis(range=(0.0, 1.05))),
        rrb.TimeSeriesView(origin="/plots/subscores", name="PDMS subscores", axis_y=rrb.ScalarAxis(range=(0.0, 1.05))),
        rrb.TimeSeriesView(origin="/plots/routing/lateral", name="routing: lateral", axis_y=rrb.ScalarAxis(range=(0.0, 1.0))),
        rrb.TimeSeriesView(
            origin="/plots/routing/longitudinal", name="routing: longitudinal", axis_y=rrb.ScalarAxis(range=(0.0, 1.0))
        ),
        rrb.TimeSeriesView(
            origin="/plots/selected",
            contents=["$origin/**", "/plots/experts/**"],
            name="selected style (0 aggr., 1 normal, 2 cons.) and experts",
        ),
        rrb.Vertical(
            rrb.TextDocumentView(origin=f"/{ENT_SELECTED_TEXT}", name="selected style"),
            rrb.TextLogView(origin=f"/{ENT_SELECTION_LOG}", name="selections"),
            row_shares=[1, 3],
        ),
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*left, row_shares=[1] * len(left)),
            rrb.Grid(*plots, grid_columns=2),
            column_shares=[1.1, 1.0],
        ),
        collapse_panels=False,
    )


# -- static entities ------------------------------------------------------------------------------------
def _log_static(rec: rr.RecordingStream) -> set[str]:
    """What every recording has: the world's up axis and the ego box."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(
        f"{ENT_EGO}/box",
        rr.Boxes3D(
            centers=[(EGO_REAR_AXLE_TO_CENTER_M, 0.0, EGO_HEIGHT_M / 2)],
            sizes=[(EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M)],
            colors=[(255, 255, 255)],
            labels=["ego"],
        ),
        static=True,
    )
    return {"world", f"{ENT_EGO}/box"}


def static_style(path: str) -> Any | None:
    """The static styling (colours, widths, series names) of an entity, logged with its first data."""
    parts = path.split("/")
    try:
        style = Style.parse(parts[-1])
    except ValueError:
        style = None
    if style is None:
        if path == ENT_EGO_SPEED:
            return rr.SeriesLines(colors=[(230, 230, 230)], widths=[1.5], names=["ego (logged)"])
        if path == ENT_SELECTED_INDEX:
            return rr.SeriesLines(colors=[(230, 230, 230)], widths=[2.0], names=["selected style"])
        return None
    rgb = STYLE_COLORS_RGB[style]
    if path.startswith(f"{ENT_CAMERA}/trajectories/"):
        return rr.LineStrips2D.from_fields(colors=[rgb])
    if path.startswith((f"{ENT_EGO}/style_pool/", f"{ENT_EGO}/planner/")):
        return rr.LineStrips3D.from_fields(colors=[rgb])
    if parts[0] != "plots":
        return None
    kind = parts[1]
    if kind == "routing":
        classes = LATERAL_CLASSES if parts[2] == "lateral" else LONGITUDINAL_CLASSES
        return rr.SeriesLines(
            colors=[_shade(rgb, i, len(classes)) for i in range(len(classes))],
            names=[f"{style.label} {c}" for c in classes],
        )
    if kind == "experts":
        return rr.SeriesLines(colors=[rgb], names=[f"{parts[2]} expert {style.label}"])
    src = parts[2]  # speed_1s | speed_4s | pdms: plots/<kind>/<src>/<style>; subscores: plots/subscores/<src>/<key>/<style>
    label = f"{src} {style.label}" + (f" {parts[3]}" if kind == "subscores" else "")
    return rr.SeriesLines(colors=[rgb], widths=[2.5 if src == "planner" else 1.0], names=[label])


def _log_map(rec: rr.RecordingStream, m: MapData, bbox: tuple[float, float, float, float]) -> set[str]:
    m = m.crop(bbox, margin_m=80.0)
    ents: set[str] = set()
    drivable = [_closed(p.exterior, 0.0) for p in m.drivable] + [_closed(h, 0.0) for p in m.drivable for h in p.holes]
    if drivable:
        rec.log("world/map/drivable", rr.LineStrips3D(drivable, colors=[(170, 170, 170)], radii=[-1.0]), static=True)
        ents.add("world/map/drivable")
    lanes = [np.column_stack([lane.centerline, np.full(len(lane.centerline), 0.01)]) for lane in m.lanes]
    if lanes:
        rec.log("world/map/lanes", rr.LineStrips3D(lanes, colors=[(255, 230, 120)], radii=[-0.75]), static=True)
        ents.add("world/map/lanes")
    inter = [_closed(p.exterior, 0.02) for p in m.intersections]
    if inter:
        rec.log("world/map/intersections", rr.LineStrips3D(inter, colors=[(140, 140, 255)], radii=[-0.75]), static=True)
        ents.add("world/map/intersections")
    return ents


# -- per keyframe ---------------------------------------------------------------------------------------
@dataclass
class _Counts:
    keyframes: int = 0
    images: int = 0
    pool: int = 0
    candidates: int = 0
    selections: int = 0
    first_ns: int | None = None
    last_ns: int = 0
    xy_min: np.ndarray = field(default_factory=lambda: np.full(2, np.inf))
    xy_max: np.ndarray = field(default_factory=lambda: np.full(2, -np.inf))


def _bev_strip(poses: np.ndarray) -> list[np.ndarray]:
    p = ground_points(poses)
    p[:, 2] = TRAJ_Z_M
    return [p]


def _scores(cols: _Columns, kf: Keyframe, src: str, style: Style, scores: dict[str, float | None]) -> None:
    for key, value in scores.items():
        if value is None or not np.isfinite(value):
            continue
        if key == PDMS:
            cols.add(f"plots/pdms/{src}/{style.label}", "scalar", kf, float(value))
        elif not key.endswith("_m"):  # subscores in [0, 1]; progress_m (metres) is left out of this view
            cols.add(f"plots/subscores/{src}/{key}/{style.label}", "scalar", kf, float(value))


def _add_keyframe(
    cols: _Columns,
    counts: _Counts,
    kf: Keyframe,
    *,
    camera: str | None,
    ego_frame: str,
) -> None:
    ego = kf.ego
    counts.keyframes += 1
    counts.first_ns = kf.log_time_ns if counts.first_ns is None else counts.first_ns
    counts.last_ns = kf.log_time_ns
    xy = np.asarray(ego.position_m[:2], dtype=np.float64)
    counts.xy_min = np.minimum(counts.xy_min, xy)
    counts.xy_max = np.maximum(counts.xy_max, xy)
    cols.add(ENT_EGO, "transform", kf, (list(ego.position_m), _xyzw(ego.rotation_wxyz)))
    cols.add(ENT_EGO_SPEED, "scalar", kf, ego.speed_mps)

    if kf.agents is not None:
        b = kf.agents.boxes
        yaw = b[:, BoxColumn.YAW]
        quats = np.column_stack([np.zeros(len(b)), np.zeros(len(b)), np.sin(yaw / 2), np.cos(yaw / 2)])
        colors = np.array([AGENT_RGB.get(n, STATIC_AGENT_RGB) for n in kf.agents.names], dtype=np.uint8).reshape(-1, 3)
        centers = b[:, [BoxColumn.X, BoxColumn.Y, BoxColumn.Z]]
        halves = b[:, [BoxColumn.LENGTH, BoxColumn.WIDTH, BoxColumn.HEIGHT]] / 2
        cols.add(f"{ENT_EGO}/agents", "boxes", kf, (centers, halves, quats, colors))

    # The trajectories of this keyframe: (source, style) -> (poses, radius).
    selected = kf.selection.style if kf.selection is not None else None
    trajs: dict[tuple[str, Style], tuple[np.ndarray, float]] = {}
    if kf.style_pool is not None:
        counts.pool += 1
        for t in kf.style_pool.trajectories:
            trajs[("style_pool", t.style)] = (t.poses, POOL_RADIUS)
            _scores(cols, kf, "pool", t.style, t.scores)
    if kf.candidates is not None:
        counts.candidates += 1
        for c in kf.candidates.candidates:
            radius = SELECTED_RADIUS if c.style == selected else CANDIDATE_RADIUS
            trajs[("planner", c.style)] = (c.poses, radius)
            _scores(cols, kf, "planner", c.style, c.scores)
            cols.add(f"plots/routing/lateral/{c.style.label}", "scalars", kf, np.asarray(c.lateral_probs, dtype=np.float64))
            cols.add(
                f"plots/routing/longitudinal/{c.style.label}", "scalars", kf, np.asarray(c.longitudinal_probs, dtype=np.float64)
            )
            cols.add(f"plots/experts/lateral/{c.style.label}", "scalar", kf, float(c.lateral_expert))
            cols.add(f"plots/experts/longitudinal/{c.style.label}", "scalar", kf, float(c.longitudinal_expert))
    if trajs:
        stacked = np.stack([poses for poses, _ in trajs.values()])  # (T, K, 3)
        v1, v4 = speed_at(stacked, 1.0), speed_at(stacked, 4.0)  # (T,)
    for j, ((src, style), (poses, radius)) in enumerate(trajs.items()):
        cols.add(f"{ENT_EGO}/{src}/{style.label}", "strips3d", kf, _bev_strip(poses), radius)
        plot_src = "planner" if src == "planner" else "pool"
        cols.add(f"plots/speed_1s/{plot_src}/{style.label}", "scalar", kf, float(v1[j]))
        cols.add(f"plots/speed_4s/{plot_src}/{style.label}", "scalar", kf, float(v4[j]))

    if kf.selection is not None:
        sel = kf.selection
        counts.selections += 1
        cols.add(ENT_SELECTED_INDEX, "scalar", kf, float(int(sel.style)))
        score = "-" if sel.score is None else f"{sel.score:.3f}"
        arg = f" {sel.argument}" if sel.argument else ""
        cols.add(ENT_SELECTED_TEXT, "text_doc", kf, f"# {sel.style.label}\n\nmode `{sel.mode}{arg}`, PDMS {score}")
        cols.add(
            ENT_SELECTION_LOG,
            "text_log",
            kf,
            f"{sel.style.label}  (mode {sel.mode}{arg}, PDMS {score}): {sel.reason}",
            STYLE_COLORS_RGB[sel.style],
        )

    if camera is None:
        return
    cal = kf.calibrations.get(camera)
    ego_from_camera = _ego_from(camera, kf.transforms, ego_frame)
    if cal is None or ego_from_camera is None:
        return
    k = np.asarray(list(cal.K), dtype=np.float64).reshape(3, 3)
    q = matrix_to_quat_wxyz(ego_from_camera[:3, :3])
    cols.add(ENT_CAMERA, "transform", kf, (ego_from_camera[:3, 3].tolist(), _xyzw(q)))
    cols.add(ENT_CAMERA, "pinhole", kf, (k, (int(cal.width), int(cal.height))))
    data = kf.images.get(camera)
    if data is not None:
        counts.images += 1
        cols.add(ENT_IMAGE, "image", kf, data, _media_type(kf.image_formats.get(camera, "jpeg")))
    for (src, style), (poses, radius) in trajs.items():
        strips = project_polyline(ground_points(poses), ego_from_camera, k)
        cols.add(f"{ENT_CAMERA}/trajectories/{src}/{style.label}", "strips2d", kf, strips, radius)


# -- the entry point ------------------------------------------------------------------------------------
def default_rrd_path(mcap_path: str | Path) -> Path:
    return Path(mcap_path).with_suffix(".rrd")


def pick_camera(cameras: Sequence[str]) -> str | None:
    """CAM_F0 if the log has it, else its first camera, else None."""
    if "CAM_F0" in cameras:
        return "CAM_F0"
    return cameras[0] if cameras else None


def build_recording(
    path: str | Path,
    *,
    out_rrd: str | Path,
    start_s: float | None = None,
    end_s: float | None = None,
    application_id: str = "d3moe-logs",
    batch_keyframes: int = 128,
) -> ViewReport:
    """Convert the log at ``path`` into a Rerun recording with an embedded blueprint at ``out_rrd``.

    ``start_s`` and ``end_s`` (inclusive) select keyframes by seconds from the log start. The file is written
    to a temporary name beside ``out_rrd`` and renamed into place only when complete. Works on a converted
    log (with or without a style pool) and on a replay output (candidates, selection).
    """
    if start_s is not None and end_s is not None and end_s < start_s:
        raise ConfigError(f"--to {end_s} is before --from {start_s}")
    if batch_keyframes < 1:
        raise ConfigError("batch_keyframes must be at least 1")
    t0 = time.perf_counter()
    target = Path(out_rrd)
    target.parent.mkdir(parents=True, exist_ok=True)
    with LogReader(path) as reader:
        summary = reader.summary()
        log_start = summary.start_ns
        start_ns = None if start_s is None else log_start + int(round(start_s * 1e9))
        end_ns = None if end_s is None else log_start + int(round(end_s * 1e9)) + 1  # inclusive
        camera = pick_camera(reader.cameras)
        ego_frame = reader.metadata.ego_frame
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".partial.rrd", dir=target.parent)
        os.close(fd)
        tmp = Path(tmp_name)
        rec = rr.RecordingStream(application_id, recording_id=uuid.uuid4(), send_properties=True)
        try:
            rec.save(tmp, default_blueprint=blueprint(camera=camera))
            rec.send_recording_name(reader.metadata.log_name or Path(path).stem)
            rec.send_recording_start_time_nanos(int(log_start))
            seen = _log_static(rec)
            cols = _Columns(rec)
            counts = _Counts()
            cams = (camera,) if camera is not None else ()
            pending = 0
            for kf in reader.iter_keyframes(start_ns=start_ns, end_ns=end_ns, cameras=cams):
                _add_keyframe(cols, counts, kf, camera=camera, ego_frame=ego_frame)
                pending += 1
                if pending >= batch_keyframes:
                    cols.flush()
                    pending = 0
            cols.flush()
            if counts.keyframes == 0:
                raise ConfigError(f"{path}: no keyframes in the selected time range")
            m = reader.map()
            has_map = m is not None and not m.is_empty
            if m is not None and has_map:
                bbox = (float(counts.xy_min[0]), float(counts.xy_min[1]), float(counts.xy_max[0]), float(counts.xy_max[1]))
                seen |= _log_map(rec, m, bbox)
            rec.flush()
            rec.disconnect()
            os.replace(tmp, target)
        except BaseException:
            rec.disconnect()
            tmp.unlink(missing_ok=True)
            raise
    entities = seen | cols.entities
    assert counts.first_ns is not None
    return ViewReport(
        path=str(target),
        keyframes=counts.keyframes,
        entities=len(entities),
        seconds=time.perf_counter() - t0,
        camera=camera,
        images=counts.images,
        style_pool_keyframes=counts.pool,
        candidate_keyframes=counts.candidates,
        selection_keyframes=counts.selections,
        has_map=has_map,
        first_s=(counts.first_ns - log_start) / 1e9,
        last_s=(counts.last_ns - log_start) / 1e9,
        bytes_written=target.stat().st_size,
    )


def spawn_viewer(rrd_path: str | Path) -> subprocess.Popen[bytes]:
    """Open ``rrd_path`` in the Rerun viewer (the ``rerun`` executable, else ``python -m rerun``)."""
    exe = shutil.which("rerun")
    cmd = [exe, str(rrd_path)] if exe else [sys.executable, "-m", "rerun", str(rrd_path)]
    return subprocess.Popen(cmd)
