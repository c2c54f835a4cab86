"""What a cluster's size says it is, when no camera label is at hand.

A low-cost 3D LiDAR shows the extent of an object, not its look (paper 000), so a cluster
is classified by its height above the ground and the length and width of its oriented
box (paper 002 filters clusters "by size and shape" the same way). Each class is one or
more size ranges; a dimension inside its range scores 1 and the score falls linearly to
0 within ``MARGIN`` outside it, so a cluster at a boundary gets a low confidence rather
than a hard flip; below ``MIN_FIT`` no class is given (``obstacle``). Too few points
classify as ``unknown``.

Walls reach the ceiling or run long: those are ``structure`` (taller than
``structure_min_height`` or longer than ``structure_min_length``), never an obstacle or a
person; so is what hangs overhead (nothing within ``overhead_min_bottom`` of the ground:
a ceiling's ring of returns, a beam; low clearance is the hazard stage's business; not
a person-sized cluster the LiDAR sees only the top of behind something nearer,
:attr:`Cluster.occluded_below`) and
a vertical edge (thin both ways, ``edge_min_extent`` tall: a jamb, a wall's end); so
are flat clusters (thinner than ``min_thickness``) that line up into a long wall
(:func:`wall_pieces`). Any other flat cluster (a panel, a box seen face-on) is an obstacle,
never a person.
The person ranges come from :class:`FusionParams` (standing, lying); vehicle and cyclist
ranges are road-user sizes (KITTI's classes), used for labelling and the KITTI evaluation.

Size alone cannot tell a knocked-over locker from a person lying on the side: both are
~1.8 m long and ~0.45 m high. The cluster's height profile (:attr:`Cluster.height_profile`,
the highest return in equal slices along its length) can: a box has the same top all
along (or the ring that cuts it does), a body's top rises and falls (head, shoulder,
waist, hip, legs). A lying-size cluster higher than a body on its back with a flat top is
a box (:func:`box_likeness`); clusters without a profile are classed by size alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from common.messages import Cluster
from services.fusion.params import FusionParams

MARGIN = 0.15  # m of soft boundary on every range
MIN_FIT = 0.5  # a class fitting worse than this is no label: the cluster is an obstacle
# A body on its back is no higher than its chest (~0.25 m); a lying cluster whose top is
# higher must be a body on its side, whose top rises and falls along it (head, shoulder,
# waist, hip, legs): the same top all along it is a box's (a knocked-over locker, a crate).
BACK_MAX_HEIGHT = (0.28, 0.36)  # m: flatness counts fully above the second, not below the first
FLAT_TOLERANCE = 0.08  # m: a profile slice this close to the top is part of a flat top
FLAT_SHARE = (0.55, 0.8)  # share of slices at the top: a body's below the first, a box's above the second

Range = tuple[float, float]


@dataclass(frozen=True)
class SizeRange:
    """Height above ground, oriented-box length (the longer side) and width."""

    height: Range
    length: Range
    width: Range


@dataclass(frozen=True)
class Shape:
    label: str  # person, person_lying, vehicle, cyclist, structure, obstacle, unknown
    confidence: float

    @property
    def is_person(self) -> bool:
        return self.label in ("person", "person_lying")


_ROAD: dict[str, tuple[SizeRange, ...]] = {
    # a car seen whole (long), end-on (wide), or a sparse far one (low and longish)
    "vehicle": (
        SizeRange((1.0, 2.4), (2.3, 6.5), (0.0, 2.6)),
        SizeRange((1.0, 2.4), (1.1, 6.5), (1.1, 2.6)),
        SizeRange((0.9, 1.55), (1.3, 6.5), (0.0, 2.6)),
    ),
    "cyclist": (SizeRange((1.4, 2.1), (1.2, 2.3), (0.0, 1.0)),),
}


def _soft(values: np.ndarray, rng: Range) -> np.ndarray:
    lo, hi = rng
    gap = np.maximum(lo - values, values - hi)
    return np.clip(1.0 - np.maximum(gap, 0.0) / MARGIN, 0.0, 1.0)


def _ramp(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """0 at or below ``lo``, 1 at or above ``hi``, linear between."""
    return np.clip((x - lo) / (hi - lo), 0.0, 1.0)


def profiles(clusters: Sequence[Cluster]) -> np.ndarray:
    """N×S height profiles (:attr:`Cluster.height_profile`), shorter ones padded with empty
    slices (0); S is 0 when no cluster carries one."""
    width = max((len(c.height_profile) for c in clusters), default=0)
    out = np.zeros((len(clusters), width))
    for i, c in enumerate(clusters):
        out[i, :len(c.height_profile)] = c.height_profile
    return out


def top_flatness(profile: np.ndarray) -> np.ndarray:
    """Share of each profile's slices with returns whose top is within ``FLAT_TOLERANCE`` of
    the highest: 1 for a box's flat top, lower where the top rises and falls; NaN without
    a profile."""
    seen = profile > 0
    top = profile.max(axis=1, initial=0.0)
    at_top = seen & (profile >= top[:, None] - FLAT_TOLERANCE)
    with np.errstate(invalid="ignore", divide="ignore"):
        return at_top.sum(axis=1) / seen.sum(axis=1)


def box_likeness(profile: np.ndarray) -> np.ndarray:
    """0..1 per cluster: how much its profile says "a box lying there, not a body": a flat
    top higher than a body on its back reaches (module constants); 0 without a profile."""
    top = profile.max(axis=1, initial=0.0)
    flat = np.nan_to_num(top_flatness(profile), nan=0.0)
    return _ramp(flat, *FLAT_SHARE) * _ramp(top, *BACK_MAX_HEIGHT)


def size_ranges(params: FusionParams) -> dict[str, tuple[SizeRange, ...]]:
    """Every class's ranges; persons from the parameters."""
    return {
        "person": (SizeRange((params.person_min_height, params.person_max_height),
                             (0.0, params.person_max_footprint), (0.0, 1.0)),),
        "person_lying": (SizeRange((0.15, params.lying_max_height),
                                   (params.lying_min_length, params.lying_max_length),
                                   (0.0, params.lying_max_width)),),
        **_ROAD,
    }


def dimensions(clusters: Sequence[Cluster]) -> np.ndarray:
    """N×3 (height above ground, length, width) with length ≥ width."""
    a = np.array([(c.height, c.obb_size[0], c.obb_size[1]) for c in clusters], dtype=np.float64)
    a = a.reshape(-1, 3)
    return np.column_stack([a[:, 0], a[:, 1:].max(axis=1), a[:, 1:].min(axis=1)])


def classify_all(clusters: Sequence[Cluster], params: FusionParams,
                 ranges: dict[str, tuple[SizeRange, ...]] | None = None) -> list[Shape]:
    """The best-fitting class of each cluster and its confidence (0..1), scaled by point support."""
    if not clusters:
        return []
    dims = dimensions(clusters)
    h, l, w = dims[:, 0], dims[:, 1], dims[:, 2]
    table = ranges or size_ranges(params)
    labels = list(table)
    scores = np.stack([
        np.max([_soft(h, r.height) * _soft(l, r.length) * _soft(w, r.width) for r in table[k]], axis=0)
        for k in labels
    ], axis=1)
    extent = np.array([c.obb_size[2] for c in clusters], dtype=np.float64)
    if "person_lying" in labels:  # a flat-topped box is no body lying on its side
        k = labels.index("person_lying")
        scores[:, k] *= 1.0 - box_likeness(profiles(clusters))
        far = np.array([c.range for c in clusters], dtype=np.float64) > params.lying_max_range
        scores[(w < params.lying_min_width) | far, k] = 0.0
    hidden = np.array([c.occluded_below for c in clusters], dtype=bool)
    bottom = h - extent
    best = scores.argmax(axis=1)
    points = np.array([c.n_points for c in clusters], dtype=np.float64)
    support = np.minimum(1.0, points / (3.0 * params.min_points))
    flat = w < params.min_thickness
    # a person-sized cluster whose lower part something nearer hides does not hang: it
    # stands behind that (a person behind a car); anything else seen floating stays structure
    standing = (np.array(labels)[best] == "person") & (scores[np.arange(len(best)), best] >= MIN_FIT)
    bottom[hidden & standing] = 0.0
    # a vertical line of returns, thin both ways: the edge of a wall, a jamb, a pipe
    edge = (l < 2 * params.min_thickness) & flat & (extent >= params.edge_min_extent)
    wall = wall_pieces(clusters, flat, params.structure_min_length)
    out = []
    for i in range(len(clusters)):
        if points[i] < params.min_points:
            out.append(Shape("unknown", 0.0))
        elif (h[i] >= params.structure_min_height or l[i] >= params.structure_min_length or wall[i]
              or bottom[i] >= params.overhead_min_bottom or edge[i]):
            out.append(Shape("structure", 1.0))
        elif flat[i] or scores[i, best[i]] < MIN_FIT:  # a panel or a box's face: not a person
            out.append(Shape("obstacle", float(support[i])))
        else:
            out.append(Shape(labels[best[i]], float(scores[i, best[i]] * (0.5 + 0.5 * support[i]))))
    return out


def wall_pieces(clusters: Sequence[Cluster], flat: np.ndarray, min_length: float,
                max_angle_deg: float = 10.0, max_offset: float = 0.15, max_gap: float = 1.0) -> np.ndarray:
    """Which flat clusters are pieces of one long wall: chains of flat clusters lying on one
    line (directions within ``max_angle_deg``, centres within ``max_offset`` of each other's
    line, ends within ``max_gap``) that together reach ``min_length``. A sparse LiDAR cuts a
    wall into pieces of an object's size; joined up, they are a wall again."""
    idx = np.flatnonzero(flat)
    out = np.zeros(len(clusters), dtype=bool)
    if len(idx) < 2:
        return out
    thin = [clusters[int(i)] for i in idx]
    c = np.array([k.obb_center[:2] for k in thin])
    yaw = np.array([k.obb_yaw for k in thin])
    half = np.array([max(k.obb_size[0], k.obb_size[1]) for k in thin]) / 2.0
    u = np.column_stack([np.cos(yaw), np.sin(yaw)])
    rel = c[None, :, :] - c[:, None, :]  # [i, j]: j's centre seen from i
    along = np.einsum("ijk,ik->ij", rel, u)
    across = np.abs(np.einsum("ijk,ik->ij", rel, np.column_stack([-u[:, 1], u[:, 0]])))
    parallel = np.abs(np.sin(yaw[:, None] - yaw[None, :])) < np.sin(np.radians(max_angle_deg))
    near = np.abs(along) - half[:, None] - half[None, :] < max_gap
    linked = parallel & (np.maximum(across, across.T) < max_offset) & near
    _, group = connected_components(csr_matrix(linked), directed=False)
    for g in np.unique(group):
        members = np.flatnonzero(group == g)
        if len(members) < 2:
            continue
        base, axis = c[members[0]], u[members[0]]
        t = (c[members] - base) @ axis
        extent = float((t + half[members]).max() - (t - half[members]).min())
        if extent >= min_length:
            out[idx[members]] = True
    return out


def classify(cluster: Cluster, params: FusionParams) -> Shape:
    """One cluster's class (see :func:`classify_all`)."""
    return classify_all([cluster], params)[0]
