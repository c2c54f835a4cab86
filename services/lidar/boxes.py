"""Per-cluster geometry: centroid, boxes, the closest return, and the object's box centre.

The centroid of what a LiDAR sees of a car is not the car's centre: only the faces towards
the sensor return points, so the centroid sits short of the centre (0.6–1.4 m on the KITTI
cars in ``data/kitti/object``). The centre is therefore taken from a fitted rectangle: the
L-shape fit of Zhang et al. (2017, "Efficient L-shape fitting for vehicle detection using
laser scanners", closeness criterion) finds the orientation, the points' extent along it
gives the visible rectangle, and where the sensor sees only one side along an axis the
rectangle is extended away from the sensor to the typical vehicle dimension
(``vehicle_length`` × ``vehicle_width``), for clusters of a vehicle's height and size.
That is sound because the hidden part of an object lies behind its visible faces: the
visible extent along such an axis is only a lower bound of the true one.

Everything is computed for all clusters at once, over points sorted by label.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.messages import Cluster
from services.lidar.cloud import run_starts
from services.lidar.params import LidarParams

_LSHAPE_MAX_POINTS = 150  # points per cluster the orientation search scores
_LSHAPE_COARSE_DEG = 5.0
_CLOSENESS_FLOOR = 0.01  # d0 of Zhang et al.: distances below 1 cm count as 1 cm
PROFILE_SLICES = 8  # slices of a cluster's height profile along its length


@dataclass(frozen=True)
class Groups:
    """Points sorted by cluster label: ``order`` into the input, ``first`` index of each run."""

    order: np.ndarray
    first: np.ndarray
    label: np.ndarray  # label of each run
    size: np.ndarray

    @classmethod
    def of(cls, labels: np.ndarray, *, stable: bool = False) -> Groups:
        """``stable`` keeps each group's points in input order: a radix sort where the labels
        fit 16 bits, a few times faster than the default sort."""
        keep = np.flatnonzero(labels >= 0)
        lab = labels[keep]
        if stable and len(lab) and int(lab.max()) < 2**16:
            lab = lab.astype(np.uint16)
        order = keep[np.argsort(lab, kind="stable" if stable else None)]
        lab = labels[order]
        first = run_starts(lab)
        return cls(order, first, lab[first], np.diff(first, append=len(lab)))

    def run(self) -> np.ndarray:
        """Run index of each sorted point."""
        return np.repeat(np.arange(len(self.first)), self.size)

    def sorted(self, values: np.ndarray) -> np.ndarray:
        """``values`` in the groups' order (np.take: rows several times faster than [ ])."""
        return np.take(values, self.order, axis=0)

    def sum(self, values: np.ndarray) -> np.ndarray:
        return np.add.reduceat(self.sorted(values), self.first, axis=0)

    def max(self, values: np.ndarray) -> np.ndarray:
        return np.maximum.reduceat(self.sorted(values), self.first, axis=0)

    def min(self, values: np.ndarray) -> np.ndarray:
        return np.minimum.reduceat(self.sorted(values), self.first, axis=0)


def _edge_distance(c: np.ndarray, first: np.ndarray, run: np.ndarray) -> np.ndarray:
    """Distance of each coordinate to the nearer end of its run's extent (per angle).

    The extents are spread back to the points with np.take by run index: np.repeat of
    whole rows is ~6× slower here."""
    hi = np.take(np.maximum.reduceat(c, first), run, axis=0)
    lo = np.take(np.minimum.reduceat(c, first), run, axis=0)
    hi -= c
    np.subtract(c, lo, out=lo)
    return np.minimum(hi, lo, out=hi)


def _closeness(u: np.ndarray, v: np.ndarray, delta: np.ndarray, first: np.ndarray,
               run: np.ndarray) -> np.ndarray:
    """Closeness score (runs × angles) of each run at each angle of ``delta``, the points
    given already rotated to their run's base angle (``u``, ``v``); ``run`` is each point's
    run, ``first`` each run's first point.

    Points near an edge of the run's bounding rectangle at that angle score high, so the
    best angle lines the edges up with the visible sides (an L, or one straight side).
    The angles are shared by all runs, so no per-point trigonometry; float32 is plenty
    for a score.
    """
    cos, sin = np.cos(delta).astype(np.float32), np.sin(delta).astype(np.float32)
    uf, vf = u.astype(np.float32)[:, None], v.astype(np.float32)[:, None]
    d = np.minimum(_edge_distance(uf * cos + vf * sin, first, run),
                   _edge_distance(vf * cos - uf * sin, first, run))
    return np.add.reduceat(1.0 / np.maximum(d, np.float32(_CLOSENESS_FLOOR)), first)


def lshape_yaws(xy: np.ndarray, groups: Groups, step_deg: float) -> np.ndarray:
    """L-shape orientation in [0, π/2) of every cluster: 5° steps, then ``step_deg`` steps
    around each cluster's best coarse angle.

    Each cluster is scored on at most ``_LSHAPE_MAX_POINTS`` of its points, taken evenly.
    """
    stride = np.maximum(1, -(-groups.size // _LSHAPE_MAX_POINTS))
    rank = np.arange(len(groups.order)) - np.repeat(groups.first, groups.size)
    keep = rank % np.repeat(stride, groups.size) == 0
    run = groups.run()[keep]
    pts = np.take(xy, np.compress(keep, groups.order), axis=0)
    first = run_starts(run)  # every cluster keeps its first point: run is 0, 1, 2, …
    coarse_step = max(_LSHAPE_COARSE_DEG, step_deg)
    coarse = np.radians(np.arange(0.0, 90.0, coarse_step))
    best = coarse[np.argmax(_closeness(pts[:, 0], pts[:, 1], coarse, first, run), axis=1)]
    u, v = _rotate(pts[:, 0], pts[:, 1], best[run])
    fine = np.radians(np.arange(-coarse_step + step_deg, coarse_step, step_deg))
    score = _closeness(u, v, fine, first, run)
    return np.mod(best + fine[np.argmax(score, axis=1)], np.pi / 2)


def complete_rects(
    yaw: np.ndarray, lo: np.ndarray, hi: np.ndarray, height: np.ndarray, p: LidarParams
) -> tuple[np.ndarray, np.ndarray]:
    """Extend visible rectangles (bounds ``lo``/``hi`` along axes yaw, yaw+90°) to vehicles.

    Only clusters ``vehicle_min_height``…``vehicle_max_height`` tall that show at least
    ``vehicle_min_visible`` (a person shows ~1 m) and at most 1.5 vehicle lengths are
    completed. The axis already longer than a vehicle's width (+0.3 m) is the length; if
    neither is (an end face seen alone), the length lies along the axis closer to the line
    of sight. An axis is completed only where less than half its typical size shows (one
    face seen, not the object's extent) and the sensor lies beyond one of its two sides:
    that side faces the sensor, and the hidden one is pushed back to the typical size.
    """
    size = hi - lo
    longest = size.max(axis=1)
    eligible = (height >= p.vehicle_min_height) & (height <= p.vehicle_max_height)
    eligible &= (longest >= p.vehicle_min_visible) & (longest <= 1.5 * p.vehicle_length)
    centre = (lo + hi) / 2.0  # in the rectangle's own axes: the line of sight is this vector
    long_axis = np.where(longest > p.vehicle_width + 0.3, np.argmax(size, axis=1),
                         np.argmax(np.abs(centre), axis=1))
    typical = np.where(np.arange(2)[None, :] == long_axis[:, None], p.vehicle_length,
                       p.vehicle_width)
    short = eligible[:, None] & (size < 0.5 * typical)
    front_low = short & (lo > 0)
    front_high = short & (hi < 0)
    return np.where(front_high, hi - typical, lo), np.where(front_low, lo + typical, hi)


def height_profiles(along: np.ndarray, lo: np.ndarray, hi: np.ndarray, heights: np.ndarray,
                    run: np.ndarray, slices: int = PROFILE_SLICES) -> np.ndarray:
    """Highest point above the ground in each of ``slices`` equal slices of every run's
    extent ``lo``…``hi`` along its length (runs × slices, 0 where a slice has no point).

    A box (a knocked-over locker) has the same top all along; a body's top rises and falls
    (head, shoulders, hips, legs); the classifier reads the shape off this profile.
    """
    frac = (along - lo[run]) / np.maximum(hi - lo, 1e-9)[run]
    k = np.clip((frac * slices).astype(np.intp), 0, slices - 1)
    out = np.zeros(len(lo) * slices)
    np.maximum.at(out, run * slices + k, heights)
    return out.reshape(len(lo), slices)


def _rotate(x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates along (yaw, yaw + 90°)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return x * c + y * s, y * c - x * s


def describe_all(
    pts: np.ndarray,
    weights: np.ndarray,
    labels: np.ndarray,
    raw: np.ndarray,
    raw_labels: np.ndarray,
    heights: np.ndarray,
    params: LidarParams,
    occluded: np.ndarray | None = None,
) -> list[Cluster]:
    """Describe every cluster and keep those passing the filters of paper 002.

    ``pts`` are voxel means carrying ``weights`` LiDAR points each, with cluster
    ``labels``; ``raw`` the LiDAR points with ``raw_labels`` (the exact extent, the closest
    real return); ``heights`` the voxels' heights above the ground. Filters: LiDAR points
    within ``cluster_min_points…cluster_max_points``, oriented length up to
    ``cluster_max_length``, height up to ``cluster_max_height``, closest return within
    ``cluster_max_range``. ``occluded`` (per label) sets :attr:`Cluster.occluded_below`.
    """
    p = params
    labelled = labels >= 0
    if not labelled.any():
        return []
    count = np.bincount(labels[labelled], weights[labelled])
    keep = (count >= p.cluster_min_points) & (count <= p.cluster_max_points)
    labels = np.where(labelled & keep[np.maximum(labels, 0)], labels, -1)
    g = Groups.of(labels)
    if len(g.first) == 0:
        return []
    count = g.sum(weights)
    centroid = g.sum(pts * weights[:, None]) / count[:, None]
    height = g.max(heights)
    z_lo, z_hi = g.min(pts[:, 2]), g.max(pts[:, 2])
    # oriented box from the principal axes of the ground plan (2×2 covariance, closed form)
    run = g.run()
    xy = g.sorted(pts[:, :2])
    mean = np.add.reduceat(xy, g.first, axis=0) / g.size[:, None]
    d = xy - np.take(mean, run, axis=0)
    sxx, syy, sxy = (np.add.reduceat(v, g.first)
                     for v in (d[:, 0] ** 2, d[:, 1] ** 2, d[:, 0] * d[:, 1]))
    yaw = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    along, across = _rotate(d[:, 0], d[:, 1], yaw[run])
    a_lo, a_hi = np.minimum.reduceat(along, g.first), np.maximum.reduceat(along, g.first)
    c_lo, c_hi = np.minimum.reduceat(across, g.first), np.maximum.reduceat(across, g.first)
    obb_mid_a, obb_mid_c = (a_lo + a_hi) / 2, (c_lo + c_hi) / 2
    profile = height_profiles(along, a_lo, a_hi, g.sorted(heights), run)
    obb_xy = mean + np.stack([obb_mid_a * np.cos(yaw) - obb_mid_c * np.sin(yaw),
                              obb_mid_a * np.sin(yaw) + obb_mid_c * np.cos(yaw)], axis=1)
    # raw returns: exact axis-aligned box and the return closest to the centroid
    rg = Groups.of(raw_labels, stable=True)  # only extremes are taken: any order will do
    rslot = np.searchsorted(rg.label, g.label)
    raw_sorted = rg.sorted(raw)
    r_lo = np.minimum.reduceat(raw_sorted, rg.first, axis=0)[rslot]
    r_hi = np.maximum.reduceat(raw_sorted, rg.first, axis=0)[rslot]
    rrun = rg.run()
    centre_of_run = np.zeros((len(rg.first), 3))
    centre_of_run[rslot] = centroid
    offset = raw_sorted - np.take(centre_of_run, rrun, axis=0)
    dist2 = np.einsum("ij,ij->i", offset, offset)
    # the first point of each run at its run's smallest distance
    nearest = np.flatnonzero(dist2 == np.minimum.reduceat(dist2, rg.first)[rrun])
    firsts = nearest[run_starts(rrun[nearest])]
    closest = raw_sorted[firsts][rslot]
    rng = np.linalg.norm(closest, axis=1)
    # object centre: L-shape rectangle, completed to a vehicle where only one side shows
    lyaw = lshape_yaws(pts[:, :2], g, p.lshape_angle_step_deg)
    e1, e2 = _rotate(xy[:, 0], xy[:, 1], lyaw[run])
    lo = np.stack([np.minimum.reduceat(e1, g.first), np.minimum.reduceat(e2, g.first)], axis=1)
    hi = np.stack([np.maximum.reduceat(e1, g.first), np.maximum.reduceat(e2, g.first)], axis=1)
    lo, hi = complete_rects(lyaw, lo, hi, height, p)
    m1, m2 = (lo[:, 0] + hi[:, 0]) / 2, (lo[:, 1] + hi[:, 1]) / 2
    centre_xy = np.stack([m1 * np.cos(lyaw) - m2 * np.sin(lyaw),
                          m1 * np.sin(lyaw) + m2 * np.cos(lyaw)], axis=1)
    passed = (a_hi - a_lo <= p.cluster_max_length) & (height <= p.cluster_max_height)
    passed &= rng <= p.cluster_max_range
    k = np.flatnonzero(passed)
    hidden = np.zeros(len(k), dtype=bool)
    if occluded is not None:
        hidden = occluded[g.label[k]]
    # every field as one row of floats per cluster: one tolist() instead of a float() each
    rows = np.column_stack([
        np.round(count[k]), centroid[k], centre_xy[k], (r_lo[k, 2] + r_hi[k, 2]) / 2.0,
        r_lo[k], r_hi[k], obb_xy[k], (z_lo[k] + z_hi[k]) / 2.0, a_hi[k] - a_lo[k],
        c_hi[k] - c_lo[k], z_hi[k] - z_lo[k], yaw[k], np.maximum(height[k], 0.0), closest[k],
        rng[k], profile[k],
    ]).tolist()
    return [
        Cluster(id=n, n_points=int(r[0]), centroid=tuple(r[1:4]), center=tuple(r[4:7]),
                aabb_min=tuple(r[7:10]), aabb_max=tuple(r[10:13]), obb_center=tuple(r[13:16]),
                obb_size=tuple(r[16:19]), obb_yaw=r[19], height=r[20],
                closest_point=tuple(r[21:24]), range=r[24], height_profile=tuple(r[25:]),
                occluded_below=bool(hidden[n]))
        for n, r in enumerate(rows)
    ]
