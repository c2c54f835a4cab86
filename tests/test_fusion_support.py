"""Builders shared by the fusion tests: a pinhole camera on a robot, clusters, scans (no tests here)."""

from __future__ import annotations

import math

import numpy as np

from common.messages import (
    Calibration,
    Cluster,
    Detection,
    Detections,
    Header,
    ImageQuality,
    LaserScan,
)
from tests.lidar_scenes import Box

W, H, F = 640, 480, 400.0
#: Optical camera axes from base (x forward, y left, z up): x right, y down, z forward.
R_CAM_BASE = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def calibration(cam_height: float = 0.0, lidar2d_offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
                robot_width: float = 0.5) -> Calibration:
    """A 640×480 camera with f = 400 px (77° hfov) looking along base x; the 3D LiDAR is base."""
    t_cam = np.eye(4)
    t_cam[:3, :3] = R_CAM_BASE
    t_cam[:3, 3] = -R_CAM_BASE @ np.array([0.0, 0.0, cam_height])
    t_cam_l2d = np.eye(4)
    t_cam_l2d[:3, :3] = R_CAM_BASE
    t_cam_l2d[:3, 3] = R_CAM_BASE @ (np.array(lidar2d_offset) - np.array([0.0, 0.0, cam_height]))
    k = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
    return Calibration(
        header=Header(stamp=0.0, frame_id="camera"), image_width=W, image_height=H, K=k,
        P=np.hstack([k, np.zeros((3, 1))]), T_cam_lidar3d=t_cam, T_cam_lidar2d=t_cam_l2d,
        robot_width=robot_width, source="test",
    )


def cluster(x: float, y: float, size: tuple[float, float, float] = (0.5, 0.4, 1.7), z0: float = -0.5,
            n: int = 200, cid: int = 0, yaw: float = 0.0, height: float | None = None,
            profile: tuple[float, ...] = ()) -> Cluster:
    """A cluster standing on a floor at z = ``z0`` (base frame) centred at (x, y)."""
    l, w, h = size
    zc = z0 + h / 2
    centre = (x, y, zc)
    closest = (x - l / 2, y, zc)
    return Cluster(
        id=cid, n_points=n, centroid=centre, center=centre,
        aabb_min=(x - l / 2, y - w / 2, z0), aabb_max=(x + l / 2, y + w / 2, z0 + h),
        obb_center=centre, obb_size=size, obb_yaw=yaw, height=h if height is None else height,
        closest_point=closest, range=float(np.linalg.norm(closest)), height_profile=profile,
    )


Part = tuple[float, float, float]  # length, top above the floor, depth (m)
#: A person lying on the side, head first: head, shoulders, waist, hips, legs.
SIDE_LYING: list[Part] = [(0.22, 0.24, 0.2), (0.45, 0.45, 0.3), (0.25, 0.31, 0.26), (0.28, 0.38, 0.3),
                          (0.55, 0.24, 0.24)]
#: A person lying on the back: head, chest, hips, legs.
BACK_LYING: list[Part] = [(0.22, 0.21, 0.18), (0.6, 0.24, 0.5), (0.3, 0.22, 0.36), (0.63, 0.19, 0.32)]
LOCKER: list[Part] = [(1.8, 0.5, 0.45)]  # knocked over


def lying(x0: float, parts: list[Part], y: float = 1.0, floor: float = -0.5) -> list[Box]:
    """Boxes (for :mod:`tests.lidar_scenes`) on the floor one after another along x
    from ``x0``, centred on ``y``: an object lying there, seen obliquely from the origin."""
    out = []
    for length, top, depth in parts:
        out.append(Box((x0, y - depth / 2, floor), (x0 + length, y + depth / 2, floor + top)))
        x0 += length
    return out


def image_box(calib: Calibration, c: Cluster, grow: float = 0.0) -> tuple[float, float, float, float]:
    """Where a camera would put a box around a cluster (its corners projected), grown by px."""
    from services.fusion.associate import box_corners, project_boxes

    proj = project_boxes(box_corners([c]), calib.P, calib.T_cam_lidar3d, W, H)
    x1, y1, x2, y2 = proj.boxes[0]
    return (max(0.0, x1 - grow), max(0.0, y1 - grow), min(W, x2 + grow), min(H, y2 + grow))


def quality(reason: str | None = None) -> ImageQuality:
    return ImageQuality(brightness=0.02 if reason == "dark" else 0.5, contrast=0.2, haze=0.1,
                        sharpness=100.0, degraded=reason is not None, reason=reason)


def detections(stamp: float, dets: list[Detection], reason: str | None = None, size: tuple[int, int] = (W, H)
               ) -> Detections:
    return Detections(header=Header(stamp=stamp, frame_id="camera"), image_width=size[0],
                      image_height=size[1], detections=dets, quality=quality(reason))


def person(box: tuple[float, float, float, float], score: float = 0.9) -> Detection:
    return Detection(class_id=0, label="person", role="victim", score=score, box=box)


def door(box: tuple[float, float, float, float], score: float = 0.8) -> Detection:
    return Detection(class_id=80, label="door", role="door", score=score, box=box)


def ray_scan(segments: list[tuple[tuple[float, float], tuple[float, float]]], beams: int = 720,
             range_max: float = 12.0, stamp: float = 0.0, noise: float = 0.0, seed: int = 0) -> LaserScan:
    """A 360° scan from the origin against line segments (lidar2d frame), nearest hit per beam."""
    a = -math.pi + np.arange(beams) * (2 * math.pi / beams)
    d = np.stack([np.cos(a), np.sin(a)], axis=1)
    r = np.full(beams, np.inf)
    for (x1, y1), (x2, y2) in segments:
        e = np.array([x2 - x1, y2 - y1])
        # solve t·d = p1 + s·e for t ≥ 0, 0 ≤ s ≤ 1
        den = d[:, 0] * (-e[1]) - d[:, 1] * (-e[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (x1 * (-e[1]) - y1 * (-e[0])) / den
            s = (d[:, 0] * y1 - d[:, 1] * x1) / den
        hit = (np.abs(den) > 1e-12) & (t > 0) & (s >= 0) & (s <= 1)
        r = np.where(hit & (t < r), t, r)
    if noise:
        r = r + np.random.default_rng(seed).normal(0, noise, beams)
    r = np.where(r > range_max, np.inf, r)
    return LaserScan(header=Header(stamp=stamp, frame_id="lidar2d"), angle_min=-math.pi,
                     angle_increment=2 * math.pi / beams, range_min=0.05, range_max=range_max,
                     ranges=r.astype(np.float32))


def door_box(calib: Calibration, left: tuple[float, float], right: tuple[float, float],
             z: tuple[float, float] = (-0.5, 1.5)) -> tuple[float, float, float, float]:
    """Image box of a doorway between two floor points (base frame), from z[0] to z[1]."""
    from common.geometry import project

    pts = np.array([[*left, z[0]], [*left, z[1]], [*right, z[0]], [*right, z[1]]])
    uv, _ = project(calib.P, calib.T_cam_lidar3d, pts)
    return (float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max()))
