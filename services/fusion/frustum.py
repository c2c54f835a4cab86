"""And back: the camera tells the LiDAR where to look.

A person box the clusters do not explain (no cluster matched it, or the one matched is no
person's size: two pedestrians merged into one, a person against a car or a wall) is
searched for in the raw scan: the points that project into the box's central columns, in
front of the camera and above the ground plane, are split into groups along the ray
(a gap of ``frustum_gap`` in range starts a new one), and the nearest group that
:func:`services.fusion.shapes.classify_all` sizes as a person (standing, lying, on a
bicycle) is the person's place. The raw points are those before the lidar stage's indoor
and structure filters, so a person beside a wall or merged into a bigger cluster is found.
"""

from __future__ import annotations

import math

import numpy as np

from common import geometry
from common.messages import Cluster
from services.fusion.params import FusionParams
from services.fusion.shapes import classify_all

#: LiDAR shapes a camera person box may be (a rider is a person).
PERSON_SHAPES = ("person", "person_lying", "cyclist")


def project(points: np.ndarray, P: np.ndarray, t_cam: np.ndarray, min_depth: float = 0.1
            ) -> np.ndarray:
    """N×2 pixel (u, v) of the points (N×3, any frame; ``t_cam`` maps it to the camera); NaN
    for points nearer than ``min_depth`` or behind the camera. Once per scan: every box of
    the frame is then a comparison."""
    if len(points) == 0:
        return np.zeros((0, 2))
    uv, depth = geometry.project(P, t_cam, points[:, :3])
    uv[depth < min_depth] = np.nan
    return uv


def in_frustum(points: np.ndarray, box: tuple[float, float, float, float], P: np.ndarray,
               t_cam: np.ndarray, core: float = 0.6, min_depth: float = 0.1,
               uv: np.ndarray | None = None) -> np.ndarray:
    """Mask of the points (N×3, any frame; ``t_cam`` maps it to the camera) in front of the
    camera that project into the box's central ``core`` share of columns (the box's edges
    hold the background) and its rows; ``uv``: their pixels from :func:`project`, if known."""
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    if uv is None:
        uv = project(points, P, t_cam, min_depth)
    x1, y1, x2, y2 = box
    half = (x2 - x1) * core / 2.0
    cx = (x1 + x2) / 2.0
    u, v = uv[:, 0], uv[:, 1]
    with np.errstate(invalid="ignore"):
        return (u >= cx - half) & (u <= cx + half) & (v >= y1) & (v <= y2)


def depth_groups(ranges: np.ndarray, gap: float) -> list[np.ndarray]:
    """Indices of the points grouped along the ray: sorted by range, a gap wider than
    ``gap`` starts a new group; nearest group first."""
    if len(ranges) == 0:
        return []
    order = np.argsort(ranges, kind="stable")
    cuts = np.flatnonzero(np.diff(ranges[order]) > gap) + 1
    return [g for g in np.split(order, cuts) if len(g)]


def as_cluster(points: np.ndarray, heights: np.ndarray, cid: int = 0) -> Cluster:
    """A Cluster of a group of points (N×3) with their heights above the ground: its
    oriented box from the principal axis of the bird's-eye spread, its top above ground."""
    xy = points[:, :2]
    centre_xy = xy.mean(axis=0)
    if len(points) >= 3:
        cov = np.cov((xy - centre_xy).T)
        w, vec = np.linalg.eigh(cov)
        axis = vec[:, int(np.argmax(w))]
    else:
        axis = np.array([1.0, 0.0])
    yaw = math.atan2(float(axis[1]), float(axis[0]))
    rot = np.array([[math.cos(yaw), math.sin(yaw)], [-math.sin(yaw), math.cos(yaw)]])
    local = (xy - centre_xy) @ rot.T
    lo, hi = local.min(axis=0), local.max(axis=0)
    mid = centre_xy + ((lo + hi) / 2.0) @ rot
    z_lo, z_hi = float(points[:, 2].min()), float(points[:, 2].max())
    centre = (float(mid[0]), float(mid[1]), (z_lo + z_hi) / 2.0)
    centroid = points.mean(axis=0)
    closest = points[int(np.argmin(np.linalg.norm(points - centroid, axis=1)))]
    near = points[int(np.argmin(np.linalg.norm(points, axis=1)))]
    return Cluster(
        id=cid, n_points=len(points), centroid=(float(centroid[0]), float(centroid[1]), float(centroid[2])),
        center=centre, aabb_min=tuple(float(v) for v in points.min(axis=0)),
        aabb_max=tuple(float(v) for v in points.max(axis=0)),
        obb_center=centre, obb_size=(float(hi[0] - lo[0]), float(hi[1] - lo[1]), z_hi - z_lo), obb_yaw=yaw,
        height=max(0.0, float(heights.max())),
        closest_point=(float(closest[0]), float(closest[1]), float(closest[2])),
        range=float(np.linalg.norm(near)),
    )


def search(points: np.ndarray, box: tuple[float, float, float, float], P: np.ndarray,
           t_cam: np.ndarray, ground: tuple[np.ndarray, float] | None, params: FusionParams,
           within: tuple[np.ndarray, float] | None = None, uv: np.ndarray | None = None,
           ) -> Cluster | None:
    """The person-shaped group of points (N×3, the ground plane's frame) behind a camera
    person box, as a Cluster (that frame), or None. Points within ``frustum_min_height``
    of the ground are left out (with a ground plane); groups are split along the ray at
    ``frustum_gap``; the nearest one the shapes classify as a person (standing, lying,
    cyclist) wins; with ``within`` (a centre and a radius, bird's eye) only a group whose
    centre lies there (inside the too-big cluster the box was matched to). ``uv``: the
    points' pixels from :func:`project`, done once for all boxes of the scan."""
    mask = in_frustum(points, box, P, t_cam, params.frustum_core, params.min_depth, uv)
    pts = points[mask, :3].astype(np.float64)
    if ground is not None:
        n, d = ground
        heights = pts @ n + d
    else:
        heights = pts[:, 2] - (pts[:, 2].min() if len(pts) else 0.0)
    keep = heights >= params.frustum_min_height
    pts, heights = pts[keep], heights[keep]
    if len(pts) < params.min_points:
        return None
    cam = pts @ t_cam[:3, :3].T + t_cam[:3, 3]
    for g in depth_groups(np.linalg.norm(cam, axis=1), params.frustum_gap):
        if len(g) < params.min_points:
            continue
        c = as_cluster(pts[g], heights[g])
        if within is not None and np.hypot(*(np.asarray(c.center[:2]) - within[0][:2])) > within[1]:
            continue
        if classify_all([c], params)[0].label in PERSON_SHAPES:
            return c
    return None
