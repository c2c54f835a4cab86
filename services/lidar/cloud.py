"""Input hygiene: finite points only, a bounded count, the region of interest, a voxel grid."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def xyz_view(points: np.ndarray) -> np.ndarray:
    """The x, y, z columns of an N×3 or N×4 (x y z intensity) array, without a copy.

    Raises ValueError for anything that is not such an array, so a caller can report it.
    """
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"points must be N×3 or N×4, got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"points must be numeric, got dtype {arr.dtype}")
    return arr[:, :3]


_CROP_BLOCK = 1 << 16  # points per block: the temporaries stay in cache on huge clouds


def crop(
    xyz: np.ndarray,
    roi_x: tuple[float, float],
    roi_y: tuple[float, float],
    roi_z: tuple[float, float],
    min_range: float = 0.0,
) -> np.ndarray:
    """Boolean mask of the finite points inside the box and beyond ``min_range`` (bird's-eye).

    NaN and ±inf fail every comparison, so they drop out here without a separate pass.
    """
    keep = np.empty(len(xyz), dtype=bool)
    r2 = min_range * min_range
    with np.errstate(invalid="ignore", over="ignore"):
        for start in range(0, len(xyz), _CROP_BLOCK):
            block = xyz[start:start + _CROP_BLOCK]
            x, y, z = block[:, 0], block[:, 1], block[:, 2]
            m = (x > roi_x[0]) & (x < roi_x[1]) & (y > roi_y[0]) & (y < roi_y[1])
            m &= (z > roi_z[0]) & (z < roi_z[1])
            if r2 > 0:
                m &= x * x + y * y > r2
            keep[start:start + _CROP_BLOCK] = m
    return keep


def subsample(n: int, cap: int, seed: int) -> np.ndarray | None:
    """Sorted indices of ``cap`` of ``n`` items drawn without replacement, or None if n ≤ cap."""
    if n <= cap:
        return None
    idx = np.random.default_rng(seed).choice(n, size=cap, replace=False)
    idx.sort()
    return idx


@dataclass(frozen=True)
class Voxels:
    """Voxel-grid reduction of a cloud: one mean point per occupied voxel.

    ``inverse[i]`` is the voxel of input point i, ``counts[v]`` how many points voxel v holds,
    so labels found on voxels map back to the points as ``labels[inverse]``.
    """

    points: np.ndarray
    inverse: np.ndarray
    counts: np.ndarray


def cell_keys(xyz: np.ndarray, size: float) -> np.ndarray:
    """Row-major index of each point's ``size``-metre cell in the grid spanning the points,
    over all of ``xyz``'s columns: two points share a key exactly when they share a cell.

    Column by column (numpy reduces an N×3 array over axis 0 one row of three values per
    inner loop, several times slower than a strided pass per column), and 32-bit where the
    grid allows, which sorts a third faster.
    """
    inv = 1.0 / size
    cols = [np.floor(xyz[:, k] * inv) for k in range(xyz.shape[1])]
    lows = [c.min() if len(c) else 0.0 for c in cols]
    dims = [int(c.max() - lo) + 1 if len(c) else 1 for c, lo in zip(cols, lows, strict=True)]
    dtype: type[np.signedinteger] = np.int32 if math.prod(dims) < 2**31 else np.int64
    key: np.ndarray = np.zeros(len(xyz), dtype=dtype)
    for c, lo, dim in zip(cols, lows, dims, strict=True):
        key *= dim
        c -= lo
        key += c.astype(dtype)
    return key


def run_starts(values: np.ndarray) -> np.ndarray:
    """Indices where a new value starts in sorted ``values`` (0 first; empty for empty)."""
    new = np.empty(len(values), dtype=bool)
    if len(values):
        new[0] = True
        np.not_equal(values[1:], values[:-1], out=new[1:])
    return np.flatnonzero(new)


def voxel_downsample(xyz: np.ndarray, size: float) -> Voxels:
    """Mean of the points in each ``size``-metre voxel (what Open3D's voxel_down_sample does);
    voxels in key order. Works for any number of columns (bird's-eye cells on N×2)."""
    dim = xyz.shape[1] if xyz.ndim == 2 else 3
    if len(xyz) == 0:
        return Voxels(np.zeros((0, dim)), np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp))
    key = cell_keys(xyz, size)
    order = np.argsort(key)
    sorted_key = key[order]
    new_voxel = np.empty(len(key), dtype=bool)
    new_voxel[0] = True
    np.not_equal(sorted_key[1:], sorted_key[:-1], out=new_voxel[1:])
    inverse = np.empty(len(key), dtype=np.intp)
    inverse[order] = np.cumsum(new_voxel) - 1
    n = int(inverse[order[-1]]) + 1
    counts = np.bincount(inverse, minlength=n)
    means = np.stack([np.bincount(inverse, xyz[:, k], n) for k in range(dim)], axis=1)
    return Voxels(means / counts[:, None], inverse, counts)


def _rings(elevation_deg: np.ndarray, gap_deg: float) -> np.ndarray:
    """Ring index of each return: elevations sorted, a new ring after each gap over ``gap_deg``
    (a ring's returns share one elevation; binning by a fixed step would split or join rings
    that sit near a bin's edge)."""
    order = np.argsort(elevation_deg)
    ring_sorted = np.cumsum(np.r_[0, np.diff(elevation_deg[order]) > gap_deg])
    out = np.empty(len(order), dtype=np.int64)
    out[order] = ring_sorted
    return out


def airborne_returns(
    xyz: np.ndarray, intensity: np.ndarray, *, max_range: float, max_intensity: float,
    ring_spacing_deg: float, range_jump: float,
) -> np.ndarray:
    """Mask of the returns that look like smoke or dust: near, faint and off every surface.

    A particle in the air returns a weak echo (a surface's intensity is its reflectivity
    times the cosine of incidence; a particle's a few per cent) from a random range along
    its ray. Its ray's neighbours on the same ring go on to the surface behind, or stop at
    other particles at other ranges, while the neighbours of a ray that met a surface meet
    the same surface at nearly the same range, at any incidence. So a return within
    ``max_range``, at most ``max_intensity`` bright, whose previous and next returns along
    its ring (the rings recovered from the elevations, split at gaps of a quarter of
    ``ring_spacing_deg``) both lie more than ``range_jump`` nearer or farther is airborne.
    Works on unordered clouds.
    """
    out = np.zeros(len(xyz), dtype=bool)
    r = np.sqrt(xyz[:, 0] ** 2 + xyz[:, 1] ** 2)
    near = np.flatnonzero(r <= max_range)
    if len(near) < 3 or not (intensity[near] <= max_intensity).any():
        return out
    x, y, z = xyz[:, 0][near], xyz[:, 1][near], xyz[:, 2][near]
    rng = np.sqrt(r[near] ** 2 + z**2)
    ring = _rings(np.degrees(np.arctan2(z, r[near])), ring_spacing_deg / 4.0)
    order = np.argsort(ring * 8.0 + np.arctan2(y, x))  # by ring, then azimuth (span 2π < 8)
    ring_s, rng_s = ring[order], rng[order]
    same_prev = np.r_[False, ring_s[1:] == ring_s[:-1]]
    same_next = np.r_[ring_s[1:] == ring_s[:-1], False]
    jump_prev = ~same_prev | (np.abs(rng_s - np.r_[np.inf, rng_s[:-1]]) > range_jump)
    jump_next = ~same_next | (np.abs(rng_s - np.r_[rng_s[1:], np.inf]) > range_jump)
    faint = intensity[near][order] <= max_intensity
    out[near[order[faint & jump_prev & jump_next]]] = True
    return out
