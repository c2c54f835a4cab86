"""Input hygiene: finite points only, a bounded count, the region of interest, a voxel grid."""

from __future__ import annotations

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


def voxel_downsample(xyz: np.ndarray, size: float) -> Voxels:
    """Mean of the points in each ``size``-metre voxel (what Open3D's voxel_down_sample does)."""
    if len(xyz) == 0:
        return Voxels(np.zeros((0, 3)), np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp))
    cell = np.floor(xyz * (1.0 / size)).astype(np.int64)
    cell -= cell.min(axis=0)
    dims = cell.max(axis=0) + 1
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(key)
    sorted_key = key[order]
    new_voxel = np.r_[True, sorted_key[1:] != sorted_key[:-1]]
    inverse = np.empty(len(key), dtype=np.intp)
    inverse[order] = np.cumsum(new_voxel) - 1
    n = int(inverse[order[-1]]) + 1
    counts = np.bincount(inverse, minlength=n)
    means = np.stack([np.bincount(inverse, xyz[:, k], n) for k in range(3)], axis=1)
    return Voxels(means / counts[:, None], inverse, counts)
