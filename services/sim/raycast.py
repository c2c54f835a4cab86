"""Vectorised ray casting against oriented boxes and ellipsoids (numpy, float32).

Every solid of the site is a :class:`Primitives` row: a box or an ellipsoid with a centre,
half extents and a rotation (columns = its local axes in the site frame). Sensors cast many
rays from one origin; to keep that fast each sensor tells :func:`cast` which rays can hit
which primitive at all (a pixel rectangle, a range of LiDAR columns), so a ray is only
tested against the few solids in its direction. ``candidates=None`` tests everything
against everything: the brute-force reference the culled result must equal.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

BOX = 0
ELLIPSOID = 1

#: Corner signs of a unit box, corner k has bit i set ⇔ + along axis i.
_SIGNS = np.array([[(k >> i & 1) * 2 - 1 for i in range(3)] for k in range(8)], dtype=np.float32)
#: The 12 edges of a box as pairs of corner indices (corners differing in one bit).
EDGES = np.array([(k, k | 1 << i) for k in range(8) for i in range(3) if not k >> i & 1])

#: Index into a ray array's leading dimensions (slices or index arrays).
RayIndex = tuple[slice | np.ndarray, ...]
_INF = np.float32(np.inf)


def rotation(yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """``Rz(yaw) · Ry(pitch) · Rx(roll)`` (radians), as in :meth:`Odometry.matrix`."""
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


@dataclass(frozen=True)
class Primitives:
    """M solids: ``kind`` (BOX/ELLIPSOID), ``center`` M×3, ``half`` M×3, ``rot`` M×3×3."""

    kind: np.ndarray
    center: np.ndarray
    half: np.ndarray
    rot: np.ndarray

    @classmethod
    def stack(cls, kinds: list[int], centers: list[np.ndarray], halves: list[np.ndarray],
              rots: list[np.ndarray]) -> Primitives:
        return cls(
            kind=np.asarray(kinds, dtype=np.int8).reshape(-1),
            center=np.asarray(centers, dtype=np.float32).reshape(-1, 3),
            half=np.asarray(halves, dtype=np.float32).reshape(-1, 3),
            rot=np.asarray(rots, dtype=np.float32).reshape(-1, 3, 3),
        )

    def __len__(self) -> int:
        return len(self.kind)

    def corners(self) -> np.ndarray:
        """M×8×3 corners of each solid's oriented bounding box (site frame)."""
        local = _SIGNS[None, :, :] * self.half[:, None, :]
        return np.einsum("mij,mkj->mki", self.rot, local) + self.center[:, None, :]

    def extent_along(self, axes: np.ndarray) -> np.ndarray:
        """M×A half extent of each solid along unit ``axes`` (A×3): exact for both kinds."""
        proj = np.abs(np.einsum("mji,aj->mai", self.rot, axes))  # |axis in local frame|
        if not len(self):
            return np.zeros((0, len(axes)), dtype=np.float32)
        box = np.einsum("mai,mi->ma", proj, self.half)
        ell = np.sqrt(np.einsum("mai,mi->ma", proj**2, self.half**2))
        return np.where(self.kind[:, None] == BOX, box, ell).astype(np.float32)

    def distance(self, i: int, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Distance along each ray to solid ``i`` (inf where it misses; 0 from inside).

        ``origin`` is 3 or …×3 and ``dirs`` …×3 (any length, not necessarily unit: the
        result is in units of ``dirs``).
        """
        c, h, r = self.center[i], self.half[i], self.rot[i]
        ol = (np.asarray(origin, dtype=np.float32) - c) @ r
        dl = dirs @ r
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            # one axis at a time: numpy reductions over a length-3 axis are slow
            if self.kind[i] == BOX:
                near, far = _slab(ol[..., 0], dl[..., 0], h[0])
                for a in (1, 2):
                    lo, hi = _slab(ol[..., a], dl[..., a], h[a])
                    near, far = np.maximum(near, lo), np.minimum(far, hi)
                return np.where((near <= far) & (far >= 0), np.maximum(near, 0), _INF)
            # ellipsoid: the unit sphere in coordinates scaled by 1/h
            scaled = [(ol[..., a] / h[a], dl[..., a] / h[a]) for a in range(3)]
            qa = sum(d * d for _, d in scaled)
            qb = sum(o * d for o, d in scaled)
            qc = sum(o * o for o, _ in scaled) - 1
            disc = qb * qb - qa * qc
            root = np.sqrt(np.maximum(disc, 0))
            t_in, t_out = (-qb - root) / qa, (-qb + root) / qa
        return np.where((disc >= 0) & (t_out >= 0) & (qa > 0), np.maximum(t_in, 0), _INF)


def _slab(o: np.ndarray, d: np.ndarray, h: np.floating) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit distance of rays through the slab −h ≤ x ≤ h along one axis."""
    inv = np.float32(1.0) / d
    t1, t2 = (-h - o) * inv, (h - o) * inv
    return np.minimum(t1, t2), np.maximum(t1, t2)


def cast(prims: Primitives, origin: np.ndarray, dirs: np.ndarray, t: np.ndarray,
         hit: np.ndarray, candidates: Iterable[tuple[int, RayIndex]] | None = None) -> None:
    """Lower ``t`` (…) to the nearest solid along ``dirs`` (…×3) and set ``hit`` to its index.

    ``t``/``hit`` come in holding what was already found (planes, or inf/-1) and are
    updated in place. ``candidates`` lists (solid, ray index) pairs worth testing; ``None``
    tests every ray against every solid.
    """
    if candidates is None:
        candidates = ((i, (slice(None),)) for i in range(len(prims)))
    for i, index in candidates:
        d = dirs[index]
        o = origin if origin.ndim == 1 else origin[index]
        ti = prims.distance(i, o, d)
        better = ti < t[index]
        if better.any():
            tv, hv = t[index], hit[index]
            tv[better] = ti[better]
            hv[better] = i
            t[index], hit[index] = tv, hv


def surface_normals(prims: Primitives, points: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """K×3 outward unit normals at surface ``points`` of solids ``hit`` (K); hit < 0 → zero."""
    n = np.zeros(points.shape, dtype=np.float32)
    rows = np.flatnonzero(hit >= 0)
    order = np.argsort(hit[rows], kind="stable")
    rows = rows[order]
    ids = hit[rows]
    for group in np.split(rows, np.flatnonzero(np.diff(ids)) + 1):
        if not len(group):
            continue
        i = int(hit[group[0]])
        r, h = prims.rot[i], prims.half[i]
        pl = (points[group] - prims.center[i]) @ r
        if prims.kind[i] == BOX:  # along the axis where the point is furthest out
            axis = np.argmax(np.abs(pl) / h, axis=-1)
            k = np.arange(len(group))
            nl = np.zeros_like(pl)
            nl[k, axis] = np.sign(pl[k, axis])
        else:  # ellipsoid: ∝ p / h²
            nl = pl / (h * h)
            nl /= np.maximum(np.linalg.norm(nl, axis=-1, keepdims=True), 1e-12)
        n[group] = nl @ r.T
    return n
