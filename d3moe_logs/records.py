"""Contract records: frozen dataclasses for the ``d3moe.*`` JSON messages, and their byte codecs.

Bytes in, objects out: ``encode(record) -> bytes`` and ``decode(schema_name, data) -> record`` never touch
files. Arrays are numpy inside Python and nested lists in JSON. Field names in JSON carry no units; the
units are in the JSON Schemas (``d3moe_logs.schemas``) and in ``docs/log-contract.md``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import orjson

from d3moe_logs.contract import SCHEMA_VERSION, TRAJ_STEPS, Schema, Style
from d3moe_logs.errors import ContractError

ScoreDict = dict[str, float | None]


def _f(x: float) -> float | None:
    """A finite float, or None for NaN (JSON has no NaN)."""
    v = float(x)
    return None if math.isnan(v) else v


def _scores_out(scores: Mapping[str, float | None]) -> dict[str, float | None]:
    return {k: (None if v is None else _f(v)) for k, v in scores.items()}


def _scores_in(raw: Mapping[str, Any]) -> ScoreDict:
    return {str(k): (None if v is None else float(v)) for k, v in raw.items()}


def _poses(raw: Any, *, what: str) -> np.ndarray:
    arr = np.asarray(raw, dtype=np.float64)
    if arr.shape != (TRAJ_STEPS, 3):
        raise ContractError(f"{what}: expected poses of shape ({TRAJ_STEPS}, 3), got {arr.shape}")
    return arr


@dataclass(frozen=True, eq=False)
class EgoState:
    """The ego vehicle at one keyframe. Pose is the rear axle in ``world``; dynamics are in the ego frame."""

    token: str
    timestamp_ns: int
    position_m: tuple[float, float, float]  # world_from_ego translation
    rotation_wxyz: tuple[float, float, float, float]  # world_from_ego rotation, quaternion w, x, y, z
    heading_rad: float  # yaw of world_from_ego, counter-clockwise
    velocity_mps: tuple[float, float]  # (vx, vy) in the ego frame
    acceleration_mps2: tuple[float, float]  # (ax, ay) in the ego frame
    driving_command: tuple[int, int, int, int]  # one-hot [left, straight, right, unknown]
    scene_token: str = ""
    log_name: str = ""

    @property
    def world_pose_se2(self) -> np.ndarray:
        """(3,) array of (x, y, heading) in ``world``."""
        return np.array([self.position_m[0], self.position_m[1], self.heading_rad], dtype=np.float64)

    @property
    def speed_mps(self) -> float:
        return float(math.hypot(*self.velocity_mps))

    def to_dict(self) -> dict[str, Any]:
        return {
            "token": self.token,
            "timestamp": int(self.timestamp_ns),
            "scene_token": self.scene_token,
            "log_name": self.log_name,
            "position": dict(zip("xyz", map(float, self.position_m))),
            "orientation": dict(zip("wxyz", map(float, self.rotation_wxyz))),
            "heading": float(self.heading_rad),
            "velocity": dict(zip("xy", map(float, self.velocity_mps))),
            "acceleration": dict(zip("xy", map(float, self.acceleration_mps2))),
            "driving_command": [int(v) for v in self.driving_command],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EgoState:
        p, o, v, a = d["position"], d["orientation"], d["velocity"], d["acceleration"]
        cmd = tuple(int(c) for c in d["driving_command"])
        if len(cmd) != 4:
            raise ContractError(f"EgoState.driving_command must have 4 entries, got {len(cmd)}")
        return cls(
            token=str(d["token"]),
            timestamp_ns=int(d["timestamp"]),
            position_m=(float(p["x"]), float(p["y"]), float(p["z"])),
            rotation_wxyz=(float(o["w"]), float(o["x"]), float(o["y"]), float(o["z"])),
            heading_rad=float(d["heading"]),
            velocity_mps=(float(v["x"]), float(v["y"])),
            acceleration_mps2=(float(a["x"]), float(a["y"])),
            driving_command=(cmd[0], cmd[1], cmd[2], cmd[3]),
            scene_token=str(d.get("scene_token", "")),
            log_name=str(d.get("log_name", "")),
        )


@dataclass(frozen=True, eq=False)
class Agents:
    """Other road users at one keyframe, in the ego frame of that keyframe."""

    timestamp_ns: int
    boxes: np.ndarray  # (N, 7) float64: [x, y, z, length, width, height, yaw] (contract.BoxColumn)
    names: tuple[str, ...]  # nuPlan class names: vehicle, pedestrian, bicycle, traffic_cone, barrier, ...
    velocities_mps: np.ndarray  # (N, 3) float64, ego frame
    track_ids: tuple[str, ...]
    instance_ids: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        n = len(self.names)
        boxes = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 7)
        vel = np.asarray(self.velocities_mps, dtype=np.float64).reshape(-1, 3)
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "velocities_mps", vel)
        if boxes.shape[0] != n or vel.shape[0] != n or len(self.track_ids) != n:
            raise ContractError(
                f"Agents: boxes {boxes.shape[0]}, velocities {vel.shape[0]}, names {n}, "
                f"track ids {len(self.track_ids)} must agree"
            )
        if self.instance_ids and len(self.instance_ids) != n:
            raise ContractError("Agents: instance_ids must be empty or one per agent")

    def __len__(self) -> int:
        return len(self.names)

    @classmethod
    def empty(cls, timestamp_ns: int) -> Agents:
        return cls(timestamp_ns, np.zeros((0, 7)), (), np.zeros((0, 3)), ())

    def to_dict(self) -> dict[str, Any]:
        return {
            "timestamp": int(self.timestamp_ns),
            "boxes": self.boxes.tolist(),
            "names": list(self.names),
            "velocities": self.velocities_mps.tolist(),
            "track_ids": list(self.track_ids),
            "instance_ids": list(self.instance_ids),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Agents:
        return cls(
            timestamp_ns=int(d["timestamp"]),
            boxes=np.asarray(d["boxes"], dtype=np.float64).reshape(-1, 7),
            names=tuple(str(n) for n in d["names"]),
            velocities_mps=np.asarray(d["velocities"], dtype=np.float64).reshape(-1, 3),
            track_ids=tuple(str(t) for t in d["track_ids"]),
            instance_ids=tuple(str(t) for t in d.get("instance_ids", ())),
        )


@dataclass(frozen=True, eq=False)
class StyleTrajectory:
    """One style's reference trajectory in the style pool, with how it was made and how it scored."""

    style: Style
    poses: np.ndarray  # (8, 3) float64: (x, y, heading) in the keyframe's ego frame
    features: dict[str, float]  # kinematics.FEATURE_NAMES -> value
    rule: str  # the synthesis stage that produced it: logged, speed_scale, gap_keep, decel_centre, truncate
    params: dict[str, float] = field(default_factory=dict)
    scores: ScoreDict = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "style": self.style.label,
            "poses": np.asarray(self.poses, dtype=np.float64).tolist(),
            "features": {k: float(v) for k, v in self.features.items()},
            "rule": self.rule,
            "params": {k: float(v) for k, v in self.params.items()},
            "scores": _scores_out(self.scores),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StyleTrajectory:
        return cls(
            style=Style.parse(d["style"]),
            poses=_poses(d["poses"], what="StyleTrajectory"),
            features={str(k): float(v) for k, v in d.get("features", {}).items()},
            rule=str(d.get("rule", "")),
            params={str(k): float(v) for k, v in d.get("params", {}).items()},
            scores=_scores_in(d.get("scores", {})),
        )


def _three(items: Sequence[Any], what: str) -> tuple[Any, Any, Any]:
    ordered = sorted(items, key=lambda it: int(it.style))
    if [int(it.style) for it in ordered] != [0, 1, 2]:
        raise ContractError(f"{what} needs exactly one entry per style (aggressive, normal, conservative)")
    return (ordered[0], ordered[1], ordered[2])


@dataclass(frozen=True, eq=False)
class StylePool:
    """The three style references of one keyframe (paper §III-A offline augmentation)."""

    timestamp_ns: int
    token: str
    trajectories: tuple[StyleTrajectory, StyleTrajectory, StyleTrajectory]  # indexed by Style
    scorer: str = ""  # which scorer mode ranked the candidates

    def __post_init__(self) -> None:
        object.__setattr__(self, "trajectories", _three(self.trajectories, "StylePool"))

    def poses(self) -> np.ndarray:
        """(3, 8, 3) float64, indexed by Style."""
        return np.stack([t.poses for t in self.trajectories])

    def __getitem__(self, style: Style) -> StyleTrajectory:
        return self.trajectories[int(style)]

    def to_dict(self) -> dict[str, Any]:
        return {
            "timestamp": int(self.timestamp_ns),
            "token": self.token,
            "scorer": self.scorer,
            "styles": [t.to_dict() for t in self.trajectories],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StylePool:
        trajs = [StyleTrajectory.from_dict(t) for t in d["styles"]]
        return cls(int(d["timestamp"]), str(d["token"]), _three(trajs, "StylePool"), str(d.get("scorer", "")))


@dataclass(frozen=True, eq=False)
class PlannerCandidate:
    """One style's output of the planner at one keyframe."""

    style: Style
    poses: np.ndarray  # (8, 3) float64, ego frame
    lateral_probs: np.ndarray  # (5,) router softmax over contract.LATERAL_CLASSES
    longitudinal_probs: np.ndarray  # (3,) router softmax over contract.LONGITUDINAL_CLASSES
    lateral_expert: int  # the expert that ran (top-1, or forced)
    longitudinal_expert: int
    scores: ScoreDict = field(default_factory=dict)
    # The kinematic routing label of this keyframe's style-pool trajectory under the checkpoint's routing
    # statistics, when the log has a style pool: what the router should have chosen.
    label_lateral: int | None = None
    label_longitudinal: int | None = None

    def to_dict(self) -> dict[str, Any]:
        routing: dict[str, Any] = {
            "lateral_probs": np.asarray(self.lateral_probs, dtype=np.float64).tolist(),
            "longitudinal_probs": np.asarray(self.longitudinal_probs, dtype=np.float64).tolist(),
            "lateral_expert": int(self.lateral_expert),
            "longitudinal_expert": int(self.longitudinal_expert),
        }
        if self.label_lateral is not None and self.label_longitudinal is not None:
            routing["label_lateral"] = int(self.label_lateral)
            routing["label_longitudinal"] = int(self.label_longitudinal)
        return {
            "style": self.style.label,
            "poses": np.asarray(self.poses, dtype=np.float64).tolist(),
            "routing": routing,
            "scores": _scores_out(self.scores),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PlannerCandidate:
        r = d["routing"]
        return cls(
            style=Style.parse(d["style"]),
            poses=_poses(d["poses"], what="PlannerCandidate"),
            lateral_probs=np.asarray(r["lateral_probs"], dtype=np.float64),
            longitudinal_probs=np.asarray(r["longitudinal_probs"], dtype=np.float64),
            lateral_expert=int(r["lateral_expert"]),
            longitudinal_expert=int(r["longitudinal_expert"]),
            scores=_scores_in(d.get("scores", {})),
            label_lateral=None if r.get("label_lateral") is None else int(r["label_lateral"]),
            label_longitudinal=None if r.get("label_longitudinal") is None else int(r["label_longitudinal"]),
        )


@dataclass(frozen=True, eq=False)
class PlannerCandidates:
    """All three style candidates of one keyframe, as the replay planner produced and scored them."""

    timestamp_ns: int
    token: str
    candidates: tuple[PlannerCandidate, PlannerCandidate, PlannerCandidate]  # indexed by Style
    steps: int  # DDIM denoising steps
    latency_ms: float  # planner wall time for this keyframe's three styles (amortised over its batch)
    scorer: str  # oracle | causal
    forced_experts: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "candidates", _three(self.candidates, "PlannerCandidates"))

    def __getitem__(self, style: Style) -> PlannerCandidate:
        return self.candidates[int(style)]

    def poses(self) -> np.ndarray:
        return np.stack([c.poses for c in self.candidates])

    def to_dict(self) -> dict[str, Any]:
        return {
            "timestamp": int(self.timestamp_ns),
            "token": self.token,
            "steps": int(self.steps),
            "latency_ms": float(self.latency_ms),
            "scorer": self.scorer,
            "forced_experts": None if self.forced_experts is None else list(self.forced_experts),
            "candidates": [c.to_dict() for c in self.candidates],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PlannerCandidates:
        fe = d.get("forced_experts")
        return cls(
            timestamp_ns=int(d["timestamp"]),
            token=str(d["token"]),
            candidates=_three([PlannerCandidate.from_dict(c) for c in d["candidates"]], "PlannerCandidates"),
            steps=int(d["steps"]),
            latency_ms=float(d["latency_ms"]),
            scorer=str(d["scorer"]),
            forced_experts=None if fe is None else (int(fe[0]), int(fe[1])),
        )


@dataclass(frozen=True, eq=False)
class PlannerSelection:
    """Which candidate the selector chose at one keyframe, and why."""

    timestamp_ns: int
    token: str
    mode: str  # score | style | instruction
    argument: str  # the style name or the instruction text; "" for score
    style: Style
    poses: np.ndarray  # (8, 3)
    score: float | None  # PDMS of the chosen candidate under the replay's scorer
    reason: str

    def to_dict(self) -> dict[str, Any]:
        return {
            "timestamp": int(self.timestamp_ns),
            "token": self.token,
            "mode": self.mode,
            "argument": self.argument,
            "style": self.style.label,
            "poses": np.asarray(self.poses, dtype=np.float64).tolist(),
            "score": None if self.score is None else _f(self.score),
            "reason": self.reason,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PlannerSelection:
        return cls(
            timestamp_ns=int(d["timestamp"]),
            token=str(d["token"]),
            mode=str(d["mode"]),
            argument=str(d.get("argument", "")),
            style=Style.parse(d["style"]),
            poses=_poses(d["poses"], what="PlannerSelection"),
            score=None if d.get("score") is None else float(d["score"]),
            reason=str(d.get("reason", "")),
        )


class _Record(Protocol):
    def to_dict(self) -> dict[str, Any]: ...


_DECODERS: dict[str, Any] = {
    Schema.EGO_STATE: EgoState.from_dict,
    Schema.AGENTS: Agents.from_dict,
    Schema.STYLE_POOL: StylePool.from_dict,
    Schema.PLANNER_CANDIDATES: PlannerCandidates.from_dict,
    Schema.PLANNER_SELECTION: PlannerSelection.from_dict,
}


def register_decoder(schema_name: str, decoder: Any) -> None:
    """Let a module that owns a record type (e.g. ``d3moe_logs.maps``) plug in its decoder."""
    _DECODERS[schema_name] = decoder


def encode(record: _Record) -> bytes:
    """Compact UTF-8 JSON of a record; NaN and infinities are refused (use None).

    orjson writes it (an order of magnitude faster than the standard library for float-heavy records such as
    maps and agents). orjson turns NaN into null, so a record whose JSON holds a null is checked once more
    by the standard library, which refuses NaN."""
    d = record.to_dict()
    data = orjson.dumps(d, option=orjson.OPT_SERIALIZE_NUMPY)
    if b"null" in data:
        json.dumps(d, allow_nan=False)  # ValueError if a null came from a NaN rather than a None
    return data


def decode(schema_name: str, data: bytes) -> Any:
    """The record of a ``d3moe.*`` message."""
    try:
        decoder = _DECODERS[schema_name]
    except KeyError:
        raise ContractError(f"no decoder for schema {schema_name!r}") from None
    try:
        return decoder(orjson.loads(data))
    except (KeyError, TypeError, ValueError) as exc:
        raise ContractError(f"malformed {schema_name} message: {exc}") from exc


def metadata_schema_version(metadata: Mapping[str, str]) -> int:
    raw = metadata.get("schema_version")
    if raw is None:
        raise ContractError("metadata record has no schema_version")
    try:
        return int(raw)
    except ValueError:
        raise ContractError(f"schema_version {raw!r} is not an integer") from None


__all__ = [
    "SCHEMA_VERSION",
    "Agents",
    "EgoState",
    "PlannerCandidate",
    "PlannerCandidates",
    "PlannerSelection",
    "StylePool",
    "StyleTrajectory",
    "decode",
    "encode",
    "register_decoder",
]
