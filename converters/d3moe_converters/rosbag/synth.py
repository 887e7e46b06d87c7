"""The synthetic world written as a ROS bag (ROS1 ``.bag``, or ROS2 sqlite3 / mcap), with rosbags' writers.

What one log becomes (topic, type, rate):

- ``/odom`` ``nav_msgs/Odometry`` at ``odometry_hz`` (10 Hz, the simulation rate, by default; other rates
  interpolate the 10 Hz poses linearly in x, y and heading): ``map`` -> ``base_link``, the rear axle, twist
  in ``base_link`` (vx = speed, vy = 0, yaw rate = speed x curvature of the driven line);
- ``/tf`` ``tf2_msgs/TFMessage``: the same pose, with the odometry; ``/tf_static``: ``base_link`` -> each
  camera's optical frame (``CAM_F0``...), once, latched;
- ``/<CAM>/image/compressed`` ``sensor_msgs/CompressedImage`` (JPEG) or, with ``raw_images``,
  ``/<CAM>/image_raw`` ``sensor_msgs/Image`` (bgr8), and ``/<CAM>/camera_info`` ``sensor_msgs/CameraInfo``
  (plumb_bob), at the 2 Hz keyframes;
- ``/detections`` ``vision_msgs/Detection3DArray`` in ``base_link`` at the keyframes, with the message
  definitions written into the bag (vision_msgs is not in rosbags' typestores: this is the custom-type
  case). The layout is vision_msgs 4.x (ROS2 Humble) for both ROS versions; it has no velocities.

Header stamps equal the bag's log times. :func:`synth_messages` is the pure part (message objects in time
order); :func:`write_synth_bag` serialises them into a bag written beside the target and renamed into place.
"""

from __future__ import annotations

import math
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from d3moe_converters.rosbag.mapping import encode_jpeg
from d3moe_converters.rosbag.rostypes import (
    CAMERA_INFO,
    COMPRESSED_IMAGE,
    DETECTION_3D_ARRAY,
    IMAGE,
    ODOMETRY,
)
from d3moe_logs.errors import ConfigError
from d3moe_logs.geometry import matrix_to_quat_wxyz, wrap_angle

WORLD_FRAME = "map"
EGO_FRAME = "base_link"
ODOM_TOPIC = "/odom"
TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"
DETECTIONS_TOPIC = "/detections"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
STORAGES = ("sqlite3", "mcap")
ROS1_COMPRESSIONS = ("none", "bz2", "lz4")

# vision_msgs 4.x (ROS2 Humble) message definitions, the subset Detection3DArray needs.
VISION_MSGS = {
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": "ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/Detection3D": "std_msgs/Header header\nObjectHypothesisWithPose[] results\nBoundingBox3D bbox\nstring id\n",
    "vision_msgs/msg/Detection3DArray": "std_msgs/Header header\nDetection3D[] detections\n",
}


def image_topic(camera: str, *, raw: bool) -> str:
    return f"/{camera}/image_raw" if raw else f"/{camera}/image/compressed"


def info_topic(camera: str) -> str:
    return f"/{camera}/camera_info"


@dataclass(frozen=True, kw_only=True)
class SynthBagOptions:
    """- ``ros2``: a ROS2 bag folder instead of a ROS1 ``.bag``; ``storage``: sqlite3 | mcap (ROS2).
    - ``raw_images``: ``sensor_msgs/Image`` bgr8 instead of JPEG ``CompressedImage``.
    - ``odometry_hz``: 1..100 (10 = the simulation's own poses, no interpolation).
    - ``compression``: ROS1 chunk compression none | bz2 | lz4.
    - ``jpeg_quality``: 1..100.
    """

    ros2: bool = False
    storage: str = "sqlite3"
    raw_images: bool = False
    odometry_hz: float = 10.0
    compression: str = "none"
    jpeg_quality: int = 90

    def __post_init__(self) -> None:
        if self.storage not in STORAGES:
            raise ConfigError(f"storage must be one of {', '.join(STORAGES)}, got {self.storage!r}")
        if self.compression not in ROS1_COMPRESSIONS:
            raise ConfigError(f"compression must be one of {', '.join(ROS1_COMPRESSIONS)}, got {self.compression!r}")
        if self.ros2 and self.compression != "none":
            raise ConfigError("chunk compression (bz2, lz4) is a ROS1 option")
        if not 1.0 <= float(self.odometry_hz) <= 100.0:
            raise ConfigError(f"odometry rate must be 1..100 Hz, got {self.odometry_hz}")
        if not 1 <= int(self.jpeg_quality) <= 100:
            raise ConfigError(f"jpeg quality must be 1..100, got {self.jpeg_quality}")


@dataclass
class SynthBagReport:
    path: str
    ros_version: int
    frames: int
    images: int
    messages: int
    bytes_written: int


def typestore(ros2: bool) -> Any:
    """rosbags' Noetic or latest ROS2 typestore, with vision_msgs (and for ROS1 tf2_msgs) registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.LATEST if ros2 else Stores.ROS1_NOETIC)
    defs = dict(VISION_MSGS)
    if TF_MESSAGE not in store.fielddefs:  # rosbags' Noetic store has no tf2_msgs
        defs[TF_MESSAGE] = "geometry_msgs/TransformStamped[] transforms\n"
    types: dict[str, Any] = {}
    for name, text in defs.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


class _Builder:
    """Message objects of one typestore (ROS1 headers carry ``seq``; CameraInfo fields are K vs k)."""

    def __init__(self, store: Any, ros2: bool) -> None:
        self.s = store
        self.ros2 = ros2
        self.t = store.types
        self._seq = 0

    def time(self, ns: int) -> Any:
        return self.t["builtin_interfaces/msg/Time"](sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))

    def header(self, ns: int, frame: str) -> Any:
        if self.ros2:
            return self.t["std_msgs/msg/Header"](stamp=self.time(ns), frame_id=frame)
        self._seq += 1
        return self.t["std_msgs/msg/Header"](seq=self._seq, stamp=self.time(ns), frame_id=frame)

    def vec(self, x: float, y: float, z: float) -> Any:
        return self.t["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))

    def quat(self, wxyz: Sequence[float] | np.ndarray) -> Any:
        w, x, y, z = (float(v) for v in wxyz)
        return self.t["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)

    def pose(self, xyz: Sequence[float] | np.ndarray, wxyz: Sequence[float] | np.ndarray) -> Any:
        p = self.t["geometry_msgs/msg/Point"](x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))
        return self.t["geometry_msgs/msg/Pose"](position=p, orientation=self.quat(wxyz))

    def transform(self, ns: int, parent: str, child: str, xyz: Sequence[float] | np.ndarray, wxyz: Sequence[float] | np.ndarray) -> Any:
        tr = self.t["geometry_msgs/msg/Transform"](translation=self.vec(*xyz), rotation=self.quat(wxyz))
        return self.t["geometry_msgs/msg/TransformStamped"](header=self.header(ns, parent), child_frame_id=child, transform=tr)

    def tf(self, transforms: list[Any]) -> Any:
        return self.t[TF_MESSAGE](transforms=transforms)

    def odometry(self, ns: int, xyz: Sequence[float], wxyz: Sequence[float], v: Sequence[float], w: Sequence[float]) -> Any:
        cov = np.zeros(36, dtype=np.float64)
        pose = self.t["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(xyz, wxyz), covariance=cov)
        twist = self.t["geometry_msgs/msg/Twist"](linear=self.vec(*v), angular=self.vec(*w))
        twc = self.t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov.copy())
        return self.t[ODOMETRY](header=self.header(ns, WORLD_FRAME), child_frame_id=EGO_FRAME, pose=pose, twist=twc)

    def compressed(self, ns: int, frame: str, data: bytes) -> Any:
        return self.t[COMPRESSED_IMAGE](header=self.header(ns, frame), format="jpeg", data=np.frombuffer(data, dtype=np.uint8))

    def raw(self, ns: int, frame: str, bgr: np.ndarray) -> Any:
        h, w = bgr.shape[:2]
        return self.t[IMAGE](
            header=self.header(ns, frame), height=h, width=w, encoding="bgr8", is_bigendian=0, step=w * 3,
            data=np.ascontiguousarray(bgr).reshape(-1),
        )

    def camera_info(self, ns: int, frame: str, width: int, height: int, k: np.ndarray, d: np.ndarray) -> Any:
        p = np.zeros((3, 4))
        p[:, :3] = k
        roi = self.t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        arrays = {
            "d": np.asarray(d, dtype=np.float64), "k": np.asarray(k, dtype=np.float64).reshape(-1),
            "r": np.eye(3).reshape(-1), "p": p.reshape(-1),
        }
        if not self.ros2:
            arrays = {key.upper(): val for key, val in arrays.items()}
        return self.t[CAMERA_INFO](
            header=self.header(ns, frame), height=height, width=width, distortion_model="plumb_bob",
            binning_x=0, binning_y=0, roi=roi, **arrays,
        )

    def detections(self, ns: int, boxes: np.ndarray, names: Sequence[str], ids: Sequence[str]) -> Any:
        dets = []
        for box, name, tid in zip(boxes, names, ids):
            x, y, z, length, width, height, yaw = (float(v) for v in box)
            hyp = self.t["vision_msgs/msg/ObjectHypothesis"](class_id=str(name), score=1.0)
            hwp = self.t["vision_msgs/msg/ObjectHypothesisWithPose"](
                hypothesis=hyp,
                pose=self.t["geometry_msgs/msg/PoseWithCovariance"](
                    pose=self.pose((x, y, z), _yaw_wxyz(yaw)), covariance=np.zeros(36)
                ),
            )
            bbox = self.t["vision_msgs/msg/BoundingBox3D"](center=self.pose((x, y, z), _yaw_wxyz(yaw)), size=self.vec(length, width, height))
            dets.append(self.t["vision_msgs/msg/Detection3D"](header=self.header(ns, EGO_FRAME), results=[hwp], bbox=bbox, id=str(tid)))
        return self.t[DETECTION_3D_ARRAY](header=self.header(ns, EGO_FRAME), detections=dets)


def _yaw_wxyz(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0))


def _odometry_samples(log: Any, hz: float) -> list[tuple[int, np.ndarray, float, float]]:
    """(t ns, (x, y, heading), speed, yaw rate) at ``hz`` over the log, from the 10 Hz simulation."""
    from d3moe_logs.synth.traffic import SIM_DT_S

    ego = log.ego
    t0_ns = int(ego.timestamps_us[0]) * 1000
    sim = np.asarray(ego.sim_pose, dtype=np.float64)
    n = len(sim)
    sim_t = np.arange(n) * SIM_DT_S
    heading = np.unwrap(sim[:, 2])
    yaw_rate = np.asarray(ego.sim_speed_mps) * np.asarray(ego.sim_curvature)
    step_ns = int(round(1e9 / hz))
    duration_ns = int(round(sim_t[-1] * 1e9))
    out = []
    for t_rel in range(0, duration_ns + 1, step_ns):
        ts = t_rel / 1e9
        k = ts / SIM_DT_S
        if abs(k - round(k)) < 1e-9:  # on a simulation step: its values exactly
            i = int(round(k))
            pose = np.array([sim[i, 0], sim[i, 1], sim[i, 2]])
            out.append((t0_ns + t_rel, pose, float(ego.sim_speed_mps[i]), float(yaw_rate[i])))
            continue
        x = float(np.interp(ts, sim_t, sim[:, 0]))
        y = float(np.interp(ts, sim_t, sim[:, 1]))
        h = float(wrap_angle(np.interp(ts, sim_t, heading)))
        out.append((t0_ns + t_rel, np.array([x, y, h]), float(np.interp(ts, sim_t, ego.sim_speed_mps)), float(np.interp(ts, sim_t, yaw_rate))))
    return out


def synth_messages(
    log: Any, cameras: Sequence[str], builder: _Builder, opts: SynthBagOptions
) -> Iterator[tuple[str, str, int, Any]]:
    """(topic, type, log time ns, message) of one synthetic log, in time order. Renders lazily."""
    ego = log.ego
    frame_ns = [int(t) * 1000 for t in ego.timestamps_us]
    t0 = frame_ns[0]
    statics = []
    for cam in cameras:
        cal = log.calibrations[cam]
        m = np.asarray(cal.ego_from_camera)
        statics.append(builder.transform(t0, EGO_FRAME, cam, m[:3, 3], matrix_to_quat_wxyz(m[:3, :3])))
    yield TF_STATIC_TOPIC, TF_MESSAGE, t0, builder.tf(statics)
    odo = _odometry_samples(log, float(opts.odometry_hz))
    fi = 0
    for t, (x, y, h), speed, yaw_rate in odo:
        while fi < len(frame_ns) and frame_ns[fi] < t:
            yield from _frame_messages(log, fi, frame_ns[fi], cameras, builder, opts)
            fi += 1
        wxyz = _yaw_wxyz(h)
        yield ODOM_TOPIC, ODOMETRY, t, builder.odometry(t, (x, y, 0.0), wxyz, (speed, 0.0, 0.0), (0.0, 0.0, yaw_rate))
        yield TF_TOPIC, TF_MESSAGE, t, builder.tf([builder.transform(t, WORLD_FRAME, EGO_FRAME, (x, y, 0.0), wxyz)])
    while fi < len(frame_ns):
        yield from _frame_messages(log, fi, frame_ns[fi], cameras, builder, opts)
        fi += 1


def _frame_messages(
    log: Any, i: int, t: int, cameras: Sequence[str], builder: _Builder, opts: SynthBagOptions
) -> Iterator[tuple[str, str, int, Any]]:
    for cam in cameras:
        cal = log.calibrations[cam]
        yield info_topic(cam), CAMERA_INFO, t, builder.camera_info(t, cam, cal.width, cal.height, cal.intrinsic, cal.distortion)
        img = log.render(i, cam)
        if opts.raw_images:
            yield image_topic(cam, raw=True), IMAGE, t, builder.raw(t, cam, img)
        else:
            yield image_topic(cam, raw=False), COMPRESSED_IMAGE, t, builder.compressed(t, cam, encode_jpeg(img, opts.jpeg_quality))
    a = log.agents(i)
    yield DETECTIONS_TOPIC, DETECTION_3D_ARRAY, t, builder.detections(t, a.boxes, a.names, a.track_tokens)


def write_synth_bag(
    output: str | Path,
    log: Any,
    *,
    cameras: Sequence[str],
    options: SynthBagOptions | None = None,
    progress: Callable[[int], None] | None = None,
) -> SynthBagReport:
    """Write one synthetic log (``d3moe_logs.synth.generate_log``) as a ROS bag at ``output``.

    ROS1: ``output`` is a ``.bag`` file; ROS2: a folder. It must not exist; it appears only when complete.
    ``progress`` is called with 1 per keyframe written.
    """
    opts = options or SynthBagOptions()
    out = Path(output)
    if out.exists():
        raise ConfigError(f"{out} exists already; remove it or choose another path")
    if not opts.ros2 and out.suffix != ".bag":
        raise ConfigError(f"{out}: a ROS1 bag must end in .bag (or pass --ros2 for a bag folder)")
    out.parent.mkdir(parents=True, exist_ok=True)
    store = typestore(opts.ros2)
    builder = _Builder(store, opts.ros2)
    tmp_dir = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    tmp = tmp_dir / out.name
    counts = {"messages": 0, "images": 0}
    frames_done = 0
    try:
        with _open_writer(tmp, opts) as (add, write):
            conns: dict[str, Any] = {}
            for topic, msgtype, t, msg in synth_messages(log, cameras, builder, opts):
                if topic not in conns:
                    conns[topic] = add(topic, msgtype, store, latched=topic == TF_STATIC_TOPIC)
                data = store.serialize_cdr(msg, msgtype) if opts.ros2 else store.serialize_ros1(msg, msgtype)
                write(conns[topic], t, data)
                counts["messages"] += 1
                if msgtype in (COMPRESSED_IMAGE, IMAGE):
                    counts["images"] += 1
                if topic == DETECTIONS_TOPIC:
                    frames_done += 1
                    if progress is not None:
                        progress(1)
        tmp.rename(out)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) if out.is_dir() else out.stat().st_size
    return SynthBagReport(str(out), 2 if opts.ros2 else 1, frames_done, counts["images"], counts["messages"], size)


class _open_writer:  # noqa: N801 - used as a context manager like open()
    """rosbags' ROS1 or ROS2 writer behind two callables: ``add(topic, type, store, latched)`` and ``write``."""

    def __init__(self, path: Path, opts: SynthBagOptions) -> None:
        self.path = path
        self.opts = opts
        self.w: Any = None

    def __enter__(self) -> tuple[Callable[..., Any], Callable[[Any, int, bytes], None]]:
        if self.opts.ros2:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if self.opts.storage == "mcap" else StoragePlugin.SQLITE3
            self.w = Writer(self.path, version=Writer.VERSION_LATEST, storage_plugin=plugin)
            self.w.open()

            def add2(topic: str, msgtype: str, store: Any, latched: bool = False) -> Any:
                return self.w.add_connection(topic, msgtype, typestore=store)

            return add2, self.w.write
        from rosbags.rosbag1 import Writer as Writer1

        self.w = Writer1(self.path)
        if self.opts.compression != "none":
            self.w.set_compression(getattr(Writer1.CompressionFormat, self.opts.compression.upper()))
        self.w.open()

        def add1(topic: str, msgtype: str, store: Any, latched: bool = False) -> Any:
            return self.w.add_connection(topic, msgtype, typestore=store, callerid="/d3moe_synth", latching=int(latched))

        return add1, self.w.write

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.w.close()
        else:
            try:
                self.w.close()
            except Exception:  # the partial bag is deleted anyway
                pass
