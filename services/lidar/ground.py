"""Ground and ceiling planes by RANSAC with a normal constraint (papers 002 and 004).

A plane is ``n · p + d = 0`` with a unit normal pointing up (n_z > 0), so ``n · p + d`` is
the height of p above it and ``d`` the height of the sensor above it: the ground has
``d > 0`` (below the sensor), a ceiling ``d < 0``.

Deliberate improvement over RANSAC on every point: the ground is fit to the *lowest point
of each bird's-eye cell* (and a ceiling to the highest), the "lowest point representative"
of ground-segmentation work. Kerbs, pavements, car bodies and vegetation sit above the
road, so on all points a 0.2 m RANSAC band mixes them in and tilts the plane (up to 6° and
0.42 m off the KITTI road planes on the 8 frames in ``data/kitti/object``); on the lower
envelope the worst frame is 1.5° and 0.09 m off. It also makes RANSAC ~10× cheaper.
Hypotheses are drawn and scored all at once from a generator seeded per call, so the same
cloud always gives the same plane.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from services.lidar.cloud import cell_keys, run_starts

REFINE_SAMPLE = 2000  # points the ground's refit uses at most
SCORE_SAMPLE = 1000  # points a RANSAC hypothesis is scored on


@dataclass(frozen=True)
class PlaneFit:
    normal: np.ndarray  # unit, n_z > 0
    d: float
    inliers: int  # envelope cells within the RANSAC threshold

    def height(self, xyz: np.ndarray) -> np.ndarray:
        """Signed height of each point above the plane (m)."""
        return xyz @ self.normal + self.d

    def tilt_deg(self) -> float:
        return math.degrees(math.acos(min(1.0, abs(float(self.normal[2])))))


def envelope(xyz: np.ndarray, cell: float, lowest: bool) -> np.ndarray:
    """Indices of the lowest (or highest) point in each ``cell``-metre bird's-eye cell."""
    if len(xyz) == 0:
        return np.zeros(0, dtype=np.intp)
    key = cell_keys(xyz[:, :2], cell)
    order = np.argsort(key)
    k = key[order]
    first = run_starts(k)
    z = xyz[:, 2][order] if lowest else -xyz[:, 2][order]
    best = np.repeat(np.minimum.reduceat(z, first), np.diff(first, append=len(k)))
    is_best = np.flatnonzero(z == best)
    run = np.searchsorted(first, is_best, side="right") - 1
    return order[is_best[run_starts(run)]]


def _lstsq_plane(xyz: np.ndarray) -> tuple[np.ndarray, float]:
    """Total-least-squares plane through points: normal = least principal axis, n_z ≥ 0."""
    c = xyz.mean(axis=0)
    centred = xyz - c
    n = np.linalg.eigh(centred.T @ centred)[1][:, 0]  # the 3×3 scatter: no SVD of an N×3
    if n[2] < 0:
        n = -n
    return n, float(-n @ c)


def fit_plane(
    xyz: np.ndarray,
    *,
    below: bool,
    threshold: float,
    iterations: int,
    max_tilt_deg: float,
    min_inliers: int,
    max_offset: float = math.inf,
    seed: int = 0,
) -> PlaneFit | None:
    """Best near-horizontal plane below (ground) or above (ceiling) the sensor, or None.

    Candidates through 3 random points must tilt at most ``max_tilt_deg`` from horizontal,
    lie on the requested side of the sensor within ``max_offset`` and gather
    ``min_inliers`` points within ``threshold``; the winner is refit by least squares on
    its inliers (three rounds), and must still meet every constraint.
    """
    n_pts = len(xyz)
    if n_pts < max(3, min_inliers):
        return None
    rng = np.random.default_rng(seed)
    tri = xyz[rng.integers(0, n_pts, size=(iterations, 3))]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normals, axis=1)
    ok = length > 1e-9
    normals = normals[ok] / length[ok, None]
    normals *= np.where(normals[:, 2] < 0, -1.0, 1.0)[:, None]
    ds = -np.einsum("ij,ij->i", normals, tri[ok, 0])
    cos_tilt = math.cos(math.radians(max_tilt_deg))
    side = ds > 0 if below else ds < 0
    ok = (normals[:, 2] >= cos_tilt) & side & (np.abs(ds) <= max_offset)
    if not ok.any():
        return None
    normals, ds = normals[ok], ds[ok]
    # hypotheses are scored on a random sample: the best one's count is what the sample shows
    sample = xyz if n_pts <= SCORE_SAMPLE else xyz[rng.choice(n_pts, SCORE_SAMPLE, replace=False)]
    best = int(np.argmax(np.count_nonzero(np.abs(sample @ normals.T + ds) < threshold, axis=0)))
    n, d = normals[best], float(ds[best])
    inliers = np.abs(xyz @ n + d) < threshold
    for _ in range(3):
        if inliers.sum() < 3:
            return None
        n, d = _lstsq_plane(np.compress(inliers, xyz, axis=0))
        inliers = np.abs(xyz @ n + d) < threshold
    count = int(inliers.sum())
    if count < min_inliers or n[2] < cos_tilt or (d > 0) != below or abs(d) > max_offset:
        return None
    return PlaneFit(normal=n, d=d, inliers=count)


def find_ground(
    xyz: np.ndarray,
    *,
    cell: float,
    threshold: float,
    iterations: int,
    max_tilt_deg: float,
    min_inliers: int,
    min_fraction: float,
    max_depth: float,
    seed: int,
) -> PlaneFit | None:
    """The ground: the best-supported near-horizontal plane through the lowest points.

    It must lie below the sensor (at most ``max_depth``) and hold ``min_fraction`` of the
    occupied cells, so a scene without a floor yields None rather than a stray plane.
    """
    low = np.take(xyz, envelope(xyz, cell, lowest=True), axis=0)
    need = max(min_inliers, int(math.ceil(min_fraction * len(low))))
    fit = fit_plane(
        np.compress(low[:, 2] < 0, low, axis=0), below=True, threshold=threshold, iterations=iterations,
        max_tilt_deg=max_tilt_deg, min_inliers=need, max_offset=max_depth, seed=seed,
    )
    return None if fit is None else _refine(xyz, fit, threshold, iterations, max_tilt_deg, seed)


def _refine(xyz: np.ndarray, fit: PlaneFit, threshold: float, iterations: int,
            max_tilt_deg: float, seed: int) -> PlaneFit:
    """The plane fit again by RANSAC on every point near the envelope's plane, scored by
    points within half the threshold.

    Where the floor is seen only near the sensor (a low-mounted 16-ring LiDAR sees it up
    to about 10 m) the far cells' lowest points are the feet of walls and objects, a few
    centimetres up; one cell, one vote, they tilted a flat floor by 1.2° on the synthetic
    site, enough to lose a person lying on it below ``obstacle_min_height``. Counting
    every point lets the densely seen floor outvote them. Kept only when it still meets the
    tilt constraint and stays within the threshold of the envelope's plane at the sensor.
    """
    near = np.compress(np.abs(fit.height(xyz)) < threshold, xyz, axis=0)
    if len(near) > REFINE_SAMPLE:  # a random sample fits a plane as well, at a fixed cost
        near = np.take(near, np.random.default_rng(seed).choice(len(near), REFINE_SAMPLE,
                                                                 replace=False), axis=0)
    again = fit_plane(near, below=True, threshold=threshold / 2, iterations=max(1, iterations // 3),
                      max_tilt_deg=max_tilt_deg, min_inliers=min(fit.inliers, len(near)),
                      seed=seed + 2)
    if again is None or abs(again.d - fit.d) > threshold:
        return fit
    return again


def _largest_patch(xy: np.ndarray, cell: float) -> np.ndarray:
    """Mask of the points in the largest 8-connected patch of occupied ``cell`` cells."""
    c = np.floor(xy * (1.0 / cell)).astype(np.int64)
    c -= c.min(axis=0)
    image = np.zeros(tuple(c.max(axis=0) + 1), dtype=bool)
    image[c[:, 0], c[:, 1]] = True
    patches, n = ndimage.label(image, structure=np.ones((3, 3), dtype=bool))
    of_point = patches[c[:, 0], c[:, 1]]
    return of_point == np.argmax(np.bincount(of_point, minlength=n + 1)[1:]) + 1


def find_ceiling(
    xyz: np.ndarray,
    level: np.ndarray,
    ground: PlaneFit | None,
    *,
    cell: float,
    threshold: float,
    iterations: int,
    max_tilt_deg: float,
    min_inliers: int,
    min_extent: float,
    min_elevation_deg: float,
    seed: int,
) -> PlaneFit | None:
    """A ceiling: a near-horizontal plane through the highest level points above the sensor.

    Outdoors the highest returns are car roofs, treetops and the top beam sweeping walls;
    four tests keep them out. Only points on level surfaces (``level``, from their
    normals) are candidates; the inliers' largest connected patch must hold
    ``min_inliers`` cells and span ``min_extent`` along both horizontal axes (scattered
    roofs do not join up, a ceiling does); the plane is refit to that patch alone. Where a
    ground is known the ceiling must also be nearly parallel to it. And it must be overhead:
    its patch seen (median) at least ``min_elevation_deg`` above the horizon of the points'
    origin, the sensor. KITTI's top beam (+2°) grazing walls and cars 10–20 m away fits a
    "plane" 0.2–0.6 m above the sensor at 1–2.5° on 4 of its 28 frames; a corridor's
    ceiling is met by beams far steeper than that.
    """
    up = np.compress(level & (xyz[:, 2] > 0), xyz, axis=0)
    high = np.take(up, envelope(up, cell, lowest=False), axis=0)
    fit = fit_plane(
        high, below=False, threshold=threshold, iterations=iterations,
        max_tilt_deg=max_tilt_deg, min_inliers=min_inliers, seed=seed + 1,
    )
    if fit is None:
        return None
    on = np.compress(np.abs(fit.height(high)) < threshold, high, axis=0)
    patch = np.compress(_largest_patch(on[:, :2], cell), on, axis=0)
    if len(patch) < min_inliers or (np.ptp(patch[:, :2], axis=0) < min_extent).any():
        return None
    elevation = np.degrees(np.arctan2(patch[:, 2], np.hypot(patch[:, 0], patch[:, 1])))
    if float(np.median(elevation)) < min_elevation_deg:
        return None
    n, d = _lstsq_plane(patch)
    if n[2] < math.cos(math.radians(max_tilt_deg)) or d >= 0:
        return None
    if ground is not None:
        angle = math.degrees(math.acos(min(1.0, float(n @ ground.normal))))
        if angle > max_tilt_deg:
            return None
    return PlaneFit(normal=n, d=d, inliers=len(patch))
