"""Poses → Odometry in the site frame (DESIGN §9: the site is the robot's start pose).

Planar logs (CARMEN) give x, y, θ in their own odometry frame; KITTI OXTS gives a geodetic
fix that :func:`common.datasets.kitti.oxts_site_poses` turns into ``T_site_base``.
"""

from __future__ import annotations

import math

import numpy as np

from common.geometry import matrix_rpy
from common.messages import Header, Odometry

FRAME_ID = "site"


class PlanarSite:
    """Expresses planar poses relative to the first one it sees (the site origin)."""

    def __init__(self) -> None:
        self._origin: tuple[float, float, float] | None = None

    def to_site(self, x: float, y: float, theta: float) -> tuple[float, float, float]:
        if self._origin is None:
            self._origin = (x, y, theta)
        x0, y0, t0 = self._origin
        c, s = math.cos(t0), math.sin(t0)
        dx, dy = x - x0, y - y0
        yaw = math.atan2(math.sin(theta - t0), math.cos(theta - t0))
        return c * dx + s * dy, -s * dx + c * dy, yaw


def planar_odometry(site: PlanarSite, stamp: float, robot: str, x: float, y: float, theta: float,
                    v_forward: float | None = None, yaw_rate: float | None = None) -> Odometry:
    sx, sy, yaw = site.to_site(x, y, theta)
    return Odometry(header=Header(stamp=stamp, frame_id=FRAME_ID, robot_id=robot), x=sx, y=sy, yaw=yaw,
                    v_forward=v_forward, yaw_rate=yaw_rate)


def pose_odometry(t_site_base: np.ndarray, stamp: float, robot: str, **extra: float | None) -> Odometry:
    """An Odometry from a 4×4 ``T_site_base`` (``extra``: velocities, latitude/longitude)."""
    roll, pitch, yaw = matrix_rpy(t_site_base[:3, :3])
    x, y, z = (float(v) for v in t_site_base[:3, 3])
    return Odometry(header=Header(stamp=stamp, frame_id=FRAME_ID, robot_id=robot), x=x, y=y, z=z,
                    roll=roll, pitch=pitch, yaw=yaw, **extra)
