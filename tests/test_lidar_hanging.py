"""A slab sloping down from the ceiling onto a crate: one cluster until its hanging part is split off."""

from __future__ import annotations

import numpy as np

from services.lidar.params import LidarParams
from services.lidar.pipeline import _split_hanging
from services.lidar.structure import hanging_points


def _scene() -> tuple[np.ndarray, np.ndarray]:
    """Points (x, y, height above ground) of a crate's near face and top (x 0..0.25, 0.1 to
    0.5 m) and of a slab from 0.35 m at x = 1.0 up to 2.5 m at x = 4, both 1 m wide; True
    where the slab is."""
    f = np.mgrid[0.1:0.5:0.05, 0:1.0:0.05].reshape(2, -1).T
    t = np.mgrid[0.05:0.25:0.05, 0:1.0:0.05].reshape(2, -1).T
    crate = np.vstack([np.column_stack([np.zeros(len(f)), f[:, 1], f[:, 0]]),
                       np.column_stack([t, np.full(len(t), 0.5)])])
    s = np.mgrid[1.0:4.0:0.05, 0:1.0:0.05].reshape(2, -1).T
    slab = np.column_stack([s, 0.35 + (s[:, 0] - 1.0) / 3.0 * 2.15])
    pts = np.vstack([crate, slab])
    return pts, np.r_[np.zeros(len(crate), bool), np.ones(len(slab), bool)]


def test_hanging_points_are_the_slab_not_the_pile() -> None:
    pts, slab = _scene()
    hang = hanging_points(pts[:, 2], pts[:, :2], np.zeros(len(pts), dtype=np.intp), min_height=2.2,
                          gap=0.25, cell=0.3)
    assert hang[slab].all()
    assert not hang[~slab].any()


def test_short_clusters_are_left_alone() -> None:
    pts, _ = _scene()
    low = pts[:, 2] < 1.0
    hang = hanging_points(pts[low, 2], pts[low, :2], np.zeros(int(low.sum()), dtype=np.intp),
                          min_height=2.2, gap=0.25, cell=0.3)
    assert not hang.any()


def test_a_point_over_free_space_hangs_even_above_lower_returns() -> None:
    h = np.array([0.1, 0.2, 0.3, 1.2, 2.4])  # one column: a crate, then a beam above it
    hang = hanging_points(h, np.zeros((5, 2)), np.zeros(5, dtype=np.intp), min_height=2.2, gap=0.25,
                          cell=0.3)
    assert hang.tolist() == [False, False, False, True, True]


def test_split_keeps_the_slab_and_clusters_the_pile_apart() -> None:
    pts, slab = _scene()
    labels = _split_hanging(pts, pts[:, 2], np.ones(len(pts)), np.zeros(len(pts), dtype=np.intp),
                            LidarParams())
    assert len(set(labels[slab].tolist())) == 1
    pile = labels[~slab]
    assert (pile >= 0).all() and len(set(pile.tolist())) == 1
    assert pile[0] != labels[slab][0]
