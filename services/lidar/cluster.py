"""DBSCAN clustering of the obstacle points (paper 000: eps 0.8 m), refined where too coarse.

DBSCAN here is Ester et al.'s definition, computed on a radius graph: a KD-tree (scipy)
lists every pair of points within the radius once, a point is *core* if the weights of
its neighbourhood (itself included) reach ``min_samples``, clusters are the connected
components of core points, and a border point joins its nearest core neighbour. The
tests check it against scikit-learn's ``DBSCAN`` on real scans: same core points, same
clusters (scikit-learn gives a border point to whichever cluster reaches it first).

Deliberate improvements over one DBSCAN on every point (figures in the README):

- **Weighted voxels.** DBSCAN runs on ``cluster_voxel`` cell means weighted by the LiDAR
  points they hold, so the core test still counts real returns while a dense near-field
  surface costs tens of neighbours instead of thousands.
- **One graph, several radii.** The pairs within ``eps`` are found once; every finer
  radius below is a filter on their distances, so the hierarchy costs no new search.
- **Hierarchy.** eps 0.8 m keeps the sparse, broken returns of a car in one piece but
  joins things that stand close (a car and a hedge, a parked row). A cluster whose
  smallest bird's-eye rectangle is longer or wider than one object is clustered again,
  within itself, with the next radius of ``recluster_eps`` (0.5 m, then 0.4 m); one that
  stays in one piece keeps all its points, and the points a split leaves as noise rejoin
  the nearest piece.
- **Groups.** People standing together touch within 0.8 m (arms, shoulders) but leave a
  gap on the ground plan, while a car's rings fall onto one continuous outline; a cluster
  that falls apart on the ground plan at ``group_gap`` into pieces that each hold
  ``group_min_share`` of it is split.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from services.lidar.cloud import run_starts, voxel_downsample


def compact(labels: np.ndarray) -> np.ndarray:
    """Renumber cluster labels to 0…K-1 in order of label value, keeping -1 (noise)."""
    keep = labels >= 0
    if not keep.any():
        return np.full_like(labels, -1)
    present = np.zeros(int(labels.max()) + 1, dtype=bool)
    present[labels[keep]] = True
    remap = np.cumsum(present) - 1
    return np.where(keep, remap[np.maximum(labels, 0)], -1)


def _nearest(point: np.ndarray, dist: np.ndarray, n: int) -> np.ndarray:
    """Indices of the entries whose ``dist`` is the smallest among those of their ``point``.

    Exact ties keep both entries (either neighbour is equally near).
    """
    best = np.full(n, np.inf)
    np.minimum.at(best, point, dist)
    return np.flatnonzero(dist == best[point])


def _components(i: np.ndarray, j: np.ndarray, n: int) -> np.ndarray:
    """Connected-component label of each of ``n`` nodes joined by the edges (i, j), i sorted.

    Handed to scipy as the CSR matrix it would otherwise build: with the rows already in
    order that is a bincount, and float64 data is the type it would convert to (a COO
    matrix costs a conversion and a copy per call: measured ~1.4× slower per call).
    """
    indptr = np.zeros(n + 1, dtype=np.intp)
    np.cumsum(np.bincount(i, minlength=n), out=indptr[1:])
    graph = csr_matrix((np.ones(len(j)), j, indptr), shape=(n, n))
    return connected_components(graph, directed=False)[1]


@dataclass(frozen=True)
class RadiusGraph:
    """Every pair of points within ``radius``, with 3D and bird's-eye distances, in row order."""

    n: int
    radius: float
    i: np.ndarray
    j: np.ndarray
    dist: np.ndarray
    dist_bev: np.ndarray

    @classmethod
    def build(cls, xyz: np.ndarray, radius: float) -> RadiusGraph:
        # cells split at their midpoint instead of the median (balanced_tree=False): the
        # same pairs, 10 % sooner on these clouds
        pairs = cKDTree(xyz, balanced_tree=False).query_pairs(radius, output_type="ndarray")
        # in row order, which every connected-components call relies on (``_components``);
        # a stable sort of 16-bit row numbers is a radix sort, a few times faster
        rows = pairs[:, 0].astype(np.uint16) if len(xyz) <= 2**16 else pairs[:, 0]
        pairs = np.take(pairs, np.argsort(rows, kind="stable"), axis=0)
        i, j = np.ascontiguousarray(pairs[:, 0]), np.ascontiguousarray(pairs[:, 1])
        x, y, z = (np.ascontiguousarray(xyz[:, k]) for k in range(3))
        bev2 = (x[i] - x[j]) ** 2 + (y[i] - y[j]) ** 2
        return cls(len(xyz), radius, i, j, np.sqrt(bev2 + (z[i] - z[j]) ** 2), np.sqrt(bev2))

    def within(self, radius: float, *, bev: bool = False) -> RadiusGraph:
        """The pairs within a smaller ``radius`` (bird's-eye distance with ``bev``): the
        finer levels of the hierarchy search no tree, and each works on its own pairs only."""
        keep = np.flatnonzero((self.dist_bev if bev else self.dist) <= radius)
        return RadiusGraph(self.n, self.radius if bev else radius, self.i[keep], self.j[keep],
                           self.dist[keep], self.dist_bev[keep])

    def dbscan(self, weights: np.ndarray, min_samples: float,
               within: np.ndarray | None = None) -> np.ndarray:
        """DBSCAN labels over the pairs.

        With ``within`` (cluster labels, -1 for points left out), only pairs inside one of
        those clusters count, so each new cluster lies within one old one, and the points
        left out get label -1.
        """
        n, i, j, dist = self.n, self.i, self.j, self.dist
        members = None
        if within is not None:
            members = within >= 0
            keep = np.flatnonzero((within[i] == within[j]) & members[i])  # then also j
            i, j, dist = i[keep], j[keep], dist[keep]
        w = weights if members is None else np.where(members, weights, 0.0)
        core = w + np.bincount(i, w[j], n) + np.bincount(j, w[i], n) >= min_samples
        if members is not None:
            core &= members
        ci, cj = core[i], core[j]
        both = np.flatnonzero(ci & cj)
        comp = _components(i[both], j[both], n)
        out = np.where(core, comp, -1)
        # a border point (not core, a core neighbour) takes its nearest core neighbour's label
        to_core, from_core = np.flatnonzero(cj & ~ci), np.flatnonzero(ci & ~cj)
        border = np.concatenate([i[to_core], j[from_core]])
        anchor = np.concatenate([j[to_core], i[from_core]])
        pick = _nearest(border, np.concatenate([dist[to_core], dist[from_core]]), n)
        out[border[pick]] = comp[anchor[pick]]
        return compact(out)

    def attach(self, labels: np.ndarray, members: np.ndarray) -> np.ndarray:
        """Give noise points in ``members`` the label of their nearest labelled point; every
        labelled point must lie in ``members``."""
        noise = members & (labels < 0)
        labelled = labels >= 0
        i, j, dist = self.i, self.j, self.dist
        fwd = np.flatnonzero(noise[i] & labelled[j])
        back = np.flatnonzero(noise[j] & labelled[i])
        pts = np.concatenate([i[fwd], j[back]])
        src = np.concatenate([j[fwd], i[back]])
        pick = _nearest(pts, np.concatenate([dist[fwd], dist[back]]), self.n)
        out = labels.copy()
        out[pts[pick]] = labels[src[pick]]
        return out


def dbscan(
    xyz: np.ndarray, eps: float, min_samples: float, weights: np.ndarray | None = None
) -> np.ndarray:
    """DBSCAN labels (-1 = noise); ``weights`` count the points each sample stands for."""
    if len(xyz) == 0:
        return np.zeros(0, dtype=np.intp)
    w = np.ones(len(xyz)) if weights is None else np.asarray(weights, dtype=np.float64)
    return RadiusGraph.build(xyz, eps).dbscan(w, min_samples)


_FOOTPRINT_ANGLES = np.radians(np.arange(0.0, 90.0, 5.0))


def footprints(xy: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """n × 2 (length, width) of each cluster's smallest bird's-eye rectangle (5° steps).

    The smallest-area rectangle, not the principal axes: the L seen of a car at 45° has
    diagonal principal axes and would look 2.8 m wide. All clusters at once, by grouped
    min/max over the points sorted by label.
    """
    out = np.zeros((n, 2))
    keep = np.flatnonzero(labels >= 0)
    if n == 0 or len(keep) == 0:
        return out
    order = keep[np.argsort(labels[keep])]
    lab = labels[order]
    first = run_starts(lab)
    c, s = np.cos(_FOOTPRINT_ANGLES), np.sin(_FOOTPRINT_ANGLES)
    pts = np.take(xy, order, axis=0)
    a = pts @ np.stack([c, s])  # N × angles
    b = pts @ np.stack([-s, c])
    ext_a = np.maximum.reduceat(a, first, axis=0) - np.minimum.reduceat(a, first, axis=0)
    ext_b = np.maximum.reduceat(b, first, axis=0) - np.minimum.reduceat(b, first, axis=0)
    best = np.argmin(ext_a * ext_b, axis=1)
    rows = np.arange(len(first))
    ea, eb = ext_a[rows, best], ext_b[rows, best]
    out[lab[first]] = np.stack([np.maximum(ea, eb), np.minimum(ea, eb)], axis=1)
    return out


def _too_big(xy: np.ndarray, labels: np.ndarray, n: int, max_length: float,
             max_width: float) -> np.ndarray:
    """Which clusters' ``footprints`` are longer than ``max_length`` or wider than
    ``max_width``. Only where the axis-aligned box allows it is the rectangle searched: no
    rectangle is longer than that box's diagonal, and the smallest one, no larger than the
    box, is at most the square root of its area wide."""
    keep = labels >= 0
    lab, pts = np.compress(keep, labels), np.compress(keep, xy, axis=0)
    lo = np.full((n, 2), np.inf)
    hi = np.full((n, 2), -np.inf)
    for k in range(2):
        np.minimum.at(lo[:, k], lab, pts[:, k])
        np.maximum.at(hi[:, k], lab, pts[:, k])
    dx, dy = (hi - lo).T
    maybe = (np.hypot(dx, dy) > max_length) | (np.sqrt(dx * dy) > max_width)
    big = np.zeros(n, dtype=bool)
    if maybe.any():
        size = footprints(xy, np.where(keep & maybe[np.maximum(labels, 0)], labels, -1), n)
        big = (size[:, 0] > max_length) | (size[:, 1] > max_width)
    return big


def _split(
    fine: RadiusGraph, coarse: RadiusGraph, labels: np.ndarray, candidates: np.ndarray,
    weights: np.ndarray, min_samples: float, min_share: float,
) -> np.ndarray:
    """Re-cluster the candidate clusters within themselves on the ``fine`` pairs; keep
    splits into ≥ 2 pieces.

    Pairs across two clusters never count, so each piece lies in one parent. A piece must
    hold ``min_share`` of its parent's weight to count as one; what a split leaves as
    noise rejoins the nearest piece over the ``coarse`` pairs (the parent's radius).
    """
    n = int(labels.max()) + 1
    members = (labels >= 0) & candidates[np.maximum(labels, 0)]
    if not members.any():
        return labels
    sub = fine.dbscan(weights, min_samples, np.where(members, labels, -1))
    n_sub = int(sub.max()) + 1
    if n_sub < 2:
        return labels
    ok = sub >= 0
    parent_of = np.zeros(n_sub, dtype=np.intp)
    parent_of[sub[ok]] = labels[ok]
    total = np.bincount(labels[members], weights[members], n)
    big = np.bincount(sub[ok], weights[ok], n_sub) >= min_share * total[parent_of]
    pieces = np.bincount(parent_of[big], minlength=n)
    split = members & (pieces[np.maximum(labels, 0)] >= 2)
    if not split.any():
        return labels
    kept = np.where(split & ok & big[np.maximum(sub, 0)], sub, -1)
    kept = coarse.attach(kept, split)
    out = labels.copy()
    out[split] = np.where(kept[split] >= 0, n + kept[split], -1)
    return compact(out)


def cluster_points(
    xyz: np.ndarray,
    weights: np.ndarray,
    *,
    eps: float,
    min_samples: int,
    voxel: float,
    recluster_eps: Sequence[float],
    max_length: float,
    max_width: float,
    group_gap: float,
    group_min_share: float,
) -> np.ndarray:
    """Cluster labels (0…K-1, -1 noise) for obstacle points carrying ``weights`` points each.

    DBSCAN with ``eps`` on ``voxel`` cells; then each radius of ``recluster_eps`` splits the
    clusters still longer than ``max_length`` or wider than ``max_width``; then clusters
    with a ground-plan gap of ``group_gap`` (0: off) split into the groups' members.
    """
    if len(xyz) == 0:
        return np.zeros(0, dtype=np.intp)
    vox = voxel_downsample(xyz, min(voxel, eps / 2))
    w = np.bincount(vox.inverse, weights=weights, minlength=len(vox.points))
    graph = RadiusGraph.build(vox.points, eps)
    labels = graph.dbscan(w, min_samples)
    parent = graph
    for fine_eps in recluster_eps:
        n = int(labels.max()) + 1
        if n == 0:
            break
        big = _too_big(vox.points[:, :2], labels, n, max_length, max_width)
        if not big.any():
            continue
        fine = (parent if fine_eps <= parent.radius else graph).within(fine_eps)
        labels = _split(fine, parent, labels, big, w, min_samples, 0.0)
        parent = fine
    n = int(labels.max()) + 1
    if group_gap > 0 and n > 0:
        labels = _split(graph.within(group_gap, bev=True), graph, labels, np.ones(n, dtype=bool),
                        w, min_samples, group_min_share)
    return labels[vox.inverse]
