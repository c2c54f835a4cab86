"""CARMEN logs as recordings: FLASER scans and odometry, shared by the 2D LiDAR and odometry
drivers and the replay.

A CARMEN log is read once for both of its streams, in file order (the order it was logged);
header stamps are the messages' ``ipc_timestamp``. ODOM poses become site-frame odometry;
logs without ODOM messages (e.g. MIT CSAIL) use the ``odom_*`` pose each FLASER carries.
"""

from __future__ import annotations

from collections.abc import Iterator
from functools import partial
from pathlib import Path

from common import keys
from common.datasets.carmen import CarmenLaser, CarmenOdom, CarmenParam, beam_geometry, has_odom, iter_log
from common.datasets.carmen import max_range as carmen_max_range
from common.datasets.textlog import Bad
from common.messages import LaserScan
from common.playback.poses import PlanarSite, planar_odometry
from common.playback.scans import laser_scan
from common.playback.timeline import Entry, Item, Recording, drop_spikes, ready


def _flaser(rec: CarmenLaser, robot: str, range_max: float) -> LaserScan:
    angle_min, inc = beam_geometry(len(rec.ranges))
    return laser_scan(rec.stamp, robot, angle_min, inc, 0.0, range_max, rec.ranges)


def carmen_recording(path: Path, robot: str, lidar: str | None = "front", odom: bool = True) -> Recording:
    """The FLASER scans (on ``lidar``, None: none) and the odometry (``odom``) of a CARMEN log."""
    scan_key = keys.LIDAR2D_SCAN.key(robot=robot, lidar=lidar) if lidar else None
    odom_key = keys.ODOM.key(robot=robot) if odom else None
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
                yield Item(rec.stamp, odom_key, keys.ODOM.kind, ready(msg), where)
                continue
            if scan_key is not None:
                yield Item(rec.stamp, scan_key, keys.LIDAR2D_SCAN.kind,
                           partial(_flaser, rec, robot, carmen_max_range(params)), where)
            if from_flaser and odom_key is not None:
                msg = planar_odometry(site, rec.stamp, robot, *rec.robot_pose)
                yield Item(rec.stamp, odom_key, keys.ODOM.kind, ready(msg), where)

    notes = ["odometry from the FLASER odom_* poses (the log has no ODOM)"] if from_flaser else []
    return Recording(name=str(path), streams=lambda: [drop_spikes(stream())], notes=notes)
