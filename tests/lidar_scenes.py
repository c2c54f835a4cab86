"""Ray-cast scans of simple indoor scenes, for the tests of the LiDAR stage and of fusion.

A spinning LiDAR at the origin (``rings`` beams between ``fov_deg``, ``azimuths`` columns
over 360°) sees a floor with rectangular holes (and a lower floor beneath them), an
optional ceiling and axis-aligned boxes. Points come out as float32 N×4 (x y z intensity)
like a real driver's, with seeded range noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

Rect = tuple[float, float, float, float]  # x_min, x_max, y_min, y_max


@dataclass(frozen=True)
class Box:
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]


@dataclass(frozen=True)
class Scene:
    floor_z: float | None = -0.5
    ceiling_z: float | None = None
    holes: list[Rect] = field(default_factory=list)
    hole_depth: float = 1.0
    boxes: list[Box] = field(default_factory=list)


def _in_rects(x: np.ndarray, y: np.ndarray, rects: list[Rect]) -> np.ndarray:
    inside = np.zeros(x.shape, dtype=bool)
    for x0, x1, y0, y1 in rects:
        inside |= (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    return inside


def _plane_hits(d: np.ndarray, z: float) -> np.ndarray:
    """Distance along each ray to the horizontal plane at height z (inf if never)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = z / d[:, 2]
    return np.where(t > 0, t, np.inf)


def _box_hits(d: np.ndarray, box: Box) -> np.ndarray:
    """Slab test: distance along each ray to the box (inf if missed)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = np.asarray(box.lo) / d
        t2 = np.asarray(box.hi) / d
    near = np.nanmax(np.minimum(t1, t2), axis=1)
    far = np.nanmin(np.maximum(t1, t2), axis=1)
    return np.where((far >= near) & (far > 0), np.maximum(near, 0.0), np.inf)


def scan(
    scene: Scene,
    *,
    rings: int = 32,
    fov_deg: tuple[float, float] = (-30.0, 15.0),
    azimuths: int = 1024,
    max_range: float = 40.0,
    noise: float = 0.01,
    seed: int = 0,
) -> np.ndarray:
    """One scan of ``scene``: float32 N×4 (x, y, z, intensity 0.5), no-return rays dropped."""
    elev = np.radians(np.linspace(fov_deg[0], fov_deg[1], rings))
    az = np.linspace(-np.pi, np.pi, azimuths, endpoint=False)
    el, a = np.meshgrid(elev, az, indexing="ij")
    d = np.stack([np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)], -1).reshape(-1, 3)
    t = np.full(len(d), np.inf)
    if scene.floor_z is not None:
        tf = _plane_hits(d, scene.floor_z)
        tl = _plane_hits(d, scene.floor_z - scene.hole_depth)
        with np.errstate(invalid="ignore"):
            in_hole = _in_rects(tf * d[:, 0], tf * d[:, 1], scene.holes)
            low_in_hole = _in_rects(tl * d[:, 0], tl * d[:, 1], scene.holes)
        t = np.where(in_hole, np.where(low_in_hole, tl, np.inf), tf)
    if scene.ceiling_z is not None:
        t = np.minimum(t, _plane_hits(d, scene.ceiling_z))
    for box in scene.boxes:
        t = np.minimum(t, _box_hits(d, box))
    hit = t <= max_range
    rng = np.random.default_rng(seed)
    r = t[hit] + rng.normal(0.0, noise, int(hit.sum()))
    xyz = d[hit] * r[:, None]
    return np.column_stack([xyz, np.full(len(xyz), 0.5)]).astype(np.float32)
