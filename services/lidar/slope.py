"""Surface normals, slope (paper 004, eq. 1) and the traversability grid (paper 004, §2.1.3).

Normals come from a principal-component fit of the points in each ``cell``-metre voxel
(the same local-plane fit PCL's normal estimation does over a neighbourhood), computed for
all cells at once from running moments, so it costs a few milliseconds per scan. Where a
cell's points are (nearly) collinear, a single LiDAR ring crossing it, a cell three times
larger is tried above the sensor; a point still without a plane has no defined normal and
is reported as NaN rather than guessed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.messages import TraversabilityGrid
from services.lidar.cloud import voxel_downsample

_MIN_CELL_POINTS = 4
_MIN_PLANARITY = 0.05  # middle/largest eigenvalue: below this the points form a line


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a × b of n × 3 arrays: np.cross's arithmetic without its generic set-up,
    which costs more than the products on a few thousand rows."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=1)


def _smallest_eigen(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (ascending, n × 3) and the least eigenvector (n × 3) of symmetric 3×3s.

    Closed form (the trigonometric solution of the characteristic cubic, then a cross
    product of two rows of ``A − λ_min·I``): ~2.5× faster than ``numpy.linalg.eigh`` on
    thousands of tiny matrices, and exact to float64 rounding for these well-scaled ones.
    """
    a11, a22, a33 = cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2]
    a12, a13, a23 = cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 2]
    q = (a11 + a22 + a33) / 3.0
    p1 = a12**2 + a13**2 + a23**2
    p = np.sqrt(((a11 - q) ** 2 + (a22 - q) ** 2 + (a33 - q) ** 2 + 2.0 * p1) / 6.0)
    safe = np.where(p > 0, p, 1.0)
    b11, b22, b33 = (a11 - q) / safe, (a22 - q) / safe, (a33 - q) / safe
    b12, b13, b23 = a12 / safe, a13 / safe, a23 / safe
    det = b11 * (b22 * b33 - b23**2) - b12 * (b12 * b33 - b23 * b13) + b13 * (b12 * b23 - b22 * b13)
    phi = np.arccos(np.clip(det / 2.0, -1.0, 1.0)) / 3.0
    big = q + 2.0 * p * np.cos(phi)
    small = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    vals = np.stack([small, 3.0 * q - big - small, big], axis=1)
    rows = cov - small[:, None, None] * np.eye(3)
    cands = np.stack([_cross(rows[:, 0], rows[:, 1]), _cross(rows[:, 0], rows[:, 2]),
                      _cross(rows[:, 1], rows[:, 2])], axis=1)
    norms = np.linalg.norm(cands, axis=2)
    best = np.argmax(norms, axis=1)
    idx = np.arange(len(cov))
    length = norms[idx, best]
    vec = cands[idx, best] / np.where(length > 0, length, 1.0)[:, None]
    vec[length == 0] = np.nan
    return vals, vec


def _cell_normals(xyz: np.ndarray, cell: float) -> np.ndarray:
    """Normal of the plane fit to each point's ``cell`` voxel; NaN where undefined."""
    vox = voxel_downsample(xyz, cell)
    n_cells = len(vox.points)
    centred = xyz - np.take(vox.points, vox.inverse, axis=0)
    cov = np.empty((n_cells, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            m = np.bincount(vox.inverse, centred[:, a] * centred[:, b], n_cells) / vox.counts
            cov[:, a, b] = m
            cov[:, b, a] = m
    vals, normal = _smallest_eigen(cov)
    normal *= np.where(normal[:, 2] < 0, -1.0, 1.0)[:, None]
    ok = (vox.counts >= _MIN_CELL_POINTS) & (vals[:, 1] > _MIN_PLANARITY * vals[:, 2])
    normal[~ok] = np.nan
    return np.take(normal, vox.inverse, axis=0)


def point_normals(xyz: np.ndarray, cell: float) -> np.ndarray:
    """Unit normal (n_z ≥ 0) of each point's local plane; NaN rows where undefined.

    Two scales: ``cell``, then ``3 × cell`` for the points above the sensor whose small
    cell held a single line (a far ring on a ceiling or a wall), where the larger cell
    takes in the next ring too; that is what lets a sparse ceiling be recognised as level.
    Below the sensor the height above the ground decides instead, so the second pass is
    spent only where the ceiling search needs it.
    """
    normals = np.full((len(xyz), 3), np.nan)
    if len(xyz) == 0:
        return normals
    normals[:] = _cell_normals(xyz, cell)
    missing = np.flatnonzero(np.isnan(normals[:, 0]) & (xyz[:, 2] > 0))
    if len(missing):
        normals[missing] = _cell_normals(np.take(xyz, missing, axis=0), 3.0 * cell)
    return normals


def slope_deg(normals: np.ndarray) -> np.ndarray:
    """Paper 004, eq. (1): ``atan2(n_z, sqrt(n_x² + n_y²)) · 180/π``.

    90° is a level surface (normal straight up) and 0° a vertical one; the steepness of
    the surface, as a ramp angle, is ``90° − slope``.
    """
    return np.degrees(np.arctan2(normals[:, 2], np.sqrt(normals[:, 0] ** 2 + normals[:, 1] ** 2)))


@dataclass(frozen=True)
class GridSpec:
    """Cell (row, col) covers ``x ∈ origin_x + col·resolution …``, ``y`` likewise by row."""

    origin_x: float
    origin_y: float
    resolution: float
    rows: int
    cols: int

    @classmethod
    def covering(
        cls, x: tuple[float, float], y: tuple[float, float], resolution: float
    ) -> GridSpec:
        cols = max(1, int(math.ceil((x[1] - x[0]) / resolution)))
        rows = max(1, int(math.ceil((y[1] - y[0]) / resolution)))
        return cls(x[0], y[0], resolution, rows, cols)

    def index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat cell index of each point and whether it falls inside the grid.

        Paper 004: ``GridX = ⌊(x − OriginX) · InvResolution⌋`` (and GridY from y).
        """
        inv = 1.0 / self.resolution
        gx = np.floor((xy[:, 0] - self.origin_x) * inv).astype(np.int64)
        gy = np.floor((xy[:, 1] - self.origin_y) * inv).astype(np.int64)
        inside = (gx >= 0) & (gx < self.cols) & (gy >= 0) & (gy < self.rows)
        return gy * self.cols + gx, inside

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """x and y of every cell centre, each rows × cols."""
        xs = self.origin_x + (np.arange(self.cols) + 0.5) * self.resolution
        ys = self.origin_y + (np.arange(self.rows) + 0.5) * self.resolution
        return np.meshgrid(xs, ys)


@dataclass(frozen=True)
class PointClasses:
    """What each point means to the robot, decided once and shared by grid and hazards."""

    support: np.ndarray  # ground it can drive on (at ground level, not too steep)
    blocking: np.ndarray  # taller than a step, lower than the robot, or a pit below ground
    steep: np.ndarray  # at ground level but steeper than ``max_slope_deg``
    relative: np.ndarray  # height above the local ground (m)


def classify(
    xyz: np.ndarray,
    heights: np.ndarray,
    ground_like: np.ndarray,
    steepness: np.ndarray,
    spec: GridSpec,
    *,
    obstacle_height: float,
    robot_height: float,
    max_slope_deg: float,
    hole_depth: float,
) -> PointClasses:
    """Split points into support, blocking and steep by height above the *local* ground.

    The local ground of a cell is its lowest ground-like point (else the ground plane), so a
    gentle ramp or a pavement is measured from its own surface, not from a plane fit far
    away. Points higher than ``robot_height`` above it pass overhead and block nothing.
    """
    cell, _ = spec.index(xyz)
    cell = np.clip(cell, 0, spec.rows * spec.cols - 1)
    low = np.full(spec.rows * spec.cols, np.inf)
    np.minimum.at(low, cell[ground_like], heights[ground_like])
    local = np.where(np.isfinite(low), low, 0.0)
    rel = heights - local[cell]
    low_level = (rel <= obstacle_height) & (rel >= -hole_depth)
    steep = low_level & (np.nan_to_num(steepness, nan=0.0) > max_slope_deg)
    blocking = ((rel > obstacle_height) & (rel <= robot_height)) | (rel < -hole_depth)
    return PointClasses(support=low_level & ~steep, blocking=blocking, steep=steep, relative=rel)


def traversability(
    xyz: np.ndarray, classes: PointClasses, spec: GridSpec, safety_radius: float
) -> np.ndarray:
    """Rows × cols uint8: OCCUPIED where a point blocks or is too steep, FREE where the
    robot has ground to drive on, UNKNOWN where nothing was seen.

    Returns inside ``safety_radius`` of the robot are its own body (paper 004: obstacles
    count outside the safety radius); the robot stands on those cells, so they are FREE.
    """
    cells = np.full(spec.rows * spec.cols, TraversabilityGrid.UNKNOWN, dtype=np.uint8)
    idx, inside = spec.index(xyz)
    outside = (xyz[:, 0] ** 2 + xyz[:, 1] ** 2) > safety_radius**2
    use = inside & outside
    cells[idx[use & classes.support]] = TraversabilityGrid.FREE
    cells[idx[use & (classes.blocking | classes.steep)]] = TraversabilityGrid.OCCUPIED
    grid = cells.reshape(spec.rows, spec.cols)
    cx, cy = spec.centres()
    grid[cx**2 + cy**2 <= safety_radius**2] = TraversabilityGrid.FREE
    return grid
