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
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from services.lidar.cloud import voxel_downsample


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


@dataclass(frozen=True)
class RadiusGraph:
    """Every pair of points within ``radius``, with 3D and bird's-eye distances."""

    n: int
    i: np.ndarray
    j: np.ndarray
    dist: np.ndarray
    dist_bev: np.ndarray

    @classmethod
    def build(cls, xyz: np.ndarray, radius: float) -> RadiusGraph:
        pairs = cKDTree(xyz).query_pairs(radius, output_type="ndarray")
        # in row order: every later connected-components call converts a subset of these
        # pairs to a sparse matrix, which costs ~40 % less when they are already sorted
        pairs = pairs[np.argsort(pairs[:, 0] * len(xyz) + pairs[:, 1])]
        i, j = pairs[:, 0], pairs[:, 1]
        delta = xyz[i] - xyz[j]
        bev2 = delta[:, 0] ** 2 + delta[:, 1] ** 2
        return cls(len(xyz), i, j, np.sqrt(bev2 + delta[:, 2] ** 2), np.sqrt(bev2))

    def dbscan(self, edges: np.ndarray, weights: np.ndarray, min_samples: float,
               members: np.ndarray | None = None) -> np.ndarray:
        """DBSCAN labels over the pairs selected by ``edges`` (a mask over the pairs).

        Points outside ``members`` (a mask over the points) are left out: label -1.
        """
        n, i, j, dist = self.n, self.i[edges], self.j[edges], self.dist[edges]
        w = weights if members is None else np.where(members, weights, 0.0)
        core = w + np.bincount(i, w[j], n) + np.bincount(j, w[i], n) >= min_samples
        if members is not None:
            core &= members
        both = core[i] & core[j]
        graph = coo_matrix((np.ones(int(both.sum()), dtype=np.int8), (i[both], j[both])), (n, n))
        comp = connected_components(graph, directed=False)[1]
        labels = np.where(core, comp, -1)
        # a border point (not core, a core neighbour) takes its nearest core neighbour's label
        to_core = core[j] & ~core[i]
        from_core = core[i] & ~core[j]
        if members is not None:
            to_core &= members[i]
            from_core &= members[j]
        border = np.concatenate([i[to_core], j[from_core]])
        anchor = np.concatenate([j[to_core], i[from_core]])
        pick = _nearest(border, np.concatenate([dist[to_core], dist[from_core]]), n)
        labels[border[pick]] = comp[anchor[pick]]
        return compact(labels)

    def attach(self, labels: np.ndarray, members: np.ndarray, radius: float) -> np.ndarray:
        """Give noise points in ``members`` the label of their nearest labelled member."""
        noise = members & (labels < 0)
        ok = (self.dist <= radius) & members[self.i] & members[self.j]
        i, j, dist = self.i[ok], self.j[ok], self.dist[ok]
        fwd = noise[i] & (labels[j] >= 0)
        back = noise[j] & (labels[i] >= 0)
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
    graph = RadiusGraph.build(xyz, eps)
    return graph.dbscan(np.ones(len(graph.i), dtype=bool), w, min_samples)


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
    first = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    c, s = np.cos(_FOOTPRINT_ANGLES), np.sin(_FOOTPRINT_ANGLES)
    pts = xy[order]
    a = pts @ np.stack([c, s])  # N × angles
    b = pts @ np.stack([-s, c])
    ext_a = np.maximum.reduceat(a, first, axis=0) - np.minimum.reduceat(a, first, axis=0)
    ext_b = np.maximum.reduceat(b, first, axis=0) - np.minimum.reduceat(b, first, axis=0)
    best = np.argmin(ext_a * ext_b, axis=1)
    rows = np.arange(len(first))
    ea, eb = ext_a[rows, best], ext_b[rows, best]
    out[lab[first]] = np.stack([np.maximum(ea, eb), np.minimum(ea, eb)], axis=1)
    return out


def _split(
    graph: RadiusGraph, labels: np.ndarray, candidates: np.ndarray, edges: np.ndarray,
    weights: np.ndarray, min_samples: float, min_share: float, attach_radius: float,
) -> np.ndarray:
    """Re-cluster the candidate clusters within themselves; keep splits into ≥ 2 pieces.

    ``edges`` are the pairs the finer clustering may use; pairs across two clusters never
    count, so each piece lies in one parent. A piece must hold ``min_share`` of its
    parent's weight to count as one.
    """
    n = int(labels.max()) + 1
    members = (labels >= 0) & candidates[np.maximum(labels, 0)]
    if not members.any():
        return labels
    sub = graph.dbscan(edges & (labels[graph.i] == labels[graph.j]), weights, min_samples,
                       members)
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
    kept = graph.attach(kept, split, attach_radius)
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
    labels = graph.dbscan(np.ones(len(graph.i), dtype=bool), w, min_samples)
    parent_eps = eps
    for fine_eps in recluster_eps:
        n = int(labels.max()) + 1
        if n == 0:
            break
        size = footprints(vox.points[:, :2], labels, n)
        big = (size[:, 0] > max_length) | (size[:, 1] > max_width)
        labels = _split(graph, labels, big, graph.dist <= fine_eps, w, min_samples, 0.0,
                        parent_eps)
        parent_eps = fine_eps
    n = int(labels.max()) + 1
    if group_gap > 0 and n > 0:
        labels = _split(graph, labels, np.ones(n, dtype=bool), graph.dist_bev <= group_gap, w,
                        min_samples, group_min_share, eps)
    return labels[vox.inverse]
