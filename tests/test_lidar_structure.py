"""Walls out before clustering: a corridor's walls go, what stands beside them stays apart."""

from __future__ import annotations

import math

import numpy as np

from services.lidar.params import LidarParams
from services.lidar.pipeline import process
from services.lidar.structure import fit_walls, near_walls
from tests.lidar_scenes import Box, Scene, scan

# a 2.4 m corridor, floor 0.5 m below the sensor, walls 2.5 m high
WALLS = [Box((0.0, 1.2, -0.5), (20.0, 1.35, 2.0)), Box((0.0, -1.35, -0.5), (20.0, -1.2, 2.0))]
CHAIR = Box((3.0, 0.55, -0.5), (3.5, 0.95, 0.0))  # 0.25 m from the north wall


def _clusters(walls: bool) -> list[tuple[float, float, float]]:
    pts = scan(Scene(floor_z=-0.5, boxes=[*WALLS, CHAIR]), rings=16, fov_deg=(-15.0, 15.0),
               azimuths=1800)
    r = process(pts, LidarParams(wall_removal=walls))
    return [(c.center[0], c.center[1], max(c.obb_size[0], c.obb_size[1])) for c in r.clusters]


def test_an_object_beside_a_wall_is_its_own_cluster() -> None:
    found = _clusters(walls=True)
    chair = [c for c in found if math.dist(c[:2], (3.25, 0.75)) < 0.3]
    assert len(chair) == 1 and chair[0][2] < 0.8
    assert all(c[2] < 4.5 for c in found)  # no wall left as an object


def test_without_wall_removal_the_object_joins_the_wall() -> None:
    found = _clusters(walls=False)
    assert not [c for c in found if math.dist(c[:2], (3.25, 0.75)) < 0.3 and c[2] < 0.8]


def test_fit_walls_finds_a_long_run_and_not_a_short_one() -> None:
    rng = np.random.default_rng(0)
    wall = np.column_stack([np.linspace(0, 6, 120), 1.2 + rng.normal(0, 0.01, 120)])
    post = np.column_stack([np.full(20, 3.0), np.linspace(-0.3, 0.3, 20)])  # 0.6 m: a person
    walls = fit_walls(np.vstack([wall, post]), band=0.08, min_length=4.5, max_gap=1.0,
                      min_points=15, max_walls=4, iterations=100, seed=0)
    assert len(walls) == 1
    on = near_walls(np.vstack([wall, post]), walls, 0.08)
    assert on[:120].all() and not on[120:].any()
