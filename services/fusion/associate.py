"""Camera × 3D LiDAR geometry: clusters into the image, one-to-one matching, pixels onto the floor.

Projection follows DESIGN §7 (``P · T_cam_lidar3d · X``, for KITTI ``P2 · R0_rect ·
Tr_velo_to_cam``). Each cluster's oriented 3D box is clipped at the camera's near plane
before projection, so a box reaching behind the camera still gets the image box of its
visible part instead of a wrapped-around one; a box wholly behind is dropped (counted).

Matching is one-to-one (Hungarian, :func:`scipy.optimize.linear_sum_assignment`) on
``1 − IoU`` of the projected cluster box with the detection box. Paper 000 labels "the
cluster closest to the center of the image"; here that rule breaks ties: each pair's cost
also grows by ``centre_weight`` per box diagonal of offset between the two box centres, so
among clusters overlapping a box about equally the one centred on it wins.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from common.geometry import invert, iou_matrix
from common.messages import Calibration, Cluster, Plane

#: Corner k of a unit box has sign (k&1, k&2, k&4) → (+/−) along its length, width, height.
_SIGNS = np.array([[1 if k >> i & 1 else -1 for i in range(3)] for k in range(8)], dtype=np.float64)
#: The 12 edges: corner pairs that differ in one sign.
_EDGES = np.array([(k, k | 1 << i) for k in range(8) for i in range(3) if not k >> i & 1])
_NO_MATCH = 1e6


def t_base_from(calib: Calibration, frame_id: str) -> np.ndarray:
    """``T_base_<frame>`` for data in ``frame_id``: ``base`` itself, else the 3D LiDAR frame."""
    return np.eye(4) if frame_id == "base" else calib.T_base_lidar3d


def t_cam_from(calib: Calibration, frame_id: str) -> np.ndarray:
    """``T_cam_<frame>`` for clusters in ``frame_id`` (``base`` or the 3D LiDAR frame)."""
    if frame_id == "base":
        return calib.T_cam_lidar3d @ invert(calib.T_base_lidar3d)
    return calib.T_cam_lidar3d


def box_corners(clusters: Sequence[Cluster]) -> np.ndarray:
    """N×8×3 corners of each cluster's oriented box (length along ``obb_yaw``, z vertical)."""
    if not clusters:
        return np.zeros((0, 8, 3))
    centre = np.array([c.obb_center for c in clusters], dtype=np.float64)
    half = np.array([c.obb_size for c in clusters], dtype=np.float64) / 2.0
    yaw = np.array([c.obb_yaw for c in clusters], dtype=np.float64)
    local = _SIGNS[None] * half[:, None, :]
    cos, sin = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = local[..., 0] * cos - local[..., 1] * sin
    y = local[..., 0] * sin + local[..., 1] * cos
    return np.stack([x, y, local[..., 2]], axis=-1) + centre[:, None, :]


@dataclass(frozen=True)
class Projection:
    """Image boxes of N 3D boxes: ``boxes`` N×4 (x1, y1, x2, y2) clipped to the image,
    ``visible`` (some part inside the image), ``behind`` (wholly behind the camera)."""

    boxes: np.ndarray
    visible: np.ndarray
    behind: np.ndarray


def project_boxes(corners: np.ndarray, P: np.ndarray, t_cam: np.ndarray, width: int, height: int,
                  min_depth: float = 0.1) -> Projection:
    """Project N×8×3 box corners (any frame; ``t_cam`` maps it to the camera) with ``P``."""
    n = len(corners)
    if n == 0:
        z = np.zeros((0, 4))
        return Projection(z, np.zeros(0, bool), np.zeros(0, bool))
    cam = corners @ t_cam[:3, :3].T + t_cam[:3, 3]  # N×8×3
    a, b = cam[:, _EDGES[:, 0]], cam[:, _EDGES[:, 1]]  # N×12×3
    za, zb = a[..., 2] - min_depth, b[..., 2] - min_depth
    crosses = za * zb < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(crosses, za / (za - zb), 0.0)
    cut = a + s[..., None] * (b - a)  # points on the near plane where an edge crosses it
    pts = np.concatenate([cam, cut], axis=1)  # N×20×3
    ok = np.concatenate([cam[..., 2] >= min_depth, crosses], axis=1)
    uvw = pts @ P[:, :3].T + P[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[..., :2] / uvw[..., 2:3]
    u = np.where(ok, uv[..., 0], np.nan)
    v = np.where(ok, uv[..., 1], np.nan)
    behind = np.asarray(~ok.any(axis=1))
    boxes = np.zeros((n, 4))
    front = ~behind
    if front.any():
        boxes[front] = np.stack([
            np.nanmin(u[front], axis=1), np.nanmin(v[front], axis=1),
            np.nanmax(u[front], axis=1), np.nanmax(v[front], axis=1),
        ], axis=1)
    boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0.0, float(width))
    boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0.0, float(height))
    visible = front & (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
    return Projection(boxes, visible, behind)


@dataclass(frozen=True)
class Match:
    cluster: int
    detection: int
    iou: float


def match(cluster_boxes: np.ndarray, usable: np.ndarray, det_boxes: np.ndarray, min_iou: float,
          centre_weight: float, allowed: np.ndarray | None = None) -> list[Match]:
    """One-to-one cluster ↔ detection pairs with IoU ≥ ``min_iou`` (module docstring), among
    the ``allowed`` ones (N×M) if given."""
    if len(cluster_boxes) == 0 or len(det_boxes) == 0 or not usable.any():
        return []
    iou = iou_matrix(cluster_boxes, det_boxes)
    if allowed is not None:
        iou = np.where(allowed, iou, 0.0)
    cc = (cluster_boxes[:, :2] + cluster_boxes[:, 2:]) / 2.0
    dc = (det_boxes[:, :2] + det_boxes[:, 2:]) / 2.0
    diag = np.maximum(np.hypot(det_boxes[:, 2] - det_boxes[:, 0], det_boxes[:, 3] - det_boxes[:, 1]), 1.0)
    offset = np.linalg.norm(cc[:, None, :] - dc[None, :, :], axis=2) / diag[None, :]
    ok = (iou >= min_iou) & usable[:, None]
    cost = np.where(ok, 1.0 - iou + centre_weight * np.minimum(offset, 1.0), _NO_MATCH)
    rows, cols = linear_sum_assignment(cost)
    return [Match(int(r), int(c), float(iou[r, c])) for r, c in zip(rows, cols, strict=True) if ok[r, c]]


def behind_feet(closest: np.ndarray, det_boxes: np.ndarray, P: np.ndarray, t_cam: np.ndarray,
                plane: Plane | None, tol_m: float, tol_share: float) -> np.ndarray:
    """N×M: cluster ``i`` lies behind where box ``j`` stands. A box's bottom centre on the
    ground plane (``plane``, in the clusters' frame; ``t_cam`` maps that frame into the
    camera's) is the nearest its object can be: hidden feet or a raised object put the
    bottom edge higher in the image, i.e. farther, never nearer. So a cluster whose closest
    point (N×3, clusters' frame) is more than ``tol_m`` or ``tol_share`` of that depth
    (the larger) deeper in the camera is another object behind it. Measured: the whole-
    frame box of a person standing 2.6 m away matched rubble 4.4 m away, behind her in
    the image, and became a confirmed victim (the synthetic close-pair scene). All False
    without a plane, and for a box whose bottom lies above the horizon."""
    if plane is None or not len(closest) or not len(det_boxes):
        return np.zeros((len(closest), len(det_boxes)), dtype=bool)
    depth = feet_on_ground(det_boxes, P, t_cam, plane)[:, 2]  # NaN above the horizon
    z = (closest @ t_cam[:3, :3].T + t_cam[:3, 3])[:, 2]
    with np.errstate(invalid="ignore"):
        return np.asarray(z[:, None] - depth[None, :] > np.maximum(tol_m, tol_share * depth[None, :]))


def feet_on_ground(det_boxes: np.ndarray, P: np.ndarray, t_cam: np.ndarray, plane: Plane) -> np.ndarray:
    """K×3, camera frame: where each box's bottom centre meets the ground ``plane`` (given in
    the frame ``t_cam`` maps into the camera's); NaN above the horizon (:func:`ground_points`)."""
    n_cam, d_cam = plane_in(plane, invert(t_cam))
    feet = np.column_stack([(det_boxes[:, 0] + det_boxes[:, 2]) / 2.0, det_boxes[:, 3]])
    return ground_points(feet, P, n_cam, d_cam)


def plane_in(plane: Plane, t_frame_target: np.ndarray) -> tuple[np.ndarray, float]:
    """A plane given in some frame, expressed in a target frame; ``t_frame_target`` maps
    target coordinates into the plane's frame."""
    n = np.asarray(plane.normal, dtype=np.float64)
    r, t = t_frame_target[:3, :3], t_frame_target[:3, 3]
    return r.T @ n, float(n @ t + plane.d)


def ground_points(pixels: np.ndarray, P: np.ndarray, normal_cam: np.ndarray, d_cam: float) -> np.ndarray:
    """Back-project pixels (K×2) onto the plane ``n·X + d = 0`` (camera frame); K×3, NaN where
    the pixel's ray does not reach the plane in front of the camera (above the horizon)."""
    if len(pixels) == 0:
        return np.zeros((0, 3))
    m_inv = np.linalg.inv(P[:, :3])
    rays = np.column_stack([pixels, np.ones(len(pixels))]) @ m_inv.T  # X = λ·ray − offset
    offset = m_inv @ P[:, 3]
    denom = rays @ normal_cam
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (normal_cam @ offset - d_cam) / denom
    pts = lam[:, None] * rays - offset
    bad = ~np.isfinite(lam) | (lam <= 0) | (pts[:, 2] <= 0)
    pts[bad] = np.nan
    return pts
