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

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Annotated, Any

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator
from pydantic_settings import NoDecode

from common.geometry import project
from common.messages import Box2D, Calibration, FloorAssessment, FloorObstacle, Header


class FloorConfig(BaseModel):
    """Floor segmentation, shape and obstacle settings (image sizes in working pixels).

    A frozen model, so each field is also a setting of the vision service (``--max-taper``).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    work_width: int = Field(default=320, description="the floor is assessed at this width, px")
    seed_height: float = Field(default=0.08, description="bottom share of the frame that seeds the floor")
    seed_width: float = Field(
        default=0.3, description="central share of the frame's width that seeds the floor")
    color_distance: float = Field(
        default=3.5, description="Mahalanobis distance (r, g chromaticity) still counted as floor")
    chroma_noise: float = Field(
        default=0.008, description="added to the seed's chromaticity spread (JPEG, sensor noise)")
    intensity_range: Annotated[tuple[float, float], NoDecode] = Field(
        default=(0.2, 3.0), description="floor intensity, of the seed's median (low,high)")
    max_range_m: float = Field(
        default=15.0, description="floor prior: floor points at most this far from the camera, m")
    min_floor_fraction: float = Field(default=0.02, description="of the frame, for any floor")
    min_height_fraction: float = Field(default=0.2, description="of the frame's height, for a floor")
    max_taper: float = Field(
        default=0.5, description="top-band width / bottom-band width of an accessible floor")
    robot_width_m: float = Field(
        default=0.5, description="the strip ahead that must be floor (with a floor plane), m")
    ahead_m: float = Field(default=2.0, description="how far the robot must be able to drive on, m")
    open_kernel: int = Field(default=5, description="the opening of the obstacle evidence, px")
    close_kernel: int = Field(default=5, description="then its closing, px")
    min_segment: float = Field(default=8.0, description="LSD segments kept, px")
    min_obstacle_fraction: float = Field(default=0.001, description="of the frame's area")
    min_seed: int = Field(default=8, description="px of a non-floor blob inside the expected floor")
    min_contact: int = Field(
        default=3, description="columns in which an obstacle stands right above floor pixels")
    min_wall_support: int = Field(
        default=12, description="floor boundary pixels along a wall's base line")
    min_wall_length: float = Field(default=30.0, description="px that they span")
    wall_tolerance: float = Field(default=1.5, description="px from that line")
    wall_spread: float = Field(
        default=0.02, description="rad: lines this close to the outermost are the same wall")
    wall_gap: float = Field(
        default=4.0, description="px: a gap along the line longer than this ends a stretch")
    wall_piece: float = Field(default=3.0, description="px: shorter stretches only cross the line")
    wall_from_vanishing: float = Field(
        default=20.0, description="px: nearer the vanishing point, every line fits")
    lidar_ground_tolerance: float = Field(
        default=0.15, description="LiDAR floor points: at most this far from the ground plane, m")
    lidar_point_radius: int = Field(default=4, description="LiDAR floor points grow this far, px")

    @field_validator("intensity_range", mode="before")
    @classmethod
    def _pair(cls, v: Any) -> Any:
        """A flag or variable gives the pair as ``low,high`` (or JSON)."""
        if isinstance(v, str):
            return json.loads(v) if v.lstrip().startswith("[") else v.split(",")
        return v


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
        return _strip(tuple(self.normal), self.d, tuple(self.K.ravel()), image_size,
                      _work_size(*image_size, config), config.robot_width_m, config.ahead_m, step)


@lru_cache(maxsize=8)
def _strip(normal: tuple[float, ...], d: float, k: tuple[float, ...], image_size: tuple[int, int],
           work: tuple[int, int], robot_width: float, ahead: float, step: float
           ) -> tuple[np.ndarray, np.ndarray]:
    """Cached, as :func:`_prior`."""
    n, K = np.asarray(normal), np.reshape(k, (3, 3))
    forward = np.array([0.0, 0.0, 1.0]) - n[2] * n  # optical axis along the floor
    forward /= np.linalg.norm(forward)
    side = np.cross(n, forward)
    dist = np.arange(step, ahead + robot_width / 2 + 1e-9, step)
    across = np.linspace(-robot_width / 2, robot_width / 2, 9)
    xyz = -d * n + dist[:, None, None] * forward + across[None, :, None] * side
    uvw = xyz @ K.T
    w, h = work
    sx, sy = w / image_size[0], h / image_size[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[..., :2] / uvw[..., 2:]
    uv = np.stack([(uv[..., 0] + 0.5) * sx - 0.5, (uv[..., 1] + 0.5) * sy - 0.5], axis=-1)
    inside = ((uvw[..., 2] > 1e-3) & (uv[..., 0] >= 0) & (uv[..., 0] <= w - 1)
              & (uv[..., 1] >= 0) & (uv[..., 1] <= h - 1))
    uv = np.where(inside[..., None], uv, np.nan)
    dist.setflags(write=False)
    uv.setflags(write=False)
    return dist, uv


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
    n, found = cv2.connectedComponents(mask, connectivity=4)
    labels = np.asarray(found, dtype=np.int32)  # OpenCV's labels are int32: no copy
    keep = np.zeros(n, np.uint8)  # a lookup table label → 0/255 (no full-frame isin)
    keep[labels[cv2.bitwise_and(seed, mask) > 0]] = 255
    keep[0] = 0
    return keep[labels]


@dataclass(frozen=True)
class Colours:
    """A working-resolution frame's colour, blurred: float32 (B+1, G+1, R+1), on which the
    chromaticity (r, g = R, G over R+G+B) and the brightness (R+G+B) are tested."""

    bgr: np.ndarray

    @classmethod
    def of(cls, small_bgr: np.ndarray) -> Colours:
        f = cv2.GaussianBlur(small_bgr, (3, 3), 0)
        if f.ndim == 2:
            f = cv2.cvtColor(f, cv2.COLOR_GRAY2BGR)
        bgr = f.astype(np.float32)
        bgr += 1.0
        return cls(bgr)

    def like(self, pick: np.ndarray, config: FloorConfig) -> np.ndarray:
        """Pixels (uint8 0/255) whose colour is that of the pixels ``pick`` (bool):
        Mahalanobis distance of the chromaticity to theirs (robust to a minority of other
        pixels among them, e.g. debris on the seed), and brightness within
        ``intensity_range`` of theirs."""
        px = self.bgr[pick].astype(np.float64)
        total = px.sum(axis=1)
        samples = px[:, [2, 1]] / total[:, None]
        median = np.median(samples, axis=0)
        spread = np.abs(samples - median).max(axis=1)
        typical = samples[spread <= 3 * 1.4826 * np.median(spread) + config.chroma_noise]
        mr, mg = typical.mean(axis=0)
        noise = np.eye(2) * config.chroma_noise**2
        cov = (np.cov(typical.T) if len(typical) > 2 else np.zeros((2, 2))) + noise
        whiten = np.linalg.cholesky(np.linalg.inv(cov)).T / config.color_distance
        # (r − r̄, g − ḡ)·S is linear in (B, G, R), so is its whitened form y: one
        # cv2.transform gives (y, S), and the distance is within bounds where |y| ≤ S
        rg = np.array([[-mr, -mr, 1 - mr], [-mg, 1 - mg, -mg]])
        m = np.vstack([whiten @ rg, np.ones(3)]).astype(np.float32)  # (a float64 one is slow)
        y1, y2, level = (cv2.transform(self.bgr, m[i : i + 1]) for i in range(3))
        seed_level = float(np.median(total))
        lo, hi = config.intensity_range
        near = cv2.compare(cv2.magnitude(y1, y2), level, cv2.CMP_LE)
        return cv2.bitwise_and(near, cv2.inRange(level, lo * seed_level, hi * seed_level))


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
    candidate = cv2.morphologyEx(cv2.bitwise_and(similar, inside), cv2.MORPH_OPEN, _kernel(3))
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
    h, w = mask.shape
    rows = np.flatnonzero(mask.any(axis=1))
    if cv2.countNonZero(mask) / mask.size < c.min_floor_fraction or len(rows) < 4:
        return Shape(False, "none", 0.9, 0.0, 0.0)
    top, bottom = int(rows[0]), int(rows[-1])
    band = max(1, (bottom - top + 1) // 10)

    def extent(on: np.ndarray) -> float:  # median width of a band of rows (0 where empty)
        width = np.where(on.any(axis=1), w - np.argmax(on[:, ::-1], axis=1) - np.argmax(on, axis=1), 0)
        return float(np.median(width))

    taper = extent(mask[top : top + band] > 0) / max(1.0, extent(mask[bottom - band + 1 : bottom + 1] > 0))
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


_SAMPLES = np.linspace(0.0, 1.0, 9)  # along a segment, for _touching


def _touching(segments: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Mask of the segments with any of their points (sampled) inside ``mask``."""
    if len(segments) == 0:
        return np.zeros(0, bool)
    t = _SAMPLES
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
    side's, N×2) lie, in straight stretches spanning ``min_wall_length``; refitted to
    those points, as (vx, vy, x0, y0) (cv2.fitLine). None if there is none.

    The lines through 60 of the points are scored at once: the points sorted by their
    distance from the vanishing point, each line's stretches are the runs of its points
    in that order without a step over ``wall_gap`` (a wall's base, broken by doorways);
    runs shorter than ``wall_piece`` only cross the line."""
    d = points - np.asarray(vanishing)
    r = np.hypot(d[:, 0], d[:, 1])
    keep = (d[:, 1] > 0) & (r >= config.wall_from_vanishing)
    d, p, r = d[keep], points[keep], r[keep]
    if len(d) < config.min_wall_support:
        return None
    lines = np.arctan2(np.abs(d[:: max(1, len(d) // 60), 0]), d[:: max(1, len(d) // 60), 1])
    order = np.argsort(r, kind="stable")
    along_all = r[order]
    # distance (px) of every point from every line through the vanishing point (one side:
    # |x| folds the angle, as the side's points all lie to one side of the vanishing point)
    near = np.abs(np.abs(d[order, 0]) * np.cos(lines)[:, None]
                  - d[order, 1] * np.sin(lines)[:, None]) <= config.wall_tolerance
    line, point = np.nonzero(near)  # row-major: every line's points by distance
    along = along_all[point]
    new = np.ones(len(line), bool)
    new[1:] = (line[1:] != line[:-1]) | (np.diff(along) > config.wall_gap)
    first = np.flatnonzero(new)
    last = np.append(first[1:] - 1, len(line) - 1)
    long = along[last] - along[first] >= config.wall_piece
    first, last = first[long], last[long]
    of = line[first]
    support = np.bincount(of, weights=last - first + 1, minlength=len(lines))
    start = np.full(len(lines), np.inf)
    end = np.full(len(lines), -np.inf)
    np.minimum.at(start, of, along[first])
    np.maximum.at(end, of, along[last])
    qualified = (support >= config.min_wall_support) & (end - start >= config.min_wall_length)
    if not qualified.any():
        return None
    # the best fit among the outermost lines (lines a little further out still pass within
    # the tolerance of the base's pixels near the vanishing point)
    outermost = lines[qualified].max()
    best = int(np.argmax(np.where(qualified & (lines >= outermost - config.wall_spread), support, 0)))
    runs = np.zeros(len(line) + 1, np.int32)
    np.add.at(runs, first[of == best], 1)
    np.add.at(runs, last[of == best] + 1, -1)
    on = np.zeros(len(p), bool)
    on[order[point[np.cumsum(runs[:-1]) > 0]]] = True  # (in the points' own order)
    return cv2.fitLine(p[on].astype(np.float32), cv2.DIST_L2, 0, 0.01, 0.01).ravel()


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
    xs, ys = np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32)
    for sign in (-1.0, 1.0):
        line = _wall_line(inner[(inner[:, 0] - vx) * sign >= 0], vanishing, config)
        cols = np.flatnonzero((xs - vx) * sign >= 0)
        if line is None or len(cols) == 0:
            continue
        dx, dy, x0, y0 = (float(v) for v in line)
        own = dx * (h - 1 - y0) - dy * (vx - x0)  # the robot's own floor is inside
        half = slice(int(cols[0]), int(cols[-1]) + 1)  # this side's columns
        below = ys >= vy
        across = dx * (ys[below, None] - y0) - dy * (xs[None, half] - x0)  # which side of the line
        out[:, half] = 0
        out[below, half] = np.where(across * own >= 0, 255, 0).astype(np.uint8)
    return out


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
    full_extent = expected_floor(floor, c, vanishing)
    # the masks are worked on the expected floor's box only (with room for the morphology)
    bx, by, bw, bh = cv2.boundingRect(full_extent)
    if bw == 0:
        return []
    pad = 12
    ox, oy = max(0, bx - pad), max(0, by - pad)
    box = (slice(oy, min(h, by + bh + pad)), slice(ox, min(w, bx + bw + pad)))
    extent, floor = full_extent[box], floor[box]
    not_floor = cv2.bitwise_not(floor)
    evidence = cv2.morphologyEx(cv2.bitwise_and(extent, not_floor), cv2.MORPH_OPEN, _kernel(3))
    n, found, stats, _ = cv2.connectedComponentsWithStats(evidence, connectivity=8)
    labels = np.asarray(found, dtype=np.int32)  # OpenCV's labels are int32: no copy
    # the columns in which a blob stands on the floor (a floor pixel right below it); where
    # the floor ends only because the prior's range does, nothing stands
    standing = cv2.bitwise_and(evidence[:-1], floor[1:])
    if prior is not None:
        standing = cv2.bitwise_and(standing, prior[box][:-1])
    ys, xs = np.nonzero(standing)
    cw = labels.shape[1]
    columns = np.unique(labels[ys, xs].astype(np.int64) * cw + xs)
    seeds = ((np.bincount(columns // cw, minlength=n) >= c.min_contact)
             & (stats[:, cv2.CC_STAT_AREA] >= c.min_seed))
    seeds[0] = False
    if not seeds.any():
        return []
    evidence = np.where(seeds, 255, 0).astype(np.uint8)[labels]
    # LSD only where the evidence is and above it (the segment detector is the costly step)
    ex, ey, ew, eh = cv2.boundingRect(evidence)
    x0, x1, y1 = max(0, ox + ex - 8), min(w, ox + ex + ew + 8), min(h, oy + ey + eh + 8)
    segments = _segments(gray[:y1, x0:x1], c.min_segment)
    segments[:, [0, 2]] += x0
    local = segments - np.array([ox, oy, ox, oy], np.float32)  # in the box's pixels
    near = local[_touching(local, cv2.dilate(evidence, _kernel(5)))]
    drawn = evidence.copy()
    cv2.polylines(drawn, list(np.rint(near).astype(np.int32).reshape(-1, 2, 2)), False, 255, 2)
    evidence = cv2.bitwise_and(cv2.bitwise_and(drawn, cv2.dilate(extent, _kernel(5))), not_floor)
    evidence = cv2.morphologyEx(evidence, cv2.MORPH_OPEN, _kernel(c.open_kernel))
    evidence = cv2.morphologyEx(evidence, cv2.MORPH_CLOSE, _kernel(c.close_kernel))
    n, found, stats, _ = cv2.connectedComponentsWithStats(evidence, connectivity=8)
    labels = np.asarray(found, dtype=np.int32)  # OpenCV's labels are int32: no copy
    if n > 1:
        full = np.zeros((h, w), np.int32)
        full[box] = labels
        labels = full
    out = []
    min_area = c.min_obstacle_fraction * h * w
    for k in range(1, n):
        x, y, bw, bh, area = (int(v) for v in stats[k])
        x, y = x + ox, y + oy
        if area < min_area:
            continue
        top = _top_point(labels, k, segments, (x, x + bw))
        out.append(((x, int(min(y, top[1])), x + bw, y + bh), top, area))
    return out


def _top_point(labels: np.ndarray, k: int, segments: np.ndarray, columns: tuple[int, int]
               ) -> tuple[float, float]:
    """Uppermost characteristic point: the highest end of the segments chained to
    component ``k`` of ``labels`` within its columns (or the component's own highest
    pixel). Works on those columns only (plus what a drawn segment can reach)."""
    margin = max(3, (columns[1] - columns[0]) // 10)
    within = segments[
        (np.minimum(segments[:, 0], segments[:, 2]) >= columns[0] - margin)
        & (np.maximum(segments[:, 0], segments[:, 2]) <= columns[1] + margin)
    ]
    x0 = max(0, columns[0] - margin - 4)
    comp = np.where(labels[:, x0 : columns[1] + margin + 4] == k, 255, 0).astype(np.uint8)
    ys, xs = np.nonzero(comp)
    best = (float(xs[np.argmin(ys)] + x0), float(ys.min()))
    within = within - np.array([x0, 0, x0, 0], np.float32)
    reach = cv2.dilate(comp, _kernel(5))
    used = np.zeros(len(within), bool)
    for _ in range(4):  # follow chains of segments upwards
        new = _touching(within, reach) & ~used
        if not new.any():
            break
        used |= new
        cv2.polylines(reach, list(np.rint(within[new]).astype(np.int32).reshape(-1, 2, 2)), False, 255, 5)
    for x1, y1, x2, y2 in within[used]:
        for px, py in ((x1, y1), (x2, y2)):
            if py < best[1]:
                best = (float(px + x0), float(py))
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
