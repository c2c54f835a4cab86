"""Frames, rigid transforms, rotations, camera projection and box overlap: pure math on numpy.

Transforms are 4×4 matrices named ``T_<to>_<from>`` so that ``p_to = T_to_from @ p_from``
(DESIGN §9). Calibration files load in :mod:`common.datasets.calib`.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt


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


def major_axis(xy: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Unit vector of the major axis of N×2 points' (weighted) scatter: the principal
    direction of the 2×2 covariance in closed form, cheaper than an eigen- or SVD solve on
    the few dozen points of a wall or a cluster, called thousands of times a second."""
    w = np.ones(len(xy)) if weights is None else weights
    d = xy - (w @ xy) / w.sum()
    sxx, syy, sxy = float(w @ (d[:, 0] ** 2)), float(w @ (d[:, 1] ** 2)), float(w @ (d[:, 0] * d[:, 1]))
    yaw = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    return np.array([math.cos(yaw), math.sin(yaw)])


# --- rotations -------------------------------------------------------------------------------


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """``Rz(yaw) · Ry(pitch) · Rx(roll)`` (radians), the convention of ``Odometry.matrix``."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx


def matrix_rpy(r: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of a rotation, the inverse of :func:`rpy_matrix`."""
    pitch = float(np.arcsin(np.clip(-r[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(r[2, 1], r[2, 2]))
    yaw = float(np.arctan2(r[1, 0], r[0, 0]))
    return roll, pitch, yaw


def rigid(rotation: np.ndarray, translation: npt.ArrayLike) -> np.ndarray:
    """A 4×4 transform from a 3×3 rotation and a translation."""
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return t


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """N×M intersection over union of pixel boxes ``(x1, y1, x2, y2)``; 0 where the union is empty."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area_a = np.prod(np.clip(a[:, 2:] - a[:, :2], 0, None), axis=1)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0, None), axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)
