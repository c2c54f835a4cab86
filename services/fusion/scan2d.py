"""Objects from the 2D LiDAR alone, and camera boxes placed with it (paper 000, §3.3.1).

Paper 000 compares camera + 3D LiDAR with a 2D LiDAR and with camera + 2D LiDAR (its
Tables 1 and 2). Here, on a scan prepared by :func:`services.fusion.openings.prepare`:

- :func:`scan_objects`: runs of consecutive returns broken at depth jumps are objects when
  they are short (at most ``max_extent`` across) and not a straight wall piece; a 2D scan
  shows where something is, not what it is, so these carry no class;
- :func:`locate_box`: a camera box is placed at the nearest group of the beams in its image
  columns (an object stands in front of what is behind it). An object below or above the
  scan plane, such as a person lying on the floor, is not in the scan: the box then lands
  on what the beams hit behind it.
"""

from __future__ import annotations

import numpy as np

from services.fusion.openings import Beams, fit_line, runs

#: Beams within this much of a span's nearest returns belong to the object in front.
NEAR_GROUP = 0.3


def _xy(beams: Beams, idx: np.ndarray) -> np.ndarray:
    r = beams.range[idx]
    return np.column_stack([r * np.cos(beams.angle[idx]), r * np.sin(beams.angle[idx])])


def scan_objects(beams: Beams, max_extent: float = 2.0, min_beams: int = 3,
                 wall_tolerance: float = 0.06, in_view: bool = True) -> list[np.ndarray]:
    """Centres (lidar2d frame, x y) of the small things in the scan (module docstring)."""
    idx = np.flatnonzero(beams.in_view if in_view else beams.valid | beams.through)
    out = []
    for run in runs(beams, idx):
        if len(run) < min_beams:
            continue
        pts = _xy(beams, run)
        extent = float(np.hypot(*(pts.max(axis=0) - pts.min(axis=0))))
        if extent > max_extent:
            continue
        line = fit_line(pts, wall_tolerance)
        if line is not None and line.inliers == len(pts) and extent > 1.0:
            continue  # a straight piece of wall seen between two openings
        out.append(pts.mean(axis=0))
    return out


def locate_box(beams: Beams, box: tuple[float, float, float, float], min_beams: int = 2
               ) -> np.ndarray | None:
    """Where (lidar2d frame, x y) the scan puts the thing in a camera box, or None."""
    with np.errstate(invalid="ignore"):
        inside = (beams.column >= box[0]) & (beams.column <= box[2])
        span = np.flatnonzero(beams.in_view & beams.valid & inside)
    if len(span) < min_beams:
        return None
    r = beams.range[span]
    near = span[r <= np.percentile(r, 10) + NEAR_GROUP]
    if len(near) < min_beams:
        return None
    return _xy(beams, near).mean(axis=0)
