"""LiDAR-only classes from shape: a box lying there against a person lying on the back or side."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.messages import Cluster
from services.fusion.params import FusionParams
from services.fusion.shapes import box_likeness, classify, classify_all, profiles, top_flatness
from services.lidar.params import LidarParams
from services.lidar.pipeline import process
from tests.lidar_scenes import Scene, scan
from tests.test_fusion_support import BACK_LYING, LOCKER, SIDE_LYING, Part, cluster, lying

BOX = (0.45, 0.45, 0.44, 0.45, 0.43, 0.44, 0.45, 0.44)  # a knocked-over locker cut by one ring
SIDE = (0.24, 0.45, 0.44, 0.31, 0.38, 0.36, 0.24, 0.22)  # head, shoulders, waist, hips, legs
BACK = (0.21, 0.24, 0.24, 0.23, 0.22, 0.2, 0.19, 0.19)  # flat, but no higher than a chest


def test_top_flatness_and_box_likeness_of_profiles() -> None:
    prof = profiles([cluster(0, 0, profile=p) for p in (BOX, SIDE, BACK, (0.45, 0.0, 0.45, 0.44))]
                    + [cluster(0, 0)])
    flat = top_flatness(prof)
    assert flat[:4] == pytest.approx([1.0, 3 / 8, 1.0, 1.0])  # empty slices do not count
    assert math.isnan(flat[4])  # no profile: unknown
    np.testing.assert_allclose(box_likeness(prof), [1.0, 0.0, 0.0, 1.0, 0.0])


def test_profiles_of_different_lengths_are_padded_with_empty_slices() -> None:
    prof = profiles([cluster(0, 0, profile=(0.3, 0.4)), cluster(0, 0, profile=(0.2, 0.2, 0.1, 0.2))])
    np.testing.assert_allclose(prof, [[0.3, 0.4, 0.0, 0.0], [0.2, 0.2, 0.1, 0.2]])
    assert profiles([cluster(0, 0)]).shape == (1, 0)


def test_a_flat_topped_box_of_a_lying_persons_size_is_an_obstacle() -> None:
    p = FusionParams()
    size = (1.8, 0.45, 0.35)
    # size alone cannot tell them apart (a body on its side is this high)
    assert classify(cluster(5, 0, size=size, height=0.45), p).label == "person_lying"
    assert classify(cluster(5, 0, size=size, height=0.45, profile=BOX), p).label == "obstacle"
    side = classify(cluster(5, 0, size=size, height=0.45, profile=SIDE), p)
    assert side.label == "person_lying" and side.confidence >= p.victim_min_confidence
    low = (1.8, 0.45, 0.14)
    assert classify(cluster(5, 0, size=low, height=0.24, profile=BACK), p).label == "person_lying"


def _scanned(parts: list[Part], x0: float, rings: int, fov: tuple[float, float]) -> Cluster:
    cloud = scan(Scene(boxes=lying(x0, parts)), rings=rings, fov_deg=fov, azimuths=2048)
    clusters = process(cloud, LidarParams()).clusters
    return min(clusters, key=lambda c: math.dist(c.center[:2], (x0 + 0.9, 1.0)))


@pytest.mark.parametrize(("rings", "fov"), [(16, (-15.0, 15.0)), (32, (-30.0, 15.0))])
@pytest.mark.parametrize("x0", [2.5, 3.0])
def test_scanned_locker_is_an_obstacle_and_lying_people_are_people(
        rings: int, fov: tuple[float, float], x0: float) -> None:
    p = FusionParams()
    locker, side, back = (_scanned(parts, x0, rings, fov) for parts in (LOCKER, SIDE_LYING, BACK_LYING))
    shapes = classify_all([locker, side, back], p)
    assert [s.label for s in shapes] == ["obstacle", "person_lying", "person_lying"]
    assert min(s.confidence for s in shapes[1:]) >= p.victim_min_confidence
    # what the profile adds: by its size the locker is a person lying on the side
    assert classify(locker.model_copy(update={"height_profile": ()}), p).label == "person_lying"


def test_a_lying_shape_far_away_or_as_thin_as_a_kerb_is_no_body() -> None:
    """Beyond ``lying_max_range`` a 2° LiDAR puts at most one ring on a body on the floor, and
    a body is wider than ``lying_min_width``: both are kerbs, low walls, hedges' feet there."""
    p = FusionParams()
    near = cluster(4.0, 0.0, size=(1.7, 0.4, 0.3), profile=SIDE)
    assert classify(near, p).label == "person_lying"
    far = cluster(p.lying_max_range + 3.0, 0.0, size=(1.7, 0.4, 0.3), profile=SIDE)
    assert classify(far, p).label != "person_lying"
    kerb = cluster(4.0, 0.0, size=(1.7, 0.1, 0.3), profile=SIDE)
    assert classify(kerb, p).label != "person_lying"
