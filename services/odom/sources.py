"""Odometry sources as recordings: KITTI raw OXTS, CARMEN logs, or none (robot at the origin).

KITTI OXTS follow the devkit (``convertOxtsToPose``): Mercator with the scale of the first
record's latitude, the site frame being the first pose; the base is the Velodyne (the IMU
when the drive has no ``calib_imu_to_velo.txt``). Latitude, longitude and altitude of
each record travel along. Stamps are ``oxts/timestamps.txt``.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from common import keys
from common.datasets import DatasetError
from common.datasets.calib import CalibrationError
from common.datasets.carmen import is_carmen
from common.datasets.kitti import (
    KittiRawDrive,
    OxtsPacket,
    RawFrame,
    open_raw_drive,
    oxts_site_poses,
    read_oxts,
)
from common.datasets.textlog import Bad
from common.geometry import invert
from common.playback.carmen import carmen_recording
from common.playback.poses import PlanarSite, planar_odometry, pose_odometry
from common.playback.timeline import Entry, Item, Recording, ready

DEFAULT_RATE_HZ = 10.0


def oxts_recording(drive: KittiRawDrive, robot: str) -> Recording:
    """The OXTS records of a KITTI raw drive as site-frame odometry of the Velodyne."""
    frames = drive.frames("oxts", ".txt")
    topic = keys.ODOM.bind(robot=robot)
    key = topic.key()
    notes = []
    try:
        t_imu_base: np.ndarray | None = invert(drive.t_velo_imu())
    except CalibrationError:
        t_imu_base = None
        notes.append(f"{drive.date_dir}: no calib_imu_to_velo.txt, odometry is of the IMU")
    n_stamps = len(drive.timestamps("oxts")) if frames else 0
    if frames and len(frames) < n_stamps:
        notes.append(f"{drive.drive_dir / 'oxts'}: {len(frames)} of {n_stamps} records present")

    def stream() -> Iterator[Entry]:
        read: list[tuple[RawFrame, OxtsPacket] | Bad] = []
        for f in frames:
            try:
                read.append((f, read_oxts(f.path)))
            except DatasetError as exc:
                read.append(Bad.of(str(f.path), exc))
        good = [r for r in read if not isinstance(r, Bad)]
        poses = iter(oxts_site_poses([p for _, p in good], t_imu_base))  # site: the first good record
        for r in read:
            if isinstance(r, Bad):
                yield r
                continue
            f, p = r
            msg = pose_odometry(next(poses), f.stamp, robot, v_forward=p.vf, yaw_rate=p.wu,
                                latitude=p.lat, longitude=p.lon, altitude=p.alt)
            yield Item(f.stamp, key, topic.kind, ready(msg), str(f.path))

    span = (frames[0].stamp, frames[-1].stamp) if frames else None
    return Recording(name=str(drive.drive_dir / "oxts"), streams=lambda: [stream()], span=span, notes=notes)


def origin_recording(robot: str, rate_hz: float = DEFAULT_RATE_HZ) -> Recording:
    """A robot standing at the site origin, stamped with the wall clock at ``rate_hz`` (live)."""
    topic = keys.ODOM.bind(robot=robot)
    key = topic.key()
    site = PlanarSite()

    def stream() -> Iterator[Entry]:
        next_t = time.time()
        while True:
            delay = next_t - time.time()
            if delay > 0:
                time.sleep(delay)
            stamp = time.time()
            yield Item(stamp, key, topic.kind, ready(planar_odometry(site, stamp, robot, 0.0, 0.0, 0.0)),
                       "origin")
            next_t += 1.0 / rate_hz

    return Recording(name="origin", streams=lambda: [stream()], live=True)


def open_odom(source: str, robot: str, rate_hz: float = DEFAULT_RATE_HZ) -> Recording:
    """``none`` (robot at the origin), a KITTI raw drive (or its ``oxts/``), or a CARMEN log."""
    if source in ("", "none"):
        return origin_recording(robot, rate_hz)
    path = Path(source)
    if path.is_file():
        if not is_carmen(path):
            raise DatasetError(f"{path}: not a CARMEN log (.clf/.log[.gz|.bz2])")
        return carmen_recording(path, robot, lidar=None, odom=True)
    if not path.is_dir():
        raise DatasetError(f"{path}: no such odometry source ('none', a KITTI raw drive or a CARMEN log)")
    return oxts_recording(open_raw_drive(path), robot)
