"""Floor accessibility and obstacles on the floor (paper 000, sections 3.2 and 4).

1. **Floor region.** A geometric prior from the floor plane (the LiDAR's ground plane
   through the calibration, or a known camera height): the pixels whose ray meets the
   floor in front of the camera within ``max_range_m``. Inside it, the image decides: the
   region connected to the bottom-centre seed (where the robot's own floor is) over pixels
   of the seed's chromaticity (r, g = R, G over R+G+B: unchanged by shading and distance,
   so near and far floor look alike, while walls, doors and obstacles do not). LiDAR
   ground points seed the region too; when the camera is degraded they alone are the
   floor. Obstacles standing on the floor are holes and notches in this region. The paper
   segments the floor with Mask R-CNN; no such model ships with sarbot, so the region is
   grown classically.
2. **Shape → accessibility.** An unobstructed corridor floor is a roughly triangular
   region narrowing towards the vanishing point; a floor cut by something blocking the way
   ends in a wide, flat top edge, or is too short. The taper (width of the region's top band
   over its bottom band) and the region's height decide; with a floor plane, the triangle
   must also hold the robot's width for ``ahead_m`` straight ahead (the strip is projected
   into the image), so something lying across the way makes the floor blocked (on the
   image's floor: a LiDAR's floor starts metres ahead).
3. **Obstacles** (accessible floors only). The floor the corridor would have without
   them is the triangle between the walls' base lines, which run to the vanishing point
   (the horizon, known from the plane, above the floor's apex): on each side the outermost
   line there that the floor's boundary follows. Without a plane, the floor's convex hull.
   What is not floor inside it and stands on the floor (right above floor pixels, within
   range) is obstacle evidence: holes and notches, things along a wall included, while
   a doorway's recess is outside. LSD line segments touching it bound it (drawn into the
   evidence), an opening then a closing keep the main characteristics, and each
   remaining component is an obstacle. Segments chained above it give its uppermost
   characteristic point, the obstacle's top; with the floor plane the top row over the
   bottom contact row becomes a height in metres.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache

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
    color_distance: float = 3.5  # Mahalanobis distance (r, g chromaticity) still counted as floor
    chroma_noise: float = 0.008  # added to the seed's chromaticity spread (JPEG, sensor noise)
    intensity_range: tuple[float, float] = (0.2, 3.0)  # of the seed's median intensity
    max_range_m: float = 15.0  # floor prior: floor points at most this far from the camera
    min_floor_fraction: float = 0.02
    min_height_fraction: float = 0.2  # of the frame's height
    max_taper: float = 0.5  # top-band width / bottom-band width of an accessible floor
    robot_width_m: float = 0.5  # the strip ahead that must be floor (with a floor plane)
    ahead_m: float = 2.0  # how far the robot must be able to drive straight on
    open_kernel: int = 5  # the paper's opening, then closing, of the obstacle evidence
    close_kernel: int = 5
    min_segment: float = 8.0  # px, LSD segments kept
    min_obstacle_fraction: float = 0.001  # of the frame's area
    min_seed: int = 8  # px of a non-floor blob inside the expected floor
    min_contact: int = 3  # columns in which it stands right above floor pixels
    min_wall_support: int = 12  # floor boundary pixels along a wall's base line
    min_wall_length: float = 30.0  # px that they span
    wall_tolerance: float = 1.5  # px from that line
    wall_spread: float = 0.02  # rad: lines this close to the outermost are the same wall
    wall_gap: float = 4.0  # px: a gap along the line longer than this ends a stretch
    wall_piece: float = 3.0  # px: shorter stretches only cross the line
    wall_from_vanishing: float = 20.0  # px: nearer the vanishing point, every line fits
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

    def vanishing(self, floor: np.ndarray, image_size: tuple[int, int]) -> tuple[float, float] | None:
        """Where the floor's lines meet (working pixels): the horizon above the floor's apex."""
        rows = np.flatnonzero(floor.any(axis=1))
        if len(rows) == 0:
            return None
        h, w = floor.shape
        sx, sy = image_size[0] / w, image_size[1] / h
        u = (float(np.flatnonzero(floor[rows[0]]).mean()) + 0.5) * sx - 0.5
        a, b, c = self.normal @ np.linalg.inv(self.K)  # n · K⁻¹ (u, v, 1) = 0 on the horizon
        if abs(b) < 1e-12:
            return None
        v = -(a * u + c) / b
        return (u + 0.5) / sx - 0.5, (v + 0.5) / sy - 0.5

    def prior(self, image_size: tuple[int, int], config: FloorConfig) -> np.ndarray:
        """Working-resolution mask of the pixels that look at the floor within range."""
        return _prior(tuple(self.normal), self.d, tuple(self.K.ravel()), image_size,
                      _work_size(*image_size, config), config.max_range_m)

    def strip(self, image_size: tuple[int, int], config: FloorConfig, step: float = 0.05
              ) -> tuple[np.ndarray, np.ndarray]:
        """The robot's way ahead on the floor: distances (m, S) and the working-pixel
        (u, v) of ``robot_width_m``-wide rows of samples at them (S×9×2, NaN out of view)."""
        n = self.normal
        forward = np.array([0.0, 0.0, 1.0]) - n[2] * n  # optical axis along the floor
        forward /= np.linalg.norm(forward)
        side = np.cross(n, forward)
        dist = np.arange(step, config.ahead_m + config.robot_width_m / 2 + 1e-9, step)
        across = np.linspace(-config.robot_width_m / 2, config.robot_width_m / 2, 9)
        xyz = (-self.d * n + dist[:, None, None] * forward
               + across[None, :, None] * side)
        uvw = xyz @ self.K.T
        w, h = _work_size(*image_size, config)
        sx, sy = w / image_size[0], h / image_size[1]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[..., :2] / uvw[..., 2:]
        uv = np.stack([(uv[..., 0] + 0.5) * sx - 0.5, (uv[..., 1] + 0.5) * sy - 0.5], axis=-1)
        inside = ((uvw[..., 2] > 1e-3) & (uv[..., 0] >= 0) & (uv[..., 0] <= w - 1)
                  & (uv[..., 1] >= 0) & (uv[..., 1] <= h - 1))
        return dist, np.where(inside[..., None], uv, np.nan)


@lru_cache(maxsize=8)
def _prior(normal: tuple[float, ...], d: float, k: tuple[float, ...], image_size: tuple[int, int],
           work: tuple[int, int], max_range: float) -> np.ndarray:
    """Cached: a robot's floor plane changes rarely, its frames arrive 10+ times a second."""
    (w0, h0), (w, h) = image_size, work
    uu, vv = np.meshgrid((np.arange(w) + 0.5) * (w0 / w) - 0.5, (np.arange(h) + 0.5) * (h0 / h) - 0.5)
    rays = np.stack([uu, vv, np.ones_like(uu)], axis=-1) @ np.linalg.inv(np.reshape(k, (3, 3))).T
    n = np.asarray(normal)
    denom = rays @ n
    ahead = denom < -1e-9
    t = np.where(ahead, -d / np.where(ahead, denom, -1.0), 0.0)
    along = rays * t[..., None] + d * n  # from the camera's foot on the floor
    mask = ahead & (np.linalg.norm(along, axis=-1) <= max_range)
    out = np.where(mask, 255, 0).astype(np.uint8)
    out.setflags(write=False)
    return out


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


@dataclass(frozen=True)
class Colours:
    """Per-pixel colour of a working-resolution frame: chromaticity and brightness."""

    r: np.ndarray  # R / (R+G+B)
    g: np.ndarray  # G / (R+G+B)
    level: np.ndarray  # R+G+B

    @classmethod
    def of(cls, small_bgr: np.ndarray) -> Colours:
        f = cv2.GaussianBlur(small_bgr, (3, 3), 0).astype(np.float32) + 1.0
        if f.ndim == 2:
            f = np.repeat(f[..., None], 3, axis=2)
        total = f.sum(axis=2)
        return cls(f[..., 2] / total, f[..., 1] / total, total)

    def like(self, pick: np.ndarray, config: FloorConfig) -> np.ndarray:
        """Pixels whose colour is that of the pixels ``pick`` (bool): Mahalanobis distance
        of the chromaticity to theirs (robust to a minority of other pixels among them,
        e.g. debris on the seed), and brightness within ``intensity_range`` of theirs."""
        samples = np.stack([self.r[pick], self.g[pick]], axis=1)
        median = np.median(samples, axis=0)
        spread = np.abs(samples - median).max(axis=1)
        typical = samples[spread <= 3 * 1.4826 * np.median(spread) + config.chroma_noise]
        mean = typical.mean(axis=0)
        noise = np.eye(2) * config.chroma_noise**2
        cov = (np.cov(typical.T) if len(typical) > 2 else np.zeros((2, 2))) + noise
        inv = np.linalg.inv(cov)
        dr, dg = self.r - mean[0], self.g - mean[1]
        dist2 = inv[0, 0] * dr * dr + 2 * inv[0, 1] * dr * dg + inv[1, 1] * dg * dg
        level = float(np.median(self.level[pick]))
        lo, hi = config.intensity_range
        return (dist2 <= config.color_distance**2) & (self.level >= lo * level) & (self.level <= hi * level)


def segment_floor(small_bgr: np.ndarray, config: FloorConfig | None = None,
                  prior: np.ndarray | None = None, seed: np.ndarray | None = None) -> np.ndarray:
    """Floor mask (uint8 0/255) of a working-resolution frame, grown from the bottom centre
    (and ``seed``, e.g. LiDAR ground points) inside ``prior`` over floor-coloured pixels."""
    c = config or FloorConfig()
    h, w = small_bgr.shape[:2]
    inside = prior if prior is not None else np.full((h, w), 255, np.uint8)
    out = np.zeros((h, w), np.uint8)
    rows = np.flatnonzero(inside.any(axis=1))
    if len(rows) == 0:
        return out
    r0 = int(rows[0])  # nothing above the horizon is floor: no need to look there
    inside = inside[r0:]
    base = np.zeros_like(inside)
    sx0, sx1 = round(w * (0.5 - c.seed_width / 2)), round(w * (0.5 + c.seed_width / 2))
    base[max(0, h - r0 - max(1, round(h * c.seed_height))) :, sx0:sx1] = 255
    base &= inside
    if not base.any():
        return out
    similar = Colours.of(small_bgr[r0:]).like(base > 0, c)
    candidate = cv2.morphologyEx(np.where(similar, 255, 0).astype(np.uint8) & inside,
                                 cv2.MORPH_OPEN, _kernel(3))
    seeds = base if seed is None else base | (seed[r0:] & inside)
    out[r0:] = cv2.morphologyEx(_component_touching(candidate, seeds), cv2.MORPH_CLOSE, _kernel(3))
    return out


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
    on = mask > 0
    w = mask.shape[1]
    extent = np.where(on.any(axis=1), w - np.argmax(on[:, ::-1], axis=1) - np.argmax(on, axis=1), 0)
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


def free_ahead(mask: np.ndarray, strip: tuple[np.ndarray, np.ndarray]) -> float | None:
    """How far (m) the robot's strip ahead stays on the floor ``mask``; None when no part
    of the strip is in view (e.g. a high camera that sees the floor only further on)."""
    dist, uv = strip
    seen = ~np.isnan(uv[..., 0])
    if not seen.any():
        return None
    u = np.rint(np.nan_to_num(uv[..., 0])).astype(int)
    v = np.rint(np.nan_to_num(uv[..., 1])).astype(int)
    blocked = (seen & (mask[v, u] == 0)).any(axis=1)
    if not blocked.any():
        return float(dist[-1])
    return float(dist[int(np.argmax(blocked))] - (dist[1] - dist[0] if len(dist) > 1 else 0.0))


def _segments(gray: np.ndarray, min_length: float) -> np.ndarray:
    """LSD line segments (N×4: x1 y1 x2 y2) at least ``min_length`` long."""
    lsd = cv2.createLineSegmentDetector(cv2.LSD_REFINE_NONE)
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


def _wall_line(points: np.ndarray, vanishing: tuple[float, float], config: FloorConfig
               ) -> np.ndarray | None:
    """The base of one side's wall: the outermost line from (near) the vanishing point
    along which at least ``min_wall_support`` of the floor's boundary ``points`` (that
    side's, N×2) lie, over ``min_wall_length``; refitted to those points, as
    (vx, vy, x0, y0) (cv2.fitLine). None if there is none."""
    d = points - np.asarray(vanishing)
    keep = (d[:, 1] > 0) & (np.hypot(d[:, 0], d[:, 1]) >= config.wall_from_vanishing)
    d, p = d[keep], points[keep]
    if len(d) < config.min_wall_support:
        return None
    candidates = np.arange(0, len(d), max(1, len(d) // 60))  # lines through 60 of them
    angle = np.arctan2(np.abs(d[:, 0]), d[:, 1])
    r = np.hypot(d[:, 0], d[:, 1])
    # distance (px) of every point from the line through the vanishing point at each angle
    near = np.abs(r[None, :] * np.sin(angle[None, :] - angle[candidates, None])) <= config.wall_tolerance
    support = np.zeros(len(candidates), int)
    span = np.where(near, r[None, :], 0).max(axis=1) - np.where(near, r[None, :], np.inf).min(axis=1)
    hopeful = (np.count_nonzero(near, axis=1) >= config.min_wall_support) & (span >= config.min_wall_length)
    outermost = None
    for i in np.flatnonzero(hopeful)[np.argsort(-angle[candidates[hopeful]])]:  # outermost first
        if outermost is not None and angle[candidates[i]] < outermost - config.wall_spread:
            break
        starts, ends = _stretches(np.sort(r[near[i]]), config.wall_gap, config.wall_piece)
        count = int(np.count_nonzero(_within(r[near[i]], starts, ends)))
        if (count >= config.min_wall_support and len(starts)
                and ends[-1] - starts[0] >= config.min_wall_length):
            support[i] = count
            outermost = angle[candidates[i]] if outermost is None else outermost
    if outermost is None:
        return None
    best = int(np.argmax(support))  # the best fit among the outermost lines (lines a little
    # further out still pass within the tolerance of the base's pixels near the vanishing point)
    starts, ends = _stretches(np.sort(r[near[best]]), config.wall_gap, config.wall_piece)
    on = near[best] & _within(r, starts, ends)
    return cv2.fitLine(p[on].astype(np.float32), cv2.DIST_L2, 0, 0.01, 0.01).ravel()


def _stretches(values: np.ndarray, gap: float, piece: float) -> tuple[np.ndarray, np.ndarray]:
    """(starts, ends) of the stretches of sorted ``values`` (distances along a line)
    without a step larger than ``gap`` that are at least ``piece`` long: straight pieces
    of boundary along the line (a wall's base, broken by doorways), not the few pixels
    where it crosses one."""
    if len(values) == 0:
        return values, values
    cut = np.flatnonzero(np.diff(values) > gap)
    starts = values[np.concatenate(([0], cut + 1))]
    ends = values[np.concatenate((cut, [len(values) - 1]))]
    long = ends - starts >= piece
    return starts[long], ends[long]


def _within(values: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Which ``values`` fall inside one of the sorted [start, end] stretches."""
    k = np.searchsorted(starts, values, side="right") - 1
    return (k >= 0) & (values <= ends[np.maximum(k, 0)]) if len(starts) else np.zeros(len(values), bool)


@lru_cache(maxsize=4)
def _grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of every working pixel (cached: the same size every frame)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    yy.setflags(write=False)
    xx.setflags(write=False)
    return yy, xx


def expected_floor(floor: np.ndarray, config: FloorConfig,
                   vanishing: tuple[float, float] | None = None) -> np.ndarray:
    """Where the floor would be without obstacles (uint8 mask).

    With a vanishing point (the horizon above the floor's apex) it is the triangle below
    the horizon between the walls' base lines: on each side the outermost straight line
    towards the vanishing point that the floor's boundary follows (a wall holds back the
    floor along a line; an obstacle along the wall, a doorway's recess do not move it). A
    side without such a line keeps the floor's convex hull there, as does a frame without
    a vanishing point.
    """
    h, w = floor.shape
    out = np.zeros_like(floor)
    contours, _ = cv2.findContours(floor, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return out
    points = np.vstack(contours).reshape(-1, 2)
    cv2.fillPoly(out, [cv2.convexHull(points)], 255)
    if vanishing is None:
        return out
    vx, vy = vanishing
    inner = points[(points[:, 0] > 0) & (points[:, 0] < w - 1) & (points[:, 1] < h - 1)].astype(np.float64)
    yy, xx = _grid(h, w)
    for sign in (-1.0, 1.0):
        line = _wall_line(inner[(inner[:, 0] - vx) * sign >= 0], vanishing, config)
        if line is None:
            continue
        dx, dy, x0, y0 = (float(v) for v in line)
        across = dx * (yy - y0) - dy * (xx - x0)  # signed: which side of the line
        own = dx * (h - 1 - y0) - dy * (vx - x0)  # the robot's own floor is inside
        half = (xx - vx) * sign >= 0
        inside = (yy >= vy) & (across * own >= 0)
        out[half] = np.where(inside[half], 255, 0)
    return out


def _base(comp: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """The columns in which a blob stands on the floor (a floor pixel right below it)."""
    return np.flatnonzero(((comp[:-1] > 0) & (floor[1:] > 0)).any(axis=0))


def find_obstacles(
    gray: np.ndarray, floor: np.ndarray, config: FloorConfig | None = None,
    vanishing: tuple[float, float] | None = None, prior: np.ndarray | None = None,
) -> list[tuple[tuple[int, int, int, int], tuple[float, float], int]]:
    """Obstacles on a floor (working resolution): (box x1 y1 x2 y2, top point, area).

    What is not floor inside :func:`expected_floor` and stands on the floor (right above
    floor pixels, within the ``prior``'s range) is obstacle evidence. LSD segments
    touching it are drawn in (they bound it: the obstacles' outlines), an opening then a
    closing keep the main characteristics, and each component left is an obstacle whose
    top is the highest end of the segments chained above it.
    """
    c = config or FloorConfig()
    h, w = floor.shape
    extent = expected_floor(floor, c, vanishing)
    evidence = cv2.morphologyEx(extent & ~floor, cv2.MORPH_OPEN, _kernel(3))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(evidence, connectivity=8)
    # where the floor ends only because the prior's range does, nothing stands
    standing = labels * (prior > 0) if prior is not None else labels
    seeds = []
    for k in range(1, n):
        x, y, bw, bh, area = (int(v) for v in stats[k])
        window = (slice(y, y + bh + 1), slice(x, x + bw))
        if area >= c.min_seed and len(_base(standing[window] == k, floor[window])) >= c.min_contact:
            seeds.append(k)
    if not seeds:
        return []
    evidence = np.where(np.isin(labels, seeds), 255, 0).astype(np.uint8)
    # LSD only where the evidence is and above it (the segment detector is the costly step)
    ys, xs = np.nonzero(evidence)
    pad = 8
    x0, x1 = max(0, int(xs.min()) - pad), min(w, int(xs.max()) + pad + 1)
    y1 = min(h, int(ys.max()) + pad + 1)
    segments = _segments(gray[:y1, x0:x1], c.min_segment)
    segments[:, [0, 2]] += x0
    near = _touching(segments, cv2.dilate(evidence, _kernel(5)))
    drawn = evidence.copy()
    for sx1, sy1, sx2, sy2 in segments[near]:
        cv2.line(drawn, (round(sx1), round(sy1)), (round(sx2), round(sy2)), 255, 2)
    evidence = cv2.bitwise_and(drawn, cv2.dilate(extent, _kernel(5))) & ~floor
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

    ``plane`` (the floor in the camera frame) bounds the floor to the pixels that look at
    it, checks the robot's way ahead and gives heights in metres. ``lidar_mask`` (from
    :func:`lidar_floor_mask`) seeds the image's floor, or is the floor when ``use_image``
    is False (a dark or smoky frame) or there is no image.
    """
    c = config or FloorConfig()
    if image_bgr is not None:
        h0, w0 = image_bgr.shape[:2]
    elif image_size is not None:
        w0, h0 = image_size
    else:
        raise ValueError("assess_floor needs an image or an image_size")
    w, h = _work_size(w0, h0, c)
    prior = plane.prior((w0, h0), c) if plane is not None else np.full((h, w), 255, np.uint8)
    small = (cv2.resize(image_bgr, (w, h), interpolation=cv2.INTER_AREA)
             if image_bgr is not None and use_image else None)
    if small is not None:
        floor = segment_floor(small, c, prior, lidar_mask)
        source = "image" if lidar_mask is None else "image+lidar"
    elif lidar_mask is not None:
        floor, source = lidar_mask & prior, "lidar"
    else:
        return FloorResult(False, 0.0, 0.0, "none", np.zeros((0, 2), np.float32), [], "image",
                           "no usable floor source (camera degraded, no LiDAR floor)",
                           np.zeros((h, w), np.uint8))
    shape = classify_shape(floor, c)
    reason = (f"floor taper {shape.taper:.2f} (accessible ≤ {c.max_taper}), height "
              f"{shape.height_fraction:.2f} of the frame (≥ {c.min_height_fraction})")
    accessible, label = shape.accessible, shape.shape
    if plane is not None and small is not None and label != "none":  # (the LiDAR's floor
        # starts metres ahead: it cannot tell the way right in front of the robot)
        free = free_ahead(floor, plane.strip((w0, h0), c))
        if free is not None:
            needed = c.ahead_m + c.robot_width_m / 2
            reason += f"; {c.robot_width_m:g} m wide way ahead free for {free:.2f} m (≥ {needed:g})"
            if free < needed - 1e-6:
                accessible, label = False, "blocked"
    scale = w0 / w
    polygon = _polygon(floor) * scale
    obstacles: list[FloorObstacle] = []
    if accessible and small is not None:
        gray = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY) if small.ndim == 3 else small
        vanishing = plane.vanishing(floor, (w0, h0)) if plane is not None else None
        for (x1, y1, x2, y2), top, area in find_obstacles(gray, floor, c, vanishing, prior):
            box: Box2D = (x1 * scale, y1 * scale, x2 * scale, y2 * scale)
            top_full = (top[0] * scale, top[1] * scale)
            height = plane.height(((box[0] + box[2]) / 2, box[3]), top_full[1]) if plane else None
            obstacles.append(FloorObstacle(box=box, top=top_full, height_m=height,
                                           area_px=area * scale * scale))
    return FloorResult(
        accessible=accessible, confidence=shape.confidence,
        floor_fraction=float(floor.mean() / 255.0), shape=label,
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
    """Ground truth of one frame.

    ``obstacles`` are the scored ones (visible, standing on the floor in view), with their
    ``heights`` (m, None where the top is out of view); a detection on something in
    ``ignore`` (too small, not on the floor, a person) is neither found nor false.
    ``floor`` is the frame's floor pixels (H×W bool) when known.
    """

    accessible: bool
    obstacles: Sequence[Box2D] = ()
    heights: Sequence[float | None] = ()
    ignore: Sequence[Box2D] = ()
    floor: np.ndarray | None = None


@dataclass
class FloorScore:
    frames: int = 0
    correct: int = 0
    obstacles: int = 0
    found: int = 0
    reported: int = 0
    false: int = 0
    ignored: int = 0
    ious: list[float] = field(default_factory=list)
    height_errors: list[float] = field(default_factory=list)  # m, |found − true|
    ms: list[float] = field(default_factory=list)  # assess_floor per frame

    @property
    def accuracy(self) -> float:
        return self.correct / self.frames if self.frames else 1.0

    @property
    def obstacle_recall(self) -> float:
        return self.found / self.obstacles if self.obstacles else 1.0

    @property
    def obstacle_precision(self) -> float:
        counted = self.reported - self.ignored
        return (counted - self.false) / counted if counted else 1.0


def _iou(a: Sequence[float], b: Sequence[float]) -> float:
    inter = _intersection(a, b)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _intersection(a: Sequence[float], b: Sequence[float]) -> float:
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    return iw * ih


def _mask_iou(pred: np.ndarray, truth: np.ndarray) -> float:
    pred = cv2.resize(pred.astype(np.uint8), (truth.shape[1], truth.shape[0]),
                      interpolation=cv2.INTER_NEAREST).astype(bool)
    union = np.logical_or(pred, truth).sum()
    return float(np.logical_and(pred, truth).sum() / union) if union else 1.0


def score_floor(
    samples: Iterable[tuple[np.ndarray, FloorTruth]], config: FloorConfig | None = None,
    iou: float = 0.3, plane: FloorPlane | None = None,
) -> FloorScore:
    """Accessibility accuracy, floor IoU, and obstacle recall/precision (box IoU ≥ ``iou``,
    greedy one-to-one) on frames whose truth is accessible (obstacles are only looked for
    on accessible floors), with the height error of the found ones."""
    score = FloorScore()
    for image, truth in samples:
        t0 = time.perf_counter()
        result = assess_floor(image, config=config, plane=plane)
        score.ms.append((time.perf_counter() - t0) * 1e3)
        score.frames += 1
        score.correct += result.accessible == truth.accessible
        if truth.floor is not None:
            score.ious.append(_mask_iou(result.mask > 0, truth.floor))
        if not truth.accessible:
            continue
        score.obstacles += len(truth.obstacles)
        score.reported += len(result.obstacles)
        pairs = sorted(((_iou(o.box, t), i, j) for i, o in enumerate(result.obstacles)
                        for j, t in enumerate(truth.obstacles)), reverse=True)
        matched: dict[int, int] = {}
        for overlap, i, j in pairs:
            if overlap >= iou and i not in matched and j not in matched.values():
                matched[i] = j
        score.found += len(matched)
        for i, obs in enumerate(result.obstacles):
            if i in matched:
                j = matched[i]
                true_h = truth.heights[j] if j < len(truth.heights) else None
                if true_h is not None and obs.height_m is not None:
                    score.height_errors.append(abs(obs.height_m - true_h))
            elif any(_iou(obs.box, b) >= iou or _intersection(obs.box, b) >= 0.5 * _area(obs.box)
                     for b in truth.ignore):
                score.ignored += 1
            else:
                score.false += 1
    return score


def _area(box: Sequence[float]) -> float:
    return max(0.0, box[2] - box[0]) * max(0.0, box[3] - box[1])
