"""Hazards on the path ahead: low clearance, a collapsed ceiling, holes, steep ground.

The path is a corridor ``path_half_width`` either side of the x axis, from the edge of the
robot's safety radius to ``path_length`` ahead. Everything here needs the ground: without
it nothing can be said about clearance or holes, and the caller reports hazards unknown.
"""

from __future__ import annotations

import math

import numpy as np

from common.messages import Hazard
from services.lidar.ground import PlaneFit
from services.lidar.params import LidarParams
from services.lidar.slope import PointClasses

_MIN_EVIDENCE = 3  # points (voxels) a hazard needs, so one stray return raises nothing


def in_corridor(xyz: np.ndarray, params: LidarParams) -> np.ndarray:
    x, y = xyz[:, 0], xyz[:, 1]
    return (x > params.safety_radius) & (x < params.path_length) & (
        np.abs(y) <= params.path_half_width
    )


def _plane_z(plane: PlaneFit, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    n = plane.normal
    return -(n[0] * x + n[1] * y + plane.d) / n[2]


def ceiling_clearance(
    ground: PlaneFit, ceiling: PlaneFit, params: LidarParams
) -> Hazard | None:
    """``low_clearance`` where the ceiling plane over the corridor is below ``min_clearance``."""
    x = np.linspace(params.safety_radius, params.path_length, 32)
    clearance = (_plane_z(ceiling, x, np.zeros_like(x)) - _plane_z(ground, x, np.zeros_like(x)))
    clearance *= float(ground.normal[2])  # vertical gap → gap along the ground normal
    low = clearance < params.min_clearance
    if not low.any():
        return None
    i = int(np.argmax(low))  # the nearest place ahead where it is too low
    least = float(clearance.min())
    x0 = float(x[i])
    return Hazard(
        kind="low_clearance",
        position=(x0, 0.0, float(_plane_z(ceiling, np.array([x0]), np.zeros(1))[0])),
        extent=float(x[-1] - x0),
        clearance_m=max(least, 0.0),
        severity=float(np.clip(1.0 - least / params.min_clearance, 0.1, 1.0)),
        description=f"ceiling {least:.2f} m above the floor ahead "
                    f"(needs {params.min_clearance:.2f} m)",
    )


def overhangs(
    xyz: np.ndarray,
    heights: np.ndarray,
    labels: np.ndarray,
    ceiling: PlaneFit | None,
    corridor: np.ndarray,
    params: LidarParams,
) -> list[Hazard]:
    """Structures over the corridor with free space beneath them.

    A cluster whose corridor part starts ``overhang_min_gap`` or more above the floor is
    overhead. Hanging from a known ceiling (its top within ``ceiling_drop`` of it) and
    reaching ``ceiling_drop`` below it, it is a ``collapsed_ceiling``; otherwise it is a
    ``low_clearance`` if its underside is lower than ``min_clearance``.
    """
    out: list[Hazard] = []
    sel = corridor & (labels >= 0)
    for k in np.unique(labels[sel]):
        part = sel & (labels == k)
        if part.sum() < _MIN_EVIDENCE:
            continue
        h = heights[part]
        bottom = float(h.min())
        if bottom < params.overhang_min_gap:
            continue  # stands on the floor: an obstacle, already in the clusters and grid
        pts = xyz[part]
        lowest = pts[int(np.argmin(h))]
        extent = float(np.ptp(pts[:, 0]))
        if ceiling is not None:
            below_ceiling = -ceiling.height(pts)  # ≥ 0 under the ceiling
            if float(below_ceiling.min()) <= params.ceiling_drop + params.plane_threshold and float(
                below_ceiling.max()
            ) >= params.ceiling_drop:
                out.append(Hazard(
                    kind="collapsed_ceiling", position=_v(lowest), extent=extent,
                    clearance_m=bottom,
                    severity=1.0 if bottom < params.min_clearance else 0.5,
                    description=f"ceiling sags {float(below_ceiling.max()):.2f} m, "
                                f"{bottom:.2f} m above the floor",
                ))
                continue
        if bottom < params.min_clearance:
            out.append(Hazard(
                kind="low_clearance", position=_v(lowest), extent=extent, clearance_m=bottom,
                severity=float(np.clip(1.0 - bottom / params.min_clearance, 0.1, 1.0)),
                description=f"overhead structure {bottom:.2f} m above the floor "
                            f"(needs {params.min_clearance:.2f} m)",
            ))
    return out


def _gaps(xyz: np.ndarray, classes: PointClasses, ground: PlaneFit, corridor: np.ndarray,
          params: LidarParams) -> list[tuple[float, float]]:
    """(start, end) x of the stretches of corridor without floor returns that count.

    A stretch counts only between floor seen before and after it, in front of anything
    standing in the corridor (an obstacle's shadow is no hole), and only if it is longer
    than twice the spacing the LiDAR's rings leave on flat floor at that range,
    ``r² · Δθ / sensor height``: a missing ring or two is how a floor far away looks.
    """
    step = params.grid_resolution
    edges = np.arange(params.safety_radius, params.path_length + step, step)
    if len(edges) < 3:
        return []
    seen = np.histogram(xyz[corridor & classes.support, 0], edges)[0] > 0
    standing = corridor & (classes.blocking | classes.steep) & (classes.relative > 0)
    blocked = np.histogram(xyz[standing, 0], edges)[0] > 0
    first_block = int(np.argmax(blocked)) if blocked.any() else len(seen)
    sensor_h = max(ground.d, 0.1)
    dtheta = math.radians(params.vertical_resolution_deg)
    idx = np.flatnonzero(seen)
    out = []
    for a, b in zip(idx[:-1], idx[1:], strict=True):
        start, end = float(edges[a + 1]), float(edges[b])
        if b - a < 2 or b > first_block:
            continue
        if end - start > max(params.hole_min_length, 2.0 * start * start * dtheta / sensor_h):
            out.append((start, end))
    return out


def holes(
    xyz: np.ndarray,
    classes: PointClasses,
    ground: PlaneFit,
    corridor: np.ndarray,
    params: LidarParams,
) -> list[Hazard]:
    """Holes in the floor ahead: a stretch without floor returns, or returns from below it.

    Returns more than ``hole_depth`` below the local floor are direct evidence (the floor
    beneath, seen through the hole); a gap (see :func:`_gaps`) without them is a hole too,
    less certain (a black or wet floor can return nothing).
    """
    out: list[Hazard] = []
    pit = corridor & (classes.relative < -params.hole_depth)
    pit_x = xyz[pit, 0]
    used = np.zeros(len(pit_x), dtype=bool)
    for start, end in _gaps(xyz, classes, ground, corridor, params):
        inside = (pit_x >= start - params.grid_resolution) & (pit_x <= end + params.grid_resolution)
        used |= inside
        mid = (start + end) / 2.0
        z = float(-(ground.normal[0] * mid + ground.d) / ground.normal[2])
        if inside.sum() >= _MIN_EVIDENCE:
            depth = float(-classes.relative[pit][inside].min())
            text, severity = f"floor drops {depth:.2f} m over {end - start:.2f} m", 1.0
        else:
            text, severity = f"no floor returns for {end - start:.2f} m", 0.6
        out.append(Hazard(kind="hole", position=(mid, 0.0, z), extent=end - start,
                          severity=severity, description=f"{text} at {start:.1f} m ahead"))
    rest = ~used
    if rest.sum() >= _MIN_EVIDENCE:
        pts = xyz[pit][rest]
        depth = float(-classes.relative[pit][rest].min())
        out.append(Hazard(
            kind="hole", position=_v(pts.mean(axis=0)), extent=float(np.ptp(pts[:, 0])),
            severity=1.0, description=f"floor drops {depth:.2f} m ahead",
        ))
    return out


def steep_ground(xyz: np.ndarray, classes: PointClasses, corridor: np.ndarray,
                 params: LidarParams) -> Hazard | None:
    """``steep_slope`` where the floor in the corridor is steeper than ``max_slope_deg``.

    Steep points at the foot of something taller (a wall, a box) belong to that obstacle,
    so only steep cells without blocking points count.
    """
    res = params.grid_resolution
    cell = np.floor(xyz[:, :2] / res).astype(np.int64)
    key = cell[:, 0] * 1_000_003 + cell[:, 1]
    taller = np.unique(key[corridor & classes.blocking])
    steep = corridor & classes.steep & ~np.isin(key, taller)
    if steep.sum() < _MIN_EVIDENCE:
        return None
    pts = xyz[steep]
    nearest = pts[int(np.argmin(pts[:, 0]))]
    return Hazard(
        kind="steep_slope", position=_v(nearest), extent=float(np.ptp(pts[:, 0])),
        severity=0.7,
        description=f"ground steeper than {params.max_slope_deg:.0f}° "
                    f"from {nearest[0]:.1f} m ahead",
    )


def detect(
    xyz: np.ndarray,
    heights: np.ndarray,
    labels: np.ndarray,
    classes: PointClasses,
    ground: PlaneFit,
    ceiling: PlaneFit | None,
    params: LidarParams,
) -> list[Hazard]:
    """All hazards on the path ahead, nearest evidence first within each kind."""
    corridor = in_corridor(xyz, params)
    found: list[Hazard] = []
    if ceiling is not None:
        low = ceiling_clearance(ground, ceiling, params)
        if low is not None:
            found.append(low)
    found += overhangs(xyz, heights, labels, ceiling, corridor, params)
    found += holes(xyz, classes, ground, corridor, params)
    steep = steep_ground(xyz, classes, corridor, params)
    if steep is not None:
        found.append(steep)
    return found


def _v(p: np.ndarray) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), float(p[2]))
