"""2D LiDAR sources as recordings: CARMEN logs (FLASER, with ODOM), sarbot CSV, BreezySLAM.

A CARMEN log is read once for both of its streams, in file order (the order it was logged);
header stamps are the messages' ``ipc_timestamp``. ODOM poses become site-frame odometry;
logs without ODOM messages (e.g. MIT CSAIL) use the ``odom_*`` pose each FLASER carries.
"""

from __future__ import annotations

from collections.abc import Iterator
from functools import partial
from pathlib import Path

import numpy as np

from common import keys
from common.datasets.carmen import CarmenLaser, CarmenOdom, CarmenParam, beam_geometry, has_odom, iter_log
from common.datasets.carmen import max_range as carmen_max_range
from common.datasets.kitti import DatasetError
from common.datasets.scans import Scan, iter_breezyslam, iter_scan_csv
from common.datasets.textlog import Bad
from common.messages import Header, LaserScan, Odometry
from services.odom.poses import PlanarSite, planar_odometry
from services.replay.timeline import Entry, Item, Recording, drop_spikes, ready

FRAME_ID = "lidar2d"
CARMEN_SUFFIXES = (".clf", ".log")


def _scan(stamp: float, robot: str, angle_min: float, inc: float, range_min: float, range_max: float,
          ranges: np.ndarray) -> LaserScan:
    return LaserScan(header=Header(stamp=stamp, frame_id=FRAME_ID, robot_id=robot), angle_min=angle_min,
                     angle_increment=inc, range_min=range_min, range_max=range_max, ranges=ranges)


def _flaser(rec: CarmenLaser, robot: str, range_max: float) -> LaserScan:
    angle_min, inc = beam_geometry(len(rec.ranges))
    return _scan(rec.stamp, robot, angle_min, inc, 0.0, range_max, rec.ranges)


def is_carmen(path: Path) -> bool:
    """``.clf``/``.log``, possibly compressed (``intel.clf.bz2``, ``aces-corrected.log.gz``)."""
    suffixes = [s.lower() for s in path.suffixes]
    return any(s in CARMEN_SUFFIXES for s in suffixes[-2:])


def carmen_recording(path: Path, robot: str, lidar: str | None = "front", odom: bool = True) -> Recording:
    """The FLASER scans (on ``lidar``, None: none) and the odometry (``odom``) of a CARMEN log."""
    scan_key = keys.lidar2d_scan(robot, lidar) if lidar else None
    odom_key = keys.odom(robot) if odom else None
    from_flaser = odom and not has_odom(path)

    def stream() -> Iterator[Entry]:
        params: dict[str, str] = {}
        site = PlanarSite()
        messages = ("PARAM", *(("FLASER",) if scan_key or from_flaser else ()),
                    *(("ODOM",) if odom and not from_flaser else ()))
        for rec in iter_log(path, messages):
            if isinstance(rec, Bad | CarmenParam):
                if isinstance(rec, Bad):
                    yield rec
                else:
                    params[rec.name] = rec.value
                continue
            where = f"{path}:{rec.line}"
            if isinstance(rec, CarmenOdom):
                assert odom_key is not None
                msg = planar_odometry(site, rec.stamp, robot, rec.x, rec.y, rec.theta, rec.tv, rec.rv)
                yield Item(rec.stamp, odom_key, Odometry, ready(msg), where)
                continue
            if scan_key is not None:
                yield Item(rec.stamp, scan_key, LaserScan,
                           partial(_flaser, rec, robot, carmen_max_range(params)), where)
            if from_flaser and odom_key is not None:
                msg = planar_odometry(site, rec.stamp, robot, *rec.robot_pose)
                yield Item(rec.stamp, odom_key, Odometry, ready(msg), where)

    notes = ["odometry from the FLASER odom_* poses (the log has no ODOM)"] if from_flaser else []
    return Recording(name=str(path), streams=lambda: [drop_spikes(stream())], notes=notes)


def _scan_items(name: str, scans: Iterator[Scan | Bad], key: str, robot: str) -> Iterator[Entry]:
    for s in scans:
        if isinstance(s, Bad):
            yield s
            continue
        yield Item(s.stamp, key, LaserScan, partial(_scan, s.stamp, robot, s.angle_min, s.angle_increment,
                                                    s.range_min, s.range_max, s.ranges), f"{name}:{s.line}")


def _breezy_scans(path: Path) -> Iterator[Scan | Bad]:
    for entry in iter_breezyslam(path):
        yield entry if isinstance(entry, Bad) else entry[0]


def open_lidar2d(source: str, robot: str, lidar: str = "front") -> Recording:
    """A CARMEN log, a sarbot scan CSV or a BreezySLAM ``.dat`` as a LaserScan recording."""
    path = Path(source)
    if not path.is_file():
        raise DatasetError(f"{path}: no such 2D LiDAR log")
    key = keys.lidar2d_scan(robot, lidar)
    if is_carmen(path):
        return carmen_recording(path, robot, lidar, odom=False)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return Recording(str(path), lambda: [_scan_items(str(path), iter_scan_csv(path), key, robot)])
    if suffix == ".dat":
        return Recording(str(path), lambda: [_scan_items(str(path), _breezy_scans(path), key, robot)])
    raise DatasetError(f"{path}: not a CARMEN log (.clf/.log[.gz|.bz2]), scan .csv or BreezySLAM .dat")
