"""Floor accessibility and obstacles on the floor (paper 000, section 3.2).

1. **Floor region.** From the image: the region grown from the bottom-centre of the frame
   (where a robot's own floor is) over pixels of the floor's colour (Mahalanobis distance
   in Lab to the seed's colour model), stopped by Canny edges. From the LiDAR: ground points
   (within a tolerance of the ground plane) projected through the calibration. The paper
   segments the floor with Mask R-CNN; no such model ships with sarbot, so the region is
   grown classically, and the LiDAR floor replaces it when the camera is degraded.
2. **Shape → accessibility.** An unobstructed corridor floor is a roughly triangular
   region narrowing towards the vanishing point; a floor cut by something blocking the way
   ends in a wide, flat top edge, or is too short. The taper (width of the region's top band
   over its bottom band) and the region's height decide.
3. **Obstacles** (accessible floors only). Inside the floor's convex hull, what is not floor
   is obstacle evidence; LSD line segments touching it are added, an opening then a closing
   keep the main characteristics, and each remaining component is an obstacle. Segments
   chained above it give its uppermost characteristic point, the obstacle's top; with a
   known floor plane and intrinsics that top becomes a height in metres.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from common.geometry import project
from common.messages import Box2D, Calibration, FloorAssessment, FloorObstacle, Header


@dataclass(frozen=True)
class FloorConfig:
    """Floor segmentation, shape and obstacle settings (image sizes in working pixels)."""

    work_width: int = 320
    seed_height: float = 0.08  # bottom share of the frame that seeds the floor
    seed_width: float = 0.3  # central share of the frame's width that seeds the floor
    color_distance: float = 3.5  # Mahalanobis distance (Lab) still counted as floor
    canny: tuple[int, int] = (40, 120)
    min_floor_fraction: float = 0.02
    min_height_fraction: float = 0.2  # of the frame's height
    max_taper: float = 0.5  # top-band width / bottom-band width of an accessible floor
    open_kernel: int = 5
    close_kernel: int = 9
    min_segment: float = 8.0
    min_obstacle_fraction: float = 0.002  # of the frame's area
    lidar_ground_tolerance: float = 0.15  # m from the ground plane
    lidar_point_radius: int = 4


@dataclass(frozen=True)
class FloorPlane:
    """Floor plane ``n·X + d = 0`` in the camera's optical frame, with the intrinsics K.

    ``n`` is oriented towards the camera (``d > 0``), i.e. it points up from the floor.
    """

    normal: np.ndarray
    d: float
    K: np.ndarray

    @classmethod
    def make(cls, normal: Sequence[float] | np.ndarray, d: float, K: np.ndarray) -> FloorPlane:
        n = np.asarray(normal, dtype=np.float64)
        scale = float(np.linalg.norm(n))
        n, d = n / scale, d / scale
        if d < 0:
            n, d = -n, -d
        return cls(n, float(d), np.asarray(K, dtype=np.float64))

    @classmethod
    def from_lidar(
        cls, normal: Sequence[float] | np.ndarray, d: float, calib: Calibration
    ) -> FloorPlane:
        """A ground plane in the LiDAR frame (e.g. ``Clusters.ground``) in the camera frame."""
        t = calib.T_cam_lidar3d
        n_cam = t[:3, :3] @ np.asarray(normal, dtype=np.float64)
        return cls.make(n_cam, d - float(n_cam @ t[:3, 3]), calib.K)

    def height(self, bottom: tuple[float, float], top_v: float) -> float | None:
        """Height (m) of a vertical object standing on the floor at pixel ``bottom`` whose
        top projects to image row ``top_v``; None if the pixel does not look at the floor."""
        ray = np.linalg.solve(self.K, np.array([bottom[0], bottom[1], 1.0]))
        denom = float(self.normal @ ray)
        if denom >= -1e-9:  # the ray never meets the floor in front of the camera
            return None
        foot = ray * (-self.d / denom)
        fy, cy = self.K[1, 1], self.K[1, 2]
        dv = top_v - cy
        den = dv * self.normal[2] - fy * self.normal[1]
        if abs(den) < 1e-9:
            return None
        h = (fy * foot[1] - dv * foot[2]) / den
        return float(h) if h >= 0 else None


@dataclass
class FloorResult:
    """What :func:`assess_floor` found; sizes in full-frame pixels."""

    accessible: bool
    confidence: float
    floor_fraction: float
    shape: str
    polygon: np.ndarray
    obstacles: list[FloorObstacle]
    source: str
    reason: str
    mask: np.ndarray = field(repr=False)  # working-resolution floor mask (uint8 0/255)

    def message(self, header: Header, width: int, height: int) -> FloorAssessment:
        return FloorAssessment(
            header=header, image_width=width, image_height=height, accessible=self.accessible,
            confidence=self.confidence, floor_fraction=self.floor_fraction, shape=self.shape,
            polygon=self.polygon.astype(np.float32), obstacles=self.obstacles,
            source=self.source, reason=self.reason,
        )


def _kernel(size: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))


def _work_size(width: int, height: int, config: FloorConfig) -> tuple[int, int]:
    w = min(config.work_width, width)
    return w, max(1, round(height * w / width))


def _component_touching(mask: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """The connected components of ``mask`` that overlap ``seed`` (both uint8 0/255)."""
    n, labels = cv2.connectedComponents(mask, connectivity=4)
    if n <= 1:
        return np.zeros_like(mask)
    hit = np.unique(labels[(seed > 0) & (mask > 0)])
    hit = hit[hit > 0]
    return np.where(np.isin(labels, hit), 255, 0).astype(np.uint8)


def segment_floor(image_bgr: np.ndarray, config: FloorConfig | None = None) -> np.ndarray:
    """Floor mask (uint8 0/255) at working resolution, grown from the bottom centre."""
    c = config or FloorConfig()
    h0, w0 = image_bgr.shape[:2]
    w, h = _work_size(w0, h0, c)
    small = cv2.resize(image_bgr, (w, h), interpolation=cv2.INTER_AREA)
    blur = cv2.GaussianBlur(small, (5, 5), 0)
    lab = cv2.cvtColor(blur, cv2.COLOR_BGR2LAB).reshape(-1, 3).astype(np.float64)
    seed = np.zeros((h, w), np.uint8)
    sx0, sx1 = round(w * (0.5 - c.seed_width / 2)), round(w * (0.5 + c.seed_width / 2))
    seed[h - max(1, round(h * c.seed_height)) :, sx0:sx1] = 255
    samples = lab[seed.reshape(-1) > 0]
    mean = samples.mean(axis=0)
    cov = np.cov(samples.T) + np.eye(3) * 4.0  # floor texture and sensor noise
    diff = lab - mean
    dist2 = np.einsum("ij,jk,ik->i", diff, np.linalg.inv(cov), diff).reshape(h, w)
    similar = np.where(dist2 <= c.color_distance**2, 255, 0).astype(np.uint8)
    edges = cv2.dilate(cv2.Canny(cv2.cvtColor(blur, cv2.COLOR_BGR2GRAY), *c.canny), _kernel(3))
    candidate = cv2.bitwise_and(similar, cv2.bitwise_not(edges))
    floor = _component_touching(candidate, seed)
    return cv2.morphologyEx(floor, cv2.MORPH_CLOSE, _kernel(5))


def lidar_floor_mask(
    points: np.ndarray, calib: Calibration, ground: tuple[Sequence[float] | np.ndarray, float],
    image_size: tuple[int, int], config: FloorConfig | None = None,
) -> np.ndarray:
    """Floor mask (working resolution) of the LiDAR ground points seen by the camera.

    ``ground`` is the plane ``(normal, d)`` in the LiDAR frame; points within
    ``lidar_ground_tolerance`` of it are floor. ``image_size`` is (width, height).
    """
    c = config or FloorConfig()
    w0, h0 = image_size
    w, h = _work_size(w0, h0, c)
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    n = np.asarray(ground[0], dtype=np.float64)
    dist = np.abs(xyz @ n / np.linalg.norm(n) + ground[1] / np.linalg.norm(n))
    xyz = xyz[dist <= c.lidar_ground_tolerance]
    mask = np.zeros((h, w), np.uint8)
    if len(xyz) == 0:
        return mask
    uv, depth = project(calib.P, calib.T_cam_lidar3d, xyz)
    uv = uv[depth > 0.1] * (w / w0)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    px = uv[inside].astype(np.int32)
    mask[px[:, 1], px[:, 0]] = 255
    grown = cv2.dilate(mask, _kernel(c.lidar_point_radius))
    return cv2.morphologyEx(grown, cv2.MORPH_CLOSE, _kernel(2 * c.lidar_point_radius + 1))


@dataclass(frozen=True)
class Shape:
    accessible: bool
    shape: str
    confidence: float
    taper: float
    height_fraction: float


def classify_shape(mask: np.ndarray, config: FloorConfig | None = None) -> Shape:
    """Accessible when the floor is tall enough and narrows upward like a corridor."""
    c = config or FloorConfig()
    h = mask.shape[0]
    rows = np.where(mask.any(axis=1))[0]
    if mask.mean() / 255.0 < c.min_floor_fraction or len(rows) < 4:
        return Shape(False, "none", 0.9, 0.0, 0.0)
    top, bottom = int(rows[0]), int(rows[-1])
    extent = np.zeros(h)
    for y in rows:
        xs = np.flatnonzero(mask[y])
        extent[y] = xs[-1] - xs[0] + 1
    band = max(1, (bottom - top + 1) // 10)
    taper = float(np.median(extent[top : top + band]) / max(1.0, np.median(extent[bottom - band + 1 :
                                                                             bottom + 1])))
    height_fraction = (bottom - top + 1) / h
    tall = height_fraction >= c.min_height_fraction
    narrowing = taper <= c.max_taper
    margin = min(abs(taper - c.max_taper) / c.max_taper,
                 abs(height_fraction - c.min_height_fraction) / c.min_height_fraction)
    confidence = float(min(1.0, 0.5 + 0.5 * margin))
    if tall and narrowing:
        return Shape(True, "triangle", confidence, taper, height_fraction)
    return Shape(False, "blocked", confidence, taper, height_fraction)


def _segments(gray: np.ndarray, min_length: float) -> np.ndarray:
    """LSD line segments (N×4: x1 y1 x2 y2) at least ``min_length`` long."""
    lsd = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD)
    lines = lsd.detect(gray)[0]
    if lines is None:
        return np.zeros((0, 4), np.float32)
    seg = lines.reshape(-1, 4)
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    return seg[length >= min_length]


def _touching(segments: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Mask of the segments with any of their points (sampled) inside ``mask``."""
    if len(segments) == 0:
        return np.zeros(0, bool)
    t = np.linspace(0.0, 1.0, 9)
    xs = segments[:, None, 0] + (segments[:, None, 2] - segments[:, None, 0]) * t
    ys = segments[:, None, 1] + (segments[:, None, 3] - segments[:, None, 1]) * t
    h, w = mask.shape
    xi = np.clip(xs.round().astype(int), 0, w - 1)
    yi = np.clip(ys.round().astype(int), 0, h - 1)
    return (mask[yi, xi] > 0).any(axis=1)


def find_obstacles(
    gray: np.ndarray, floor: np.ndarray, config: FloorConfig | None = None
) -> list[tuple[tuple[int, int, int, int], tuple[float, float], int]]:
    """Obstacles on a floor (working resolution): (box x1 y1 x2 y2, top point, area)."""
    c = config or FloorConfig()
    h, w = floor.shape
    contours, _ = cv2.findContours(floor, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return []
    hull = np.zeros_like(floor)
    cv2.fillPoly(hull, [cv2.convexHull(max(contours, key=cv2.contourArea))], 255)
    evidence = cv2.bitwise_and(hull, cv2.bitwise_not(floor))
    segments = _segments(gray, c.min_segment)
    near = _touching(segments, cv2.dilate(evidence, _kernel(5)))
    for x1, y1, x2, y2 in segments[near]:
        cv2.line(evidence, (round(x1), round(y1)), (round(x2), round(y2)), 255, 2)
    evidence = cv2.bitwise_and(evidence, cv2.dilate(hull, _kernel(5)))
    evidence = cv2.morphologyEx(evidence, cv2.MORPH_OPEN, _kernel(c.open_kernel))
    evidence = cv2.morphologyEx(evidence, cv2.MORPH_CLOSE, _kernel(c.close_kernel))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(evidence, connectivity=8)
    out = []
    min_area = c.min_obstacle_fraction * h * w
    for k in range(1, n):
        x, y, bw, bh, area = (int(v) for v in stats[k])
        if area < min_area:
            continue
        comp = np.where(labels == k, 255, 0).astype(np.uint8)
        top = _top_point(comp, segments, (x, x + bw))
        out.append(((x, int(min(y, top[1])), x + bw, y + bh), top, area))
    return out


def _top_point(comp: np.ndarray, segments: np.ndarray, columns: tuple[int, int]) -> tuple[float, float]:
    """Uppermost characteristic point: the highest end of the segments chained to ``comp``
    within its columns (or the component's own highest pixel)."""
    ys, xs = np.nonzero(comp)
    best = (float(xs[np.argmin(ys)]), float(ys.min()))
    margin = max(3, (columns[1] - columns[0]) // 10)
    within = segments[
        (np.minimum(segments[:, 0], segments[:, 2]) >= columns[0] - margin)
        & (np.maximum(segments[:, 0], segments[:, 2]) <= columns[1] + margin)
    ]
    reach = cv2.dilate(comp, _kernel(5))
    used = np.zeros(len(within), bool)
    for _ in range(4):  # follow chains of segments upwards
        new = _touching(within, reach) & ~used
        if not new.any():
            break
        used |= new
        for x1, y1, x2, y2 in within[new]:
            cv2.line(reach, (round(x1), round(y1)), (round(x2), round(y2)), 255, 5)
    for x1, y1, x2, y2 in within[used]:
        for px, py in ((x1, y1), (x2, y2)):
            if py < best[1]:
                best = (float(px), float(py))
    return best


def assess_floor(
    image_bgr: np.ndarray | None, image_size: tuple[int, int] | None = None,
    config: FloorConfig | None = None, lidar_mask: np.ndarray | None = None,
    plane: FloorPlane | None = None, use_image: bool = True,
) -> FloorResult:
    """Floor accessibility and obstacles of one frame.

    ``lidar_mask`` (from :func:`lidar_floor_mask`) is joined to the image's floor, or used
    alone when ``use_image`` is False (a dark or smoky frame) or there is no image.
    """
    c = config or FloorConfig()
    if image_bgr is not None:
        h0, w0 = image_bgr.shape[:2]
    elif image_size is not None:
        w0, h0 = image_size
    else:
        raise ValueError("assess_floor needs an image or an image_size")
    w, h = _work_size(w0, h0, c)
    masks, sources = [], []
    if image_bgr is not None and use_image:
        masks.append(segment_floor(image_bgr, c))
        sources.append("image")
    if lidar_mask is not None:
        masks.append(lidar_mask)
        sources.append("lidar")
    if not masks:
        return FloorResult(False, 0.0, 0.0, "none", np.zeros((0, 2), np.float32), [], "image",
                           "no usable floor source (camera degraded, no LiDAR floor)",
                           np.zeros((h, w), np.uint8))
    floor = masks[0] if len(masks) == 1 else cv2.bitwise_or(masks[0], masks[1])
    source = "+".join(sources)
    shape = classify_shape(floor, c)
    scale = w0 / w
    polygon = _polygon(floor) * scale
    reason = (f"floor taper {shape.taper:.2f} (accessible ≤ {c.max_taper}), height "
              f"{shape.height_fraction:.2f} of the frame (≥ {c.min_height_fraction})")
    obstacles: list[FloorObstacle] = []
    if shape.accessible and image_bgr is not None:
        small = cv2.resize(image_bgr, (w, h), interpolation=cv2.INTER_AREA)
        gray = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY) if small.ndim == 3 else small
        for (x1, y1, x2, y2), top, area in find_obstacles(gray, floor, c):
            box: Box2D = (x1 * scale, y1 * scale, x2 * scale, y2 * scale)
            top_full = (top[0] * scale, top[1] * scale)
            height = plane.height(((box[0] + box[2]) / 2, box[3]), top_full[1]) if plane else None
            obstacles.append(FloorObstacle(box=box, top=top_full, height_m=height,
                                           area_px=area * scale * scale))
    return FloorResult(
        accessible=shape.accessible, confidence=shape.confidence,
        floor_fraction=float(floor.mean() / 255.0), shape=shape.shape,
        polygon=polygon.astype(np.float32), obstacles=obstacles, source=source, reason=reason,
        mask=floor,
    )


def _polygon(mask: np.ndarray) -> np.ndarray:
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return np.zeros((0, 2))
    biggest = max(contours, key=cv2.contourArea)
    approx = cv2.approxPolyDP(biggest, 0.015 * cv2.arcLength(biggest, True), True)
    return approx.reshape(-1, 2).astype(np.float64)


# --- scoring against ground truth ------------------------------------------------------


@dataclass(frozen=True)
class FloorTruth:
    """Ground truth of one frame: is the way accessible, and the obstacles' boxes."""

    accessible: bool
    obstacles: Sequence[Box2D] = ()


@dataclass
class FloorScore:
    frames: int = 0
    correct: int = 0
    obstacles: int = 0
    found: int = 0
    reported: int = 0
    false: int = 0

    @property
    def accuracy(self) -> float:
        return self.correct / self.frames if self.frames else 1.0

    @property
    def obstacle_recall(self) -> float:
        return self.found / self.obstacles if self.obstacles else 1.0

    @property
    def obstacle_precision(self) -> float:
        return (self.reported - self.false) / self.reported if self.reported else 1.0


def _iou(a: Sequence[float], b: Sequence[float]) -> float:
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def score_floor(
    samples: Iterable[tuple[np.ndarray, FloorTruth]], config: FloorConfig | None = None,
    iou: float = 0.3,
) -> FloorScore:
    """Accessibility accuracy, and obstacle recall/precision (box IoU ≥ ``iou``) on frames
    whose truth is accessible (obstacles are only looked for on accessible floors)."""
    score = FloorScore()
    for image, truth in samples:
        result = assess_floor(image, config=config)
        score.frames += 1
        score.correct += result.accessible == truth.accessible
        if not truth.accessible:
            continue
        score.obstacles += len(truth.obstacles)
        score.reported += len(result.obstacles)
        matched: set[int] = set()
        for obs in result.obstacles:
            ious = [(_iou(obs.box, t), j) for j, t in enumerate(truth.obstacles) if j not in matched]
            best = max(ious, default=(0.0, -1))
            if best[0] >= iou:
                matched.add(best[1])
            else:
                score.false += 1
        score.found += len(matched)
    return score
