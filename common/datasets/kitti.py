"""KITTI object-detection layout: velodyne scans, images, labels, calibration, road planes."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common.geometry import homogeneous, load_kitti_object_calib
from common.messages import Calibration


class DatasetError(ValueError):
    """A data file is missing or malformed; the message names the file (and line)."""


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

    def calibration(self, robot_id: str = "r1") -> Calibration:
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


def read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"{path}: cannot decode image")
    return img


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG from its IHDR chunk."""
    try:
        with path.open("rb") as f:
            head = f.read(24)
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read image: {exc.strerror}") from exc
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n":
        img = read_image(path)
        return img.shape[1], img.shape[0]
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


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


__all__ = [
    "DatasetError", "KittiLabel", "KittiObjectFrame", "homogeneous", "iter_object_frames",
    "plane_in_velo", "read_image", "read_labels", "read_plane", "read_velodyne",
]
