"""The map: drivable-area polygons, lane centerlines and intersections in the ``world`` frame.

On disk beside NAVSIM-layout logs as GeoJSON (``ROOT/maps/<log_name>.geojson``); in MCAP as one
``d3moe.Map`` JSON message on ``/d3moe/map`` at the log's start. GeoJSON layout (a FeatureCollection):

- ``{"type": "Polygon", properties: {"kind": "drivable_area"}}`` -- exterior ring (and holes) in metres;
- ``{"type": "LineString", properties: {"kind": "lane", "id": str, "width": float (m),
  "successors": [id, ...], "in_intersection": bool}}`` -- the centerline, in driving direction;
- ``{"type": "Polygon", properties: {"kind": "intersection", "id": str}}``.

Coordinates are plain metres in the log's ``world`` frame (not WGS84: nuPlan's map frame is UTM-like
and ours is local); the FeatureCollection carries ``"crs": "d3moe-world"`` to say so. Real nuPlan
``.gpkg`` maps are not read yet: :func:`load_map` is the one entry point that will dispatch on them.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from d3moe_logs.contract import Schema
from d3moe_logs.errors import SourceError
from d3moe_logs.records import register_decoder

MAP_CRS = "d3moe-world"


@dataclass(frozen=True, eq=False)
class Lane:
    id: str
    centerline: np.ndarray  # (M, 2) float64, world frame, in driving direction
    width_m: float = 3.5
    successors: tuple[str, ...] = ()
    in_intersection: bool = False


@dataclass(frozen=True, eq=False)
class Polygon:
    exterior: np.ndarray  # (M, 2) float64, world frame, not closed (first point not repeated)
    holes: tuple[np.ndarray, ...] = ()
    id: str = ""


@dataclass(frozen=True, eq=False)
class MapData:
    drivable: tuple[Polygon, ...] = ()
    lanes: tuple[Lane, ...] = ()
    intersections: tuple[Polygon, ...] = ()
    name: str = ""
    _cache: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def is_empty(self) -> bool:
        return not self.drivable and not self.lanes

    def bounds(self) -> tuple[float, float, float, float]:
        pts = [p.exterior for p in self.drivable] + [lane.centerline for lane in self.lanes]
        if not pts:
            return (0.0, 0.0, 0.0, 0.0)
        allp = np.concatenate(pts)
        return (float(allp[:, 0].min()), float(allp[:, 1].min()), float(allp[:, 0].max()), float(allp[:, 1].max()))

    def drivable_shape(self) -> Any:
        """The drivable area as one shapely geometry (cached)."""
        if "drivable" not in self._cache:
            from shapely.geometry import Polygon as SPolygon
            from shapely.ops import unary_union

            polys = [SPolygon(p.exterior, [h for h in p.holes]) for p in self.drivable]
            self._cache["drivable"] = unary_union([p.buffer(0) for p in polys]) if polys else None
        return self._cache["drivable"]

    def intersection_shape(self) -> Any:
        if "intersections" not in self._cache:
            from shapely.geometry import Polygon as SPolygon
            from shapely.ops import unary_union

            polys = [SPolygon(p.exterior) for p in self.intersections]
            self._cache["intersections"] = unary_union(polys) if polys else None
        return self._cache["intersections"]

    def crop(self, bbox: tuple[float, float, float, float], *, margin_m: float = 50.0) -> MapData:
        """Only the features that touch ``bbox`` (xmin, ymin, xmax, ymax) grown by ``margin_m``."""
        x0, y0, x1, y1 = bbox[0] - margin_m, bbox[1] - margin_m, bbox[2] + margin_m, bbox[3] + margin_m

        def touches(pts: np.ndarray) -> bool:
            return bool(
                pts[:, 0].max() >= x0 and pts[:, 0].min() <= x1 and pts[:, 1].max() >= y0 and pts[:, 1].min() <= y1
            )

        return MapData(
            drivable=tuple(p for p in self.drivable if touches(p.exterior)),
            lanes=tuple(lane for lane in self.lanes if touches(lane.centerline)),
            intersections=tuple(p for p in self.intersections if touches(p.exterior)),
            name=self.name,
        )

    # -- d3moe.Map JSON message -------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "frame_id": "world",
            "drivable_areas": [_poly_out(p) for p in self.drivable],
            "lanes": [
                {
                    "id": lane.id,
                    "centerline": lane.centerline.tolist(),
                    "width": float(lane.width_m),
                    "successors": list(lane.successors),
                    "in_intersection": bool(lane.in_intersection),
                }
                for lane in self.lanes
            ],
            "intersections": [_poly_out(p) for p in self.intersections],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MapData:
        return cls(
            drivable=tuple(_poly_in(p) for p in d.get("drivable_areas", ())),
            lanes=tuple(
                Lane(
                    id=str(lane["id"]),
                    centerline=np.asarray(lane["centerline"], dtype=np.float64).reshape(-1, 2),
                    width_m=float(lane.get("width", 3.5)),
                    successors=tuple(str(s) for s in lane.get("successors", ())),
                    in_intersection=bool(lane.get("in_intersection", False)),
                )
                for lane in d.get("lanes", ())
            ),
            intersections=tuple(_poly_in(p) for p in d.get("intersections", ())),
            name=str(d.get("name", "")),
        )


def _poly_out(p: Polygon) -> dict[str, Any]:
    return {"id": p.id, "exterior": p.exterior.tolist(), "holes": [h.tolist() for h in p.holes]}


def _poly_in(d: Mapping[str, Any]) -> Polygon:
    return Polygon(
        exterior=np.asarray(d["exterior"], dtype=np.float64).reshape(-1, 2),
        holes=tuple(np.asarray(h, dtype=np.float64).reshape(-1, 2) for h in d.get("holes", ())),
        id=str(d.get("id", "")),
    )


register_decoder(Schema.MAP, MapData.from_dict)


# -- GeoJSON on disk ----------------------------------------------------------------------------------
def _ring(coords: Sequence[Sequence[float]]) -> np.ndarray:
    arr = np.asarray(coords, dtype=np.float64).reshape(-1, 2)
    if len(arr) > 1 and np.allclose(arr[0], arr[-1]):
        arr = arr[:-1]
    return arr


def _closed(ring: np.ndarray) -> list[list[float]]:
    pts = ring.tolist()
    return pts + [pts[0]] if pts else pts


def map_to_geojson(m: MapData) -> dict[str, Any]:
    feats: list[dict[str, Any]] = []
    for p in m.drivable:
        feats.append(
            {
                "type": "Feature",
                "geometry": {"type": "Polygon", "coordinates": [_closed(p.exterior)] + [_closed(h) for h in p.holes]},
                "properties": {"kind": "drivable_area", "id": p.id},
            }
        )
    for lane in m.lanes:
        feats.append(
            {
                "type": "Feature",
                "geometry": {"type": "LineString", "coordinates": lane.centerline.tolist()},
                "properties": {
                    "kind": "lane",
                    "id": lane.id,
                    "width": lane.width_m,
                    "successors": list(lane.successors),
                    "in_intersection": lane.in_intersection,
                },
            }
        )
    for p in m.intersections:
        feats.append(
            {
                "type": "Feature",
                "geometry": {"type": "Polygon", "coordinates": [_closed(p.exterior)]},
                "properties": {"kind": "intersection", "id": p.id},
            }
        )
    return {"type": "FeatureCollection", "name": m.name, "crs": MAP_CRS, "features": feats}


def map_from_geojson(doc: Mapping[str, Any], *, name: str = "") -> MapData:
    if doc.get("type") != "FeatureCollection":
        raise SourceError("map GeoJSON must be a FeatureCollection")
    drivable: list[Polygon] = []
    lanes: list[Lane] = []
    inters: list[Polygon] = []
    for f in doc.get("features", ()):
        geom, props = f.get("geometry") or {}, f.get("properties") or {}
        kind = props.get("kind")
        if kind == "drivable_area" and geom.get("type") == "Polygon":
            rings = geom["coordinates"]
            drivable.append(Polygon(_ring(rings[0]), tuple(_ring(r) for r in rings[1:]), str(props.get("id", ""))))
        elif kind == "intersection" and geom.get("type") == "Polygon":
            inters.append(Polygon(_ring(geom["coordinates"][0]), (), str(props.get("id", ""))))
        elif kind == "lane" and geom.get("type") == "LineString":
            lanes.append(
                Lane(
                    id=str(props.get("id", len(lanes))),
                    centerline=np.asarray(geom["coordinates"], dtype=np.float64).reshape(-1, 2),
                    width_m=float(props.get("width", 3.5)),
                    successors=tuple(str(s) for s in props.get("successors", ())),
                    in_intersection=bool(props.get("in_intersection", False)),
                )
            )
    return MapData(tuple(drivable), tuple(lanes), tuple(inters), name=str(doc.get("name", name)))


def write_geojson(m: MapData, path: str | Path) -> None:
    Path(path).write_text(json.dumps(map_to_geojson(m)))


def load_map(path: str | Path) -> MapData:
    """Read a map file. GeoJSON now; nuPlan ``.gpkg`` is refused with a clear error until it is supported."""
    p = Path(path)
    if p.suffix == ".gpkg":
        raise SourceError(f"{p}: nuPlan .gpkg maps are not supported yet; convert with --maps pointing to GeoJSON")
    try:
        doc = orjson.loads(p.read_bytes())
    except (OSError, ValueError) as exc:
        raise SourceError(f"{p}: cannot read map GeoJSON ({exc})") from exc
    return map_from_geojson(doc, name=p.stem)
