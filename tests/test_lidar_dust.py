"""Smoke and dust returns: faint, near and off every surface, they are dropped before anything."""

from __future__ import annotations

import numpy as np

from services.lidar.cloud import airborne_returns
from services.lidar.params import LidarParams
from services.lidar.pipeline import process
from tests.lidar_scenes import Box, Scene, scan


def _smoky(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A corridor-like scan with 8 % of the rays stopped by smoke at 0.6–2.5 m, faint."""
    pts = scan(Scene(floor_z=-0.5, boxes=[Box((4.0, -3.0, -0.5), (4.2, 3.0, 1.5))]), rings=16,
               fov_deg=(-15.0, 15.0), azimuths=1800)
    rng = np.random.default_rng(seed)
    smoke = rng.random(len(pts)) < 0.08
    r = rng.uniform(0.6, 2.5, int(smoke.sum()))
    unit = pts[smoke, :3] / np.linalg.norm(pts[smoke, :3], axis=1, keepdims=True)
    out = np.column_stack([pts[:, :3], np.full(len(pts), 0.4)])
    out[smoke, :3] = unit * r[:, None]
    out[smoke, 3] = rng.uniform(0.0, 0.05, int(smoke.sum()))
    return out, smoke


def test_smoke_returns_are_found_and_surfaces_kept() -> None:
    pts, smoke = _smoky()
    found = airborne_returns(pts[:, :3], pts[:, 3], max_range=5.0, max_intensity=0.1,
                             ring_spacing_deg=2.0, range_jump=0.15)
    assert found[smoke].mean() > 0.8
    assert not found[~smoke].any()


def test_faint_surfaces_are_not_smoke() -> None:
    pts, smoke = _smoky()
    pts[~smoke, 3] = 0.02  # a dark, grazing surface is faint too, but it is a surface
    found = airborne_returns(pts[:, :3], pts[:, 3], max_range=5.0, max_intensity=0.1,
                             ring_spacing_deg=2.0, range_jump=0.15)
    assert found[~smoke].mean() < 0.01


def test_smoke_leaves_little_of_an_object_before_the_wall() -> None:
    pts, _ = _smoky()

    def near_points(dust_filter: bool) -> int:
        clusters = process(pts, LidarParams(dust_filter=dust_filter)).clusters
        return sum(c.n_points for c in clusters if c.center[0] < 3.5)

    assert near_points(False) > 300  # without the filter the smoke is an object
    assert near_points(True) < 0.1 * near_points(False)
