"""People standing together, clustered as one, split into one cluster each.

DBSCAN at 0.8 m (paper 000) joins people who stand closer than that, and the ground-plan
gap of ``cluster.py`` only separates those who leave a gap at every height: people side
by side touch at the arms, shoulders or legs. On KITTI (``data/kitti/more``) 5 of 9
pedestrians were lost that way, as one 1.4–2.5 m wide "cyclist" or "vehicle".

What still tells them apart is their tops. Seen along the group (its principal axis in
the ground plan), the highest return in each ``people_bin`` slice rises to a head or a
shoulder per person and falls between two people; a car's roof, a box or a wall keeps
its top along its length, rising once (hood, roof, trunk). This is the height-profile
cue of human detection in 3D LiDAR (Navarro-Serment et al. 2010, "Pedestrian detection
and tracking using three-dimensional LADAR data"; Yan et al. 2020, "Online learning for
3D LiDAR-based human detection", whose cluster features include slice profiles), used
here to cut a cluster rather than to score it: the cut goes through the deepest valley
between two tops, one reaching a person's height (``people_min_top``), at least
``people_min_separation`` apart and both ``people_min_dip`` above the valley; each side
is cut again the same way. A cut must leave ``people_min_points`` LiDAR points on both
sides (fewer are strays). Only clusters standing on the ground (lowest point within
``people_max_bottom``), no taller than a person (``people_max_top``) and between
``people_min_length`` and ``people_max_length`` long are looked at, and a split is kept
only where ``people_min_people`` pieces are person-sized and none is longer than
``people_max_other``; the pieces are then classified by :mod:`services.fusion.shapes`
like any cluster (:func:`split_people`).

Two more ways a person is lost at clustering: low returns (a kerb, grass, rubble) join
them to the wall behind (:func:`split_bridges`), and something nearer hides their legs,
so that what is seen floats like an overhang (:func:`occluded_below`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from common.geometry import major_axis
from services.lidar.cloud import voxel_downsample
from services.lidar.cluster import _too_big, compact, dbscan
from services.lidar.params import LidarParams


def _members(labels: np.ndarray) -> list[np.ndarray]:
    """Indices of each label's points (labels 0…K-1), from one sort."""
    order = np.argsort(labels, kind="stable")
    n = int(labels.max()) + 1 if len(labels) else 0
    bounds = np.searchsorted(labels[order], np.arange(n + 1))
    return [order[bounds[k]:bounds[k + 1]] for k in range(n)]


def top_profile(along: np.ndarray, heights: np.ndarray, bin_size: float, smooth: int = 0) -> np.ndarray:
    """Highest ``heights`` in each ``bin_size`` slice of ``along`` from its minimum (0 where
    a slice has none); with ``smooth`` (slices), gaps and spikes narrower than that are
    removed (a grey closing, then an opening): a missed row of returns is no valley
    between two people, one high return (a mirror, a pole's tip) no person's top."""
    k = ((along - along.min()) / bin_size).astype(np.intp)
    out = np.zeros(int(k.max()) + 1)
    np.maximum.at(out, k, heights)
    if smooth > 1:
        out = _opening(_closing(out, smooth), smooth)
    return out


def _slide(x: np.ndarray, size: int, op: np.ufunc, origin: int) -> np.ndarray:
    """``op`` (np.maximum, np.minimum) over windows of ``size`` slices, the ends repeated:
    scipy.ndimage's grey dilation/erosion (mode "nearest"), without its per-call cost on
    profiles of a few dozen slices."""
    left = size // 2 + origin
    padded = np.concatenate([np.repeat(x[:1], left), x, np.repeat(x[-1:], size - 1 - left)])
    out = padded[:len(x)].copy()
    for k in range(1, size):
        op(out, padded[k:k + len(x)], out=out)
    return out


def _closing(x: np.ndarray, size: int) -> np.ndarray:
    """scipy.ndimage.grey_closing(x, size, mode="nearest") (even windows placed as scipy's)."""
    return _slide(_slide(x, size, np.maximum, -(1 - size % 2)), size, np.minimum, 0)


def _opening(x: np.ndarray, size: int) -> np.ndarray:
    """scipy.ndimage.grey_opening(x, size, mode="nearest")."""
    return _slide(_slide(x, size, np.minimum, 0), size, np.maximum, -(1 - size % 2))


def best_cut(profile: np.ndarray, bin_size: float, *, min_top: float, min_dip: float,
             min_separation: float) -> float | None:
    """Where to cut the profile, in slices from its start, or None: through the middle of
    the lowest run of slices between two tops, one reaching ``min_top`` (a person; the
    other may be something beside them), both at least ``min_dip`` above it and at least
    ``min_separation`` apart (the module docstring); the deepest such valley wins."""
    n = len(profile)
    if n < 3:
        return None
    left_max = np.maximum.accumulate(profile)
    right_max = np.maximum.accumulate(profile[::-1])[::-1]
    idx = np.arange(n)
    # where the highest top so far lies, seen from each side
    left_pos = np.maximum.accumulate(np.where(profile >= left_max, idx, 0))
    right_pos = np.minimum.accumulate(np.where(profile >= right_max, idx, n - 1)[::-1])[::-1]
    best, best_dip = None, min_dip
    for s in range(1, n - 1):
        lo, hi = left_max[s - 1], right_max[s + 1]
        if max(lo, hi) < min_top:
            continue
        lp, rp = int(left_pos[s - 1]), int(right_pos[s + 1])
        if (rp - lp) * bin_size < min_separation:
            continue
        valley = float(profile[lp:rp + 1].min())
        dip = min(lo, hi) - valley
        if profile[s] > valley or dip < best_dip or (best is not None and dip == best_dip):
            continue
        low = np.flatnonzero(profile[lp:rp + 1] <= valley) + lp
        run = low[np.searchsorted(low, s):]
        end = int(run[np.argmax(np.diff(np.r_[run, n + 1]) > 1)])  # the run's last slice
        best, best_dip = (s + end + 1) / 2.0, dip
    return best


def _low_tails(xy: np.ndarray, heights: np.ndarray, weights: np.ndarray, p: LidarParams) -> np.ndarray:
    """Mask of a piece's low, sparse ends: slices from either end along its axis that stay
    below ``people_max_bottom`` and hold fewer than ``people_min_points`` together (clutter
    on the ground beside a person, left to it by the cut)."""
    out = np.zeros(len(xy), dtype=bool)
    if len(xy) < 3:
        return out
    along = xy @ major_axis(xy, weights)
    k = ((along - along.min()) / p.people_bin).astype(np.intp)
    top = np.zeros(int(k.max()) + 1)
    np.maximum.at(top, k, heights)
    w = np.bincount(k, weights, len(top))
    for order in (np.arange(len(top)), np.arange(len(top))[::-1]):
        low = np.cumprod(top[order] < p.people_max_bottom).astype(bool)
        tail = order[low & (np.cumsum(w[order]) < p.people_min_points)]
        out |= np.isin(k, tail)
    return out if not out.all() else np.zeros(len(xy), dtype=bool)


def split_cluster(xy: np.ndarray, heights: np.ndarray, weights: np.ndarray,
                  p: LidarParams) -> np.ndarray:
    """Piece number (0…K-1) of each point of one cluster, cut at the valleys between its
    people's tops (``best_cut``, again on each piece); all 0 where nothing is cut. Where a
    cut leaves fewer than ``people_min_points`` on one side, those points are strays
    (-1: a few returns of clutter beside a person would make them look 1.7 m long), and so
    are the low, sparse ends of the pieces of a split (``_low_tails``)."""
    out = np.zeros(len(xy), dtype=np.intp)
    todo = [np.arange(len(xy))]
    done: list[np.ndarray] = []
    pieces = 0
    while todo:
        members = todo.pop()
        cut = None
        if weights[members].sum() >= 2 * p.people_min_points and len(members) >= 3:
            u = major_axis(xy[members], weights[members])
            along = xy[members] @ u
            if along.max() - along.min() >= p.people_min_length:
                prof = top_profile(along, heights[members], p.people_bin, p.people_smooth)
                s = best_cut(prof, p.people_bin, min_top=p.people_min_top, min_dip=p.people_min_dip,
                             min_separation=p.people_min_separation)
                if s is not None:
                    left = (along - along.min()) < s * p.people_bin
                    wl = weights[members][left].sum()
                    wr = weights[members][~left].sum()
                    if min(wl, wr) >= p.people_min_points:
                        cut = left
                    else:  # too few to be anything: strays across a valley, off the piece
                        small = left if wl < wr else ~left
                        out[members[small]] = -1
                        todo.append(members[~small])
                        continue
        if cut is None:
            out[members] = pieces
            done.append(members)
            pieces += 1
        else:
            todo += [members[~cut], members[cut]]
    if pieces > 1:
        for members in done:
            out[members[_low_tails(xy[members], heights[members], weights[members], p)]] = -1
    return out


def _all_people(xy: np.ndarray, heights: np.ndarray, weights: np.ndarray, piece: np.ndarray,
                k: int, p: LidarParams) -> bool:
    """Whether the pieces are people (and maybe something small beside them): at least two
    reach ``people_min_top`` within ``people_max_piece`` of length, and none is longer than
    ``people_max_other`` (shorter than any car: a car's or a hedge's pieces are kept whole)."""
    people = 0
    for i in range(k):
        m = piece == i
        if not m.any():
            continue
        length = 0.0
        if m.sum() >= 2:
            along = xy[m] @ major_axis(xy[m], weights[m])
            length = float(along.max() - along.min())
        if length > p.people_max_other:
            return False
        people += bool(heights[m].max() >= p.people_min_top and length <= p.people_max_piece)
    return people >= p.people_min_people


def split_people(xyz: np.ndarray, heights: np.ndarray, weights: np.ndarray, labels: np.ndarray,
                 p: LidarParams) -> np.ndarray:
    """Cluster ``labels`` (-1 noise) with every group of people split into one cluster per
    person (module docstring); ``heights`` above the ground, ``weights`` LiDAR points per
    voxel. Labels stay 0…K-1 (``compact``), the pieces after the clusters; a split's strays
    become noise."""
    keep = labels >= 0
    if not keep.any():
        return labels
    n = int(labels.max()) + 1
    lab = labels[keep]
    bottom, top, lo, hi = _extents(lab, heights[keep], xyz[keep], n)
    diag = np.hypot(*(hi - lo).T)
    mass = np.bincount(lab, weights[keep], n)  # a cut leaves people_min_points each side
    cand = np.flatnonzero((top >= p.people_min_top) & (top <= p.people_max_top)
                          & (bottom <= p.people_max_bottom) & (diag >= p.people_min_length)
                          & (diag <= p.people_max_length * np.sqrt(2.0))
                          & (mass >= 2 * p.people_min_points))
    out = labels.copy()
    nxt = n
    groups = _members(np.where(keep, labels, n))
    for c in cand:
        members = groups[c]
        along = xyz[members, :2] @ major_axis(xyz[members, :2], weights[members])
        if along.max() - along.min() > p.people_max_length:
            continue
        piece = split_cluster(xyz[members, :2], heights[members], weights[members], p)
        k = int(piece.max()) + 1
        if k < 2 or not _all_people(xyz[members, :2], heights[members], weights[members], piece, k, p):
            continue
        out[members[piece > 0]] = nxt + piece[piece > 0] - 1
        out[members[piece < 0]] = -1
        nxt += k - 1
    return compact(out)


def _dbscan_cells(xyz: np.ndarray, weights: np.ndarray, p: LidarParams) -> np.ndarray:
    """DBSCAN (``eps``, ``min_samples``) on ``cluster_voxel`` cell means weighted by the
    points they hold, as the first level of ``cluster.cluster_points``: labels per point."""
    vox = voxel_downsample(xyz, min(p.cluster_voxel, p.eps / 2))
    w = np.bincount(vox.inverse, weights=weights, minlength=len(vox.points))
    return dbscan(vox.points, p.eps, p.min_samples, w)[vox.inverse]


def split_bridges(xyz: np.ndarray, heights: np.ndarray, weights: np.ndarray, labels: np.ndarray,
                  p: LidarParams) -> np.ndarray:
    """Clusters still too big for one object (longer than ``split_max_length`` or wider than
    ``split_max_width`` after the DBSCAN hierarchy), re-clustered (``_dbscan_cells``)
    without their returns lower than ``bridge_height``: on a kerb, grass or rubble, low
    returns link a person to the wall or the hedge behind them at any radius, and the parts
    above them do not touch. The low returns then join the nearest part within
    ``cluster_voxel``; the rest are clustered among themselves. Labels stay 0…K-1."""
    keep = labels >= 0
    if not keep.any() or p.bridge_height <= 0:
        return labels
    n = int(labels.max()) + 1
    big = np.flatnonzero(_too_big(xyz[:, :2], labels, n, p.split_max_length, p.split_max_width))
    if not len(big):
        return labels
    groups = _members(np.where(keep, labels, n))
    out = labels.copy()
    nxt = n
    for c in big:
        members = groups[c]
        high = heights[members] >= p.bridge_height
        if high.sum() < 2:
            continue
        sub = _dbscan_cells(xyz[members[high]], weights[members[high]], p)
        if sub.max() < 1:
            continue
        piece = np.full(len(members), -1, dtype=np.intp)
        piece[high] = sub
        low = np.flatnonzero(~high)
        labelled = np.flatnonzero(piece >= 0)
        if len(low) and len(labelled):
            dist, near = cKDTree(xyz[members[labelled]]).query(xyz[members[low]])
            close = dist <= p.cluster_voxel
            piece[low[close]] = piece[labelled[near[close]]]
            rest = low[~close]
            if len(rest):
                lone = _dbscan_cells(xyz[members[rest]], weights[members[rest]], p)
                piece[rest] = np.where(lone >= 0, lone + int(piece.max()) + 1, -1)
        out[members] = np.where(piece > 0, nxt + piece - 1, np.where(piece == 0, c, -1))
        nxt += max(int(piece.max()), 0)
    return compact(out)


def occluded_below(xyz: np.ndarray, heights: np.ndarray, labels: np.ndarray, solid: np.ndarray,
                   p: LidarParams) -> np.ndarray:
    """Per label: whether the cluster's lower part is hidden from the sensor (at the origin):
    among the ``solid`` points (above the ground) nearer by ``occluder_margin`` and within
    its azimuths, at least ``occluder_min_points`` lie at elevations from its lowest
    return's down to ``occluder_rings`` ring spacings (``vertical_resolution_deg``) below
    it. A person behind a car or a table shows only the head and shoulders: a cluster
    that seems to float, but whose bottom is where the nearer object's shadow ends; a
    ceiling's ring, a beam or a lamp have free sight lines under them. Only clusters whose
    lowest point is ``occluder_min_bottom`` above the ground, whose top is at most
    ``people_max_top`` and whose ground plan fits a ``people_max_piece`` square are looked at
    (what else floats is structure whatever hides it: services.fusion.shapes)."""
    n = int(labels.max()) + 1 if (labels >= 0).any() else 0
    out = np.zeros(n, dtype=bool)
    keep = labels >= 0
    if n == 0:
        return out
    lab = labels[keep]
    bottom, top, lo, hi = _extents(lab, heights[keep], xyz[keep], n)
    # only what could be a person's upper body: no taller, no wider than one
    cand = np.flatnonzero((bottom >= p.occluder_min_bottom) & (top <= p.people_max_top)
                          & (np.hypot(*(hi - lo).T) <= p.people_max_piece * np.sqrt(2.0)))
    if not len(cand):
        return out
    rho = np.hypot(xyz[:, 0], xyz[:, 1])
    az = np.arctan2(xyz[:, 1], xyz[:, 0])
    elev = np.arctan2(xyz[:, 2], rho)
    window = np.radians(p.occluder_rings * p.vertical_resolution_deg)
    groups = _members(np.where(keep, labels, n))
    lows = np.array([elev[groups[c]].min() for c in cand])
    far = max(float(rho[groups[c]].min()) for c in cand)
    # occluders: solid, nearer than the farthest candidate, in the elevations any looks at
    occ = np.flatnonzero(solid & (rho < far) & (elev >= lows.min() - window) & (elev <= lows.max()))
    occ = occ[np.argsort(az[occ])]  # by azimuth: each cluster looks at its own sector only
    occ_az = az[occ]
    for c in cand:
        m = groups[c]
        mid = np.arctan2(np.sin(az[m]).mean(), np.cos(az[m]).mean())
        rel = np.angle(np.exp(1j * (az[m] - mid)))
        lo_az, hi_az = mid + rel.min(), mid + rel.max()
        sectors = [(lo_az, hi_az)]  # split where the sector crosses ±π
        if lo_az < -np.pi:
            sectors = [(lo_az + 2 * np.pi, np.pi), (-np.pi, hi_az)]
        elif hi_az > np.pi:
            sectors = [(lo_az, np.pi), (-np.pi, hi_az - 2 * np.pi)]
        o = np.concatenate([occ[np.searchsorted(occ_az, a):np.searchsorted(occ_az, b, side="right")]
                            for a, b in sectors])
        o = o[labels[o] != c]
        low = float(elev[m].min())
        hidden = ((rho[o] < rho[m].min() - p.occluder_margin) & (elev[o] <= low)
                  & (elev[o] >= low - window))
        out[c] = int(hidden.sum()) >= p.occluder_min_points
    return out


def _extents(lab: np.ndarray, heights: np.ndarray, xyz: np.ndarray, n: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per label of ``n``: lowest and highest height above the ground, and the ground-plan
    box's low and high corners (n×2)."""
    bottom = np.full(n, np.inf)
    top = np.full(n, -np.inf)
    np.minimum.at(bottom, lab, heights)
    np.maximum.at(top, lab, heights)
    lo = np.full((n, 2), np.inf)
    hi = np.full((n, 2), -np.inf)
    for k in range(2):
        np.minimum.at(lo[:, k], lab, xyz[:, k])
        np.maximum.at(hi[:, k], lab, xyz[:, k])
    return bottom, top, lo, hi
