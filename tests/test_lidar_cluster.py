"""DBSCAN (against scikit-learn), the hierarchy and the group split of services.lidar."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from sklearn.cluster import DBSCAN

from common.datasets.kitti import iter_object_frames
from services.lidar.cloud import crop, voxel_downsample
from services.lidar.cluster import cluster_points, dbscan, footprints
from services.lidar.params import LidarParams


def assert_same_clustering(ours: np.ndarray, xyz: np.ndarray, eps: float, min_samples: int,
                           weights: np.ndarray | None = None) -> None:
    """Same core points, same clusters of core points, border points in a touching cluster."""
    ref = DBSCAN(eps=eps, min_samples=min_samples).fit(xyz, sample_weight=weights)
    core = np.zeros(len(xyz), dtype=bool)
    core[ref.core_sample_indices_] = True
    assert ((ours >= 0) | ~core).all(), "a core point was left as noise"
    pairs = {(int(a), int(b)) for a, b in zip(ours[core], ref.labels_[core], strict=True)}
    assert len({a for a, _ in pairs}) == len(pairs) == len({b for _, b in pairs}), \
        "core clusters differ"
    assert ((ours >= 0) == (ref.labels_ >= 0)).all(), "noise points differ"
    # a border point's cluster must contain a core point within eps of it
    for k in np.flatnonzero(~core & (ours >= 0)):
        near = np.linalg.norm(xyz[core] - xyz[k], axis=1) <= eps
        assert (ours[core][near] == ours[k]).any()


def test_dbscan_equals_sklearn_on_blobs_with_noise() -> None:
    rng = np.random.default_rng(3)
    blobs = [rng.normal(c, 0.3, (150, 3)) for c in ((0, 0, 0), (3, 0, 0), (0, 4, 1))]
    xyz = np.concatenate([*blobs, rng.uniform(-5, 8, (200, 3))])
    assert_same_clustering(dbscan(xyz, 0.5, 8), xyz, 0.5, 8)


def test_weighted_dbscan_equals_sklearn_sample_weight() -> None:
    rng = np.random.default_rng(4)
    xyz = rng.uniform(0, 6, (600, 3))
    weights = rng.integers(1, 6, 600).astype(np.float64)
    assert_same_clustering(dbscan(xyz, 0.6, 12, weights), xyz, 0.6, 12, weights)


def test_a_heavy_point_alone_is_a_cluster_and_light_ones_are_noise() -> None:
    xyz = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    labels = dbscan(xyz, 0.8, 10, np.array([10.0, 9.0]))
    assert labels.tolist() == [0, -1]


def test_dbscan_equals_sklearn_on_a_real_kitti_scan(data: Path) -> None:
    frame = next(iter_object_frames(data / "kitti" / "object"))
    pts = frame.points()[:, :3].astype(np.float64)
    p = LidarParams()
    vox = voxel_downsample(pts[crop(pts, p.roi_x, p.roi_y, p.roi_z)], 0.3)
    above = vox.points[:, 2] > -1.4  # roughly off the road, as the stage clusters
    xyz, w = vox.points[above], vox.counts[above].astype(np.float64)
    assert len(xyz) > 3000
    assert_same_clustering(dbscan(xyz, 0.8, 10, w), xyz, 0.8, 10, w)


def _surface(lo: tuple[float, float, float], hi: tuple[float, float, float],
             step: float = 0.1) -> np.ndarray:
    axes = [np.arange(a, b + 1e-9, step) for a, b in zip(lo, hi, strict=True)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def _cluster(xyz: np.ndarray, **overrides: object) -> np.ndarray:
    p = LidarParams.model_validate(overrides)
    return cluster_points(
        xyz, np.ones(len(xyz)), eps=p.eps, min_samples=p.min_samples, voxel=p.cluster_voxel,
        recluster_eps=p.recluster_eps, max_length=p.split_max_length,
        max_width=p.split_max_width, group_gap=p.group_gap, group_min_share=p.group_min_share,
    )


def test_hierarchy_splits_a_car_off_a_long_wall() -> None:
    wall = _surface((0, 0, 0), (12, 0.1, 2))
    car = _surface((4, 0.75, 0), (8, 2.5, 1.4), 0.15)  # 0.65 m from the wall: eps 0.8 joins
    xyz = np.concatenate([wall, car])
    flat = _cluster(xyz, recluster_eps=[], group_gap=0)
    assert len(set(flat[: len(wall)]) & set(flat[len(wall):])) == 1, "eps 0.8 alone joins them"
    labels = _cluster(xyz)
    car_labels = set(labels[len(wall):].tolist())
    assert len(car_labels) == 1 and car_labels.isdisjoint(labels[: len(wall)].tolist())


def test_group_split_separates_people_standing_close() -> None:
    person = _surface((0, 0, 0), (0.4, 0.3, 1.7))
    other = person + [0, 0.8, 0]  # a 0.5 m gap: touching at eps 0.8, apart on the plan
    xyz = np.concatenate([person, other])
    assert len(set(_cluster(xyz, group_gap=0).tolist())) == 1
    labels = _cluster(xyz)
    assert len(set(labels[: len(person)])) == 1 and len(set(labels[len(person):])) == 1
    assert labels[0] != labels[-1]


def test_group_split_keeps_a_car_outline_whole() -> None:
    side = _surface((0, 0, 0.2), (4.0, 0.05, 1.4))
    back = _surface((0, 0, 0.2), (0.05, 1.7, 1.4))
    labels = _cluster(np.concatenate([side, back]))
    assert set(labels.tolist()) == {0}


def test_footprints_use_the_smallest_rectangle() -> None:
    rect = _surface((-2, -0.9, 0), (2, 0.9, 0))[:, :2]
    c, s = np.cos(np.radians(45)), np.sin(np.radians(45))
    turned = rect @ np.array([[c, s], [-s, c]])
    size = footprints(turned, np.zeros(len(turned), dtype=np.intp), 1)[0]
    assert size == pytest.approx([4.0, 1.8], abs=0.1)
