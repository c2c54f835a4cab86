"""ROS 2 bags (rosbag2: sqlite3 or MCAP storage, CDR) as sarbot messages, read with ``rosbags``.

What is read, and into which kind:

- ``sensor_msgs/msg/PointCloud2`` → PointCloud (x, y, z, and intensity if present; any
  offsets and numeric types; non-finite points dropped);
- ``sensor_msgs/msg/Image`` → CompressedImage (``rgb8``, ``bgr8``, ``mono8``, ``mono16``,
  encoded as JPEG); ``sensor_msgs/msg/CompressedImage`` → CompressedImage (JPEG or PNG,
  bytes as they are);
- ``sensor_msgs/msg/LaserScan`` → LaserScan;
- ``nav_msgs/msg/Odometry`` → Odometry (pose, forward speed, yaw rate);
- ``tf2_msgs/msg/TFMessage`` → Odometry, from the transforms whose child is the robot's base
  frame (:data:`BASE_FRAMES`), only when the bag has no Odometry topic.

Which key a topic feeds is the caller's (``keys_for``, see :mod:`common.playback.rosbag`,
which plays a bag); a message that does not convert (an unknown image encoding, a cloud
without x/y/z) raises ValueError saying why.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from common.datasets.images import encode_jpeg, jpeg_size
from common.messages import CompressedImage, Header, LaserScan, Message, Odometry, PointCloud

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
LASERSCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"
KIND_OF: dict[str, type[Message]] = {
    POINTCLOUD2: PointCloud, IMAGE: CompressedImage, COMPRESSED: CompressedImage, LASERSCAN: LaserScan,
    ODOMETRY: Odometry, TF: Odometry,
}
#: child frame ids taken as the robot's base in ``/tf``
BASE_FRAMES = ("base_link", "base_footprint", "base")
#: sensor_msgs/msg/PointField datatype → numpy type
_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}

KeysFor = Callable[[str, str], str | None]


def is_rosbag(path: Path) -> bool:
    """A rosbag2 folder (``metadata.yaml`` beside its storage) or a bare ``.db3`` file."""
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.suffix == ".db3" and path.is_file()


def _stamp(header: Any) -> float:
    return float(header.stamp.sec) + float(header.stamp.nanosec) * 1e-9


def _header(ros: Any, robot: str, seq: int, frame_id: str | None = None) -> Header:
    return Header(stamp=_stamp(ros.header), frame_id=(frame_id or ros.header.frame_id or "base")[:64],
                  seq=seq, robot_id=robot)


def cloud_points(ros: Any) -> np.ndarray:
    """N×4 float32 (x, y, z, intensity; 0 without one) of a PointCloud2, any layout."""
    fields = {f.name: f for f in ros.fields}
    if not {"x", "y", "z"} <= set(fields):
        raise ValueError(f"PointCloud2 without x, y, z fields (has {', '.join(fields) or 'none'})")
    order = ">" if ros.is_bigendian else "<"
    names = [n for n in ("x", "y", "z", "intensity") if n in fields]
    for n in names:
        if fields[n].datatype not in _FIELD_TYPES:
            raise ValueError(f"PointCloud2 field {n}: unknown datatype {fields[n].datatype}")
    formats = [order + _FIELD_TYPES[fields[n].datatype] for n in names]
    dtype = np.dtype({"names": names, "formats": formats, "offsets": [fields[n].offset for n in names],
                      "itemsize": ros.point_step})
    n = ros.width * ros.height
    raw = np.asarray(ros.data, dtype=np.uint8)
    if raw.size < n * ros.point_step:
        raise ValueError(f"PointCloud2 data has {raw.size} bytes, {n} points need {n * ros.point_step}")
    rows = raw.reshape(ros.height, -1)[:, : ros.width * ros.point_step] if ros.height > 1 else raw
    pts = np.frombuffer(np.ascontiguousarray(rows).tobytes()[: n * ros.point_step], dtype=dtype)
    out = np.zeros((n, 4), dtype=np.float32)
    for i, name in enumerate(names):
        out[:, i] = pts[name]
    return out[np.isfinite(out[:, :3]).all(axis=1)]


def image_pixels(ros: Any) -> np.ndarray:
    """The BGR (or grey) pixels of a ``sensor_msgs/Image``."""
    enc = ros.encoding.lower()
    channels = {"rgb8": 3, "bgr8": 3, "mono8": 1, "mono16": 1, "8uc1": 1, "8uc3": 3}.get(enc)
    if channels is None:
        raise ValueError(f"Image encoding {ros.encoding!r} not supported (rgb8, bgr8, mono8, mono16)")
    dtype = np.dtype(">u2" if ros.is_bigendian else "<u2") if enc == "mono16" else np.dtype(np.uint8)
    row = ros.width * channels * dtype.itemsize
    data = np.asarray(ros.data, dtype=np.uint8).reshape(ros.height, ros.step)[:, :row]
    img = np.frombuffer(np.ascontiguousarray(data).tobytes(), dtype=dtype)
    img = img.reshape(ros.height, ros.width, channels)
    if enc == "mono16":
        img = (img // 256).astype(np.uint8)
    if enc == "rgb8":
        img = np.ascontiguousarray(img[:, :, ::-1])  # RGB → OpenCV's BGR
    return img


def convert(msgtype: str, ros: Any, robot: str, seq: int, quality: int) -> Message | None:
    """The sarbot message of one ROS message (None: a TF without the base frame)."""
    if msgtype == POINTCLOUD2:
        return PointCloud(header=_header(ros, robot, seq), points=cloud_points(ros))
    if msgtype == IMAGE:
        data = encode_jpeg(image_pixels(ros), quality)
        return CompressedImage(header=_header(ros, robot, seq), format="jpeg", width=ros.width,
                               height=ros.height, data=data)
    if msgtype == COMPRESSED:
        data = bytes(np.asarray(ros.data, dtype=np.uint8))
        if data[:2] == b"\xff\xd8":
            width, height = jpeg_size(data)
            return CompressedImage(header=_header(ros, robot, seq), format="jpeg", width=width,
                                   height=height, data=data)
        if data[:8] == b"\x89PNG\r\n\x1a\n":
            return CompressedImage(header=_header(ros, robot, seq), format="png",
                                   width=int.from_bytes(data[16:20], "big"),
                                   height=int.from_bytes(data[20:24], "big"), data=data)
        raise ValueError(f"CompressedImage format {ros.format!r}: neither JPEG nor PNG")
    if msgtype == LASERSCAN:
        return LaserScan(header=_header(ros, robot, seq), angle_min=ros.angle_min,
                         angle_increment=ros.angle_increment, range_min=max(0.0, ros.range_min),
                         range_max=ros.range_max, ranges=np.asarray(ros.ranges, dtype=np.float32))
    if msgtype == ODOMETRY:
        p, q = ros.pose.pose.position, ros.pose.pose.orientation
        return _odometry(_header(ros, robot, seq, "site"), (p.x, p.y, p.z), (q.x, q.y, q.z, q.w),
                         ros.twist.twist.linear.x, ros.twist.twist.angular.z)
    if msgtype == TF:
        for t in ros.transforms:
            if t.child_frame_id.lstrip("/") in BASE_FRAMES:
                v, q = t.transform.translation, t.transform.rotation
                header = Header(stamp=_stamp(t.header), frame_id="site", seq=seq, robot_id=robot)
                return _odometry(header, (v.x, v.y, v.z), (q.x, q.y, q.z, q.w), None, None)
        return None
    raise ValueError(f"{msgtype} is not read")


def _odometry(header: Header, xyz: tuple[float, float, float], quat: tuple[float, float, float, float],
              v: float | None, w: float | None) -> Odometry:
    yaw, pitch, roll = Rotation.from_quat(quat).as_euler("ZYX")
    return Odometry(header=header, x=xyz[0], y=xyz[1], z=xyz[2], roll=float(roll), pitch=float(pitch),
                    yaw=float(yaw), v_forward=v, yaw_rate=w)


def to_base(tf: Any) -> bool:
    """Whether a TFMessage holds the robot's pose (a transform to one of :data:`BASE_FRAMES`)."""
    return any(t.child_frame_id.lstrip("/") in BASE_FRAMES for t in tf.transforms)
