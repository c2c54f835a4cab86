"""Walls out before clustering: long vertical surfaces that rise past what the LiDAR sees.

Indoors one DBSCAN radius cannot both keep a sparse object in one piece and keep it apart
from the wall it stands beside (a chair 0.25 m from a corridor wall joins it at 0.8 m),
and a wall cut by the rings into pieces gives object-sized fragments. So the wall points
are taken out first.

A wall is told from an object by two things the LiDAR shows of it:

- **it rises past the view.** Its column of returns reaches the top of the LiDAR's
  vertical field of view at that range (the highest ring: the top ``vertical_resolution``
  band of elevations in the scan, where that ring returns in most directions), the
  ceiling, or ``high`` above the ground, and reaches
  down from there by ``min_drop`` (less near the sensor, where the rings see only a short
  piece: half the field of view's extent at that range), and it stands: no return in its
  direction lies more than ``beyond`` farther and lower than its lowest point (the view
  passes under a slab hanging from the ceiling, never under a wall, even one whose foot
  an object hides). Cars, people lying and furniture end
  below the top ring; a standing person close by does not, hence:
- **it runs long and straight.** Those tall points are fitted with lines (RANSAC, then a
  least-squares refinement); a run of inliers at least ``min_length`` long without a gap of
  ``max_gap`` is a wall. A standing person is at most about 0.6 m wide.

Every obstacle point within ``band`` of a wall's run, at any height, is structure: the
wall's foot and the part of it seen under an overhang go with it. What stands beside the
wall keeps all its points farther than ``band`` from the wall's face.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.lidar.cloud import cell_keys, voxel_downsample

SCORE_SAMPLE = 1500  # points a RANSAC hypothesis is scored on
AZIMUTH_SECTOR_DEG = 2.0  # directions, for the top ring's coverage
TOP_COVERAGE = 0.5  # share of the directions the top ring must return in


@dataclass(frozen=True)
class Wall:
    """A wall's run in the bird's-eye view (sensor frame): from ``a`` to ``b``."""

    a: np.ndarray
    b: np.ndarray
    points: int


@dataclass(frozen=True)
class Polar:
    """Bird's-eye range, elevation and azimuth (radians) of each point seen from the sensor,
    computed once per scan: the wall tests look them up several times."""

    r: np.ndarray
    elevation: np.ndarray
    azimuth: np.ndarray

    @classmethod
    def of(cls, xyz: np.ndarray) -> Polar:
        x, y = xyz[:, 0], xyz[:, 1]
        r = np.sqrt(x * x + y * y)
        return cls(r, np.arctan2(xyz[:, 2], np.maximum(r, 1e-6)), np.arctan2(y, x))


def _fov(polar: Polar, resolution: float) -> tuple[float | None, float, float]:
    """(top, bottom, band) of the scan's elevations in radians; band = one ring spacing.

    The top is the highest ring only where that ring returns in most directions
    (``TOP_COVERAGE`` of the azimuths that return at all): under an open sky the highest
    returns are just the tallest object's, and it would seem to rise past the view. Then
    ``top`` is None.
    """
    elev = polar.elevation
    band = float(np.radians(resolution))
    bottom, top = (float(q) for q in np.quantile(elev, [0.001, 0.999]))
    sector = np.floor(np.degrees(polar.azimuth) / AZIMUTH_SECTOR_DEG)
    sector = (sector - sector.min()).astype(np.int64)
    any_return = np.bincount(sector) > 0
    top_return = np.bincount(np.compress(elev >= top - band, sector), minlength=len(any_return)) > 0
    covered = top_return.sum() / max(1, any_return.sum())
    return (top if covered >= TOP_COVERAGE else None), bottom, band


def seen_beyond(polar: Polar, azimuth: np.ndarray, elevation: np.ndarray,
                distance: np.ndarray, sector_deg: float = 1.0) -> np.ndarray:
    """For each query (``azimuth``, ``elevation``, ``distance``): does some return of
    ``polar`` in the same azimuth sector, below that elevation, lie farther than ``distance``?

    One sort of the returns by (sector, elevation) and a running maximum of their range per
    sector answer all queries by binary search."""
    out = np.zeros(len(azimuth), dtype=bool)
    if len(azimuth) == 0:
        return out
    far = np.flatnonzero(polar.r > distance.min())  # nearer returns can answer no query
    r, el = polar.r[far], polar.elevation[far]
    sector = np.floor(np.degrees(polar.azimuth[far]) / sector_deg)
    key = sector * 10.0 + el  # elevations lie within ±π/2: sectors never mix
    order = np.argsort(key)
    key_s = key[order]
    best = np.maximum.accumulate(r[order] + sector[order] * 1e4) - sector[order] * 1e4
    q_sector = np.floor(np.degrees(azimuth) / sector_deg)
    pos = np.searchsorted(key_s, q_sector * 10.0 + elevation) - 1
    ok = pos >= 0
    same = np.zeros(len(azimuth), dtype=bool)
    same[ok] = np.floor(key_s[pos[ok]] / 10.0 + 0.5) == q_sector[ok]
    out[same] = best[pos[same]] > distance[same]
    return out


def tall_points(xyz: np.ndarray, heights: np.ndarray, candidates: np.ndarray, solid: np.ndarray,
                ceiling_heights: np.ndarray | None, *, cell: float, high: float, min_drop: float,
                beyond: float, resolution_deg: float) -> np.ndarray:
    """Mask of the candidate points in bird's-eye cells whose column rises past the view.

    ``xyz`` is the whole scan, the view the test is about. The columns are of the
    candidates and the ``solid`` points (off the floor: a wall's foot, where local normals
    call it level ground, still shows where it stands)."""
    out = np.zeros(len(xyz), dtype=bool)
    idx = np.flatnonzero(candidates | solid)
    if not candidates.any():
        return out
    polar = Polar.of(xyz)
    top, bottom, band = _fov(polar, resolution_deg)
    p = np.take(xyz, idx, axis=0)
    r, elev = polar.r[idx], polar.elevation[idx]
    reach = heights[idx] >= high
    if top is not None:
        reach |= elev >= top - band
    if ceiling_heights is not None:
        reach |= ceiling_heights[idx] >= -0.3
    inv = voxel_downsample(p[:, :2], cell).inverse
    n = int(inv.max()) + 1
    z_top = np.full(n, -np.inf)
    np.maximum.at(z_top, np.compress(reach, inv), np.compress(reach, p[:, 2]))
    z_low = np.full(n, np.inf)
    np.minimum.at(z_low, inv, p[:, 2])
    r_cell = np.zeros(n)
    np.maximum.at(r_cell, inv, r)
    view = np.inf if top is None else 0.5 * r_cell * (np.tan(top) - np.tan(bottom))
    need = np.minimum(min_drop, view)
    # the view passes under what hangs: returns beyond it, lower than its lowest point
    low = np.full(n, np.inf)
    np.minimum.at(low, inv, elev)
    az = np.zeros(n)
    az[inv] = polar.azimuth[idx]
    tall = np.isfinite(z_top) & (z_top - z_low >= need)
    tall[tall] = ~seen_beyond(polar, az[tall], low[tall], r_cell[tall] + beyond)
    out[idx[tall[inv]]] = True
    return out & candidates


def column_means(xy: np.ndarray, cell: float) -> np.ndarray:
    """One bird's-eye point per occupied ``cell`` (the mean of its points): a wall's column of
    returns counts once, so the line fit costs cells, not returns."""
    return voxel_downsample(xy, cell).points


def _runs(t: np.ndarray, max_gap: float, min_length: float) -> list[tuple[float, float, int]]:
    """(start, end, count) of the runs of positions ``t`` without a gap over ``max_gap``
    that are at least ``min_length`` long."""
    if len(t) == 0:
        return []
    t = np.sort(t)
    cut = np.flatnonzero(np.diff(t) > max_gap)
    starts = np.r_[0, cut + 1]
    ends = np.r_[cut, len(t) - 1]
    long = t[ends] - t[starts] >= min_length
    return [(float(t[s]), float(t[e]), int(e - s + 1))
            for s, e in zip(starts[long], ends[long], strict=True)]


def fit_walls(xy: np.ndarray, *, band: float, min_length: float, max_gap: float,
              min_points: int, max_walls: int, iterations: int, seed: int) -> list[Wall]:
    """Straight runs in the tall points ``xy`` (sequential RANSAC lines)."""
    rng = np.random.default_rng(seed)
    pool = np.ones(len(xy), dtype=bool)
    walls: list[Wall] = []
    for _ in range(max_walls * 2):
        left = np.flatnonzero(pool)
        if len(left) < min_points or len(walls) >= max_walls:
            break
        pts = np.take(xy, left, axis=0)
        pairs = rng.integers(0, len(pts), size=(iterations, 2))
        d = pts[pairs[:, 1]] - pts[pairs[:, 0]]
        length = np.hypot(d[:, 0], d[:, 1])
        ok = length > band
        if not ok.any():
            break
        normal = np.stack([-d[ok, 1], d[ok, 0]], axis=1) / length[ok, None]
        offset = np.einsum("ij,ij->i", normal, pts[pairs[ok, 0]])
        # hypotheses are scored on a random sample of at most SCORE_SAMPLE points
        sample = pts if len(pts) <= SCORE_SAMPLE else pts[rng.choice(len(pts), SCORE_SAMPLE,
                                                                      replace=False)]
        best = int(np.argmax((np.abs(sample @ normal.T - offset) <= band).sum(axis=0)))
        inl = np.abs(pts @ normal[best] - offset[best]) <= band
        if inl.sum() < min_points:
            break
        # least-squares refinement of the line on its inliers, then inliers again
        centre = pts[inl].mean(axis=0)
        direction = np.linalg.svd(pts[inl] - centre, full_matrices=False)[2][0]
        normal1 = np.array([-direction[1], direction[0]])
        inl = np.abs((pts - centre) @ normal1) <= band
        t = (pts[inl] - centre) @ direction
        for lo, hi, count in _runs(t, max_gap, min_length):
            if count >= min_points:
                walls.append(Wall(centre + lo * direction, centre + hi * direction, count))
        pool[left[inl]] = False
    return walls


def near_walls(xy: np.ndarray, walls: list[Wall], band: float) -> np.ndarray:
    """Mask of the points within ``band`` of some wall's run (all walls at once, walls × points)."""
    if not walls or len(xy) == 0:
        return np.zeros(len(xy), dtype=bool)
    a = np.array([w.a for w in walls])
    d = np.array([w.b for w in walls]) - a
    length = np.sqrt((d**2).sum(axis=1))
    u = d / length[:, None]
    normal = np.stack([-u[:, 1], u[:, 0]], axis=1)
    t = u @ xy.T - (u * a).sum(axis=1)[:, None]
    off = np.abs(normal @ xy.T - (normal * a).sum(axis=1)[:, None])
    near = (off <= band) & (t >= -band) & (t <= (length + band)[:, None])
    return np.logical_or.reduce(near, axis=0)


def hanging_points(heights: np.ndarray, xy: np.ndarray, labels: np.ndarray, *, min_height: float,
                   gap: float, cell: float) -> np.ndarray:
    """Mask of the points of tall clusters (reaching ``min_height``) that hang: in their
    bird's-eye ``cell`` a free height of at least ``gap`` lies under them, above the ground
    or between them and the column's lower returns. A slab sloping down from the ceiling onto
    a debris pile joins it and the rubble under it in one cluster reaching the ceiling; on
    the floor, they are apart."""
    out = np.zeros(len(labels), dtype=bool)
    ok = labels >= 0
    if not ok.any():
        return out
    top = np.full(int(labels.max()) + 1, -np.inf)
    np.maximum.at(top, labels[ok], heights[ok])
    idx = np.flatnonzero(ok & (top[np.maximum(labels, 0)] >= min_height))
    if len(idx) == 0:
        return out
    keys = cell_keys(np.take(xy, idx, axis=0), cell)
    col = labels[idx].astype(np.int64) * (int(keys.max()) + 1) + keys
    order = np.lexsort((heights[idx], col))
    h, c = heights[idx][order], col[order]
    first = np.r_[True, c[1:] != c[:-1]]
    below = np.where(first, 0.0, np.r_[0.0, h[:-1]])  # what lies under each point
    opened = (h - below >= gap).astype(np.int64)
    # a point hangs once some gap opened under it in its column: cumulative within the column
    start = np.flatnonzero(first)
    run = np.cumsum(opened)
    run -= np.repeat(run[start] - opened[start], np.diff(np.r_[start, len(h)]))
    out[idx[order[run > 0]]] = True
    return out
