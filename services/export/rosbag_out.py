"""``sarbot export rosbag IN.mcap -o DIR``: our sensor streams as a ROS 2 bag (``rosbags``, CDR).

Each key becomes the topic ``/`` + key with ``-`` as ``_`` (ROS names allow no hyphen).

| sarbot | ROS 2 |
|---|---|
| PointCloud | ``sensor_msgs/msg/PointCloud2`` (x, y, z, intensity FLOAT32, point_step 16) |
| CompressedImage | ``sensor_msgs/msg/CompressedImage`` |
| LaserScan | ``sensor_msgs/msg/LaserScan`` |
| Odometry | ``nav_msgs/msg/Odometry`` (site → base) and ``/tf`` (``tf2_msgs/msg/TFMessage``) |
| Calibration | ``/tf_static`` (base → sensors) |

Perception outputs and stats have no standard ROS 2 message and are left out (counted).
Bag time is the recorder's ``log_time``; header stamps are the messages' own.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from common.messages import Calibration, CompressedImage, LaserScan, Message, Odometry, PointCloud
from services.export.foxglove_out import ExportStats
from services.export.scene import (
    BASE,
    SITE,
    Transform,
    calibration_transforms,
    decoded,
    odom_transform,
    sensor_frames,
)

TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)
T = TYPESTORE.types
FLOAT32 = 7  # sensor_msgs/msg/PointField.FLOAT32
STORAGE = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}


def ros_topic(key: str) -> str:
    return "/" + key.strip("/").replace("-", "_")


def _time(seconds: float) -> Any:
    sec = int(np.floor(seconds))
    nanosec = min(999_999_999, int(round((seconds - sec) * 1e9)))
    return T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def _header(seconds: float, frame_id: str) -> Any:
    return T["std_msgs/msg/Header"](stamp=_time(seconds), frame_id=frame_id)


def _tf(t: Transform, seconds: float) -> Any:
    g = T
    return g["geometry_msgs/msg/TransformStamped"](
        header=_header(seconds, t.parent), child_frame_id=t.child,
        transform=g["geometry_msgs/msg/Transform"](
            translation=g["geometry_msgs/msg/Vector3"](x=t.translation[0], y=t.translation[1],
                                                       z=t.translation[2]),
            rotation=g["geometry_msgs/msg/Quaternion"](x=t.rotation[0], y=t.rotation[1], z=t.rotation[2],
                                                       w=t.rotation[3])))


def _odometry(msg: Odometry) -> Any:
    g, t = T, odom_transform(msg)
    pose = g["geometry_msgs/msg/Pose"](
        position=g["geometry_msgs/msg/Point"](x=msg.x, y=msg.y, z=msg.z),
        orientation=g["geometry_msgs/msg/Quaternion"](x=t.rotation[0], y=t.rotation[1], z=t.rotation[2],
                                                      w=t.rotation[3]))
    zero = g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    twist = g["geometry_msgs/msg/Twist"](
        linear=g["geometry_msgs/msg/Vector3"](x=msg.v_forward or 0.0, y=0.0, z=0.0),
        angular=g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=msg.yaw_rate or 0.0) if msg.yaw_rate else zero)
    cov = np.zeros(36, dtype=np.float64)
    return g["nav_msgs/msg/Odometry"](
        header=_header(msg.header.stamp, SITE), child_frame_id=BASE,
        pose=g["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
        twist=g["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov.copy()))


def convert(key: str, msg: Message, frames: Any) -> list[tuple[str, str, Any]]:
    """(topic, ROS type, message) for one sarbot message; [] for a kind with no ROS 2 counterpart."""
    h, g = msg.header, T
    if isinstance(msg, PointCloud):
        pts = np.ascontiguousarray(msg.points, dtype="<f4")
        fields = [g["sensor_msgs/msg/PointField"](name=n, offset=4 * i, datatype=FLOAT32, count=1)
                  for i, n in enumerate(("x", "y", "z", "intensity"))]
        return [(ros_topic(key), "sensor_msgs/msg/PointCloud2", g["sensor_msgs/msg/PointCloud2"](
            header=_header(h.stamp, h.frame_id), height=1, width=len(pts), fields=fields, is_bigendian=False,
            point_step=16, row_step=16 * len(pts), data=pts.view(np.uint8).reshape(-1), is_dense=False))]
    if isinstance(msg, CompressedImage):
        return [(ros_topic(key), "sensor_msgs/msg/CompressedImage", g["sensor_msgs/msg/CompressedImage"](
            header=_header(h.stamp, h.frame_id), format=msg.format,
            data=np.frombuffer(msg.data, dtype=np.uint8)))]
    if isinstance(msg, LaserScan):
        n = len(msg.ranges)
        return [(ros_topic(key), "sensor_msgs/msg/LaserScan", g["sensor_msgs/msg/LaserScan"](
            header=_header(h.stamp, h.frame_id), angle_min=msg.angle_min,
            angle_max=msg.angle_min + msg.angle_increment * max(n - 1, 0),
            angle_increment=msg.angle_increment,
            time_increment=0.0, scan_time=0.0, range_min=msg.range_min, range_max=msg.range_max,
            ranges=np.asarray(msg.ranges, dtype=np.float32), intensities=np.zeros(0, dtype=np.float32)))]
    if isinstance(msg, Odometry):
        tf = g["tf2_msgs/msg/TFMessage"](transforms=[_tf(odom_transform(msg), h.stamp)])
        return [(ros_topic(key), "nav_msgs/msg/Odometry", _odometry(msg)),
                ("/tf", "tf2_msgs/msg/TFMessage", tf)]
    if isinstance(msg, Calibration):
        static = [_tf(t, h.stamp) for t in calibration_transforms(msg, frames)]
        tf = g["tf2_msgs/msg/TFMessage"](transforms=static)
        return [("/tf_static", "tf2_msgs/msg/TFMessage", tf)]
    return []


def export_rosbag(files: list[Path], output: Path, storage: str = "sqlite3") -> ExportStats:
    """Write ``files`` as a rosbag2 folder (``storage`` sqlite3 or mcap, CDR serialization)."""
    if storage not in STORAGE:
        raise ValueError(f"storage must be one of {', '.join(STORAGE)}")
    stats = ExportStats()
    frames = sensor_frames(files)
    connections: dict[str, Any] = {}
    with Writer(output, version=9, storage_plugin=STORAGE[storage]) as writer:
        for item, msg in decoded(files):
            converted = convert(item.key, msg, frames)
            if not converted:
                stats.skipped[item.kind] += 1
            for topic, msgtype, ros in converted:
                conn = connections.get(topic)
                if conn is None:
                    conn = connections[topic] = writer.add_connection(topic, msgtype, typestore=TYPESTORE)
                writer.write(conn, item.log_time, TYPESTORE.serialize_cdr(ros, msgtype))
                stats.written[topic] += 1
    return stats
