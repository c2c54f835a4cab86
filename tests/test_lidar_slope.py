"""Slope from normals (paper 004, eq. 1), normals, grid indices and traversability cells."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.messages import TraversabilityGrid as TG
from services.lidar.params import LidarParams
from services.lidar.pipeline import process
from services.lidar.slope import GridSpec, _smallest_eigen, point_normals, slope_deg
from tests.lidar_scenes import Box, Scene, scan


def test_slope_formula_of_paper_004() -> None:
    normals = np.array([[0, 0, 1.0], [1.0, 0, 0], [0, math.sin(math.radians(30)),
                                                     math.cos(math.radians(30))]])
    assert slope_deg(normals) == pytest.approx([90.0, 0.0, 60.0])


def _ramp(deg: float, n: int = 40) -> np.ndarray:
    """A plane rising ``deg`` along x, sampled every 5 cm, 1.5 m below the sensor."""
    x, y = np.meshgrid(np.linspace(2, 4, n), np.linspace(-1, 1, n))
    z = -1.5 + (x - 2) * math.tan(math.radians(deg))
    return np.stack([x.ravel(), y.ravel(), z.ravel()], 1)


@pytest.mark.parametrize("deg", [0.0, 12.0, 35.0, 70.0])
def test_normals_give_the_surface_steepness(deg: float) -> None:
    steep = 90.0 - slope_deg(point_normals(_ramp(deg), 0.4))
    assert np.nanmedian(steep) == pytest.approx(deg, abs=1.0)


def test_points_on_a_line_have_no_normal() -> None:
    line = np.column_stack([np.linspace(0, 3, 60), np.zeros(60), np.zeros(60)])
    assert np.isnan(point_normals(line, 0.4)).all()


def test_closed_form_eigen_matches_numpy() -> None:
    rng = np.random.default_rng(6)
    pts = rng.normal(size=(500, 8, 3)) * [1.0, 0.4, 0.02]
    cov = np.einsum("nki,nkj->nij", pts, pts) / 8
    vals, vec = _smallest_eigen(cov)
    ref_vals, ref_vecs = np.linalg.eigh(cov)
    assert vals == pytest.approx(ref_vals, abs=1e-9)
    assert np.abs((vec * ref_vecs[:, :, 0]).sum(axis=1)) == pytest.approx(1.0, abs=1e-9)


def test_grid_index_follows_paper_004() -> None:
    spec = GridSpec.covering((-2.0, 6.0), (-3.0, 3.0), 0.25)
    assert (spec.rows, spec.cols) == (24, 32)
    idx, inside = spec.index(np.array([[0.3, 1.1], [-2.0, -3.0], [6.0, 0.0], [5.99, 2.99]]))
    # GridX = floor((x − OriginX)·InvResolution), cell = GridY · cols + GridX
    assert idx[0] == math.floor((1.1 + 3) * 4) * 32 + math.floor((0.3 + 2) * 4)
    assert inside.tolist() == [True, True, False, True]


def test_grid_marks_obstacles_free_floor_and_unseen_cells() -> None:
    p = LidarParams(roi_x_min=-10, roi_x_max=10, roi_y_min=-10, roi_y_max=10)
    box = Box((4.0, -0.5, -0.5), (5.0, 0.5, 0.5))
    r = process(scan(Scene(floor_z=-0.5, boxes=[box]), max_range=9.0), p)
    spec = r.grid_spec

    def cell(x: float, y: float) -> int:
        idx, inside = spec.index(np.array([[x, y]]))
        assert inside[0]
        return int(r.grid.reshape(-1)[idx[0]])

    assert cell(4.1, 0.0) == TG.OCCUPIED  # the box's face
    assert cell(2.5, 2.5) == TG.FREE  # open floor
    assert cell(7.0, 0.0) == TG.UNKNOWN  # in the box's shadow
    assert cell(9.8, -9.8) == TG.UNKNOWN  # beyond the LiDAR's range
    assert cell(0.1, 0.1) == TG.FREE  # the robot's own footprint (safety radius)
    assert r.grid.dtype == np.uint8 and r.grid.shape == (spec.rows, spec.cols)


def _ramp_scene_cells(deg: float) -> np.ndarray:
    floor = scan(Scene(floor_z=-0.5), max_range=12.0)[:, :3]
    under = (floor[:, 0] >= 2) & (floor[:, 0] <= 4) & (np.abs(floor[:, 1]) <= 1)
    ramp = _ramp(deg, 60)
    ramp[:, 2] += 1.0  # its foot on the floor (z = -0.5)
    cloud = np.concatenate([floor[~under], ramp[ramp[:, 2] < 0.3]])
    r = process(cloud, LidarParams(roi_x_min=-12, roi_x_max=12, roi_y_min=-12, roi_y_max=12))
    idx, _ = r.grid_spec.index(np.array([[2.3, 0.0], [2.5, 0.5]]))
    return r.grid.reshape(-1)[idx]


def test_a_steep_ramp_is_occupied_and_a_gentle_one_free() -> None:
    assert (_ramp_scene_cells(40.0) == TG.OCCUPIED).all()
    assert (_ramp_scene_cells(10.0) == TG.FREE).all()
