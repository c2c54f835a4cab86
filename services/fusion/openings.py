"""Doors, windows and wall gaps from the 2D LiDAR (paper 001, equations 2–8).

Paper 001 keeps the scan inside the camera's 90° view (eq. 2), maps a door box to beams by
scaling pixels with 1920/90 (eq. 3–6), averages the ranges of the box's span and of the
left and right neighbouring spans of half its width (eq. 7) and calls the door OPEN when
either neighbour differs by more than 0.4 m (eq. 8). Here:

- **Calibrated mapping, not 1920/90.** Every beam's end point is put through
  ``T_cam_lidar2d`` and ``P`` to get its image column, so the span of a box is exactly the
  beams that land in its columns, for any lens and any mounting (the offset between the
  sensors included: a beam's column depends on its range). Beams outside the image, or
  behind the camera, are the eq. 2 cut.
- **Wall line (deliberately better, ``state_rule="wall_line"``, the default).** Eq. 8
  compares raw mean ranges, which only works facing the wall: seen at 45°, a closed door's
  neighbours differ from it by about half its width and read as OPEN. The neighbour beams
  are therefore fitted with a straight wall line (total least squares, trimmed), and the
  door is OPEN when its beams reach on average more than the threshold *behind that
  line*. Facing the wall this is eq. 8; when no straight wall is found it falls back to eq. 8.
- **Width from the scan.** Paper 001 takes the width from the box, which it names as its
  weak point. A CLOSED door's width is the law of cosines between the two edge beams of its
  span; an OPEN one's is between the jambs found in the scan: the wall beams next to the
  run of beams that pass behind the wall, each edge placed half way between the last beam
  on the wall and the first one through, on the wall line.

Without a door box (the COCO detector has none), in the camera's view or all round:

- **Gaps** (the "gaps in the wall" of paper 001's related work [25]): two collinear wall
  segments, each at least ``gap_min_wall_length`` long, with mostly beams more than
  ``recess_max`` behind their line between them (or no returns) and nothing in front of it.
  The width is paper 001's law of cosines between the two edge beams, the edges being the
  jambs: each wall's last beam on its face (points of a jamb's face, behind the line, are
  passed over) and the first beam past it, half way between them on the wall line, or the
  jamb's face itself when the scan sees it. Seen so obliquely that those two beams lie more
  than ``edge_max_spacing`` apart along the wall, an edge cannot be placed: no opening.
- **Closed doors**: a leaf sits back in its frame (a real door's is a few cm behind the
  wall's face), so a closed door is a door-wide run of beams ``recess_min``–``recess_max``
  behind a straight wall's face, flat and parallel to it, with the face on both sides; its
  width comes from its jambs as a gap's. A leaf flush with the wall is invisible to a 2D
  scan.

Ranges: NaN (and negative, or below ``range_min``) are invalid and dropped (counted);
``inf`` or ``≥ range_max`` is "no return": the beam went through, so it counts as
``range_max`` and as behind any wall.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common.geometry import major_axis
from common.messages import Box2D, Calibration, LaserScan, Opening
from services.fusion.params import FusionParams

#: The wall line of a door is fitted on this many box widths of beams each side.
WALL_FIT_SPAN = 1.0
MIN_WALL_BEAMS = 4
#: Beams that may interrupt a run through an opening (spurious returns) without ending it.
BRIDGE = 3
#: A closed door's recess must span this share of its box to give the width.
MIN_LEAF_SHARE = 0.5
#: A wall gap may have this many other segments (jambs, a door leaf, the room behind)
#: between its walls.
GAP_LOOKAHEAD = 8
#: Sine of the largest angle between a gap's two walls (each fitted alone) and their line.
MAX_WALL_TURN = math.sin(math.radians(5.0))
#: Openings found this near each other (m, centres) are one.
SAME_OPENING = 0.3


@dataclass(frozen=True)
class Beams:
    """A scan prepared for the camera: beams sorted by angle, with their image columns."""

    angle: np.ndarray  # rad, lidar2d frame, ascending (CCW)
    range: np.ndarray  # m; "no return" beams hold range_max
    valid: np.ndarray  # a real return
    through: np.ndarray  # no return within range_max
    column: np.ndarray  # image column u, NaN behind the camera
    in_view: np.ndarray  # eq. 2: inside the image's columns
    range_max: float
    invalid: int  # NaN / negative / below range_min
    xy: np.ndarray  # N×2 beam end points (NaN range: NaN)


def prepare(scan: LaserScan, calib: Calibration, min_depth: float = 0.05) -> Beams:
    """Clean the ranges and give every beam its image column (see module docstring)."""
    angle = scan.angles()
    r = np.asarray(scan.ranges, dtype=np.float64)
    order = np.argsort(angle, kind="stable")
    angle, r = angle[order], r[order]
    with np.errstate(invalid="ignore"):
        through = (np.isposinf(r) | (r >= scan.range_max)) & ~np.isnan(r)
        valid = np.isfinite(r) & (r >= max(scan.range_min, 1e-6)) & ~through
    invalid = int((~valid & ~through).sum())
    rr = np.where(valid, r, scan.range_max)
    pts = np.column_stack([rr * np.cos(angle), rr * np.sin(angle), np.zeros_like(rr)])
    cam = pts @ calib.T_cam_lidar2d[:3, :3].T + calib.T_cam_lidar2d[:3, 3]
    uvw = cam @ calib.P[:, :3].T + calib.P[:, 3]
    front = cam[:, 2] > min_depth
    with np.errstate(divide="ignore", invalid="ignore"):
        column = np.where(front, uvw[:, 0] / uvw[:, 2], np.nan)
    with np.errstate(invalid="ignore"):
        in_view = front & (column >= 0) & (column <= calib.image_width) & (valid | through)
    ranges = np.where(valid | through, rr, np.nan)
    xy = np.column_stack([ranges * np.cos(angle), ranges * np.sin(angle)])
    return Beams(angle, ranges, valid, through, column, in_view, float(scan.range_max), invalid, xy)


@dataclass(frozen=True)
class Line:
    """A wall line ``n · p = c`` in the lidar2d plane (unit normal ``n``)."""

    normal: np.ndarray
    offset: float
    rms: float
    inliers: int

    def range_along(self, angle: np.ndarray) -> np.ndarray:
        """Where each beam meets the line (m); NaN if it runs (nearly) parallel or away."""
        cos = np.cos(angle) * self.normal[0] + np.sin(angle) * self.normal[1]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = self.offset / cos
        return np.where((np.abs(cos) > 0.1) & (t > 0), t, np.nan)


def _tls(xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Total-least-squares line through points: (unit normal, offset ≥ 0). The normal is
    square to the points' major axis (:func:`common.geometry.major_axis`: an SVD of the N×2
    points cost more than the rest of the opening search)."""
    c = xy.mean(axis=0)
    ax, ay = major_axis(xy)
    n = np.array([-ay, ax])
    off = float(n @ c)
    return (-n, -off) if off < 0 else (n, off)


@dataclass(frozen=True)
class _Moments:
    """Sums over a point set (count, x, y, x², y², xy): the total-least-squares line of two
    sets joined comes from theirs, without joining the points (the opening search tries
    some 170 pairs of wall segments a scan; with a fit of the joined points per pair, the
    pairs were half the search's time)."""

    n: int
    x: float
    y: float
    xx: float
    yy: float
    xy: float

    @classmethod
    def of(cls, pts: np.ndarray) -> _Moments:
        sx, sy = pts.sum(axis=0)
        sq = (pts * pts).sum(axis=0)
        return cls(len(pts), float(sx), float(sy), float(sq[0]), float(sq[1]), float(pts[:, 0] @ pts[:, 1]))

    def __add__(self, o: _Moments) -> _Moments:
        return _Moments(self.n + o.n, self.x + o.x, self.y + o.y, self.xx + o.xx, self.yy + o.yy,
                        self.xy + o.xy)

    def line(self) -> tuple[np.ndarray, float]:
        """:func:`_tls` of the points summed."""
        cx, cy = self.x / self.n, self.y / self.n
        sxx, syy, sxy = self.xx - self.x * cx, self.yy - self.y * cy, self.xy - self.x * cy
        yaw = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
        n = np.array([-math.sin(yaw), math.cos(yaw)])
        off = float(n[0] * cx + n[1] * cy)
        return (-n, -off) if off < 0 else (n, off)


def fit_line(xy: np.ndarray, tolerance: float, max_samples: int = 40,
             side: np.ndarray | None = None) -> Line | None:
    """The best-supported straight line through the points (RANSAC over point pairs of an
    even subsample, so it is deterministic), refit by total least squares on its inliers.

    A wall seen through an opening leaves the points behind it in the minority, so the
    line with the most points within ``tolerance`` is the wall, not a mix of both. With
    ``side`` (True/False per point: left or right of a door), support from both sides
    counts extra, so the wall a door sits in wins over a thing standing beside the door.
    """
    if len(xy) < 3:
        return None
    sub = xy[np.unique(np.linspace(0, len(xy) - 1, min(len(xy), max_samples)).astype(np.intp))]
    i, j = np.triu_indices(len(sub), 1)
    d = sub[j] - sub[i]
    length = np.hypot(d[:, 0], d[:, 1])
    ok = length > 1e-6
    if not ok.any():
        return None
    normals = np.column_stack([-d[ok, 1], d[ok, 0]]) / length[ok, None]
    offsets = np.einsum("ij,ij->i", normals, sub[i[ok]])
    inl = np.abs(xy @ normals.T - offsets) <= tolerance
    support = inl.sum(axis=0).astype(np.float64)
    if side is not None:
        support += 2.0 * np.minimum(inl[side].sum(axis=0), inl[~side].sum(axis=0))
    best = int(np.argmax(support - 1e-3 * np.abs(offsets)))  # ties: the nearer line
    keep = np.abs(xy @ normals[best] - offsets[best]) <= tolerance
    for _ in range(2):
        if keep.sum() < 3:
            return None
        n, off = _tls(xy[keep])
        keep = np.abs(xy @ n - off) <= tolerance
    resid = np.abs(xy[keep] @ n - off)
    return Line(n, off, float(np.sqrt(np.mean(resid**2))) if keep.any() else math.inf, int(keep.sum()))


def _chord(r1: float, r2: float, a1: float, a2: float) -> float:
    """Law of cosines: distance between two points seen at ranges r1, r2 and angles a1, a2."""
    return math.sqrt(max(0.0, r1 * r1 + r2 * r2 - 2.0 * r1 * r2 * math.cos(a2 - a1)))


def _mean(beams: Beams, idx: np.ndarray) -> float:
    return float(np.mean(beams.range[idx])) if len(idx) else math.nan


@dataclass(frozen=True)
class _Edges:
    """An opening's two edges (lidar2d angles, ranges on the wall) and its centre point."""

    a_right: float
    r_right: float
    a_left: float
    r_left: float

    def width(self) -> float:
        return _chord(self.r_right, self.r_left, self.a_right, self.a_left)

    def centre(self) -> np.ndarray:
        p1 = self.r_right * np.array([math.cos(self.a_right), math.sin(self.a_right)])
        p2 = self.r_left * np.array([math.cos(self.a_left), math.sin(self.a_left)])
        return (p1 + p2) / 2.0


def _gap_edges(beams: Beams, region: np.ndarray, behind: np.ndarray, seed: np.ndarray,
               line: Line) -> _Edges | None:
    """Edges of the run of ``behind`` beams (within ``region``, in angle order) that covers
    most of ``seed``; each edge half way between the last wall beam and the first through.
    Interruptions of up to ``BRIDGE`` beams (dust or smoke returns) do not end a run."""
    if not behind.any():
        return None
    runs: list[tuple[int, int]] = []
    start = None
    for k in range(len(region) + 1):
        b = k < len(region) and behind[k]
        if b and start is None:
            if runs and start is None and k - runs[-1][1] - 1 <= BRIDGE:
                start = runs.pop()[0]
            else:
                start = k
        elif not b and start is not None:
            runs.append((start, k - 1))
            start = None
    seed_set = set(seed.tolist())
    best = max(runs, key=lambda s: sum(int(region[k]) in seed_set for k in range(s[0], s[1] + 1)))
    lo, hi = best
    a_lo = beams.angle[region[lo]]
    a_hi = beams.angle[region[hi]]
    if lo > 0:
        a_lo = (a_lo + beams.angle[region[lo - 1]]) / 2.0
    if hi < len(region) - 1:
        a_hi = (a_hi + beams.angle[region[hi + 1]]) / 2.0
    r_lo, r_hi = line.range_along(np.array([a_lo, a_hi]))
    if not (np.isfinite(r_lo) and np.isfinite(r_hi)):
        return None
    return _Edges(float(a_lo), float(r_lo), float(a_hi), float(r_hi))


def _smooth(depth: np.ndarray) -> np.ndarray:
    """Median of 3 along the scan, so one noisy beam neither makes nor breaks a run."""
    if len(depth) < 3:
        return depth
    padded = np.r_[depth[0], depth, depth[-1]]
    # nanmedian of each three, by hand (numpy's goes through masked arrays: most of the
    # opening search's time): sorted with NaN last, the middle of the values there are;
    # all three NaN (beams through, or parallel) stays NaN
    s = np.sort(np.stack([padded[:-2], padded[1:-1], padded[2:]]), axis=0)
    count = np.isfinite(s).sum(axis=0)
    return np.where(count == 3, s[1], np.where(count == 2, (s[0] + s[1]) / 2.0, s[0]))


def _box_width(beams: Beams, inside: np.ndarray, line: Line) -> float:
    a1, a2 = float(beams.angle[inside[0]]), float(beams.angle[inside[-1]])
    r1, r2 = line.range_along(np.array([a1, a2]))
    return _chord(float(r1), float(r2), a1, a2) if np.isfinite([r1, r2]).all() else 0.0


def _span(beams: Beams, u0: float, u1: float) -> np.ndarray:
    """Indices of in-view beams whose column lies in [u0, u1], in angle order."""
    with np.errstate(invalid="ignore"):
        return np.flatnonzero(beams.in_view & (beams.column >= u0) & (beams.column <= u1))


def _confidence(value: float, threshold: float) -> float:
    return 0.5 + 0.5 * min(1.0, abs(value - threshold) / threshold)


def door_state(beams: Beams, box: Box2D, kind: str, params: FusionParams, robot_width: float
               ) -> Opening | None:
    """State, distance and width of a door/window box (pixels of the calibrated image).

    None when none of the box's columns has a beam (it lies outside the scan's view).
    ``position_site`` is left equal to ``position_base`` (lidar2d plane): the caller moves it.
    """
    x1, x2 = float(box[0]), float(box[2])
    w = x2 - x1
    inside = _span(beams, x1, x2)
    if len(inside) == 0:
        return None
    left_px = _span(beams, x1 - w / 2.0, x1 - 1e-9)  # image left = larger lidar angles
    right_px = _span(beams, x2 + 1e-9, x2 + w / 2.0)
    d_i, d_l, d_r = _mean(beams, inside), _mean(beams, left_px), _mean(beams, right_px)
    diffs = [abs(d_i - d) for d in (d_l, d_r) if math.isfinite(d)]
    paper_value = max(diffs) if diffs else 0.0
    # the wall line is fitted on wider neighbours (a box too narrow for its door leaves
    # part of the opening in the half-width spans of eq. 5–6)
    fit_l = _span(beams, x1 - WALL_FIT_SPAN * w, x1 - 1e-9)
    fit_r = _span(beams, x2 + 1e-9, x2 + WALL_FIT_SPAN * w)
    neighbours = np.concatenate([fit_l, fit_r])
    is_left = np.r_[np.ones(len(fit_l), bool), np.zeros(len(fit_r), bool)][beams.valid[neighbours]]
    wall_idx = neighbours[beams.valid[neighbours]]
    line = fit_line(beams.xy[wall_idx], params.wall_tolerance, side=is_left)
    if line is not None and line.inliers < max(MIN_WALL_BEAMS, 0.3 * len(wall_idx)):
        line = None
    value = paper_value
    if params.state_rule == "wall_line" and line is not None:
        depth = beams.range[inside] - line.range_along(beams.angle[inside])
        if np.isfinite(depth).any():
            value = float(np.nanmean(depth))
    is_open = value > params.open_threshold
    edges: _Edges | None = None
    if line is not None:
        region = np.unique(np.concatenate([fit_l, inside, fit_r]))  # sorted = angle order
        depth = _smooth(beams.range[region] - line.range_along(beams.angle[region]))
        if is_open:
            behind = beams.through[region] | (depth > params.wall_tolerance)
        else:  # a closed leaf set back in its frame shows its own edges
            behind = ~beams.through[region] & (depth > params.recess_min) & (depth < params.open_threshold)
        found = _gap_edges(beams, region, behind, inside, line)
        if found is not None and (
                is_open or found.width() >= MIN_LEAF_SHARE * _box_width(beams, inside, line)):
            edges = found
    if edges is None:
        # the box edges: its outermost beams, on the wall line when there is one (a closed
        # door's leaf lies in it), else their measured ranges
        a1, a2 = float(beams.angle[inside[0]]), float(beams.angle[inside[-1]])
        r1, r2 = float(beams.range[inside[0]]), float(beams.range[inside[-1]])
        if line is not None:
            on = line.range_along(np.array([a1, a2]))
            if np.isfinite(on).all():
                r1, r2 = float(on[0]), float(on[1])
        edges = _Edges(a1, r1, a2, r2)
    width = edges.width()
    centre = edges.centre()
    distance = float(np.hypot(*centre)) if line is not None else d_i
    return Opening(
        kind=kind, state="OPEN" if is_open else "CLOSED", distance=distance, width=width,
        passable=bool(is_open and width > robot_width + 2.0 * params.passage_margin),
        bearing_left=edges.a_left, bearing_right=edges.a_right, range_inside=d_i,
        range_left=d_l if math.isfinite(d_l) else 0.0, range_right=d_r if math.isfinite(d_r) else 0.0,
        position_base=(float(centre[0]), float(centre[1]), 0.0),
        position_site=(float(centre[0]), float(centre[1]), 0.0),
        confidence=_confidence(value, params.open_threshold), image_box=tuple(box),
    )


def runs(beams: Beams, idx: np.ndarray) -> list[np.ndarray]:
    """Runs of consecutive real returns among beams ``idx``, broken at a missing return or
    where neighbouring points lie farther apart than five beam spacings (a depth jump)."""
    if len(idx) < 2:
        return [idx] if len(idx) and beams.valid[idx[0]] else []
    pts = beams.xy[idx]
    step = np.abs((np.diff(beams.angle[idx]) + math.pi) % (2.0 * math.pi) - math.pi)  # across ±π too
    gaps = np.hypot(*np.diff(pts, axis=0).T)
    with np.errstate(invalid="ignore"):
        cut = ~(beams.valid[idx][:-1] & beams.valid[idx][1:]) | \
            ~(gaps <= 0.05 + 5.0 * beams.range[idx][:-1] * step)
    bounds = np.flatnonzero(cut) + 1
    return [idx[a:b] for a, b in zip(np.r_[0, bounds], np.r_[bounds, len(idx)], strict=True)
            if beams.valid[idx[a]]]


def segments(beams: Beams, idx: np.ndarray, tolerance: float, min_points: int) -> list[np.ndarray]:
    """Straight pieces of the :func:`runs` (split and merge): a run splits at its farthest
    point from the chord while that is more than ``tolerance`` off; pieces shorter than
    ``min_points`` go."""
    out = []
    stack = [r for r in runs(beams, idx) if len(r) >= min_points]
    while stack:
        run = stack.pop()
        if len(run) < min_points:
            continue
        pts = beams.xy[run]
        chord = pts[-1] - pts[0]
        norm = float(np.hypot(*chord))
        if norm < 1e-9:
            continue
        off = np.abs((pts - pts[0]) @ np.array([-chord[1], chord[0]]) / norm)
        k = int(np.argmax(off))
        if off[k] > tolerance and 0 < k < len(run) - 1:
            stack += [run[:k], run[k:]]
        else:
            out.append(run)
    rank = np.zeros(len(beams.angle), dtype=np.intp)
    rank[idx] = np.arange(len(idx))
    return sorted(out, key=lambda seg: int(rank[seg[0]]))


def _jamb(beams: Beams, wall: int, past: int, line: Line, tolerance: float
          ) -> tuple[np.ndarray, float]:
    """A jamb's edge on the wall line between beam ``wall`` (the last one on the wall) and
    beam ``past`` (the first one past the jamb), and how far apart the two lie along it.

    The edge lies between the wall point (projected square onto the line, so a point on
    the jamb's face gives the jamb itself) and where beam ``past`` crosses the line; the
    middle is off by at most half that spacing. When beam ``past`` lands on the jamb's
    face too (square behind the wall point, within ``tolerance``) the jamb is measured.
    """
    p, q = beams.xy[np.array([wall, past])]
    on_wall = p - (p @ line.normal - line.offset) * line.normal
    along = np.array([-line.normal[1], line.normal[0]])
    if beams.valid[past] and q @ line.normal - line.offset > 0 and abs((q - p) @ along) <= tolerance:
        return on_wall, 0.0
    r = float(line.range_along(beams.angle[[past]])[0])
    if not math.isfinite(r):
        return on_wall, math.inf
    a = float(beams.angle[past])
    crossing = r * np.array([math.cos(a), math.sin(a)])
    return (on_wall + crossing) / 2.0, float(np.hypot(*(crossing - on_wall)))


def _edges(beams: Beams, order: np.ndarray, k_right: int, k_left: int, line: Line,
           params: FusionParams) -> _Edges | None:
    """The opening between wall beams ``order[k_right]`` and ``order[k_left]`` (the jambs'
    last wall beams, ``k_right < k_left``), or None when seen too obliquely to place them."""
    tol = params.jamb_tolerance
    right, s_right = _jamb(beams, int(order[k_right]), int(order[k_right + 1]), line, tol)
    left, s_left = _jamb(beams, int(order[k_left]), int(order[k_left - 1]), line, tol)
    if max(s_right, s_left) > params.edge_max_spacing:
        return None
    return _Edges(math.atan2(right[1], right[0]), float(np.hypot(*right)),
                  math.atan2(left[1], left[0]), float(np.hypot(*left)))


def _opening(beams: Beams, kind: str, state: str, edges: _Edges, inside: np.ndarray,
             right: np.ndarray, left: np.ndarray, confidence: float, passable: bool) -> Opening:
    centre = edges.centre()
    return Opening(
        kind=kind, state=state, distance=float(np.hypot(*centre)), width=edges.width(),
        passable=passable, bearing_left=edges.a_left, bearing_right=edges.a_right,
        range_inside=_mean(beams, inside), range_left=_mean(beams, left),
        range_right=_mean(beams, right), position_base=(float(centre[0]), float(centre[1]), 0.0),
        position_site=(float(centre[0]), float(centre[1]), 0.0), confidence=confidence,
    )


def _wall_end(on: np.ndarray, k: int, step: int, stop: int) -> int | None:
    """From a wall segment's end ``k``, its last beam on the wall's face toward the opening
    (``step`` +1 or −1): back past points of the jamb's face, then on along the face while
    the beams stay on it (a short piece of wall split off at the corner; a few noisy beams
    do not end it), short of ``stop``."""
    while not on[k]:
        k -= step
        if not 0 <= k < len(on) or k == stop:
            return None
    while True:  # a noisy beam or a few (up to BRIDGE) on the face do not end it
        ahead = [j for j in range(k + step, k + step * (BRIDGE + 2), step)
                 if (j - stop) * step < 0 and on[j]]
        if not ahead:
            return k
        k = ahead[0]


def _gap(beams: Beams, a: np.ndarray, b: np.ndarray, moments: tuple[_Moments, _Moments], order: np.ndarray,
         position: dict[int, int], params: FusionParams, robot_width: float) -> Opening | None:
    """The opening between wall segments ``a`` and ``b`` (``moments``: their points' sums;
    ``order``: the searched beams in angle order, ``position`` a beam's place in it), if they
    are one straight wall with a passage between them. Its edges are the jambs: the wall's
    end beams on each side."""
    walls = np.concatenate([a, b])
    pts = beams.xy[walls]
    n, off = (moments[0] + moments[1]).line()
    if np.abs(pts @ n - off).max() > 2.0 * params.wall_tolerance:
        return None
    direction = np.array([-n[1], n[0]])
    along = pts @ direction
    if min(np.ptp(along[:len(a)]), np.ptp(along[len(a):])) < params.gap_min_wall_length:
        return None
    if any(abs(m.line()[0] @ direction) > MAX_WALL_TURN for m in moments):
        return None  # two walls (or a wall and a thing's face) meeting at an angle
    line = Line(n, off, 0.0, len(walls))
    first = position[int(a[0])]
    span = order[first: position[int(b[-1])] + 1]
    depth = _smooth(beams.xy[span] @ n - off)  # square to the wall (a leaf's recess)
    on = beams.valid[span] & (np.abs(depth) <= params.jamb_tolerance)
    k_b = position[int(b[0])] - first
    k_a = _wall_end(on, position[int(a[-1])] - first, 1, k_b)
    k_b_end = _wall_end(on, k_b, -1, -1 if k_a is None else k_a)
    if k_a is None or k_b_end is None or k_b_end - k_a < 2:
        return None
    between = span[k_a + 1: k_b_end]
    inner = depth[k_a + 1: k_b_end]
    behind = beams.through[between] | (inner > params.recess_max)
    if (inner < -params.wall_tolerance).sum() > BRIDGE or behind.mean() < 0.5:
        return None  # something stands in the gap, nearer than the wall line
    edges = _edges(beams, span, k_a, k_b_end, line, params)
    if edges is None:
        return None
    width = edges.width()
    if not params.gap_min_width <= width <= params.gap_max_width:
        return None
    mean_depth = float(np.mean(np.where(beams.through[between], beams.range_max, inner)))
    return _opening(beams, "gap", "OPEN", edges, between, a, b,
                    _confidence(mean_depth, params.open_threshold),
                    bool(width > robot_width + 2.0 * params.passage_margin))


def _orders(beams: Beams, in_view: bool) -> list[np.ndarray]:
    """The beams to search, in angle order: those in the camera's view, or all round twice,
    the seam (where the order starts) half a turn apart, so that an opening across one
    seam is whole in the other order."""
    if in_view:
        return [np.flatnonzero(beams.in_view)]
    idx = np.flatnonzero(beams.valid | beams.through)
    return [idx, np.roll(idx, len(idx) // 2)]


def _add(out: list[Opening], o: Opening, exclude: Sequence[tuple[float, float]]) -> None:
    """Keep ``o`` unless a door box explains it (``exclude``: (right, left) angle intervals)
    or it was found already (from the other seam)."""
    if any(o.bearing_right < hi and o.bearing_left > lo for lo, hi in exclude):
        return
    if any(math.dist(o.position_base, f.position_base) < SAME_OPENING for f in out):
        return
    out.append(o)


def wall_gaps(beams: Beams, params: FusionParams, robot_width: float,
              exclude: Sequence[tuple[float, float]] = (), in_view: bool = True) -> list[Opening]:
    """Openings in straight walls of the scan (in the camera's view, or all of it), without
    a door box: two collinear wall segments with nothing in front of their line between
    them, and mostly beams behind it (or no returns); the opening lies between their end
    beams. The search goes on after the second wall, so one doorway is one opening.

    ``exclude`` holds (right, left) angle intervals already explained by door boxes.
    """
    out: list[Opening] = []
    tried: dict[tuple[int, ...], Opening | None] = {}  # the second order repeats most pairs
    for idx in _orders(beams, in_view):
        segs = segments(beams, idx, params.wall_tolerance, params.gap_min_wall_beams)
        moments = [_Moments.of(beams.xy[seg]) for seg in segs]
        position = {int(b): k for k, b in enumerate(idx)}
        si = 0
        while si < len(segs):
            nxt = si + 1
            for sj in range(si + 1, min(len(segs), si + 1 + GAP_LOOKAHEAD)):
                key = (*_ends(segs[si]), *_ends(segs[sj]))
                if key not in tried:
                    tried[key] = _gap(beams, segs[si], segs[sj], (moments[si], moments[sj]), idx, position,
                                      params, robot_width)
                o = tried[key]
                if o is not None:
                    _add(out, o, exclude)
                    nxt = sj
                    break
            si = nxt
    return out


def _ends(beams_idx: np.ndarray) -> tuple[int, int, int]:
    """A contiguous piece of a search order named by its first and last beam and length:
    the same piece in both orders of an all-round search gives the same result."""
    return int(beams_idx[0]), int(beams_idx[-1]), len(beams_idx)


def _true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) of each run of True."""
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(np.int8), 0]))
    return [(int(lo), int(hi) - 1) for lo, hi in zip(edges[::2], edges[1::2], strict=True)]


def recessed_doors(beams: Beams, params: FusionParams, exclude: Sequence[tuple[float, float]] = (),
                   in_view: bool = True) -> list[Opening]:
    """Closed doors without a door box: a leaf set back in its frame is a door-wide run of
    beams ``recess_min``–``recess_max`` behind a straight wall's face, flat and parallel to
    it, with the wall's face on both sides (the jambs). Seen too obliquely (the jambs'
    beams farther apart than ``edge_max_spacing`` along the wall) it is not placed.
    """
    m = params.gap_min_wall_beams
    out: list[Opening] = []
    seen: set[tuple[int, int, int]] = set()  # the second order repeats most runs
    for run in (r for idx in _orders(beams, in_view) for r in runs(beams, idx)):
        if len(run) < 2 * m + 3 or _ends(run) in seen:
            continue
        seen.add(_ends(run))
        pts = beams.xy[run]
        line = fit_line(pts, params.jamb_tolerance)
        if line is None or line.inliers < 2 * m:
            continue
        depth = _smooth(pts @ line.normal - line.offset)
        wall = np.abs(depth) <= params.jamb_tolerance
        recess = (depth > params.recess_min) & (depth < params.recess_max)
        for lo, hi in _true_runs(recess):
            if lo < m or hi > len(run) - 1 - m or not (
                    wall[lo - m:lo].all() and wall[hi + 1:hi + 1 + m].all()):
                continue
            leaf = depth[lo:hi + 1]
            core = leaf[len(leaf) // 10: len(leaf) - len(leaf) // 10]  # the jambs' faces out
            if np.mean(np.abs(core - np.median(core)) <= params.jamb_tolerance) < 0.9:
                continue  # not a flat leaf parallel to the wall
            edges = _edges(beams, run, lo - 1, hi + 1, line, params)
            if edges is None or not params.gap_min_width <= edges.width() <= params.closed_max_width:
                continue
            o = _opening(beams, "door", "CLOSED", edges, run[lo:hi + 1], run[lo - m:lo],
                         run[hi + 1:hi + 1 + m], _confidence(float(np.median(core)), params.recess_min),
                         passable=False)
            _add(out, o, exclude)
    return out
