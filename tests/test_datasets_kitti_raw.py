"""KITTI raw readers on the real drive 2011_09_26_0001: timestamps, OXTS, drive layout."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from common.datasets import DatasetError
from common.datasets.kitti import (
    OxtsPacket,
    open_raw_drive,
    oxts_pose,
    oxts_site_poses,
    parse_timestamp,
    read_oxts,
    read_timestamps,
)

DRIVE = "kitti/raw/2011_09_26_drive_0001"
SYNC = f"{DRIVE}/2011_09_26/2011_09_26_drive_0001_sync"


def test_timestamps_keep_nanoseconds_and_read_as_utc() -> None:
    t = parse_timestamp("2011-09-26 13:02:25.961661696")
    # 2011-09-26T13:02:25Z is 1317042145 s after the epoch (calendar arithmetic, independent of us)
    assert int(t) == 1317042145
    assert abs((t - 1317042145) - 0.961661696) < 1e-6
    with pytest.raises(ValueError, match="not a KITTI timestamp"):
        parse_timestamp("26/09/2011 13:02")


@pytest.mark.parametrize("sensor", ["image_00", "image_01", "image_02", "image_03", "oxts",
                                    "velodyne_points"])
def test_every_timestamp_file_of_the_drive(data: Path, sensor: str) -> None:
    stamps = read_timestamps(data / SYNC / sensor / "timestamps.txt")
    assert len(stamps) == 108
    steps = np.diff(stamps)
    assert np.all(steps > 0.09) and np.all(steps < 0.12)  # 10 Hz
    assert abs(stamps[0] - parse_timestamp("2011-09-26 13:02:25.9")) < 0.1


def test_velodyne_start_and_end_bracket_the_forward_facing_time(data: Path) -> None:
    folder = data / SYNC / "velodyne_points"
    start, mid, end = (read_timestamps(folder / f"timestamps{s}.txt") for s in ("_start", "", "_end"))
    assert np.all(start < mid) and np.all(mid < end)


def test_bad_timestamp_line_names_file_and_line(tmp_path: Path) -> None:
    f = tmp_path / "timestamps.txt"
    f.write_text("2011-09-26 13:02:25.961661696\n2011-09-26 13:02:26.0x\n")
    with pytest.raises(DatasetError, match=r"timestamps\.txt:2: "):
        read_timestamps(f)


def test_oxts_record_fields(data: Path) -> None:
    p = read_oxts(data / SYNC / "oxts/data/0000000000.txt")
    assert len(p.values) == 30
    assert p.lat == pytest.approx(49.015003823272) and p.lon == pytest.approx(8.4342971002335)
    assert p.alt == pytest.approx(116.43032836914) and p.yaw == pytest.approx(-2.6087069803847)
    assert p.field("numsats") == 11
    # forward speed on a level road is the horizontal speed from the north/east components
    assert p.vf == pytest.approx(math.hypot(p.field("vn"), p.field("ve")), rel=1e-3)


def test_oxts_site_frame_is_the_first_pose_and_mercator_distances_are_metric(data: Path) -> None:
    p0 = read_oxts(data / SYNC / "oxts/data/0000000000.txt")
    assert np.allclose(oxts_site_poses([p0])[0], np.eye(4), atol=1e-9)
    # a second record 0.0001° further north (≈ 11.12 m on the WGS84 meridian at 49°N) and east
    north = OxtsPacket((p0.lat + 1e-4, *p0.values[1:]))
    east = OxtsPacket((p0.lat, p0.lon + 1e-4, *p0.values[2:]))
    scale = math.cos(math.radians(p0.lat))
    d_north = oxts_pose(north, scale)[:3, 3] - oxts_pose(p0, scale)[:3, 3]
    d_east = oxts_pose(east, scale)[:3, 3] - oxts_pose(p0, scale)[:3, 3]
    # Mercator at the reference latitude: ~1 % off true distance at most over such offsets
    assert d_north[0] == pytest.approx(0, abs=1e-6) and d_north[1] == pytest.approx(11.12, rel=0.01)
    assert d_east[1] == pytest.approx(0, abs=1e-6) and d_east[0] == pytest.approx(11.12 * scale, rel=0.01)
    # in the site frame (x along the first heading, yaw −2.61 rad: facing south-west) the step
    # north is mostly backwards and to the right
    site = oxts_site_poses([p0, north])[1][:3, 3]
    yaw = p0.yaw
    assert site[0] == pytest.approx(d_north[1] * math.sin(yaw), abs=0.05)
    assert site[1] == pytest.approx(d_north[1] * math.cos(yaw), abs=0.05)


def test_bad_oxts_records_name_the_file(tmp_path: Path) -> None:
    f = tmp_path / "0000000000.txt"
    f.write_text("49.0 8.4 116\n")
    with pytest.raises(DatasetError, match=r"0000000000\.txt:1: expected 30 OXTS fields, got 3"):
        read_oxts(f)
    f.write_text(" ".join(["95.0"] + ["1"] * 29))
    with pytest.raises(DatasetError, match="out of range"):
        read_oxts(f)


@pytest.mark.parametrize("where", [DRIVE, f"{DRIVE}/2011_09_26", SYNC, f"{SYNC}/oxts"])
def test_drive_is_found_from_any_level(data: Path, where: str) -> None:
    drive = open_raw_drive(data / where)
    assert drive.name == "2011_09_26_drive_0001_sync"
    assert (drive.date_dir / "calib_cam_to_cam.txt").is_file()
    assert [f.index for f in drive.frames("oxts", ".txt")] == [0]
    assert drive.frames("image_02", ".png") == []  # the copy has timestamps but no images


def test_frames_beyond_the_timestamps_are_an_error(tmp_path: Path, data: Path) -> None:
    drive_dir = tmp_path / "2011_09_26" / "2011_09_26_drive_0001_sync"
    (drive_dir / "velodyne_points" / "data").mkdir(parents=True)
    shutil.copy(data / SYNC / "velodyne_points/timestamps.txt", drive_dir / "velodyne_points")
    src = data / "kitti/object/velodyne/000001.bin"
    shutil.copy(src, drive_dir / "velodyne_points/data/0000000003.bin")
    shutil.copy(src, drive_dir / "velodyne_points/data/0000000200.bin")
    drive = open_raw_drive(tmp_path)
    with pytest.raises(DatasetError, match=r"0000000200\.bin: frame 200 has no line in .*\(108 lines\)"):
        drive.frames("velodyne_points", ".bin")


def test_no_drive_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no KITTI raw drive"):
        open_raw_drive(tmp_path)
