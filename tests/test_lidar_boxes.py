"""Cluster geometry: the box centre from the L-shape fit and its completion, the other fields."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.messages import Cluster
from services.lidar.boxes import PROFILE_SLICES, complete_rects, height_profiles
from services.lidar.params import LidarParams
from services.lidar.pipeline import process
from tests.lidar_scenes import Box, Scene, scan
from tests.test_fusion_support import LOCKER, SIDE_LYING, Part, lying

P = LidarParams(roi_x_min=-40.0)


def _car(cx: float, cy: float, length: float = 4.2, width: float = 1.8) -> Box:
    return Box((cx - length / 2, cy - width / 2, -0.5), (cx + length / 2, cy + width / 2, 1.0))


def _turn(points: np.ndarray, deg: float) -> np.ndarray:
    """The scan of the scene turned by ``deg`` about the sensor's vertical axis."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    out = points.copy()
    out[:, :2] = points[:, :2] @ np.array([[c, s], [-s, c]])
    return out


def _nearest(clusters: list[Cluster], xy: tuple[float, float]) -> Cluster:
    return min(clusters, key=lambda c: math.dist(c.center[:2], xy))


def _rot(xy: tuple[float, float], deg: float) -> tuple[float, float]:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return (xy[0] * c - xy[1] * s, xy[0] * s + xy[1] * c)


@pytest.mark.parametrize("turn", [0.0, 30.0, -55.0])
def test_box_centre_of_a_car_seen_as_an_l(turn: float) -> None:
    truth = _rot((12.0, 4.0), turn)
    clusters = process(_turn(scan(Scene(boxes=[_car(12.0, 4.0)]), azimuths=2048), turn), P).clusters
    car = _nearest(clusters, truth)
    assert math.dist(car.center[:2], truth) < 0.35
    assert math.dist(car.centroid[:2], truth) > 0.6  # what the fit corrects


def test_box_centre_of_a_car_seen_end_on_is_completed_behind_its_face() -> None:
    clusters = process(scan(Scene(boxes=[_car(15.0, 0.0)]), azimuths=2048), P).clusters
    car = _nearest(clusters, (15.0, 0.0))
    assert car.centroid[0] < 13.5  # only the rear face shows
    assert math.dist(car.center[:2], (15.0, 0.0)) < 0.5


def test_a_person_sized_cluster_is_not_completed_to_a_vehicle() -> None:
    person = Box((8.0, -0.25, -0.5), (8.4, 0.25, 1.3))
    clusters = process(scan(Scene(boxes=[person]), azimuths=2048), P).clusters
    c = _nearest(clusters, (8.2, 0.0))
    assert math.dist(c.center[:2], (8.2, 0.0)) < 0.25
    assert c.height == pytest.approx(1.8, abs=0.1)


def test_cluster_fields_are_consistent() -> None:
    cloud = scan(Scene(boxes=[_car(10.0, -3.0)]), azimuths=2048)
    clusters = process(cloud, P).clusters
    car = _nearest(clusters, (10.0, -3.0))
    lo, hi = np.array(car.aabb_min), np.array(car.aabb_max)
    inside = np.all((cloud[:, :3] >= lo - 1e-6) & (cloud[:, :3] <= hi + 1e-6), axis=1)
    assert car.n_points <= inside.sum()
    assert car.n_points > 100
    # the closest point is a real return, and the range is its distance from the sensor
    assert np.isclose(np.abs(cloud[:, :3] - np.array(car.closest_point)).sum(axis=1), 0,
                      atol=1e-5).any()
    assert car.range == pytest.approx(float(np.linalg.norm(car.closest_point)))
    assert car.obb_size[0] >= car.obb_size[1]
    assert car.obb_size[0] == pytest.approx(4.2, abs=0.3)  # the long visible side


def test_completion_extends_only_away_from_the_sensor() -> None:
    p = LidarParams()
    yaw = np.zeros(3)
    # sensor beyond the low side on both axes; sensor within the span of axis 2; a person
    lo = np.array([[10.0, 3.0], [10.0, -0.8], [8.0, 0.0]])
    hi = np.array([[14.0, 3.2], [10.3, 0.8], [8.4, 0.5]])
    new_lo, new_hi = complete_rects(yaw, lo, hi, np.array([1.5, 1.5, 1.7]), p)
    assert new_lo[0].tolist() == [10.0, 3.0]
    assert new_hi[0] == pytest.approx([14.0, 3.0 + p.vehicle_width])
    assert new_hi[1] == pytest.approx([10.0 + p.vehicle_length, 0.8])  # end face: length goes back
    assert new_lo[1][1] == -0.8
    assert (new_lo[2] == lo[2]).all() and (new_hi[2] == hi[2]).all()


def test_height_profile_takes_the_highest_point_of_each_slice_along_the_length() -> None:
    # two runs: a staircase 0.2 / 0.5 / 0.3 m along 0..3 m, and one with an empty middle slice
    along = np.array([0.0, 0.5, 1.2, 1.8, 2.9, 3.0, 0.0, 0.1, 2.0])
    heights = np.array([0.2, 0.1, 0.5, 0.4, 0.3, 0.25, 0.3, 0.2, 0.35])
    run = np.array([0, 0, 0, 0, 0, 0, 1, 1, 1])
    prof = height_profiles(along, np.array([0.0, 0.0]), np.array([3.0, 2.0]), heights, run, slices=3)
    np.testing.assert_allclose(prof, [[0.2, 0.5, 0.3], [0.3, 0.0, 0.35]])


@pytest.mark.parametrize("x0", [2.5, 3.5])
def test_a_box_has_a_flat_profile_a_body_on_its_side_does_not(x0: float) -> None:
    def profile(parts: list[Part]) -> np.ndarray:
        clusters = process(scan(Scene(boxes=lying(x0, parts)), azimuths=2048), P).clusters
        c = _nearest(clusters, (x0 + 0.9, 1.0))
        assert len(c.height_profile) == PROFILE_SLICES
        assert max(c.height_profile) == pytest.approx(c.height)
        return np.array(c.height_profile)

    box = profile(LOCKER)
    assert (box > 0).all() and np.ptp(box) < 0.05  # the same top all along (the ring that cuts it)
    body = profile(SIDE_LYING)
    assert np.ptp(body[body > 0]) > 0.15  # shoulders and hips stand out of head, waist and legs
