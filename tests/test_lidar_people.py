"""People standing together split into one cluster each (services.lidar.people)."""

from __future__ import annotations

import numpy as np

from services.fusion.params import FusionParams
from services.fusion.shapes import classify_all
from services.lidar.params import LidarParams
from services.lidar.people import best_cut, split_cluster, split_people
from services.lidar.pipeline import process
from tests.lidar_scenes import Box, Scene, scan

P = LidarParams()


def person_points(cx: float, cy: float, top: float = 1.75, step: float = 0.05) -> np.ndarray:
    """A standing person's front as a LiDAR sees it: legs and torso 0.5 m wide up to the
    shoulders, a 0.2 m head above them (x toward the sensor, y across)."""
    pts = []
    for z in np.arange(0.1, top + 1e-9, step):
        half = 0.25 if z <= top - 0.3 else 0.1
        for y in np.arange(-half, half + 1e-9, step):
            pts.append((cx, cy + y, z))
    return np.array(pts)


def car_points(step: float = 0.05) -> np.ndarray:
    """A car's side: 4 m long, the body 0.9 m high, the cabin (1.45 m) over its middle 2.2 m."""
    pts = []
    for x in np.arange(0.0, 4.0 + 1e-9, step):
        top = 1.45 if 0.9 <= x <= 3.1 else 0.9
        for z in np.arange(0.2, top + 1e-9, step):
            pts.append((10.0 + x, 2.0, z))
    return np.array(pts)


def pieces(xyz: np.ndarray) -> np.ndarray:
    return split_cluster(xyz[:, :2], xyz[:, 2], np.ones(len(xyz)), P)


def test_two_people_side_by_side_split_into_two() -> None:
    a, b = person_points(10.0, 0.0), person_points(10.0, 0.6, top=1.65)
    xyz = np.concatenate([a, b])
    piece = pieces(xyz)
    assert piece.max() == 1
    # each piece is one person: its centre within 5 cm of theirs (the shoulders touch)
    centres = sorted(xyz[piece == k, 1].mean() for k in range(2))
    assert abs(centres[0] - a[:, 1].mean()) < 0.05 and abs(centres[1] - b[:, 1].mean()) < 0.05


def test_three_people_split_into_three() -> None:
    xyz = np.concatenate([person_points(10.0, 0.6 * k) for k in range(3)])
    assert pieces(xyz).max() == 2


def test_one_person_and_a_car_do_not_split() -> None:
    assert pieces(person_points(10.0, 0.0)).max() == 0
    car = car_points()
    labels = np.zeros(len(car), dtype=np.intp)
    out = split_people(car, car[:, 2], np.ones(len(car)), labels, P)
    assert (out == 0).all()


def test_a_spike_or_a_missed_row_is_no_valley() -> None:
    flat = np.full(20, 1.4)
    flat[7] = 0.0  # one empty slice
    assert best_cut(flat, 0.1, min_top=1.0, min_dip=0.25, min_separation=0.4) is None
    prof = np.array([1.7, 1.7, 1.7, 1.3, 1.3, 1.3, 1.6, 1.6, 1.6])
    assert best_cut(prof, 0.1, min_top=1.0, min_dip=0.25, min_separation=0.4) == 4.5
    assert best_cut(prof, 0.1, min_top=1.0, min_dip=0.35, min_separation=0.4) is None


def test_split_people_keeps_other_clusters_and_numbers_pieces_after_them() -> None:
    group = np.concatenate([person_points(10.0, 0.0), person_points(10.0, 0.6)])
    box = np.column_stack([np.full(50, 5.0), np.linspace(3.0, 3.4, 50), np.full(50, 0.5)])
    xyz = np.concatenate([box, group])
    labels = np.r_[np.zeros(len(box), dtype=np.intp), np.ones(len(group), dtype=np.intp)]
    out = split_people(xyz, xyz[:, 2], np.ones(len(xyz)), labels, P)
    assert (out[:len(box)] == 0).all()
    assert set(out[len(box):]) == {1, 2}


def test_pipeline_two_people_side_by_side_become_two_persons() -> None:
    """Ray-cast: two people (0.5 m shoulders, 0.2 m heads) 0.55 m apart, 6.4 m away; without
    the split they are one 1.05 m wide cluster."""
    boxes = []
    for side in (-0.5, 0.5):  # seen at 45°: two faces, 0.5 m across the view
        x, y = 4.5 - 0.39 * side, 4.5 + 0.39 * side
        boxes += [Box((x - 0.175, y - 0.175, -0.5), (x + 0.175, y + 0.175, 0.95)),
                  Box((x - 0.07, y - 0.07, 0.95), (x + 0.07, y + 0.07, 1.25))]
    pts = scan(Scene(floor_z=-0.5, boxes=boxes), rings=64, fov_deg=(-30.0, 15.0), azimuths=2048)
    fp = FusionParams()
    split = process(pts, P).clusters
    whole = process(pts, P.model_copy(update={"people_split": False})).clusters
    assert len(whole) == 1
    assert len(split) == 2
    assert [s.label for s in classify_all(split, fp)] == ["person", "person"]
