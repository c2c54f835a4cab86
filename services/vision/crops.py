"""LiDAR-guided crops: the LiDAR tells the camera where to look.

A 30-px pedestrian on KITTI's 1242×375 frame is a few cells of the detector's grid; a
person-sized LiDAR cluster says where it stands. Each such cluster's 3D box is projected
into the image through the calibration (:func:`crop_windows`); a square window around it
is cut out and enlarged to the person model's crop input, and all the windows of a frame
run as ONE batch (:meth:`services.vision.detector.Detector.detect_windows`); the boxes
come back in full-image pixels, marked ``origin="crop"`` (:func:`merge`).

Which clusters are person-sized: the fusion's person classes (``FusionParams`` person
ranges, ``services/fusion/shapes.py``: standing, lying) and the cyclist range (a rider is a
person), each widened by ``crop_size_margin`` (shapes' soft margin): the person model, not
the size, decides. Vision may not import the fusion (``tests/test_layers.py``), so the
ranges are written here; ``tests/test_vision_crops.py`` checks that every cluster shapes
classes as a person or cyclist is person-sized here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from common.geometry import invert, iou_matrix
from common.messages import Calibration, Cluster, Detection, Look

#: (height above ground, longest side, shortest side) ranges, m: FusionParams' defaults
#: (person_min/max_height, person_max_footprint; 0.15, lying_max_height,
#: lying_min/max_length, lying_max_width) and shapes' cyclist.
PERSON_SIZES: tuple[tuple[tuple[float, float], tuple[float, float], tuple[float, float]], ...] = (
    ((0.9, 2.1), (0.0, 1.2), (0.0, 1.0)),  # standing
    ((0.15, 0.4), (1.0, 2.3), (0.0, 1.0)),  # lying
    ((1.4, 2.1), (1.2, 2.3), (0.0, 1.0)),  # cyclist
)
#: A standing person's image box is about this share of its height wide, at least.
PERSON_ASPECT = 0.5
#: Box corners as ± half sizes (length, width, height).
_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)


def _dims(clusters: Sequence[Cluster]) -> np.ndarray:
    """N×3 (height above ground, longest side, shortest side)."""
    a = np.array([(c.height, c.obb_size[0], c.obb_size[1]) for c in clusters], dtype=np.float64)
    a = a.reshape(-1, 3)
    return np.column_stack([a[:, 0], a[:, 1:3].max(axis=1), a[:, 1:3].min(axis=1)])


def _gaps(clusters: Sequence[Cluster]) -> np.ndarray:
    """N×R: per size range, the largest distance of a dimension outside it (0 inside), m."""
    dims = _dims(clusters)
    out = np.zeros((len(clusters), len(PERSON_SIZES)))
    for r, ranges in enumerate(PERSON_SIZES):
        for k, (lo, hi) in enumerate(ranges):
            out[:, r] = np.maximum(out[:, r], np.maximum(lo - dims[:, k], dims[:, k] - hi))
    return np.maximum(out, 0.0)


def person_fit(clusters: Sequence[Cluster], margin: float = 0.15) -> np.ndarray:
    """0..1 per cluster: how well its size fits a person (standing, lying, on a bicycle):
    1 inside a range, falling linearly to 0 at ``margin`` outside it (shapes' soft ranges)."""
    if not clusters:
        return np.zeros(0)
    gap = _gaps(clusters).min(axis=1)
    return np.clip(1.0 - gap / margin, 0.0, 1.0) if margin > 0 else (gap <= 0).astype(np.float64)


def person_sized(clusters: Sequence[Cluster], margin: float = 0.15, min_points: int = 10) -> np.ndarray:
    """Mask of the clusters whose size fits a person (standing, lying, on a bicycle), each
    range widened by ``margin``, with at least ``min_points`` returns."""
    if not clusters:
        return np.zeros(0, dtype=bool)
    points = np.array([c.n_points for c in clusters])
    return (_gaps(clusters).min(axis=1) <= margin) & (points >= min_points)


def t_cam_from(calib: Calibration, frame_id: str) -> np.ndarray:
    """``T_cam_<frame>`` for clusters in ``frame_id`` (``base`` or the 3D LiDAR frame)."""
    if frame_id == "base":
        return calib.T_cam_lidar3d @ invert(calib.T_base_lidar3d)
    return calib.T_cam_lidar3d


def project_clusters(clusters: Sequence[Cluster], calib: Calibration, frame_id: str,
                     min_depth: float = 0.1, stand: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(N×4 image boxes x1, y1, x2, y2 of the clusters' oriented 3D boxes, clipped to the
    image; N mask: wholly in front of the camera and partly in the image). With ``stand``,
    the box of a cluster that stands (its top at least a standing person's least height
    above the ground) reaches from the ground to ``stand`` m above it at least: where a
    whole person standing there would be, when the LiDAR sees only part of them."""
    n = len(clusters)
    if n == 0:
        return np.zeros((0, 4)), np.zeros(0, dtype=bool)
    centre = np.array([c.obb_center for c in clusters], dtype=np.float64)
    half = np.array([c.obb_size for c in clusters], dtype=np.float64) / 2.0
    if stand is not None:
        height = np.array([c.height for c in clusters], dtype=np.float64)
        top = centre[:, 2] + half[:, 2]
        ground = top - height
        up = height >= PERSON_SIZES[0][0][0]
        top[up] = ground[up] + np.maximum(height[up], stand)
        bottom = np.where(up, ground, centre[:, 2] - half[:, 2])
        centre[:, 2], half[:, 2] = (top + bottom) / 2.0, (top - bottom) / 2.0
    yaw = np.array([c.obb_yaw for c in clusters], dtype=np.float64)
    local = _SIGNS[None] * half[:, None, :]
    cos, sin = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    corners = np.stack([local[..., 0] * cos - local[..., 1] * sin,
                        local[..., 0] * sin + local[..., 1] * cos, local[..., 2]], axis=-1) + centre[:, None]
    t = t_cam_from(calib, frame_id)
    cam = corners @ t[:3, :3].T + t[:3, 3]
    front = (cam[..., 2] >= min_depth).all(axis=1)
    uvw = cam @ calib.P[:, :3].T + calib.P[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[..., :2] / np.where(front[:, None, None], uvw[..., 2:3], 1.0)
    boxes = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
    w, h = calib.image_width, calib.image_height
    boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0.0, float(w))
    boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0.0, float(h))
    visible = front & (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
    return boxes, visible


def square_window(box: np.ndarray, margin: float, min_side: int, width: int, height: int
                  ) -> tuple[int, int, int, int]:
    """A square window (x, y, side, side) centred on ``box``, its longer side plus ``margin``
    of it on each side, at least ``min_side``, at most the image's short side, moved
    inside the image."""
    bw, bh = box[2] - box[0], box[3] - box[1]
    side = int(round(max(min_side, max(bw, bh) * (1.0 + 2.0 * margin))))
    side = max(1, min(side, width, height))
    cx, cy = (box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0
    x = int(round(min(max(cx - side / 2.0, 0.0), width - side)))
    y = int(round(min(max(cy - side / 2.0, 0.0), height - side)))
    return x, y, side, side


def crop_windows(clusters: Sequence[Cluster], calib: Calibration, frame_id: str, **kw: Any
                 ) -> list[tuple[int, int, int, int]]:
    """The windows of :func:`crop_plan`."""
    return crop_plan(clusters, calib, frame_id, **kw).windows


class CropPlan(NamedTuple):
    windows: list[tuple[int, int, int, int]]  # x, y, side, side
    guides: np.ndarray  # K×4 image boxes of the person-sized clusters in view
    standing: np.ndarray  # K×4: the same where a whole person standing there would be
    ranges: np.ndarray  # K: each cluster's range, m
    places: np.ndarray  # W×3: the centre of each window's cluster (the clusters' frame), m


def crop_plan(clusters: Sequence[Cluster], calib: Calibration, frame_id: str, *,
              margin: float = 0.3, min_side: int = 64, max_box: float = 150.0, max_crops: int = 8,
              size_margin: float = 0.15, min_points: int = 10,
              seen: Sequence[tuple[float, float, float, float]] = (), seen_cover: float = 0.8,
              stand: float | None = None) -> CropPlan:
    """The image windows (x, y, side, side) to detect again, and the image boxes (K×4) of
    every person-sized cluster in view (what a crop's person must stand on,
    :func:`agrees`), plain and standing (:func:`project_clusters` with ``stand``; windows
    are cut around those): one window per person-sized cluster
    (:func:`person_sized`) in view whose projected box is at most ``max_box`` px tall
    (a bigger person the whole-frame pass sees at scale) and is not ``seen_cover`` covered
    by one of the boxes ``seen`` (what the whole-frame pass already found there); best
    :func:`person_fit` first, then the farthest; at most ``max_crops``; a window lying (≥ 80 %)
    inside one already chosen is left out. (Joining neighbouring windows into one larger
    crop was tried: it loses the enlargement that finds the small ones, 6/9 → 3/9 persons
    on kitti/more.)"""
    if not clusters:
        return CropPlan([], np.zeros((0, 4)), np.zeros((0, 4)), np.zeros(0), np.zeros((0, 3)))
    boxes, visible = project_clusters(clusters, calib, frame_id)
    standing = boxes if stand is None else project_clusters(clusters, calib, frame_id, stand=stand)[0]
    ok = person_sized(clusters, size_margin, min_points) & visible & (boxes[:, 3] - boxes[:, 1] <= max_box)
    if len(seen) and ok.any():
        ok &= coverage(boxes, np.asarray(seen, dtype=np.float64).reshape(-1, 4)).max(axis=1) < seen_cover
    fit = person_fit(clusters, size_margin)
    # the farthest first: the near ones are big enough for the whole-frame pass
    order = sorted(np.flatnonzero(ok), key=lambda i: (-round(float(fit[i]), 2), -clusters[int(i)].range))
    out: list[tuple[int, int, int, int]] = []
    places: list[tuple[float, float, float]] = []
    for i in order:
        win = square_window(standing[i], margin, min_side, calib.image_width, calib.image_height)
        if any(_inside(win, other) >= 0.8 for other in out):
            continue  # a crop already holds it, at that crop's scale
        out.append(win)
        places.append(clusters[int(i)].center)
        if len(out) >= max_crops:
            break
    # every person-sized cluster in view confirms a person found on it, whichever crop saw it
    guide = person_sized(clusters, size_margin, min_points) & visible
    ranges = np.array([c.range for c in clusters], dtype=np.float64)
    return CropPlan(out, boxes[guide].reshape(-1, 4), standing[guide].reshape(-1, 4), ranges[guide],
                    np.array(places, dtype=np.float64).reshape(-1, 3))


@dataclass
class CropTurns:
    """Which crops of a frame run when its budget allows only some: those whose place
    was looked at longest ago, never-looked ones first, in plan order otherwise. Without
    turns the plan's first always ran: on the synthetic site one crop fits a frame's
    budget, so the farthest person-sized cluster took every crop and a lying person
    nearer never had one (3 agreeing boxes over upright-furniture day instead of 23). A
    place is the window's cluster centre in the clusters' frame (the robot's ``base``),
    the same one within ``radius`` m for ``keep_s`` s of sensor time: the robot moves
    little in that time."""

    radius: float = 0.5
    keep_s: float = 2.0
    _places: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    _stamps: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def pick(self, places: np.ndarray, stamp: float, n: int) -> list[int]:
        """Indices (ascending) of the ``n`` of ``places`` (W×3) to look at, at ``stamp``;
        they are remembered as looked at then."""
        fresh = np.abs(stamp - self._stamps) <= self.keep_s  # a replay that restarts forgets
        self._places, self._stamps = self._places[fresh], self._stamps[fresh]
        if len(places) == 0 or n <= 0:
            return []
        near = np.linalg.norm(places[:, None, :] - self._places[None], axis=2) <= self.radius
        last = np.where(near, self._stamps[None], -np.inf).max(axis=1, initial=-np.inf)
        chosen = sorted(sorted(range(len(places)), key=lambda i: (last[i], i))[:n])
        self._places = np.vstack([self._places, places[chosen]])
        self._stamps = np.concatenate([self._stamps, np.full(len(chosen), stamp)])
        return chosen


def agrees(found: Sequence[Detection], guides: np.ndarray, grow: float = 0.0) -> list[Detection]:
    """The crop boxes whose centre lies inside the image box of a person-sized cluster
    (``guides``, grown by ``grow`` of its size each side): the LiDAR says something
    person-sized stands there; a box beside it is the person model's alone (measured: its false person
    on the collapsed ceiling's debris, which took two obstacles' clusters)."""
    if not found or not len(guides):
        return []
    size = guides[:, 2:] - guides[:, :2]
    lo, hi = guides[:, :2] - grow * size, guides[:, 2:] + grow * size
    out = []
    for d in found:
        c = np.array([(d.box[0] + d.box[2]) / 2.0, (d.box[1] + d.box[3]) / 2.0])
        if ((c >= lo) & (c <= hi)).all(axis=1).any():
            out.append(d)
    return out


def looks(plan: CropPlan, windows: Sequence[tuple[int, int, int, int]], weak: Sequence[Detection],
          image_size: tuple[int, int], grow: float = 0.25, cover: float = 0.99,
          depth_gap: float = 0.5) -> list[Look]:
    """What the crops say of each person-sized cluster they held. For every standing box of
    ``plan``, at least ``PERSON_ASPECT`` of its height wide and grown by ``grow`` of its
    size each side and cut to the image (``image_size``: width, height), that lies
    ``cover`` or more inside a window (x, y, side, side): the best score of the crops' weak
    persons (:meth:`Detector.scan_windows` below the threshold) whose centre lies inside
    it, 0 where none does, published with the plain box. A box is the cluster's it fits
    best (IoU with the widened box) and of the others within ``depth_gap`` of its range,
    not of one nearer or farther. The widening is for a cluster that holds only a sliver
    of a person (the side a neighbour leaves in view: on KITTI, a 9×50 px cluster of a
    person boxed 54 px wide); the whole box inside the window, for a person the window's
    edge would cut (a cut box is dropped)."""
    guides, standing = plan.guides, plan.standing
    if not len(guides) or not windows:
        return []
    win = np.array([(x, y, x + w, y + h) for x, y, w, h in windows], dtype=np.float64)
    centre, size = (standing[:, :2] + standing[:, 2:]) / 2.0, standing[:, 2:] - standing[:, :2]
    size[:, 0] = np.maximum(size[:, 0], PERSON_ASPECT * size[:, 1])  # a sliver of a person
    lo = np.maximum(centre - (0.5 + grow) * size, 0.0)
    hi = np.minimum(centre + (0.5 + grow) * size, np.array(image_size, dtype=np.float64))
    held = coverage(np.hstack([lo, hi]), win).max(axis=1) >= cover
    boxes = np.array([d.box for d in weak], dtype=np.float64).reshape(-1, 4)
    scores = np.array([d.score for d in weak], dtype=np.float64)
    centres = (boxes[:, :2] + boxes[:, 2:]) / 2.0
    inside = ((centres[None] >= lo[:, None]) & (centres[None] <= hi[:, None])).all(axis=2)  # K×D
    # one person box is one person's: it speaks for the cluster it fits best, not for one
    # behind it (measured: a locker 3 m behind a standing person, and a coat rack
    # 0.8 m behind and beside her, took her score and became confirmed victims in daylight);
    # two pieces of one person, at one range, both keep it
    fit = np.where(inside, iou_matrix(np.hstack([centre - size / 2.0, centre + size / 2.0]), boxes), -1.0)
    ranges = plan.ranges
    owner = fit.argmax(axis=0) if len(boxes) else np.zeros(0, dtype=np.int64)
    out = []
    for k in np.flatnonzero(held):
        mine = inside[k] & (np.abs(ranges[owner] - ranges[k]) < depth_gap)
        box = (float(guides[k, 0]), float(guides[k, 1]), float(guides[k, 2]), float(guides[k, 3]))
        out.append(Look(box=box, score=float(scores[mine].max(initial=0.0))))
    return out


def _inside(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> float:
    """Share of window ``a`` (x, y, w, h) inside window ``b``."""
    ix = max(0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    iy = max(0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    return ix * iy / max(1, a[2] * a[3])


def coverage(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """N×M: share of each box of ``a`` (x1, y1, x2, y2) inside each box of ``b``."""
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0.0, None), axis=2)
    area = np.prod(np.clip(a[:, 2:] - a[:, :2], 0.0, None), axis=1)
    return inter / np.maximum(area[:, None], 1e-9)


def merge(frame: Sequence[Detection], crops: Sequence[Detection], iou: float = 0.45,
          contain: float = 0.8) -> list[Detection]:
    """The frame's detections and the crops' (marked ``origin="crop"``), best first. A crop
    box overlapping a frame box of its label at ``iou`` or more is the same object: the
    higher score stays. Frame boxes of its label lying ``contain`` or more inside a crop box
    are parts of it (the whole-frame pass sees a far person as fragments): they give way to
    it, which takes the best of their scores (as :func:`detector.merge_contained` does)."""
    kept = list(frame)
    for d in sorted(crops, key=lambda d: -d.score):
        d = d.model_copy(update={"origin": "crop"})
        same = [k for k, f in enumerate(kept) if f.label == d.label]
        if same:
            box, others = np.array([d.box]), np.array([kept[k].box for k in same])
            ious = iou_matrix(box, others)[0]
            j = int(np.argmax(ious))
            if ious[j] >= iou:
                if d.score > kept[same[j]].score:
                    kept[same[j]] = d
                continue
            parts = {same[k] for k in np.flatnonzero(coverage(others, box)[:, 0] >= contain)}
            if parts:
                d = d.model_copy(update={"score": max([d.score, *(kept[k].score for k in parts)])})
                kept = [f for k, f in enumerate(kept) if k not in parts]
        kept.append(d)
    return sorted(kept, key=lambda d: -d.score)
