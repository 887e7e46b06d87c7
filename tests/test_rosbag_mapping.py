"""The pure half of the ROS converter, without any bag: detection rules, poses, tf, header parsing, commands."""

from __future__ import annotations

import math
from types import SimpleNamespace as NS

import numpy as np
import pytest

pytest.importorskip("rosbags")

from d3moe_converters.rosbag import mapping as m  # noqa: E402
from d3moe_converters.rosbag.detect import (  # noqa: E402
    camera_name,
    choose_agents,
    choose_cameras,
    choose_odometry,
    choose_tf_frames,
    namespace,
)
from d3moe_converters.rosbag.poses import PoseTrack, TfTree  # noqa: E402
from d3moe_converters.rosbag.rostypes import STANDARD_MD5, ros1_schema_name  # noqa: E402
from d3moe_logs.errors import ConfigError, SourceError  # noqa: E402
from d3moe_logs.geometry import quat_wxyz_yaw, yaw_to_quat_wxyz  # noqa: E402

CI = "sensor_msgs/msg/CameraInfo"
CIMG = "sensor_msgs/msg/CompressedImage"
IMG = "sensor_msgs/msg/Image"
ODOM = "nav_msgs/msg/Odometry"


def test_namespaces_and_names() -> None:
    assert namespace("/cam/front/image_raw/compressed") == "/cam/front"
    assert namespace("/cam/front/camera_info") == "/cam/front"
    assert camera_name("/sensors/CAM_L0/image/compressed") == "CAM_L0"
    assert camera_name("/cam/front/image_raw") == "cam_front"
    assert ros1_schema_name("nav_msgs/msg/Odometry") == "nav_msgs/Odometry"


def test_cameras_pair_with_camera_info_and_prefer_compressed() -> None:
    types = {
        "/cam/front/image_raw": IMG,
        "/cam/front/image_raw/compressed": CIMG,
        "/cam/front/camera_info": CI,
        "/cam/back/image_raw": IMG,
        "/cam/back/camera_info": CI,
        "/cam/side/image_raw": IMG,
    }
    cams, notes = choose_cameras(types)
    assert [(c.name, c.topic, c.info_topic) for c in cams] == [
        ("cam_front", "/cam/front/image_raw/compressed", "/cam/front/camera_info"),  # "front": the reference
        ("cam_back", "/cam/back/image_raw", "/cam/back/camera_info"),
        ("cam_side", "/cam/side/image_raw", None),
    ]
    assert any("/cam/front/image_raw" in n for n in notes) and any("cam_side" in n for n in notes)
    cams, _ = choose_cameras(types, requested=[("/cam/side/image_raw", "CAM_F0")], info_topics=["/cam/back/camera_info"])
    assert [(c.name, c.info_topic) for c in cams] == [("CAM_F0", "/cam/back/camera_info")]
    with pytest.raises(ConfigError, match="no such topic"):
        choose_cameras(types, requested=[("/nope", None)])
    with pytest.raises(ConfigError, match="not an image topic"):
        choose_cameras(types, requested=[("/cam/back/camera_info", None)])


def test_ambiguous_sources_are_errors_listing_candidates() -> None:
    types = {"/odom": ODOM, "/gps/odom": ODOM, "/det": "vision_msgs/msg/Detection3DArray", "/obj": "derived_object_msgs/msg/ObjectArray"}
    with pytest.raises(SourceError, match=r"/gps/odom, /odom.*--odometry"):
        choose_odometry(types, None)
    assert choose_odometry(types, "/odom") == "/odom"
    with pytest.raises(SourceError, match=r"/det, /obj.*--agents"):
        choose_agents(types, None)
    tree = TfTree()
    tree.add("map", "a", 0, (0, 0, 0), (1, 0, 0, 0), static=False)
    tree.add("odom", "b", 0, (0, 0, 0), (1, 0, 0, 0), static=False)
    with pytest.raises(SourceError, match=r"several roots \(map, odom\)"):
        choose_tf_frames(tree, None)


def test_tf_ego_found_by_name_through_a_chain() -> None:
    tree = TfTree()
    for i, t in enumerate((0, 100_000_000, 200_000_000)):
        tree.add("map", "odom", t, (10.0, 0, 0), (1, 0, 0, 0), static=False)
        tree.add("odom", "base_link", t, (float(i), 0, 0), yaw_to_quat_wxyz(0.1 * i), static=False)
    tree.add("base_link", "camera", 0, (1.5, 0, 1.2), (1, 0, 0, 0), static=True)
    assert choose_tf_frames(tree, None) == ("map", "base_link")
    track = tree.chain_track("map", "base_link")
    p, q = track.at(150_000_000)
    assert p[0] == pytest.approx(11.5) and quat_wxyz_yaw(q) == pytest.approx(0.15)
    mount = tree.lookup("base_link", "camera", 50_000_000)
    assert mount is not None and mount[0, 3] == pytest.approx(1.5)
    assert tree.lookup("base_link", "nowhere", 0) is None


def test_pose_track_interpolates_translation_linearly_and_rotation_by_slerp() -> None:
    q0, q1 = yaw_to_quat_wxyz(0.2), -yaw_to_quat_wxyz(1.0)  # the second in the other hemisphere
    tr = PoseTrack.from_samples([0, 1_000_000_000], np.array([[0.0, 0, 0], [2.0, 4.0, 0]]), np.array([q0, q1]))
    p, q = tr.at(250_000_000)
    np.testing.assert_allclose(p, [0.5, 1.0, 0.0])
    assert quat_wxyz_yaw(q) == pytest.approx(0.2 + 0.25 * 0.8)
    assert tr.covers(0) and not tr.covers(-1)


def test_header_parsing_matches_rosbags_for_ros1_and_cdr() -> None:
    from rosbags.typesys import Stores, get_typestore

    for store, ser in ((get_typestore(Stores.ROS1_NOETIC), "serialize_ros1"), (get_typestore(Stores.LATEST), "serialize_cdr")):
        t = store.types
        stamp = t["builtin_interfaces/msg/Time"](sec=1_700_000_000, nanosec=123_456_789)
        hdr = t["std_msgs/msg/Header"](seq=7, stamp=stamp, frame_id="/cam0") if ser == "serialize_ros1" else t["std_msgs/msg/Header"](stamp=stamp, frame_id="cam0")
        msg = t[CIMG](header=hdr, format="jpeg", data=np.frombuffer(b"\xff\xd8abc", np.uint8))
        raw = bytes(getattr(store, ser)(msg, CIMG))
        assert m.header_from_raw(raw, 1 if ser == "serialize_ros1" else 2) == (1_700_000_000_123_456_789, "cam0")


@pytest.mark.parametrize("frame_id", ["", "c", "cam0", "camera_front"])  # every alignment of what follows
@pytest.mark.parametrize("fmt", ["", "jpeg", "png", "rgb8; jpeg compressed bgr8"])
def test_compressed_image_read_raw_matches_rosbags(frame_id: str, fmt: str) -> None:
    from rosbags.typesys import Stores, get_typestore

    for store, ser, version in ((get_typestore(Stores.ROS1_NOETIC), "serialize_ros1", 1), (get_typestore(Stores.LATEST), "serialize_cdr", 2)):
        t = store.types
        stamp = t["builtin_interfaces/msg/Time"](sec=5, nanosec=6)
        hdr = t["std_msgs/msg/Header"](seq=1, stamp=stamp, frame_id=frame_id) if version == 1 else t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)
        for payload in (b"", b"\xff\xd8\xff\xe0jfif", b"\x89PNG\r\n\x1a\n" + bytes(range(200))):
            msg = t[CIMG](header=hdr, format=fmt, data=np.frombuffer(payload, np.uint8))
            raw = bytes(getattr(store, ser)(msg, CIMG))
            assert m.compressed_image_from_raw(raw, version) == m.compressed_image(getattr(store, ser.replace("serialize", "deserialize"))(raw, CIMG))
            with pytest.raises(SourceError):
                m.compressed_image_from_raw(raw[:-1] if payload else raw[: len(raw) - 5], version)


def _stores() -> list[tuple[object, str, str, int]]:
    """(typestore with tf2_msgs, serializer, deserializer, ROS version) for ROS1 and ROS2."""
    from d3moe_converters.rosbag.synth import typestore

    return [(typestore(False), "serialize_ros1", "deserialize_ros1", 1), (typestore(True), "serialize_cdr", "deserialize_cdr", 2)]


def test_standard_md5sums_are_rosbags_own() -> None:
    from rosbags.typesys import get_types_from_msg

    store = _stores()[0][0]
    store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms\n", "tf/msg/tfMessage"))  # type: ignore[attr-defined]
    for msgtype, md5 in STANDARD_MD5.items():
        assert store.generate_msgdef(msgtype, ros_version=1)[1] == md5, msgtype  # type: ignore[attr-defined]


def _header(t: dict, version: int, frame: str, sec: int = 1_700_000_000, nsec: int = 5) -> object:
    stamp = t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    if version == 1:
        return t["std_msgs/msg/Header"](seq=3, stamp=stamp, frame_id=frame)
    return t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)


@pytest.mark.parametrize("frame", ["", "m", "map", "/odom", "world_frame"])  # every alignment of what follows
@pytest.mark.parametrize("child", ["", "b", "base", "base_link"])
def test_odometry_and_tf_read_raw_match_rosbags(frame: str, child: str) -> None:
    rng = np.random.default_rng(len(frame) * 7 + len(child))
    for store, ser, deser, version in _stores():
        t = store.types  # type: ignore[attr-defined]
        g = "geometry_msgs/msg/"

        def vec(a: np.ndarray, t: dict = t) -> object:
            return t["geometry_msgs/msg/Vector3"](x=a[0], y=a[1], z=a[2])

        pose = t[g + "Pose"](position=t[g + "Point"](x=1.5, y=-2.25, z=0.125),
                             orientation=t[g + "Quaternion"](x=0.1, y=0.2, z=0.3, w=0.9))  # fmt: skip
        odom = t[ODOM](
            header=_header(t, version, frame),
            child_frame_id=child,
            pose=t[g + "PoseWithCovariance"](pose=pose, covariance=rng.normal(size=36)),
            twist=t[g + "TwistWithCovariance"](twist=t[g + "Twist"](linear=vec(rng.normal(size=3)), angular=vec(rng.normal(size=3))),
                                               covariance=rng.normal(size=36)),  # fmt: skip
        )
        raw = bytes(getattr(store, ser)(odom, ODOM))
        assert m.odometry_sample_from_raw(raw, version) == m.odometry_sample(getattr(store, deser)(raw, ODOM))
        for broken in (raw[:-8], raw + bytes(8)):
            with pytest.raises(SourceError):
                m.odometry_sample_from_raw(broken, version)
        tfs = [
            t[g + "TransformStamped"](
                header=_header(t, version, frame + "x" * k, nsec=k),
                child_frame_id=child + "y" * (2 * k),
                transform=t[g + "Transform"](translation=vec(rng.normal(size=3)), rotation=t[g + "Quaternion"](*rng.normal(size=4))),
            )
            for k in range(4)
        ]
        for n in (0, 1, 4):
            msg = t["tf2_msgs/msg/TFMessage"](transforms=tfs[:n])
            raw = bytes(getattr(store, ser)(msg, "tf2_msgs/msg/TFMessage"))
            assert m.tf_samples_from_raw(raw, version) == m.tf_samples(getattr(store, deser)(raw, "tf2_msgs/msg/TFMessage"))
            if n:
                with pytest.raises(SourceError):
                    m.tf_samples_from_raw(raw[:-8], version)


def _straight_then_turn(turn: float) -> PoseTrack:
    """A path 10 m straight along x, then a quarter circle of radius 15 m to the left (turn > 0) or right."""
    pts, yaws = [], []
    for s in np.arange(0.0, 60.0, 0.5):
        if s <= 10:
            pts.append((s, 0.0, 0.0))
            yaws.append(0.0)
        else:
            a = min((s - 10) / 15.0, math.pi / 2)
            pts.append((10 + 15 * math.sin(a), math.copysign(15 * (1 - math.cos(a)), turn), 0.0))
            yaws.append(math.copysign(a, turn))
    times = (np.arange(len(pts)) * 50_000_000).astype(np.int64)
    return PoseTrack.from_samples(times, np.array(pts), np.array([yaw_to_quat_wxyz(y) for y in yaws]))


@pytest.mark.parametrize("frame", ["", "b", "base", "base_link"])  # every alignment of what follows
@pytest.mark.parametrize("n_dets", [0, 1, 3])
def test_detections_read_raw_match_rosbags(frame: str, n_dets: int) -> None:
    """vision_msgs 4.x Detection3DArray read raw, against rosbags' decoding, ROS1 and CDR: several
    detections and results (ties: the first of the highest scores), ids of every length, no id."""
    det_type = "vision_msgs/msg/Detection3DArray"
    rng = np.random.default_rng(len(frame) * 5 + n_dets)
    for store, ser, deser, version in _stores():
        t = store.types  # type: ignore[attr-defined]
        g, v = "geometry_msgs/msg/", "vision_msgs/msg/"

        def pose(a: np.ndarray, t: dict = t, g: str = g) -> object:
            return t[g + "Pose"](position=t[g + "Point"](x=a[0], y=a[1], z=a[2]),
                                 orientation=t[g + "Quaternion"](x=a[3], y=a[4], z=a[5], w=a[6]))  # fmt: skip

        dets = []
        for i in range(n_dets):
            results = [
                t[v + "ObjectHypothesisWithPose"](
                    hypothesis=t[v + "ObjectHypothesis"](class_id=label, score=score),
                    pose=t[g + "PoseWithCovariance"](pose=pose(rng.normal(size=7)), covariance=rng.normal(size=36)),
                )
                for label, score in [("car", 0.5), ("pedestrian", 0.9), ("bicycle", 0.9)][: i + 1]
            ]
            bbox = t[v + "BoundingBox3D"](center=pose(rng.normal(size=7)), size=t[g + "Vector3"](x=4.5, y=1.9, z=1.6))
            dets.append(t[v + "Detection3D"](header=_header(t, version, frame * i), results=results, bbox=bbox, id="t" * i))
        msg = t[det_type](header=_header(t, version, frame), detections=dets)
        raw = bytes(getattr(store, ser)(msg, det_type))
        want = m.detections(getattr(store, deser)(raw, det_type), det_type)
        got = m.detections_from_raw(raw, version)
        assert m.same_detections(got, want), version
        assert got.names[2:3] in ((), ("pedestrian",))  # (0.9 twice: the first is kept)
        for bad in (raw[:-1], raw + b"\x00" * 9):
            with pytest.raises(SourceError, match="not a vision_msgs 4.x Detection3DArray"):
                m.detections_from_raw(bad, version)


def test_driving_command_follows_navsims_rule() -> None:
    assert m.driving_command(_straight_then_turn(+1), 0) == (1, 0, 0, 0)
    assert m.driving_command(_straight_then_turn(-1), 0) == (0, 0, 1, 0)
    straight = PoseTrack.from_samples([0, 10**9], np.array([[0.0, 0, 0], [30.0, 1.0, 0]]), np.array([[1.0, 0, 0, 0]] * 2))
    assert m.driving_command(straight, 0) == (0, 1, 0, 0)
    assert m.driving_command(straight, 10**9) == (0, 0, 0, 1)  # no future: unknown


def test_ego_state_from_twist_is_body_frame() -> None:
    """Circular motion at 10 m/s, yaw rate 0.5 rad/s: a_y = v * omega, in the ego frame."""
    ts = np.arange(0, 21) * 100_000_000
    yaw = 0.5 * ts / 1e9
    r = 20.0
    pts = np.stack([r * np.sin(yaw), r * (1 - np.cos(yaw)), np.zeros_like(yaw)], axis=1)
    samples = [
        m.OdomSample(int(t), "odom", "base_link", tuple(p), tuple(yaw_to_quat_wxyz(y)), (10.0, 0.0, 0.0), (0.0, 0.0, 0.5))
        for t, p, y in zip(ts, pts, yaw)
    ]
    track, twist = m.pose_track(samples), m.twist_track(samples)
    ego = m.ego_state_at(track, 1_000_000_000, log_name="x", twist=twist)
    assert ego.velocity_mps == pytest.approx((10.0, 0.0))
    assert ego.acceleration_mps2 == pytest.approx((0.0, 5.0))
    fd = m.ego_state_at(track, 1_000_000_000, log_name="x")  # finite differences of the poses
    assert fd.velocity_mps[0] == pytest.approx(10.0, rel=1e-2) and fd.acceleration_mps2[1] == pytest.approx(5.0, rel=2e-2)


def test_detections_into_ego_frame() -> None:
    def det(cls: str, x: float, yaw: float) -> NS:
        c = NS(position=NS(x=x, y=0.0, z=0.5), orientation=NS(w=math.cos(yaw / 2), x=0.0, y=0.0, z=math.sin(yaw / 2)))
        return NS(results=[NS(hypothesis=NS(class_id=cls, score=0.9))], bbox=NS(center=c, size=NS(x=4.0, y=2.0, z=1.5)), id="t1")

    msg = NS(header=NS(stamp=NS(sec=1, nanosec=0), frame_id="lidar"), detections=[det("car", 10.0, 0.3), det("person", 2.0, 0.0)])
    d = m.detections(msg, "vision_msgs/msg/Detection3DArray")
    assert d.names == ("vehicle", "pedestrian") and d.frame_id == "lidar"
    ego_from_lidar = np.eye(4)
    ego_from_lidar[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # lidar yawed +90 deg
    ego_from_lidar[0, 3] = 1.0
    agents = m.agents_in_ego(d, ego_from_lidar, 5)
    np.testing.assert_allclose(agents.boxes[0, :3], [1.0, 10.0, 0.5], atol=1e-12)
    assert agents.boxes[0, 6] == pytest.approx(0.3 + math.pi / 2)


def test_calibration_bytes_equal_the_message() -> None:
    """The ROS calibration, its fields but the timestamp cached, is the message's own serialization."""
    from d3moe_converters.rosbag.convert import _calibration, _calibration_bytes

    cal = m.Intrinsics("cam0", 640, 0, "plumb_bob", (-0.1, 0.01, 0.0, 0.0, 0.0),
                       (500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0),
                       (500.0, 0.0, 320.0, 0.0, 0.0, 500.0, 240.0, 0.0, 0.0, 0.0, 1.0, 0.0))  # fmt: skip
    for t in (0, 5, 1_700_000_000_123_456_789):
        for c in (cal, None):
            assert _calibration_bytes(t, "CAM", c, 640, 480) == _calibration(t, "CAM", c, 640, 480).SerializeToString()
