"""KITTI object-detection layout: velodyne scans, images, labels, calibration, road planes."""

from __future__ import annotations

import calendar
import datetime as _dt
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.datasets import DatasetError
from common.datasets.calib import load_kitti_object_calib, load_kitti_raw_calib, read_kitti_rigid
from common.datasets.images import png_size, read_image
from common.geometry import invert, rigid, rpy_matrix
from common.messages import DEFAULT_ROBOT_ID, Calibration

#: The classes the evaluations score (``sarbot eval lidar|fusion``).
EVAL_CLASSES = ("Car", "Pedestrian", "Cyclist")
_EVAL_CLASS_OF = {c.lower(): c for c in EVAL_CLASSES}


def eval_class(label_type: str) -> str | None:
    """The evaluated class a label type names, in any case (other KITTI-format sets, such as
    the Argoverse conversion, spell them in capitals), or None."""
    return _EVAL_CLASS_OF.get(label_type.lower())


@dataclass(frozen=True)
class KittiLabel:
    """One line of ``label_2``; location is the bottom centre of the box, rectified camera frame."""

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: tuple[float, float, float, float]
    dimensions: tuple[float, float, float]  # h, w, l
    location: tuple[float, float, float]
    rotation_y: float

    def center_cam(self) -> np.ndarray:
        """Geometric centre of the 3D box in the rectified camera frame (y points down)."""
        x, y, z = self.location
        return np.array([x, y - self.dimensions[0] / 2.0, z])

    def corners_cam(self) -> np.ndarray:
        """The 8 corners of the 3D box (rectified camera frame), 8×3."""
        h, w, l = self.dimensions
        xs = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * l / 2
        ys = np.array([0, 0, 0, 0, -1, -1, -1, -1]) * h
        zs = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * w / 2
        c, s = np.cos(self.rotation_y), np.sin(self.rotation_y)
        r = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        return (r @ np.vstack([xs, ys, zs])).T + np.array(self.location)


@dataclass(frozen=True)
class KittiObjectFrame:
    name: str
    image_path: Path
    velodyne_path: Path
    calib_path: Path
    label_path: Path | None
    plane_path: Path | None

    def points(self) -> np.ndarray:
        return read_velodyne(self.velodyne_path)

    def image(self) -> np.ndarray:
        return read_image(self.image_path)

    def image_size(self) -> tuple[int, int]:
        """(width, height) read from the PNG header, without decoding the image."""
        return png_size(self.image_path)

    def calibration(self, robot_id: str = DEFAULT_ROBOT_ID) -> Calibration:
        return load_kitti_object_calib(self.calib_path, self.image_size(), robot_id=robot_id)

    def labels(self) -> list[KittiLabel]:
        return read_labels(self.label_path) if self.label_path else []

    def plane(self) -> np.ndarray | None:
        return read_plane(self.plane_path) if self.plane_path else None

    def label_center_velo(self, label: KittiLabel) -> np.ndarray:
        """The label's box centre in the velodyne frame."""
        t = np.linalg.inv(self.calibration().T_cam_lidar3d)
        c = np.append(label.center_cam(), 1.0)
        return (t @ c)[:3]


def read_velodyne(path: Path) -> np.ndarray:
    """A ``.bin`` scan: little-endian float32 N×4 (x, y, z, reflectance)."""
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read point cloud: {exc.strerror}") from exc
    if size % 16:
        raise DatasetError(f"{path}: size {size} is not a multiple of 16 bytes (float32 ×4)")
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)


def read_labels(path: Path) -> list[KittiLabel]:
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read labels: {exc.strerror}") from exc
    out = []
    for lineno, line in enumerate(lines, 1):
        f = line.split()
        if not f:
            continue
        if len(f) < 15:
            raise DatasetError(f"{path}:{lineno}: expected 15 fields, got {len(f)}")
        try:
            v = [float(x) for x in f[1:15]]
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: non-numeric field") from None
        out.append(
            KittiLabel(
                type=f[0], truncated=v[0], occluded=int(v[1]), alpha=v[2],
                bbox=(v[3], v[4], v[5], v[6]), dimensions=(v[7], v[8], v[9]),
                location=(v[10], v[11], v[12]), rotation_y=v[13],
            )
        )
    return out


def read_plane(path: Path) -> np.ndarray:
    """AVOD road plane ``a b c d`` (``a·x + b·y + c·z + d = 0``, rectified camera frame)."""
    try:
        lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read plane: {exc.strerror}") from exc
    for line in lines:
        parts = line.split()
        if len(parts) == 4:
            try:
                return np.array([float(x) for x in parts])
            except ValueError:
                continue
    raise DatasetError(f"{path}: no 'a b c d' plane line")


def plane_in_velo(plane_cam: np.ndarray, t_cam_velo: np.ndarray) -> np.ndarray:
    """A camera-frame plane (a, b, c, d) expressed in the velodyne frame, unit normal, n_z > 0."""
    pv = plane_cam @ t_cam_velo  # plane coefficients transform with T (row vector)
    pv = pv / np.linalg.norm(pv[:3])
    return -pv if pv[2] < 0 else pv


def iter_object_frames(root: str | Path) -> Iterator[KittiObjectFrame]:
    """Frames of a KITTI object folder (``root`` or ``root/training``), sorted by name."""
    root = Path(root)
    if (root / "training" / "velodyne").is_dir():
        root = root / "training"
    velo_dir = root / "velodyne"
    if not velo_dir.is_dir():
        raise DatasetError(f"{root}: not a KITTI object folder (no velodyne/)")
    for velo in sorted(velo_dir.glob("*.bin")):
        name = velo.stem
        image = root / "image_2" / f"{name}.png"
        calib = root / "calib" / f"{name}.txt"
        label = root / "label_2" / f"{name}.txt"
        plane = root / "planes" / f"{name}.txt"
        yield KittiObjectFrame(
            name=name, image_path=image, velodyne_path=velo, calib_path=calib,
            label_path=label if label.exists() else None,
            plane_path=plane if plane.exists() else None,
        )


# --- KITTI raw: timestamps, OXTS, drives -------------------------------------------------------

#: Earth radius of the KITTI devkit's Mercator projection (``latToScale``/``latlonToMercator``).
EARTH_RADIUS = 6378137.0

OXTS_FIELDS = (
    "lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu", "ax", "ay", "az",
    "af", "al", "au", "wx", "wy", "wz", "wf", "wl", "wu", "pos_accuracy", "vel_accuracy",
    "navstat", "numsats", "posmode", "velmode", "orimode",
)


def parse_timestamp(text: str) -> float:
    """``2011-09-26 13:02:25.961661696`` → UNIX seconds, read as UTC (KITTI states no zone).

    Parsed by hand so the nanoseconds survive (``datetime`` keeps microseconds only).
    """
    date, _, clock = text.strip().partition(" ")
    ymd = date.split("-")
    hms = clock.split(":")
    if len(ymd) != 3 or len(hms) != 3:
        raise ValueError(f"not a KITTI timestamp: {text.strip()!r}")
    whole, _, frac = hms[2].partition(".")
    if not (frac.isdigit() or frac == ""):
        raise ValueError(f"not a KITTI timestamp: {text.strip()!r}")
    day = _dt.datetime(int(ymd[0]), int(ymd[1]), int(ymd[2]), int(hms[0]), int(hms[1]), int(whole),
                       tzinfo=_dt.UTC)
    return calendar.timegm(day.utctimetuple()) + (int(frac) / 10 ** len(frac) if frac else 0.0)


def read_timestamps(path: Path) -> np.ndarray:
    """A KITTI raw ``timestamps.txt`` as float64 UNIX seconds, one per line."""
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read timestamps: {exc.strerror}") from exc
    out = np.empty(len(lines), dtype=np.float64)
    n = 0
    for lineno, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            out[n] = parse_timestamp(line)
        except ValueError as exc:
            raise DatasetError(f"{path}:{lineno}: {exc}") from None
        n += 1
    return out[:n]


@dataclass(frozen=True)
class OxtsPacket:
    """One OXTS record; ``values`` follow :data:`OXTS_FIELDS` (degrees, metres, rad, m/s)."""

    values: tuple[float, ...]

    def field(self, name: str) -> float:
        return self.values[OXTS_FIELDS.index(name)]

    lat = property(lambda self: self.values[0], doc="latitude (deg)")
    lon = property(lambda self: self.values[1], doc="longitude (deg)")
    alt = property(lambda self: self.values[2], doc="altitude (m)")
    roll = property(lambda self: self.values[3], doc="rad, 0 = level, positive = left side up")
    pitch = property(lambda self: self.values[4], doc="rad, positive = front down")
    yaw = property(lambda self: self.values[5], doc="rad, 0 = east, counter-clockwise")
    vf = property(lambda self: self.values[8], doc="forward velocity (m/s)")
    wu = property(lambda self: self.values[22], doc="angular rate around the upward axis (rad/s)")


def read_oxts(path: Path) -> OxtsPacket:
    """An ``oxts/data/NNNNNNNNNN.txt`` file: one line of 30 numbers."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read OXTS record: {exc.strerror}") from exc
    fields = text.split()
    if len(fields) != len(OXTS_FIELDS):
        raise DatasetError(f"{path}:1: expected {len(OXTS_FIELDS)} OXTS fields, got {len(fields)}")
    try:
        values = tuple(float(f) for f in fields)
    except ValueError:
        raise DatasetError(f"{path}:1: non-numeric OXTS field") from None
    if not all(np.isfinite(values)) or not (-90 <= values[0] <= 90 and -180 <= values[1] <= 180):
        raise DatasetError(f"{path}:1: latitude/longitude out of range or not finite")
    return OxtsPacket(values)


def oxts_mercator_scale(lat0_deg: float) -> float:
    """The devkit's ``latToScale``: Mercator scale at the first record's latitude."""
    return float(np.cos(np.radians(lat0_deg)))


def oxts_pose(packet: OxtsPacket, scale: float) -> np.ndarray:
    """``T_world_imu`` of one record as in the devkit's ``convertOxtsToPose``: Mercator
    x (east), y (north), altitude z, rotation ``Rz(yaw)·Ry(pitch)·Rx(roll)``."""
    tx = scale * np.radians(packet.lon) * EARTH_RADIUS
    ty = scale * EARTH_RADIUS * np.log(np.tan(np.radians(90.0 + packet.lat) / 2.0))
    return rigid(rpy_matrix(packet.roll, packet.pitch, packet.yaw), [tx, ty, packet.alt])


def oxts_site_poses(packets: list[OxtsPacket], t_imu_base: np.ndarray | None = None) -> list[np.ndarray]:
    """``T_site_base`` for each record: the site frame is the first record's base pose (the
    devkit's ``inv(T_0) · T_i``), base is the IMU unless ``t_imu_base`` (e.g. ``T_imu_velo``)."""
    if not packets:
        return []
    scale = oxts_mercator_scale(packets[0].lat)
    t_ib = np.eye(4) if t_imu_base is None else t_imu_base
    world = [oxts_pose(p, scale) @ t_ib for p in packets]
    origin = invert(world[0])
    return [origin @ w for w in world]


@dataclass(frozen=True)
class RawFrame:
    """One data file of a KITTI raw sensor folder with its timestamp."""

    index: int
    stamp: float
    path: Path


@dataclass(frozen=True)
class KittiRawDrive:
    """A ``<date>/<date>_drive_NNNN_sync`` folder and the date folder with its calibration."""

    drive_dir: Path
    date_dir: Path

    @property
    def name(self) -> str:
        return self.drive_dir.name

    def has(self, sensor: str) -> bool:
        return (self.drive_dir / sensor).is_dir()

    def timestamps(self, sensor: str) -> np.ndarray:
        return read_timestamps(self.drive_dir / sensor / "timestamps.txt")

    def frames(self, sensor: str, suffix: str) -> list[RawFrame]:
        """The data files present for ``sensor`` (e.g. ``image_02``, ``.png``), in index order.

        A drive may hold fewer files than timestamps (a partial copy); a file whose index has
        no timestamp is an error naming the file.
        """
        data = self.drive_dir / sensor / "data"
        if not data.is_dir():
            return []
        stamps = self.timestamps(sensor)
        out = []
        for f in sorted(data.glob(f"*{suffix}")):
            if not f.stem.isdigit():
                continue
            index = int(f.stem)
            if index >= len(stamps):
                raise DatasetError(
                    f"{f}: frame {index} has no line in {self.drive_dir / sensor / 'timestamps.txt'}"
                    f" ({len(stamps)} lines)"
                )
            out.append(RawFrame(index, float(stamps[index]), f))
        return out

    def calibration(self, robot_id: str = DEFAULT_ROBOT_ID, camera: int = 2) -> Calibration:
        return load_kitti_raw_calib(self.date_dir, robot_id=robot_id, camera=camera)

    def t_velo_imu(self) -> np.ndarray:
        return read_kitti_rigid(self.date_dir / "calib_imu_to_velo.txt")


RAW_SENSORS = ("oxts", "velodyne_points", "image_00", "image_01", "image_02", "image_03")


def _is_raw_drive(p: Path) -> bool:
    return "_drive_" in p.name and any((p / s).is_dir() for s in RAW_SENSORS)


def open_raw_drive(path: str | Path) -> KittiRawDrive:
    """A KITTI raw drive from its ``*_sync``/``*_extract`` folder, a sensor folder inside it,
    the date folder holding one drive, or a folder above that."""
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"{path}: no such KITTI raw drive folder")
    for p in (path, path.parent):
        if _is_raw_drive(p):
            return KittiRawDrive(drive_dir=p, date_dir=p.parent)
    drives = sorted(p for p in (*path.glob("*"), *path.glob("*/*")) if p.is_dir() and _is_raw_drive(p))
    if not drives:
        raise DatasetError(f"{path}: no KITTI raw drive (<date>_drive_NNNN_sync) here")
    if len(drives) > 1:
        raise DatasetError(f"{path}: several drives ({', '.join(d.name for d in drives)}); give one")
    return KittiRawDrive(drive_dir=drives[0], date_dir=drives[0].parent)


__all__ = [
    "EVAL_CLASSES", "eval_class", "KittiLabel", "KittiObjectFrame", "iter_object_frames",
    "plane_in_velo", "read_labels", "read_plane", "read_velodyne",
    "KittiRawDrive", "OxtsPacket", "RawFrame", "open_raw_drive", "oxts_pose", "oxts_site_poses",
    "parse_timestamp", "read_oxts", "read_timestamps",
]
