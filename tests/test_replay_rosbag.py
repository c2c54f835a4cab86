"""``sarbot replay BAG``: ROS 2 bags written by rosbags' own writer (sqlite3 and MCAP storage,
CDR), every type read, the default topic → key mapping and ``--map``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from common import keys
from common.datasets import DatasetError
from common.datasets.textlog import Bad
from common.messages import CompressedImage, LaserScan, Odometry, PointCloud
from common.playback.timeline import Item, merge
from services.replay.sources import Names, open_recording, parse_map

TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types
ROBOT = "r1"
T0 = 1_700_000_000


def _header(i: int, frame: str) -> Any:
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=T0 + i, nanosec=250_000_000),
                                    frame_id=frame)


def _cloud(i: int) -> tuple[Any, np.ndarray]:
    """x, y, z float32 and intensity as a uint8 at offset 16 in a 20-byte point: not our layout."""
    rng = np.random.default_rng(i)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    inten = rng.integers(0, 255, size=50).astype(np.uint8)
    rec = np.zeros(50, dtype=np.dtype({"names": ["x", "y", "z", "i"], "formats": ["<f4", "<f4", "<f4", "u1"],
                                       "offsets": [0, 4, 8, 16], "itemsize": 20}))
    rec["x"], rec["y"], rec["z"], rec["i"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], inten
    fields = [T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1)
              for n, o, d in (("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 2))]
    msg = T["sensor_msgs/msg/PointCloud2"](header=_header(i, "velodyne"), height=1, width=50, fields=fields,
                                           is_bigendian=False, point_step=20, row_step=1000,
                                           data=np.frombuffer(rec.tobytes(), np.uint8), is_dense=True)
    return msg, np.column_stack([xyz, inten.astype(np.float32)])


def _image(i: int) -> tuple[Any, np.ndarray]:
    rgb = np.zeros((24, 32, 3), dtype=np.uint8)
    rgb[:, :, 0] = 200  # red in RGB
    rgb[:, : 8 + i, 1] = 120
    msg = T["sensor_msgs/msg/Image"](header=_header(i, "camera"), height=24, width=32, encoding="rgb8",
                                     is_bigendian=0, step=96, data=rgb.reshape(-1))
    return msg, rgb


def _scan(i: int) -> Any:
    return T["sensor_msgs/msg/LaserScan"](
        header=_header(i, "laser"), angle_min=-1.0, angle_max=1.0, angle_increment=0.5, time_increment=0.0,
        scan_time=0.1, range_min=0.1, range_max=20.0, ranges=np.array([1, 2, 3, np.inf, 5], np.float32),
        intensities=np.zeros(0, np.float32))


def _odom(i: int) -> Any:
    g = T
    yaw = 0.1 * i
    pose = g["geometry_msgs/msg/Pose"](
        position=g["geometry_msgs/msg/Point"](x=float(i), y=2.0, z=0.0),
        orientation=g["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=np.sin(yaw / 2), w=np.cos(yaw / 2)))
    v = g["geometry_msgs/msg/Vector3"]
    twist = g["geometry_msgs/msg/Twist"](linear=v(x=0.5, y=0.0, z=0.0), angular=v(x=0.0, y=0.0, z=0.1))
    return g["nav_msgs/msg/Odometry"](
        header=_header(i, "odom"), child_frame_id="base_link",
        pose=g["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=g["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))


def _compressed(i: int) -> tuple[Any, bytes]:
    ok, jpg = cv2.imencode(".jpg", np.full((16, 20, 3), 40 * i, np.uint8))
    assert ok
    return T["sensor_msgs/msg/CompressedImage"](header=_header(i, "cam2"), format="jpeg",
                                                data=np.frombuffer(jpg.tobytes(), np.uint8)), jpg.tobytes()


def write_bag(path: Path, storage: StoragePlugin, n: int = 3) -> dict[str, Any]:
    """A bag of every type, written by rosbags; returns what was put on each topic."""
    truth: dict[str, Any] = {"cloud": [], "image": [], "jpeg": []}
    with Writer(path, version=9, storage_plugin=storage) as w:
        conns = {topic: w.add_connection(topic, msgtype, typestore=TS) for topic, msgtype in (
            ("/points", "sensor_msgs/msg/PointCloud2"), ("/camera/image_raw", "sensor_msgs/msg/Image"),
            ("/scan", "sensor_msgs/msg/LaserScan"), ("/odom", "nav_msgs/msg/Odometry"),
            ("/cam2/compressed", "sensor_msgs/msg/CompressedImage"), ("/chatter", "std_msgs/msg/String"))}
        for i in range(n):
            t = (T0 + i) * 1_000_000_000
            cloud, pts = _cloud(i)
            image, rgb = _image(i)
            comp, jpg = _compressed(i)
            truth["cloud"].append(pts)
            truth["image"].append(rgb)
            truth["jpeg"].append(jpg)
            for topic, msg in (("/points", cloud), ("/camera/image_raw", image), ("/scan", _scan(i)),
                               ("/odom", _odom(i)), ("/cam2/compressed", comp),
                               ("/chatter", T["std_msgs/msg/String"](data="hi"))):
                w.write(conns[topic], t + 1000, TS.serialize_cdr(msg, conns[topic].msgtype))
    return truth


def played(source: Path, topic_map: dict[str, str] | None = None) -> tuple[dict[str, list[Any]], list[str]]:
    rec = open_recording(str(source), ROBOT, Names(), topic_map=topic_map)
    out: dict[str, list[Any]] = {}
    for entry in merge(rec.streams()):
        assert not isinstance(entry, Bad), entry
        assert isinstance(entry, Item)
        msg = entry.build()
        assert isinstance(msg, entry.kind)
        out.setdefault(entry.key, []).append(msg)
    return out, rec.notes


@pytest.mark.parametrize("storage", [StoragePlugin.SQLITE3, StoragePlugin.MCAP])
def test_every_type_plays_on_its_default_key(tmp_path: Path, storage: StoragePlugin) -> None:
    bag = tmp_path / "bag"
    truth = write_bag(bag, storage)
    got, notes = played(bag)
    clouds = got[keys.lidar3d_points(ROBOT)]
    assert len(clouds) == 3
    for msg, pts in zip(clouds, truth["cloud"], strict=True):
        assert isinstance(msg, PointCloud) and msg.header.frame_id == "velodyne"
        np.testing.assert_array_equal(msg.points, pts)
        assert msg.header.stamp == pytest.approx(T0 + msg.header.seq + 0.25)
    for msg, rgb in zip(got[keys.camera_image(ROBOT)], truth["image"], strict=True):
        assert isinstance(msg, CompressedImage) and (msg.width, msg.height) == (32, 24)
        bgr = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
        assert np.abs(bgr[:, :, ::-1].astype(int) - rgb).mean() < 4  # JPEG of the same picture, RGB kept
    (scan, *_) = got[keys.lidar2d_scan(ROBOT)]
    assert isinstance(scan, LaserScan) and scan.angle_increment == 0.5 and np.isinf(scan.ranges[3])
    odoms = got[keys.odom(ROBOT)]
    assert isinstance(odoms[2], Odometry) and odoms[2].x == 2.0 and odoms[2].yaw == pytest.approx(0.2)
    assert odoms[2].v_forward == 0.5 and odoms[2].yaw_rate == pytest.approx(0.1)
    # the second image topic has no free default key, the String no reader: both noted
    assert any("/cam2/compressed" in n for n in notes) and any("/chatter" in n for n in notes)


def test_map_puts_a_topic_on_any_key_of_its_kind(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    truth = write_bag(bag, StoragePlugin.SQLITE3, n=2)
    cam2 = keys.camera_image(ROBOT, "rear")
    got, _ = played(bag, parse_map([f"/cam2/compressed={cam2}"]))
    assert [m.data for m in got[cam2]] == truth["jpeg"]  # JPEG bytes as they were
    with pytest.raises(DatasetError, match="carries"):
        played(bag, {"/scan": keys.camera_image(ROBOT)})
    with pytest.raises(DatasetError, match="TOPIC=KEY"):
        parse_map(["/scan"])


def test_tf_gives_odometry_when_the_bag_has_none(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    g = T
    with Writer(bag, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        conn = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=TS)
        for i, child in enumerate(("camera", "base_link")):
            tr = g["geometry_msgs/msg/TransformStamped"](
                header=_header(i, "odom"), child_frame_id=child, transform=g["geometry_msgs/msg/Transform"](
                    translation=g["geometry_msgs/msg/Vector3"](x=3.0, y=4.0, z=0.0),
                    rotation=g["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))
            w.write(conn, (T0 + i) * 1_000_000_000,
                    TS.serialize_cdr(g["tf2_msgs/msg/TFMessage"](transforms=[tr]), conn.msgtype))
    got, _ = played(bag)
    (odom,) = got[keys.odom(ROBOT)]  # the camera transform is not the robot's pose
    assert isinstance(odom, Odometry) and (odom.x, odom.y) == (3.0, 4.0)
