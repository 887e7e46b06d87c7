"""A Foxglove layout for d3moe logs: 3D scene of the markers, camera images with the markers, style plots.

Foxglove renders our ``foxglove.*`` channels as they are; this layout only arranges panels. The JSON follows
the shape of layouts Foxglove exports (``configById`` of ``Type!id`` panels plus a ``layout`` split tree) but
it is not validated against Foxglove itself. Plots use message-path syntax on the JSON channels; the
candidates and the style pool list styles in :class:`~d3moe_logs.contract.Style` order, so ``candidates[0]``
is aggressive.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from d3moe_logs.atomic import atomic_write_bytes
from d3moe_logs.contract import EGO_FRAME, STYLE_COLORS_RGB, STYLES, Topic

MARKER_TOPICS = (
    Topic.MARKERS_MAP,
    Topic.MARKERS_AGENTS,
    Topic.MARKERS_STYLE_POOL,
    Topic.MARKERS_PLANNER,
)
IMAGE_MARKER_TOPICS = (Topic.MARKERS_STYLE_POOL, Topic.MARKERS_PLANNER)


def _hex(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def _camera_state(distance: float, phi: float) -> dict[str, Any]:
    return {
        "perspective": True,
        "distance": distance,
        "phi": phi,
        "thetaOffset": 90,
        "target": [0, 0, 0],
        "targetOffset": [12, 0, 0],
        "targetOrientation": [0, 0, 0, 1],
        "fovy": 45,
        "near": 0.5,
        "far": 5000,
    }


def _plot(title: str, paths: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        "foxglovePanelTitle": title,
        "paths": paths,
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "showLegend": True,
        "legendDisplay": "floating",
        "showPlotValuesInLegend": True,
        "isSynced": True,
        "xAxisVal": "timestamp",
        "sidebarDimension": 240,
    }


def _series(path: str, label: str, rgb: tuple[int, int, int]) -> dict[str, Any]:
    return {"value": path, "enabled": True, "timestampMethod": "receiveTime", "label": label, "color": _hex(rgb)}


def _split(direction: str, panels: Sequence[Any]) -> Any:
    """A balanced split tree over ``panels`` (panel ids or subtrees)."""
    if len(panels) == 1:
        return panels[0]
    half = len(panels) // 2
    return {
        "direction": direction,
        "first": _split(direction, panels[:half]),
        "second": _split(direction, panels[half:]),
        "splitPercentage": round(100 * half / len(panels), 1),
    }


def foxglove_layout(cameras: Sequence[str]) -> dict[str, Any]:
    """The layout document (a dict ready for ``json.dumps``); image panels for ``cameras``, CAM_F0 first."""
    cams = sorted(dict.fromkeys(cameras), key=lambda c: (c != "CAM_F0", list(cameras).index(c)))
    config: dict[str, Any] = {}
    bev = "3D!d3moe-bev"
    config[bev] = {
        "cameraState": _camera_state(45, 55),
        "followMode": "follow-pose",
        "followTf": EGO_FRAME,
        "scene": {"enableStats": False},
        "transforms": {},
        "topics": {t: {"visible": True} for t in MARKER_TOPICS},
        "layers": {
            "grid": {
                "visible": True,
                "frameLocked": True,
                "label": "Grid",
                "instanceId": "grid",
                "layerId": "foxglove.Grid",
                "frameId": EGO_FRAME,
                "size": 100,
                "divisions": 20,
                "lineWidth": 1,
                "color": "#248eff40",
            }
        },
        "publish": {"type": "point", "poseTopic": "/move_base_simple/goal", "pointTopic": "/clicked_point"},
        "imageMode": {},
    }
    images = []
    for cam in cams:
        pid = f"Image!d3moe-{cam}"
        images.append(pid)
        config[pid] = {
            "cameraState": _camera_state(20, 60),
            "followMode": "follow-pose",
            "scene": {},
            "transforms": {},
            "topics": {t: {"visible": True} for t in IMAGE_MARKER_TOPICS},
            "layers": {},
            "publish": {},
            "imageMode": {
                "imageTopic": Topic.camera_image(cam),
                "calibrationTopic": Topic.camera_calibration(cam),
                "annotations": {},
                "synchronize": False,
            },
        }
    cand, pool = Topic.PLANNER_CANDIDATES, Topic.STYLE_POOL
    plots = {
        "Plot!d3moe-speed": _plot(
            "speed per style (m/s): pool mean; planner x at 1 s (= mean speed over the first second)",
            [
                _series(f"{pool}.styles[{int(s)}].features.mean_speed_mps", f"pool {s.label}", STYLE_COLORS_RGB[s])
                for s in STYLES
            ]
            + [
                _series(f"{cand}.candidates[{int(s)}].poses[1][0]", f"planner {s.label}", STYLE_COLORS_RGB[s])
                for s in STYLES
            ],
        ),
        "Plot!d3moe-pdms": _plot(
            "PDMS per style",
            [_series(f"{cand}.candidates[{int(s)}].scores.pdms", f"planner {s.label}", STYLE_COLORS_RGB[s]) for s in STYLES]
            + [_series(f"{pool}.styles[{int(s)}].scores.pdms", f"pool {s.label}", STYLE_COLORS_RGB[s]) for s in STYLES],
        ),
    }
    config.update(plots)
    right = _split("column", [*images[:1], *plots.keys()]) if len(images) <= 1 else _split(
        "column", [_split("row", images), *plots.keys()]
    )
    layout = {"direction": "row", "first": bev, "second": right, "splitPercentage": 45}
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": layout,
    }


def write_foxglove_layout(path_json: str | Path, cameras: Sequence[str]) -> Path:
    """Write :func:`foxglove_layout` as JSON (temp file, then rename); returns the path written."""
    target = Path(path_json)
    atomic_write_bytes(target, (json.dumps(foxglove_layout(cameras), indent=2) + "\n").encode())
    return target
