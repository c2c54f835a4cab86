"""2D LiDAR sources as recordings: CARMEN logs (FLASER only, see
:mod:`common.playback.carmen`), sarbot CSV, BreezySLAM."""

from __future__ import annotations

from collections.abc import Iterator
from functools import partial
from pathlib import Path

from common import keys
from common.datasets import DatasetError
from common.datasets.carmen import is_carmen
from common.datasets.scans import Scan, iter_breezyslam, iter_scan_csv
from common.datasets.textlog import Bad
from common.keys import Topic
from common.messages import LaserScan
from common.playback.carmen import carmen_recording
from common.playback.scans import laser_scan
from common.playback.timeline import Entry, Item, Recording


def _scan_items(name: str, scans: Iterator[Scan | Bad], topic: Topic[LaserScan],
                robot: str) -> Iterator[Entry]:
    key = topic.key()
    for s in scans:
        if isinstance(s, Bad):
            yield s
            continue
        build = partial(laser_scan, s.stamp, robot, s.angle_min, s.angle_increment, s.range_min, s.range_max,
                        s.ranges)
        yield Item(s.stamp, key, topic.kind, build, f"{name}:{s.line}")


def _breezy_scans(path: Path) -> Iterator[Scan | Bad]:
    for entry in iter_breezyslam(path):
        yield entry if isinstance(entry, Bad) else entry[0]


def open_lidar2d(source: str, robot: str, lidar: str = "front") -> Recording:
    """A CARMEN log, a sarbot scan CSV or a BreezySLAM ``.dat`` as a LaserScan recording."""
    path = Path(source)
    if not path.is_file():
        raise DatasetError(f"{path}: no such 2D LiDAR log")
    topic = keys.LIDAR2D_SCAN.bind(robot=robot, lidar=lidar)
    if is_carmen(path):
        return carmen_recording(path, robot, lidar, odom=False)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return Recording(str(path), lambda: [_scan_items(str(path), iter_scan_csv(path), topic, robot)])
    if suffix == ".dat":
        return Recording(str(path), lambda: [_scan_items(str(path), _breezy_scans(path), topic, robot)])
    raise DatasetError(f"{path}: not a CARMEN log (.clf/.log[.gz|.bz2]), scan .csv or BreezySLAM .dat")
