"""Frames, rigid transforms, camera projection and calibration files.

Transforms are 4×4 matrices named ``T_<to>_<from>`` so that ``p_to = T_to_from @ p_from``
(DESIGN §9). Calibration files of every supported format load into one
:class:`common.messages.Calibration`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.messages import Calibration, Header


class CalibrationError(ValueError):
    """A calibration file is missing, malformed or inconsistent; the message names it."""


def homogeneous(m: np.ndarray) -> np.ndarray:
    """A 3×4 (or 3×3 rotation) matrix as a 4×4 transform."""
    t = np.eye(4)
    t[: m.shape[0], : m.shape[1]] = m
    return t


def invert(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4×4 transform without a general matrix inverse."""
    r, p = t[:3, :3], t[:3, 3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ p
    return out


def transform(t: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Apply a 4×4 transform to N×3 points (float64 result)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    return xyz @ t[:3, :3].T + t[:3, 3]


def project(p: np.ndarray, t_cam_from: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project N×3 points through ``P @ T_cam_from``; returns (N×2 pixels, N depths).

    Points with depth ≤ 0 are behind the camera: their pixels are meaningless and the
    caller must mask them with ``depth > 0``.
    """
    cam = transform(t_cam_from, xyz)
    uvw = cam @ p[:, :3].T + p[:, 3]
    depth = uvw[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / depth[:, None]
    return uv, cam[:, 2]


def _read_key_values(path: Path) -> dict[str, np.ndarray]:
    try:
        text = path.read_text()
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read calibration: {exc.strerror}") from exc
    out: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip() or ":" not in line:
            continue
        key, _, value = line.partition(":")
        try:
            out[key.strip()] = np.array([float(v) for v in value.split()], dtype=np.float64)
        except ValueError:
            if key.strip() == "calib_time":
                continue
            raise CalibrationError(f"{path}:{lineno}: {key.strip()} is not a list of numbers") from None
    return out


def _need(values: dict[str, np.ndarray], key: str, size: int, path: Path) -> np.ndarray:
    if key not in values:
        raise CalibrationError(f"{path}: missing {key}")
    if values[key].size != size:
        raise CalibrationError(f"{path}: {key} has {values[key].size} numbers, expected {size}")
    return values[key]


def load_kitti_object_calib(
    path: str | Path, image_size: tuple[int, int], robot_id: str = "r1", camera: int = 2
) -> Calibration:
    """KITTI object ``calib/NNNNNN.txt`` → Calibration of camera ``P<camera>``.

    ``T_cam_lidar3d = R0_rect · Tr_velo_to_cam``, so the camera frame is the rectified one
    and ``P2 · T_cam_lidar3d`` is KITTI's ``P2 · R0_rect · Tr_velo_to_cam``.
    ``image_size`` is (width, height) of the image the calibration belongs to.
    """
    path = Path(path)
    v = _read_key_values(path)
    p = _need(v, f"P{camera}", 12, path).reshape(3, 4)
    r0 = _need(v, "R0_rect", 9, path).reshape(3, 3)
    tr = _need(v, "Tr_velo_to_cam", 12, path).reshape(3, 4)
    t_cam_velo = homogeneous(r0) @ homogeneous(tr)
    width, height = image_size
    return Calibration(
        header=Header(stamp=0.0, frame_id="camera", robot_id=robot_id),
        image_width=width,
        image_height=height,
        K=p[:, :3].copy(),
        P=p,
        T_cam_lidar3d=t_cam_velo,
        source=str(path),
    )
