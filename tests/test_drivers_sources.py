"""Each driver's sources on real data, played into a list (no zenoh): camera, lidar3d, lidar2d, odom."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.datasets import DatasetError
from common.datasets.images import read_image
from common.datasets.kitti import read_timestamps, read_velodyne
from common.datasets.pcd import write_pcd
from common.messages import CompressedImage, LaserScan, Odometry, PointCloud
from common.playback.player import ReplayError
from services.camera.sources import open_camera
from services.lidar2d.sources import open_lidar2d
from services.lidar3d.sources import open_lidar3d
from services.odom.sources import open_odom
from tests.test_replay_player import SYNC, raw_drive_with_frames, run

# --- camera -----------------------------------------------------------------------------------


def test_camera_image_folder_at_fps(data: Path) -> None:
    sink, _ = run(open_camera(str(data / "images/people"), "r1", fps=4.0, start=10.0), speed=0)
    msgs = sink.decoded()
    assert [(m.width, m.height) for m in msgs if isinstance(m, CompressedImage)] == [
        (512, 512), (810, 1080), (512, 512), (1280, 720)]
    assert [m.header.stamp for m in msgs] == [10.0, 10.25, 10.5, 10.75]
    assert {k for k, *_ in sink.published} == {"sar/r1/sensor/camera/front/image"}


def test_camera_kitti_object_and_raw(tmp_path: Path, data: Path) -> None:
    sink, _ = run(open_camera(str(data / "kitti/object"), "r2", "left", start=0.0), speed=0)
    assert len(sink.published) == 8 and sink.published[0][0] == "sar/r2/sensor/camera/left/image"
    drive = raw_drive_with_frames(tmp_path, data)
    stamps = read_timestamps(drive / "image_02/timestamps.txt")
    for source in (drive, drive / "image_02", tmp_path):
        sink, _ = run(open_camera(str(source), "r1"), speed=0)
        assert [m.header.stamp for m in sink.decoded()] == pytest.approx(stamps[:4].tolist(), abs=1e-6)


def test_camera_video_file(tmp_path: Path, data: Path) -> None:
    video = tmp_path / "clip.avi"
    pngs = sorted((data / "kitti/object/image_2").glob("*.png"))[:5]
    frames = [cv2.resize(read_image(p), (640, 192)) for p in pngs]
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter.fourcc(*"MJPG"), 5.0, (640, 192))
    for f in frames:
        writer.write(f)
    writer.release()
    sink, _ = run(open_camera(str(video), "r1", quality=80, start=100.0), speed=0)
    msgs = [m for m in sink.decoded() if isinstance(m, CompressedImage)]
    assert len(msgs) == 5 and (msgs[0].width, msgs[0].height) == (640, 192)
    assert [m.header.stamp for m in msgs] == pytest.approx([100.0, 100.2, 100.4, 100.6, 100.8], abs=0.01)


def test_camera_sources_that_do_not_exist(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no such camera source"):
        open_camera(str(tmp_path / "nope"), "r1")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(DatasetError, match="not an image or a video"):
        open_camera(str(tmp_path / "notes.txt"), "r1")
    with pytest.raises(ReplayError, match="cannot open video"):
        (tmp_path / "broken.mp4").write_bytes(b"\x00" * 100)
        run(open_camera(str(tmp_path / "broken.mp4"), "r1"), speed=0)


# --- 3D LiDAR ---------------------------------------------------------------------------------


def test_lidar3d_kitti_object_pcd_and_raw(tmp_path: Path, data: Path) -> None:
    sink, _ = run(open_lidar3d(str(data / "kitti/object"), "r1", start=0.0), speed=0)
    clouds = [m for m in sink.decoded() if isinstance(m, PointCloud)]
    assert len(clouds) == 8 and clouds[0].header.frame_id == "lidar3d"
    assert [round(c.header.stamp, 6) for c in clouds] == [round(0.1 * i, 6) for i in range(8)]
    folder = tmp_path / "pcd"
    folder.mkdir()
    for i, b in enumerate(sorted((data / "kitti/object/velodyne").glob("*.bin"))[:3]):
        write_pcd(folder / f"{i:03d}.pcd", read_velodyne(b), binary=i % 2 == 0)
    sink, _ = run(open_lidar3d(str(folder), "r1", rate_hz=5.0, start=0.0), speed=0)
    clouds = [m for m in sink.decoded() if isinstance(m, PointCloud)]
    np.testing.assert_array_equal(clouds[1].points, read_velodyne(data / "kitti/object/velodyne/000001.bin"))
    assert [c.header.stamp for c in clouds] == [0.0, 0.2, 0.4]
    drive = raw_drive_with_frames(tmp_path / "raw", data, n=3)
    sink, _ = run(open_lidar3d(str(drive / "velodyne_points"), "r1"), speed=0)
    stamps = read_timestamps(drive / "velodyne_points/timestamps.txt")
    assert [m.header.stamp for m in sink.decoded()] == pytest.approx(stamps[:3].tolist(), abs=1e-6)


def test_lidar3d_wrong_bin_size_names_the_file(tmp_path: Path, data: Path) -> None:
    f = tmp_path / "000001.bin"
    f.write_bytes((data / "kitti/object/velodyne/000001.bin").read_bytes()[:1000])
    with pytest.raises(ReplayError, match=r"000001\.bin: size 1000 is not a multiple of 16"):
        run(open_lidar3d(str(tmp_path), "r1"), speed=0)


# --- 2D LiDAR ---------------------------------------------------------------------------------


def test_lidar2d_carmen_scans_carry_carmens_beam_geometry(data: Path) -> None:
    sink, _ = run(open_lidar2d(str(data / "laser2d/radish_fr079/fr079.clf.bz2"), "r1"), speed=0, duration=5)
    scans = [m for m in sink.decoded() if isinstance(m, LaserScan)]
    assert len(scans) > 10 and {k for k, *_ in sink.published} == {"sar/r1/sensor/lidar2d/front/scan"}
    s = scans[0]
    assert len(s.ranges) == 360 and math.degrees(s.angle_min) == pytest.approx(-90)
    assert math.degrees(s.angles()[-1]) == pytest.approx(89.5) and s.range_max == pytest.approx(80.99)


def test_lidar2d_breezyslam_and_csv(tmp_path: Path, data: Path) -> None:
    sink, _ = run(open_lidar2d(str(data / "laser2d/breezyslam_mines/exp2.dat"), "r1"), speed=0)
    scans = sink.decoded()
    assert len(scans) == 641 and all(isinstance(s, LaserScan) and len(s.ranges) == 682 for s in scans)
    csv = tmp_path / "s.csv"
    csv.write_text("stamp,angle_min,angle_increment,range_min,range_max\n1.0,-1.0,0.5,0.1,8.0,1,2,3,4,5\n")
    sink, _ = run(open_lidar2d(str(csv), "r1", "rear"), speed=0)
    (scan,) = sink.decoded()
    assert isinstance(scan, LaserScan) and sink.published[0][0] == "sar/r1/sensor/lidar2d/rear/scan"
    np.testing.assert_allclose(scan.angles(), [-1.0, -0.5, 0.0, 0.5, 1.0])
    with pytest.raises(DatasetError, match="not a CARMEN log"):
        open_lidar2d(str(data / "kitti/object/calib/000001.txt"), "r1")


# --- odometry ---------------------------------------------------------------------------------


def test_odom_kitti_oxts_keeps_the_geographic_fix(data: Path) -> None:
    rec = open_odom(str(data / SYNC), "r1")
    assert any("1 of 108 records" in n for n in rec.notes)
    sink, _ = run(rec, speed=0)
    (odom,) = sink.decoded()
    assert isinstance(odom, Odometry) and odom.header.frame_id == "site"
    assert (odom.x, odom.y, odom.z, odom.yaw) == pytest.approx((0, 0, 0, 0), abs=1e-9)  # the site origin
    assert odom.latitude == pytest.approx(49.015003823272)
    assert odom.longitude == pytest.approx(8.4342971002335)
    assert odom.v_forward == pytest.approx(13.172716663769)
    assert odom.header.stamp == pytest.approx(read_timestamps(data / SYNC / "oxts/timestamps.txt")[0])


def test_odom_carmen_is_relative_to_the_start_pose(data: Path) -> None:
    sink, _ = run(open_odom(str(data / "laser2d/radish_aces/aces.clf.bz2"), "r1"), speed=0, duration=60)
    odoms = [m for m in sink.decoded() if isinstance(m, Odometry)]
    assert len(odoms) > 100 and {k for k, *_ in sink.published} == {"sar/r1/sensor/odom"}
    assert (odoms[0].x, odoms[0].y, odoms[0].yaw) == pytest.approx((0, 0, 0), abs=1e-9)
    steps = np.hypot(np.diff([o.x for o in odoms]), np.diff([o.y for o in odoms]))
    assert steps.max() < 1.0 and sum(steps) > 1.0  # a robot driving, no jumps
    # without ODOM in the log (MIT CSAIL), the FLASER odometry poses are used
    rec = open_odom(str(data / "laser2d/radish_mit-csail/mit-csail.clf.bz2"), "r1")
    sink, _ = run(rec, speed=0, duration=5)
    assert rec.notes and len(sink.published) > 10


def test_odom_none_is_a_live_robot_at_the_origin() -> None:
    rec = open_odom("none", "r4", rate_hz=50.0)
    assert rec.live
    stream = iter(rec.streams()[0])
    items = [next(stream) for _ in range(3)]
    msgs = [i.build() for i in items]  # type: ignore[union-attr]
    assert all(isinstance(m, Odometry) and (m.x, m.y, m.yaw) == (0, 0, 0) for m in msgs)
    assert items[0].t < items[1].t < items[2].t  # type: ignore[union-attr]
