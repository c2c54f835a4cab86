"""What ``sarbot replay SOURCE`` can play, each opened as one :class:`Recording`.

- a KITTI object folder: ``image_2`` + ``velodyne`` + ``calib`` per frame, stamped at 10 Hz
  from the moment it is opened (the frames carry no time), each frame's calibration served;
- a KITTI raw drive: ``image_02``, ``velodyne_points`` and ``oxts`` at their timestamps,
  with the drive's calibration;
- a CARMEN log: FLASER scans and odometry;
- an MCAP file made by ``sarbot record`` (or its rotated parts, or a folder of them): every
  channel, payloads byte for byte, at the recorded receive times;
- ``sim:SCENE.yaml``: the synthetic site, rendered frame by frame as it is played.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader

from common import keys
from common.datasets import DatasetError
from common.datasets.calib import load_calibration
from common.datasets.carmen import is_carmen
from common.datasets.images import JpegCache
from common.datasets.kitti import KittiRawDrive, iter_object_frames, open_raw_drive
from common.datasets.mcapio import iter_recording, mcap_files
from common.datasets.textlog import Bad
from common.messages import KINDS
from common.playback.carmen import carmen_recording
from common.playback.timeline import Entry, Item, Recording, combine, ready, synthetic_times
from services.camera.sources import KITTI_RATE_HZ, files_recording
from services.lidar2d.sources import open_lidar2d
from services.lidar3d.sources import scans_recording
from services.odom.sources import oxts_recording


@dataclass(frozen=True)
class Names:
    """Sensor names used in the keys of generated recordings."""

    camera: str = "front"
    lidar3d: str = "top"
    lidar2d: str = "front"


def _calibration_item(t: float, robot: str, path: Path, image_size: tuple[int, int] | None = None) -> Item:
    return Item(t, keys.CALIB.key(robot=robot), keys.CALIB.kind,
                partial(load_calibration, path, robot, image_size), str(path))


def kitti_object_recording(root: Path, robot: str, names: Names, cache: JpegCache,
                           start: float | None = None) -> Recording:
    frames = list(iter_object_frames(root))
    if not frames:
        raise DatasetError(f"{root}: no velodyne/*.bin frames")
    stamps = synthetic_times(len(frames), KITTI_RATE_HZ, time.time() if start is None else start)
    name = str(root)
    camera = files_recording(name, [(t, f.image_path) for t, f in zip(stamps, frames, strict=True)],
                             keys.CAMERA_IMAGE.bind(robot=robot, cam=names.camera), robot, cache)
    lidar = scans_recording(name, [(t, f.velodyne_path) for t, f in zip(stamps, frames, strict=True)],
                            keys.LIDAR3D_POINTS.bind(robot=robot, lidar=names.lidar3d), robot)

    def calib() -> Iterator[Entry]:
        for t, f in zip(stamps, frames, strict=True):
            yield _calibration_item(t, robot, f.calib_path)

    calibs = Recording(name, lambda: [calib()], span=(stamps[0], stamps[-1]))
    return combine(name, [calibs, camera, lidar])


def kitti_raw_recording(drive: KittiRawDrive, robot: str, names: Names, cache: JpegCache) -> Recording:
    parts: list[Recording] = []
    notes: list[str] = []
    images = drive.frames("image_02", ".png")
    scans = drive.frames("velodyne_points", ".bin")
    for sensor, frames in (("image_02", images), ("velodyne_points", scans)):
        if drive.has(sensor) and not frames:
            notes.append(f"{drive.drive_dir / sensor}: no data/ files, stream not replayed")
    if images:
        parts.append(files_recording(str(drive.drive_dir), [(f.stamp, f.path) for f in images],
                                     keys.CAMERA_IMAGE.bind(robot=robot, cam=names.camera), robot, cache))
    if scans:
        parts.append(scans_recording(str(drive.drive_dir), [(f.stamp, f.path) for f in scans],
                                     keys.LIDAR3D_POINTS.bind(robot=robot, lidar=names.lidar3d), robot))
    if drive.has("oxts"):
        parts.append(oxts_recording(drive, robot))
    starts = [p.span[0] for p in parts if p.span is not None]
    if not starts:
        raise DatasetError(f"{drive.drive_dir}: no frames to replay (image_02, velodyne_points, oxts)")
    first = min(starts)
    calib = Recording(str(drive.date_dir), lambda: [iter([_calibration_item(first, robot, drive.date_dir)])])
    out = combine(str(drive.drive_dir), [calib, *parts])
    out.notes[:0] = notes
    return out


def mcap_recording(source: Path) -> Recording:
    """A recording made by ``sarbot record``, played at its receive (log) times."""
    files = mcap_files(source)
    first = last = None
    for path in files:
        try:
            with path.open("rb") as f:
                summary = make_reader(f).get_summary()
        except (McapError, OSError, ValueError, EOFError):
            summary = None  # reported when its messages are read
        if summary is not None and summary.statistics is not None and summary.statistics.message_count:
            s, e = summary.statistics.message_start_time, summary.statistics.message_end_time
            first = s if first is None else min(first, s)
            last = e if last is None else max(last, e)

    def stream() -> Iterator[Entry]:
        for rec in iter_recording(files):
            if isinstance(rec, Bad):
                yield rec
                continue
            kind = KINDS.get(rec.kind)
            if kind is None:
                yield Bad(rec.where, f"unknown message kind {rec.kind!r} on {rec.key}")
                continue
            yield Item(rec.log_time / 1e9, rec.key, kind, ready(rec.payload), rec.where)

    span = (first / 1e9, last / 1e9) if first is not None and last is not None else None
    return Recording(str(source), lambda: [stream()], span=span)


def is_mcap(path: Path) -> bool:
    if path.is_dir():
        return any(path.glob("*.mcap"))
    return path.suffix.lower() == ".mcap"


def open_recording(source: str, robot: str, names: Names | None = None, quality: int = 90,
                   cache: JpegCache | None = None) -> Recording:
    """Open ``source`` (see the module doc); errors name what could not be recognised or read."""
    names = names or Names()
    cache = cache or JpegCache(quality)
    if source.startswith("sim:"):
        from services.replay.sim import sim_recording  # local: loads the renderer only when used

        return sim_recording(source[4:], robot)
    path = Path(source)
    if is_mcap(path):
        return mcap_recording(path)
    if path.is_file():
        if is_carmen(path):
            return carmen_recording(path, robot, names.lidar2d, odom=True)
        return open_lidar2d(source, robot, names.lidar2d)
    if not path.is_dir():
        raise DatasetError(f"{path}: no such file or folder")
    if any((path / sub / "velodyne").is_dir() for sub in (".", "training")):
        return kitti_object_recording(path, robot, names, cache)
    return kitti_raw_recording(open_raw_drive(path), robot, names, cache)
