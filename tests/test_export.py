"""A recording of the synthetic site exported to Foxglove, Rerun and a ROS 2 bag, each read
back by that ecosystem's own library: the ``mcap`` reader with the protobuf schemas stored in
the file, Rerun's RRD reader, rosbags' reader."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool
from google.protobuf.message_factory import GetMessageClass
from mcap.reader import make_reader

from common.codec import decode
from common.datasets.mcapio import iter_recording, mcap_files
from common.messages import CompressedImage, LaserScan, PointCloud
from services.export.cli import main as export_main
from tests.recordings import write_sim_recording

POINTS = "sar/r1/sensor/lidar3d/top/points"
IMAGE = "sar/r1/sensor/camera/front/image"
SCAN = "sar/r1/sensor/lidar2d/front/scan"


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Counter[str], dict[str, list[Any]]]:
    """The recording, its messages per key, and the decoded sensor messages (the truth)."""
    path = tmp_path_factory.mktemp("rec") / "site.mcap"
    counts = write_sim_recording(path)
    truth: dict[str, list[Any]] = {}
    for item in iter_recording(mcap_files(path)):
        truth.setdefault(item.key, []).append(decode(item.payload))  # type: ignore[union-attr]
    return path, counts, truth


def _protobuf_class(schema_name: str, data: bytes) -> Any:
    """The message class of a schema, built from the FileDescriptorSet the MCAP carries."""
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(data).file:
        pool.Add(f)
    return GetMessageClass(pool.FindMessageTypeByName(schema_name))


def test_foxglove_export_is_read_back_with_its_own_schemas(recording: Any, tmp_path: Path) -> None:
    source, counts, truth = recording
    out = tmp_path / "site.foxglove.mcap"
    assert export_main(["foxglove", str(source), "-o", str(out)]) == 0
    got: dict[str, list[Any]] = {}
    schemas: dict[str, str] = {}
    with out.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            assert schema is not None and schema.encoding == "protobuf"
            assert channel.message_encoding == "protobuf"
            schemas[channel.topic] = schema.name
            got.setdefault(channel.topic, []).append(_protobuf_class(schema.name, schema.data).FromString(
                message.data))
    assert schemas[POINTS] == "foxglove.PointCloud" and schemas[IMAGE] == "foxglove.CompressedImage"
    assert schemas[SCAN] == "foxglove.LaserScan" and schemas["/tf"] == "foxglove.FrameTransform"
    for key in ("sar/r1/perception/lidar/clusters", "sar/r1/report/victim", "sar/r1/fusion/openings"):
        assert schemas[key] == "foxglove.SceneUpdate" and len(got[key]) == counts[key]
    assert schemas["sar/r1/geo/fix"] == "foxglove.LocationFix"  # the site's geographic origin
    for cloud, mine in zip(got[POINTS], truth[POINTS], strict=True):
        assert isinstance(mine, PointCloud)
        pts = np.frombuffer(cloud.data, "<f4").reshape(-1, cloud.point_stride // 4)
        assert [fl.name for fl in cloud.fields] == ["x", "y", "z", "intensity"]
        np.testing.assert_array_equal(pts, mine.points)
        assert cloud.timestamp.seconds + cloud.timestamp.nanos / 1e9 == pytest.approx(mine.header.stamp)
    for image, mine in zip(got[IMAGE], truth[IMAGE], strict=True):
        assert isinstance(mine, CompressedImage) and image.data == mine.data and image.format == "jpeg"
    for scan, mine in zip(got[SCAN], truth[SCAN], strict=True):
        assert isinstance(mine, LaserScan) and len(scan.ranges) == len(mine.ranges)
    victims = [e for u in got["sar/r1/report/victim"] for e in u.entities]
    assert victims and all(e.frame_id == "site" and e.cubes and e.texts for e in victims)
    frames = {(t.parent_frame_id, t.child_frame_id) for t in got["/tf"]}
    assert ("site", "base") in frames and ("base", "camera") in frames  # odometry, calibration


def test_rerun_export_holds_points_and_images(recording: Any, tmp_path: Path) -> None:
    import rerun as rr

    source, counts, _ = recording
    out = tmp_path / "site.rrd"
    assert export_main(["rerun", str(source), "-o", str(out)]) == 0
    schema = rr.chunk.RrdReader(out).store().schema()
    archetypes = {c.archetype for c in schema.component_columns()}
    assert {"rerun.archetypes.Points3D", "rerun.archetypes.EncodedImage", "rerun.archetypes.Boxes3D",
            "rerun.archetypes.Transform3D", "rerun.archetypes.Pinhole"} <= archetypes
    by_path = {(c.entity_path, c.archetype) for c in schema.component_columns()}
    assert ("/site/base/points", "rerun.archetypes.Points3D") in by_path
    assert ("/site/base/camera/image", "rerun.archetypes.EncodedImage") in by_path


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_rosbag_export_is_read_back_by_rosbags(recording: Any, tmp_path: Path, storage: str) -> None:
    from rosbags.rosbag2 import Reader

    from services.export.rosbag_out import TYPESTORE

    source, counts, truth = recording
    out = tmp_path / "bag"
    assert export_main(["rosbag", str(source), "-o", str(out), "--storage", storage]) == 0
    got: dict[str, list[Any]] = {}
    with Reader(out) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, _, raw in reader.messages():
            got.setdefault(conn.topic, []).append(TYPESTORE.deserialize_cdr(raw, conn.msgtype))
    assert types["/" + POINTS] == "sensor_msgs/msg/PointCloud2"
    assert types["/" + IMAGE] == "sensor_msgs/msg/CompressedImage"
    assert types["/" + SCAN] == "sensor_msgs/msg/LaserScan"
    assert types["/sar/r1/sensor/odom"] == "nav_msgs/msg/Odometry"
    assert types["/tf_static"] == "tf2_msgs/msg/TFMessage"
    for cloud, mine in zip(got["/" + POINTS], truth[POINTS], strict=True):
        assert cloud.width == len(mine.points) and cloud.point_step == 16
        np.testing.assert_array_equal(np.frombuffer(cloud.data.tobytes(), "<f4").reshape(-1, 4), mine.points)
    for image, mine in zip(got["/" + IMAGE], truth[IMAGE], strict=True):
        assert image.data.tobytes() == mine.data
    assert len(got["/sar/r1/sensor/odom"]) == counts["sar/r1/sensor/odom"]


def test_export_refuses_to_overwrite_and_names_a_missing_recording(
        recording: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source, _, _ = recording
    out = tmp_path / "x.rrd"
    out.write_text("keep")
    assert export_main(["rerun", str(source), "-o", str(out)]) == 2
    assert "exists" in capsys.readouterr().err and out.read_text() == "keep"
    assert export_main(["foxglove", str(tmp_path / "nothing.mcap")]) == 2
    assert "no such MCAP recording" in capsys.readouterr().err
