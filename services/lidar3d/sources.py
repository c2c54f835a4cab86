"""3D LiDAR sources as recordings: KITTI ``.bin`` folders (object and raw) and PCD files.

Stamps: KITTI raw by ``velodyne_points/timestamps.txt`` (the moment the spinning scanner
faced forward, when the cameras were triggered); scans without time (KITTI object, folders
of ``.bin``/``.pcd``) at ``rate_hz`` from the moment the source is opened.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path

import numpy as np

from common import keys
from common.datasets import DatasetError
from common.datasets.kitti import KittiRawDrive, open_raw_drive, read_velodyne
from common.datasets.pcd import read_pcd
from common.keys import Topic
from common.messages import Header, PointCloud
from common.playback.timeline import Entry, Item, Recording, synthetic_times

FRAME_ID = "lidar3d"
KITTI_RATE_HZ = 10.0
READERS: dict[str, Callable[[Path], np.ndarray]] = {".bin": read_velodyne, ".pcd": read_pcd}


def _message(path: Path, stamp: float, robot: str) -> PointCloud:
    points = READERS[path.suffix.lower()](path)
    return PointCloud(header=Header(stamp=stamp, frame_id=FRAME_ID, robot_id=robot), points=points)


def scans_recording(name: str, scans: list[tuple[float, Path]], topic: Topic[PointCloud],
                    robot: str) -> Recording:
    """Scan files (``.bin`` or ``.pcd``) at given stamps, each read when played."""
    key = topic.key()

    def stream() -> Iterator[Entry]:
        for stamp, path in scans:
            yield Item(stamp, key, topic.kind, partial(_message, path, stamp, robot), str(path))

    span = (scans[0][0], scans[-1][0]) if scans else None
    return Recording(name=name, streams=lambda: [stream()], span=span)


def _scan_files(folder: Path) -> list[Path]:
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in READERS and p.is_file())
    suffixes = {p.suffix.lower() for p in files}
    if len(suffixes) > 1:
        raise DatasetError(f"{folder}: mixes {' and '.join(sorted(suffixes))} scans; keep one kind")
    return files


def _raw_drive_or_none(path: Path) -> KittiRawDrive | None:
    try:
        return open_raw_drive(path)
    except DatasetError:
        return None


def open_lidar3d(source: str, robot: str, lidar: str = "top", rate_hz: float = KITTI_RATE_HZ,
                 start: float | None = None) -> Recording:
    """The scans of a KITTI object folder (``velodyne/``), a KITTI raw drive or its
    ``velodyne_points/``, a folder of ``.bin``/``.pcd`` files, or one such file."""
    topic = keys.LIDAR3D_POINTS.bind(robot=robot, lidar=lidar)
    start = time.time() if start is None else start
    path = Path(source)
    if path.is_file():
        if path.suffix.lower() not in READERS:
            raise DatasetError(f"{path}: not a .bin or .pcd scan")
        return scans_recording(str(path), [(start, path)], topic, robot)
    if not path.is_dir():
        raise DatasetError(f"{path}: no such LiDAR source")
    if (path / "timestamps.txt").is_file() and (path / "data").is_dir():  # KITTI raw velodyne_points/
        drive = open_raw_drive(path.parent)
        return scans_recording(str(path), [(f.stamp, f.path) for f in drive.frames(path.name, ".bin")],
                               topic, robot)
    for sub in (path / "velodyne", path / "training" / "velodyne"):
        if sub.is_dir():
            path = sub
            break
    else:
        raw = _raw_drive_or_none(path)
        if raw is not None:
            frames = raw.frames("velodyne_points", ".bin")
            if not frames:
                raise DatasetError(f"{raw.drive_dir}: no velodyne_points/data/*.bin scans")
            return scans_recording(str(raw.drive_dir), [(f.stamp, f.path) for f in frames], topic, robot)
    files = _scan_files(path)
    if not files:
        raise DatasetError(f"{path}: no .bin or .pcd scans in this folder")
    return scans_recording(str(path), list(zip(synthetic_times(len(files), rate_hz, start), files,
                                               strict=True)), topic, robot)
