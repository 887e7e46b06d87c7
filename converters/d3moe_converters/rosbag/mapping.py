"""The pure half of the ROS converter: deserialized ROS messages and pose tracks -> contract records.

Messages are duck-typed (rosbags' generated classes, or any object with the same fields), so this module
imports nothing from rosbags and is tested without a bag. ROS1 and ROS2 spell some fields differently
(``CameraInfo.K`` vs ``k``; vision_msgs 1.x vs 4.x); both are read.

What is *derived* rather than copied (documented in ``converters/README.md``):

- velocity ``(vx, vy)`` in the ego frame: the odometry twist (ROS: expressed in ``child_frame_id``),
  interpolated linearly; without odometry, central differences of the interpolated pose track;
- acceleration ``(ax, ay)`` in the ego frame: ``dv/dt + omega x v`` of the twist (the body-frame acceleration
  an IMU reads), or second differences of the pose track rotated into the ego frame;
- the driving command: NAVSIM's rule on the logged path, the point 20 m ahead along it (or the path's end)
  with lateral offset > 2 m -> left, < -2 m -> right, else straight; unknown when there is no future.
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from d3moe_converters.rosbag.poses import PoseTrack
from d3moe_converters.rosbag.rostypes import DETECTION_3D_ARRAY, OBJECT_ARRAY, clean_frame
from d3moe_logs.contract import DrivingCommand
from d3moe_logs.errors import SourceError
from d3moe_logs.geometry import quat_wxyz_to_matrix, quat_wxyz_yaw
from d3moe_logs.records import Agents, EgoState

COMMAND_LOOKAHEAD_M = 20.0
COMMAND_LATERAL_M = 2.0
MIN_FD_STEP_NS = 100_000_000  # finite differences over at least 0.1 s


# -- small ROS fields -------------------------------------------------------------------------------
def stamp_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` (ROS1 ``time`` reads the same through rosbags) -> ns."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _xyz(v: Any) -> tuple[float, float, float]:
    return (float(v.x), float(v.y), float(v.z))


def _wxyz(q: Any) -> tuple[float, float, float, float]:
    return (float(q.w), float(q.x), float(q.y), float(q.z))


def split_header(raw: bytes | memoryview, ros_version: int) -> tuple[int, str, int]:
    """(stamp ns, frame_id, offset where the header ends) of a message whose first field is a Header.

    Read without decoding. ROS1: ``uint32 seq, uint32 sec, uint32 nsec, uint32 len, frame_id``. CDR: a
    4-byte encapsulation header (byte 1 is 1 for little endian), ``int32 sec, uint32 nanosec, uint32 len,
    frame_id\\0``. Either way the frame id starts at byte 16.
    """
    try:
        return _header_at(raw, 0 if ros_version == 1 else 4, ros_version, _endian(raw, ros_version))
    except (struct.error, IndexError) as exc:
        raise SourceError(f"message too short for its header ({exc}; {len(raw)} bytes)") from exc


def header_from_raw(raw: bytes | memoryview, ros_version: int) -> tuple[int, str]:
    """(stamp ns, frame_id) of a message whose first field is a ``std_msgs/Header``, read without decoding."""
    stamp, frame, _ = split_header(raw, ros_version)
    return stamp, frame


# -- odometry and tf --------------------------------------------------------------------------------
@dataclass(frozen=True)
class OdomSample:
    stamp_ns: int
    world_frame: str  # header.frame_id
    ego_frame: str  # child_frame_id
    translation_m: tuple[float, float, float]  # world_from_ego
    rotation_wxyz: tuple[float, float, float, float]
    linear_mps: tuple[float, float, float]  # twist, in the ego (child) frame
    angular_radps: tuple[float, float, float]


def odometry_sample(msg: Any) -> OdomSample:
    pose = msg.pose.pose
    twist = msg.twist.twist
    return OdomSample(
        stamp_ns=stamp_ns(msg.header.stamp),
        world_frame=clean_frame(msg.header.frame_id),
        ego_frame=clean_frame(msg.child_frame_id),
        translation_m=_xyz(pose.position),
        rotation_wxyz=_wxyz(pose.orientation),
        linear_mps=_xyz(twist.linear),
        angular_radps=_xyz(twist.angular),
    )


@dataclass(frozen=True)
class TfSample:
    stamp_ns: int
    parent: str
    child: str
    translation_m: tuple[float, float, float]  # parent_from_child
    rotation_wxyz: tuple[float, float, float, float]


def tf_samples(msg: Any) -> list[TfSample]:
    """Every transform of a ``tf2_msgs/TFMessage`` (or ROS1 ``tf/tfMessage``)."""
    return [
        TfSample(
            stamp_ns=stamp_ns(t.header.stamp),
            parent=clean_frame(t.header.frame_id),
            child=clean_frame(t.child_frame_id),
            translation_m=_xyz(t.transform.translation),
            rotation_wxyz=_wxyz(t.transform.rotation),
        )
        for t in msg.transforms
    ]


# The serialized layouts below are those of the standard definitions: nav_msgs/Odometry (Header, string
# child_frame_id, PoseWithCovariance = 7 + 36 float64, TwistWithCovariance = 6 + 36 float64) and
# tf2_msgs/TFMessage (TransformStamped[]: Header, string child_frame_id, 3 + 4 float64). The converter reads
# them raw only for connections of those exact types (ROS1: the md5sum of the standard definition); any
# other connection, or a message whose length disagrees with the layout, goes through rosbags.
# pose (position, orientation), its covariance skipped, the twist (linear, angular); by byte order
_ODOM_FLOATS = {e: struct.Struct(e + "7d288x6d") for e in "<>"}
_ODOM_BODY = (7 + 36 + 6 + 36) * 8
_TRANSFORM = {e: struct.Struct(e + "7d") for e in "<>"}  # translation, rotation (x, y, z, w)


def _align(pos: int, n: int) -> int:
    """CDR alignment: ``pos`` rounded up to a multiple of ``n`` counted from the payload (byte 4)."""
    return 4 + -(-(pos - 4) // n) * n


def _endian(raw: bytes | memoryview, ros_version: int) -> str:
    """The struct byte order of a serialized message: ROS1 is little endian; CDR says so in byte 1 of its
    encapsulation header (1: little endian)."""
    return "<" if ros_version == 1 or raw[1] == 1 else ">"


def _header_at(raw: bytes | memoryview, pos: int, ros_version: int, endian: str) -> tuple[int, str, int]:
    """(stamp ns, frame_id, position after it) of a ``std_msgs/Header`` at ``pos``. ROS1: ``uint32 seq, uint32
    sec, uint32 nsec, string frame_id``; CDR (aligned to 4): ``int32 sec, uint32 nanosec, string frame_id``."""
    if ros_version == 1:
        sec, nsec = struct.unpack_from("<II", raw, pos + 4)  # after the sequence number
        pos += 12
    else:
        pos = _align(pos, 4)
        sec, nsec = struct.unpack_from(endian + "iI", raw, pos)
        pos += 8
    frame, pos = _string(raw, pos, ros_version, endian)
    return int(sec) * 1_000_000_000 + int(nsec), clean_frame(frame), pos


def _ends_at(raw: bytes | memoryview, pos: int, ros_version: int) -> None:
    """Raises unless the layout read ends the message at ``pos`` (CDR may pad the end to 8 bytes)."""
    if pos != len(raw) and not (ros_version != 1 and pos < len(raw) < pos + 8):
        raise struct.error(f"{len(raw)} bytes where the layout ends at {pos}")


def _string(raw: bytes | memoryview, pos: int, ros_version: int, endian: str) -> tuple[str, int]:
    """(text, position after it) of a serialized ``string`` at ``pos`` (CDR: aligned, NUL-terminated)."""
    if ros_version == 1:
        (n,) = struct.unpack_from("<I", raw, pos)
        end = pos + 4 + n
        text = bytes(raw[pos + 4 : end])
    else:
        pos = _align(pos, 4)
        (n,) = struct.unpack_from(endian + "I", raw, pos)
        end = pos + 4 + n
        text = bytes(raw[pos + 4 : max(pos + 4, end - 1)])
    if end > len(raw):
        raise struct.error("string runs past the message")
    return text.decode("utf-8", "replace"), end


def odometry_sample_from_raw(raw: bytes | memoryview, ros_version: int) -> OdomSample:
    """:func:`odometry_sample` of a serialized standard ``nav_msgs/Odometry``, read without decoding it."""
    try:
        stamp, frame, pos = split_header(raw, ros_version)
        endian = _endian(raw, ros_version)
        child, pos = _string(raw, pos, ros_version, endian)
        if ros_version != 1:
            pos = _align(pos, 8)
        _ends_at(raw, pos + _ODOM_BODY, ros_version)
        v = _ODOM_FLOATS[endian].unpack_from(raw, pos)
    except (struct.error, IndexError) as exc:
        raise SourceError(f"not a standard nav_msgs/Odometry ({exc})") from exc
    return OdomSample(
        stamp_ns=stamp,
        world_frame=frame,
        ego_frame=clean_frame(child),
        translation_m=(v[0], v[1], v[2]),
        rotation_wxyz=(v[6], v[3], v[4], v[5]),
        linear_mps=(v[7], v[8], v[9]),
        angular_radps=(v[10], v[11], v[12]),
    )


def tf_samples_from_raw(raw: bytes | memoryview, ros_version: int) -> list[TfSample]:
    """:func:`tf_samples` of a serialized standard ``tf2_msgs/TFMessage``, read without decoding it."""
    out = []
    try:
        endian = _endian(raw, ros_version)
        pos = 0 if ros_version == 1 else 4
        (count,) = struct.unpack_from(endian + "I", raw, pos)
        pos += 4
        for _ in range(count):
            stamp, parent, pos = _header_at(raw, pos, ros_version, endian)
            child, pos = _string(raw, pos, ros_version, endian)
            if ros_version != 1:
                pos = _align(pos, 8)
            v = _TRANSFORM[endian].unpack_from(raw, pos)
            pos += _TRANSFORM[endian].size
            out.append(
                TfSample(
                    stamp_ns=stamp,
                    parent=parent,
                    child=clean_frame(child),
                    translation_m=(v[0], v[1], v[2]),
                    rotation_wxyz=(v[6], v[3], v[4], v[5]),
                )
            )
        _ends_at(raw, pos, ros_version)
    except (struct.error, IndexError) as exc:
        raise SourceError(f"not a standard tf2_msgs/TFMessage ({exc})") from exc
    return out


# -- cameras --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Intrinsics:
    """A ``sensor_msgs/CameraInfo`` as it was logged (K, D, R, P row-major)."""

    frame_id: str
    width: int
    height: int
    distortion_model: str
    d: tuple[float, ...]
    k: tuple[float, ...]  # 9
    r: tuple[float, ...]  # 9
    p: tuple[float, ...]  # 12

    @property
    def k_matrix(self) -> np.ndarray:
        return np.asarray(self.k, dtype=np.float64).reshape(3, 3)


def _field(msg: Any, *names: str) -> Any:
    for n in names:
        if hasattr(msg, n):
            return getattr(msg, n)
    raise SourceError(f"{type(msg).__name__} has none of the fields {', '.join(names)}")


def camera_intrinsics(msg: Any) -> Intrinsics:
    return Intrinsics(
        frame_id=clean_frame(msg.header.frame_id),
        width=int(msg.width),
        height=int(msg.height),
        distortion_model=str(msg.distortion_model),
        d=tuple(float(v) for v in _field(msg, "d", "D")),
        k=tuple(float(v) for v in _field(msg, "k", "K")),
        r=tuple(float(v) for v in _field(msg, "r", "R")),
        p=tuple(float(v) for v in _field(msg, "p", "P")),
    )


def image_format(data: bytes | memoryview, declared: str = "") -> str:
    """Foxglove's ``format`` of compressed image bytes: from the magic bytes, else the ROS ``format`` field."""
    if data[:2] == b"\xff\xd8":
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    low = declared.lower()
    for fmt in ("jpeg", "png", "webp"):
        if fmt in low or (fmt == "jpeg" and "jpg" in low):
            return fmt
    return low or "jpeg"


def compressed_image_from_raw(raw: bytes | memoryview, ros_version: int) -> tuple[memoryview, str]:
    """:func:`compressed_image` of a serialized ``sensor_msgs/CompressedImage``, read without decoding it.

    After the header come ``string format`` and ``uint8[] data``. ROS1: each a ``uint32`` length, then the
    bytes. CDR: the same, each length aligned to 4 bytes from the start of the payload (byte 4), and the
    string's length counting its terminating NUL.
    """
    _, _, pos = split_header(raw, ros_version)
    try:
        endian = _endian(raw, ros_version)
        fmt, pos = _string(raw, pos, ros_version, endian)
        if ros_version != 1:
            pos = _align(pos, 4)
        (size,) = struct.unpack_from(endian + "I", raw, pos)
        pos += 4
    except struct.error as exc:
        raise SourceError(f"CompressedImage too short ({len(raw)} bytes)") from exc
    if pos + size > len(raw):
        raise SourceError(f"CompressedImage data runs past the message ({len(raw)} bytes)")
    data = memoryview(raw)[pos : pos + size]  # not copied: the caller writes it once, joined into a message
    return data, image_format(data, fmt)


def compressed_image(msg: Any) -> tuple[bytes, str]:
    """(bytes exactly as logged, foxglove format) of a ``sensor_msgs/CompressedImage``."""
    data = bytes(np.asarray(msg.data, dtype=np.uint8).tobytes())
    return data, image_format(data, str(msg.format))


_BAYER = {"bayer_rggb8": "COLOR_BayerRG2BGR", "bayer_bggr8": "COLOR_BayerBG2BGR",
          "bayer_gbrg8": "COLOR_BayerGB2BGR", "bayer_grbg8": "COLOR_BayerGR2BGR"}


def raw_image_bgr(msg: Any) -> np.ndarray:
    """A ``sensor_msgs/Image`` as an (H, W, 3) uint8 BGR array (or (H, W) for mono encodings)."""
    import cv2  # only raw images need it; keeps the converter's import light

    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    enc = str(msg.encoding).lower()
    buf = np.asarray(msg.data, dtype=np.uint8)
    if h == 0 or w == 0:
        raise SourceError("raw image has zero size")
    if buf.size < h * step:
        raise SourceError(f"raw image data has {buf.size} bytes, expected {h * step} ({h} rows of {step})")
    rows = buf[: h * step].reshape(h, step)
    if enc in ("mono16", "16uc1"):
        dt = np.dtype(">u2" if int(msg.is_bigendian) else "<u2")
        img16 = rows[:, : 2 * w].copy().view(dt).reshape(h, w).astype(np.float64)
        top = float(img16.max()) or 1.0
        return np.clip(img16 * (255.0 / top), 0, 255).astype(np.uint8)
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3,
                "uyvy": 2, "yuv422": 2, "yuyv": 2, "yuv422_yuy2": 2}
    if enc in _BAYER:
        return cv2.cvtColor(np.ascontiguousarray(rows[:, :w]), getattr(cv2, _BAYER[enc]))
    if enc not in channels:
        raise SourceError(f"raw image encoding {msg.encoding!r} is not supported")
    c = channels[enc]
    img = np.ascontiguousarray(rows[:, : w * c]).reshape(h, w, c) if c > 1 else np.ascontiguousarray(rows[:, :w])
    if enc == "rgb8":
        return cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if enc == "rgba8":
        return cv2.cvtColor(img, cv2.COLOR_RGBA2BGR)
    if enc == "bgra8":
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if enc in ("uyvy", "yuv422"):
        return cv2.cvtColor(img, cv2.COLOR_YUV2BGR_UYVY)
    if enc in ("yuyv", "yuv422_yuy2"):
        return cv2.cvtColor(img, cv2.COLOR_YUV2BGR_YUYV)
    return img


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", image, [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:
        raise SourceError("JPEG encoding failed")
    return bytes(buf)


# -- detections ------------------------------------------------------------------------------------
# derived_object_msgs/Object classification constants -> nuPlan class names.
_OBJECT_CLASSES = {
    0: "generic_object", 1: "generic_object", 2: "generic_object", 3: "generic_object",
    4: "pedestrian", 5: "bicycle", 6: "vehicle", 7: "vehicle", 8: "vehicle", 9: "vehicle",
    10: "barrier", 11: "czone_sign",
}
_CLASS_WORDS = (
    ("pedestrian", ("person", "pedestrian", "walker", "human")),
    ("bicycle", ("bicycle", "bike", "cyclist", "motorcycle")),
    ("vehicle", ("car", "vehicle", "truck", "bus", "van", "trailer")),
    ("traffic_cone", ("cone",)),
    ("barrier", ("barrier", "fence")),
)


def class_name(label: str) -> str:
    """A free-form detector label mapped to a nuPlan class name (``generic_object`` when unknown)."""
    low = label.lower()
    for name, words in _CLASS_WORDS:
        if any(w in low for w in words):
            return name
    return "generic_object"


@dataclass(frozen=True, eq=False)
class Detections:
    """Boxes of one detection message, in the message's own frame."""

    stamp_ns: int
    frame_id: str
    centers_m: np.ndarray  # (N, 3)
    rotations_wxyz: np.ndarray  # (N, 4)
    sizes_m: np.ndarray  # (N, 3) length, width, height
    velocities_mps: np.ndarray  # (N, 3), zero where the source has none
    names: tuple[str, ...]
    track_ids: tuple[str, ...]


def _detections_from_rows(stamp: int, frame: str, rows: list[tuple[Any, ...]]) -> Detections:
    n = len(rows)
    return Detections(
        stamp_ns=stamp,
        frame_id=frame,
        centers_m=np.array([r[0] for r in rows], dtype=np.float64).reshape(n, 3),
        rotations_wxyz=np.array([r[1] for r in rows], dtype=np.float64).reshape(n, 4),
        sizes_m=np.array([r[2] for r in rows], dtype=np.float64).reshape(n, 3),
        velocities_mps=np.array([r[3] for r in rows], dtype=np.float64).reshape(n, 3),
        names=tuple(r[4] for r in rows),
        track_ids=tuple(r[5] for r in rows),
    )


def detections(msg: Any, msgtype: str) -> Detections:
    """``vision_msgs/Detection3DArray`` (1.x and 4.x) or ``derived_object_msgs/ObjectArray``."""
    stamp = stamp_ns(msg.header.stamp)
    frame = clean_frame(msg.header.frame_id)
    rows: list[tuple[Any, ...]] = []
    if msgtype == DETECTION_3D_ARRAY:
        for i, det in enumerate(msg.detections):
            label = ""
            if det.results:
                best = max(det.results, key=lambda r: float(getattr(getattr(r, "hypothesis", r), "score", 0.0)))
                hyp = getattr(best, "hypothesis", None)
                label = str(hyp.class_id) if hyp is not None else str(getattr(best, "id", ""))
            track = str(getattr(det, "id", "") or getattr(det, "tracking_id", "") or i)
            c = det.bbox.center
            rows.append((_xyz(c.position), _wxyz(c.orientation), _xyz(det.bbox.size), (0.0, 0.0, 0.0), class_name(label), track))
    elif msgtype == OBJECT_ARRAY:
        for obj in msg.objects:
            dims = [float(v) for v in obj.shape.dimensions] + [0.0, 0.0, 0.0]
            name = _OBJECT_CLASSES.get(int(obj.classification), "generic_object")
            rows.append((_xyz(obj.pose.position), _wxyz(obj.pose.orientation), tuple(dims[:3]), _xyz(obj.twist.linear), name, str(obj.id)))
    else:
        raise SourceError(f"{msgtype} is not a detection type this converter reads")
    return _detections_from_rows(stamp, frame, rows)


_U32 = {e: struct.Struct(e + "I") for e in "<>"}
_F64 = {e: struct.Struct(e + "d") for e in "<>"}
_F64X10 = {e: struct.Struct(e + "10d") for e in "<>"}  # a Pose (position, orientation x y z w) and a Vector3
_RESULT_TAIL = 7 + 36  # float64s of an ObjectHypothesisWithPose after its score: the pose, its covariance


def detections_from_raw(raw: bytes | memoryview, ros_version: int) -> Detections:
    """:func:`detections` of a serialized ``vision_msgs/Detection3DArray`` of the 4.x layout (ROS2 Humble:
    results are ``ObjectHypothesisWithPose`` with ``hypothesis.class_id``, each Detection3D ends with
    ``string id``), read without decoding it. Other layouts misread: the caller checks that this gives what
    rosbags' decoder gives for the connection before relying on it (``convert.keyframe_states``)."""
    try:
        stamp, frame, pos = split_header(raw, ros_version)
        cdr = ros_version != 1
        endian = _endian(raw, ros_version)
        u32 = _U32[endian]
        pos = _align(pos, 4) if cdr else pos
        (n_det,) = u32.unpack_from(raw, pos)
        pos += 4
        rows: list[tuple[Any, ...]] = []
        for i in range(n_det):
            _, _, pos = _header_at(raw, pos, ros_version, endian)
            pos = _align(pos, 4) if cdr else pos
            (n_res,) = u32.unpack_from(raw, pos)
            pos += 4
            label, best = "", 0.0
            for r in range(n_res):
                class_id, pos = _string(raw, pos, ros_version, endian)
                pos = _align(pos, 8) if cdr else pos
                (score,) = _F64[endian].unpack_from(raw, pos)
                pos += 8 + 8 * _RESULT_TAIL
                if r == 0 or score > best:  # the first of the highest scores, as max() keeps
                    label, best = class_id, score
            pos = _align(pos, 8) if cdr else pos
            v = _F64X10[endian].unpack_from(raw, pos)
            pos += 80
            track, pos = _string(raw, pos, ros_version, endian)
            center, rotation, size = (v[0], v[1], v[2]), (v[6], v[3], v[4], v[5]), (v[7], v[8], v[9])
            rows.append((center, rotation, size, (0.0, 0.0, 0.0), class_name(label), track or str(i)))
        _ends_at(raw, pos, ros_version)
    except (struct.error, IndexError) as exc:
        raise SourceError(f"not a vision_msgs 4.x Detection3DArray ({exc})") from exc
    return _detections_from_rows(stamp, frame, rows)


def same_detections(a: Detections, b: Detections) -> bool:
    """Whether two readings of one message agree exactly (what the raw reader is checked with)."""
    return (
        a.stamp_ns == b.stamp_ns
        and a.frame_id == b.frame_id
        and a.names == b.names
        and a.track_ids == b.track_ids
        and all(
            np.array_equal(getattr(a, f), getattr(b, f))
            for f in ("centers_m", "rotations_wxyz", "sizes_m", "velocities_mps")
        )
    )


def _quat_matrices(q_wxyz: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices of (N, 4) quaternions (w, x, y, z), normalised first."""
    q = np.asarray(q_wxyz, dtype=np.float64).reshape(-1, 4)
    n = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(n > 0, q / np.where(n > 0, n, 1.0), np.array([1.0, 0.0, 0.0, 0.0]))
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=1,
    )


def agents_in_ego(det: Detections, ego_from_frame: np.ndarray, log_time_ns: int) -> Agents:
    """The boxes of ``det`` moved into the ego frame (velocities rotated, not motion-compensated)."""
    n = len(det.names)
    if n == 0:
        return Agents.empty(log_time_ns)
    r = ego_from_frame[:3, :3]
    centers = det.centers_m @ r.T + ego_from_frame[:3, 3]
    rot = r[None, :, :] @ _quat_matrices(det.rotations_wxyz)  # (N, 3, 3) ego_from_box
    yaws = np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
    boxes = np.column_stack([centers, det.sizes_m, yaws])
    return Agents(log_time_ns, boxes, det.names, det.velocities_mps @ r.T, det.track_ids)


# -- ego state ------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class TwistTrack:
    """Odometry twist over time, in the ego frame."""

    times_ns: np.ndarray  # (N,) int64, increasing
    linear_mps: np.ndarray  # (N, 3)
    angular_radps: np.ndarray  # (N, 3)

    def at(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """(linear, angular) at ``t_ns``, linear between samples, clamped outside."""
        n = len(self.times_ns)
        i1 = int(np.searchsorted(self.times_ns, t_ns))
        if i1 <= 0 or i1 >= n:
            i = 0 if i1 <= 0 else n - 1
            return self.linear_mps[i].copy(), self.angular_radps[i].copy()
        t0, t1 = int(self.times_ns[i1 - 1]), int(self.times_ns[i1])
        f = (t_ns - t0) / (t1 - t0)
        lin = (1.0 - f) * self.linear_mps[i1 - 1] + f * self.linear_mps[i1]
        ang = (1.0 - f) * self.angular_radps[i1 - 1] + f * self.angular_radps[i1]
        return lin, ang

    @property
    def is_zero(self) -> bool:
        return not bool(np.any(self.linear_mps)) and not bool(np.any(self.angular_radps))


def twist_track(samples: Sequence[OdomSample]) -> TwistTrack:
    ordered = sorted(samples, key=lambda s: s.stamp_ns)
    times = np.array([s.stamp_ns for s in ordered], dtype=np.int64)
    keep = np.append(times[1:] != times[:-1], True) if len(times) > 1 else np.ones(len(times), bool)
    return TwistTrack(
        times[keep],
        np.array([s.linear_mps for s in ordered], dtype=np.float64).reshape(-1, 3)[keep],
        np.array([s.angular_radps for s in ordered], dtype=np.float64).reshape(-1, 3)[keep],
    )


def pose_track(samples: Sequence[OdomSample]) -> PoseTrack:
    return PoseTrack.from_samples(
        [s.stamp_ns for s in samples],
        np.array([s.translation_m for s in samples]),
        np.array([s.rotation_wxyz for s in samples]),
    )


def _fd_step_ns(track: PoseTrack) -> int:
    return max(MIN_FD_STEP_NS, 2 * track.median_dt_ns())


def _window(track: PoseTrack, t_ns: int, h: int) -> tuple[int, int]:
    return max(track.start_ns, t_ns - h), min(track.end_ns, t_ns + h)


def fd_velocity_acceleration(track: PoseTrack, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """World-frame velocity and acceleration (3,) by central differences of the interpolated positions."""
    h = _fd_step_ns(track)
    t0, t1 = _window(track, t_ns, h)
    p0, p, p1 = track.position_at(t0), track.position_at(t_ns), track.position_at(t1)
    h0, h1 = (t_ns - t0) / 1e9, (t1 - t_ns) / 1e9
    v = (p1 - p0) / (h0 + h1) if h0 + h1 > 0 else np.zeros(3)
    a = 2.0 * ((p1 - p) / h1 - (p - p0) / h0) / (h0 + h1) if h0 > 0 and h1 > 0 else np.zeros(3)
    return v, a


def twist_acceleration(twist: TwistTrack, t_ns: int, step_ns: int) -> np.ndarray:
    """Body-frame acceleration ``dv/dt + omega x v`` (3,) from the twist, by central differences."""
    lo, hi = int(twist.times_ns[0]), int(twist.times_ns[-1])
    t0, t1 = max(lo, t_ns - step_ns), min(hi, t_ns + step_ns)
    v, w = twist.at(t_ns)
    if t1 <= t0:
        return np.cross(w, v)
    dv = (twist.at(t1)[0] - twist.at(t0)[0]) / ((t1 - t0) / 1e9)
    return dv + np.cross(w, v)


def driving_command(track: PoseTrack, t_ns: int) -> tuple[int, int, int, int]:
    """NAVSIM's rule on the logged path: the point 20 m ahead (or the last one), its lateral offset."""
    first = int(np.searchsorted(track.times_ns, t_ns, side="right"))
    if first >= len(track):
        return _one_hot(DrivingCommand.UNKNOWN)
    p0, q0 = track.at(t_ns)
    # Only the future needed to cover 20 m of path, in growing blocks: once the straight-line distance
    # exceeds 21 m the path (never shorter than the chord) is long enough.
    end = first
    block = 64
    while True:
        end = min(len(track), end + block)
        pts = np.vstack([p0[None, :2], track.translations_m[first:end, :2]])
        if end >= len(track) or float(np.linalg.norm(pts[-1] - pts[0])) >= COMMAND_LOOKAHEAD_M + 1.0:
            break
        block *= 2
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] >= COMMAND_LOOKAHEAD_M:
        i = int(np.searchsorted(cum, COMMAND_LOOKAHEAD_M))
        f = (COMMAND_LOOKAHEAD_M - cum[i - 1]) / seg[i - 1] if seg[i - 1] > 0 else 1.0
        target = pts[i - 1] + f * (pts[i] - pts[i - 1])
    else:
        target = pts[-1]
    heading = quat_wxyz_yaw(q0)
    dx, dy = target - p0[:2]
    lateral = -math.sin(heading) * dx + math.cos(heading) * dy
    if lateral > COMMAND_LATERAL_M:
        return _one_hot(DrivingCommand.LEFT)
    if lateral < -COMMAND_LATERAL_M:
        return _one_hot(DrivingCommand.RIGHT)
    return _one_hot(DrivingCommand.STRAIGHT)


def _one_hot(cmd: DrivingCommand) -> tuple[int, int, int, int]:
    v = [0, 0, 0, 0]
    v[int(cmd)] = 1
    return (v[0], v[1], v[2], v[3])


def keyframe_token(log_name: str, t_ns: int) -> str:
    """A stable token for a ROS keyframe: the first 16 hex digits of sha1("<log_name>:<ns>")."""
    return hashlib.sha1(f"{log_name}:{int(t_ns)}".encode()).hexdigest()[:16]


def ego_state_at(
    track: PoseTrack,
    t_ns: int,
    *,
    log_name: str,
    twist: TwistTrack | None = None,
) -> EgoState:
    """The ego at ``t_ns`` (inside the track's span): interpolated pose, velocity, acceleration, command."""
    p, q = track.at(t_ns)
    rot = quat_wxyz_to_matrix(q)
    if twist is not None and len(twist.times_ns) and not twist.is_zero:
        v_ego, _ = twist.at(t_ns)
        a_ego = twist_acceleration(twist, t_ns, _fd_step_ns(track))
    else:
        v_world, a_world = fd_velocity_acceleration(track, t_ns)
        v_ego, a_ego = rot.T @ v_world, rot.T @ a_world
    return EgoState(
        token=keyframe_token(log_name, t_ns),
        timestamp_ns=int(t_ns),
        position_m=(float(p[0]), float(p[1]), float(p[2])),
        rotation_wxyz=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
        heading_rad=quat_wxyz_yaw(q),
        velocity_mps=(float(v_ego[0]), float(v_ego[1])),
        acceleration_mps2=(float(a_ego[0]), float(a_ego[1])),
        driving_command=driving_command(track, t_ns),
        scene_token=log_name,
        log_name=log_name,
    )
