"""ROS message type names and topic conventions the converter knows, defined once.

Type names are in rosbags' normalised form (``pkg/msg/Name``) for ROS1 and ROS2 alike; the ROS1 MCAP
schema name drops the ``msg`` part (``pkg/Name``), as the MCAP ``ros1`` profile expects.
"""

from __future__ import annotations

from typing import Final

ODOMETRY: Final = "nav_msgs/msg/Odometry"
TF_TYPES: Final = frozenset({"tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"})
COMPRESSED_IMAGE: Final = "sensor_msgs/msg/CompressedImage"
IMAGE: Final = "sensor_msgs/msg/Image"
IMAGE_TYPES: Final = frozenset({COMPRESSED_IMAGE, IMAGE})
CAMERA_INFO: Final = "sensor_msgs/msg/CameraInfo"
DETECTION_3D_ARRAY: Final = "vision_msgs/msg/Detection3DArray"
OBJECT_ARRAY: Final = "derived_object_msgs/msg/ObjectArray"
DETECTION_TYPES: Final = frozenset({DETECTION_3D_ARRAY, OBJECT_ARRAY})

# ROS1 md5sums of the standard definitions of the types the converter reads raw (odometry and tf; the values
# rosbags computes from the Noetic definitions, checked by test_standard_md5sums_are_rosbags_own).
STANDARD_MD5: Final = {
    ODOMETRY: "cd5e73d190d741a2f92e81eda573aca7",
    "tf2_msgs/msg/TFMessage": "94810edda583a504dfda3829e70d7eec",
    "tf/msg/tfMessage": "94810edda583a504dfda3829e70d7eec",
}

# The MCAP schema and message encodings of pass-through channels (MCAP well-known encodings).
ROS1_SCHEMA_ENCODING: Final = "ros1msg"
ROS1_MESSAGE_ENCODING: Final = "ros1"
ROS2_MSG_SCHEMA_ENCODING: Final = "ros2msg"
ROS2_IDL_SCHEMA_ENCODING: Final = "ros2idl"
ROS2_MESSAGE_ENCODING: Final = "cdr"

# Frame names that name the vehicle body in common ROS stacks (REP-105 and driving datasets); used to pick
# the ego frame out of a tf tree when --tf is not given.
EGO_FRAME_NAMES: Final = ("base_link", "base_footprint", "ego", "ego_vehicle", "vehicle", "rear_axle", "base")


def ros1_schema_name(msgtype: str) -> str:
    """``pkg/msg/Name`` -> ``pkg/Name`` (ROS1's own spelling, used as the MCAP ros1msg schema name)."""
    parts = msgtype.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return f"{parts[0]}/{parts[2]}"
    return msgtype


def is_static_tf_topic(topic: str) -> bool:
    return topic.rstrip("/").endswith("tf_static")


def clean_frame(frame_id: str) -> str:
    """tf frame ids without the leading slash ROS1 tf allowed (``/world`` and ``world`` are one frame)."""
    return frame_id.strip().lstrip("/")
