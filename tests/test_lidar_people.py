"""People standing together split into one cluster each (services.lidar.people)."""

from __future__ import annotations

import numpy as np

from services.fusion.params import FusionParams
from services.fusion.shapes import classify_all
from services.lidar.params import LidarParams
from services.lidar.people import best_cut, split_bridges, split_cluster, split_people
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


def test_person_joined_to_a_wall_by_low_returns_is_cut_free() -> None:
    """A 7 m wall (2 m high) and a person 0.6 m in front of it, linked by a carpet of returns
    0.15 m high (kerb, grass): one cluster, too long for one object; above 0.3 m they part."""
    step = 0.1
    wall = np.array([(12.0, y, z) for y in np.arange(-3.5, 3.5, step) for z in np.arange(0.1, 2.0, step)])
    carpet = np.array([(x, y, 0.15) for x in np.arange(10.8, 12.0, step) for y in np.arange(-1.0, 1.0, step)])
    person = person_points(11.2, 0.0, step=step)
    xyz = np.concatenate([wall, carpet, person])
    labels = np.zeros(len(xyz), dtype=np.intp)
    out = split_bridges(xyz, xyz[:, 2], np.ones(len(xyz)), labels, P)
    body = out[len(wall) + len(carpet):]
    assert len(set(body)) == 1 and body[0] >= 0
    assert not (out[:len(wall)] == body[0]).any()
    # a cluster of one object's size is left as it is
    small = np.concatenate([carpet, person])
    assert (split_bridges(small, small[:, 2], np.ones(len(small)), np.zeros(len(small), dtype=np.intp), P)
            == 0).all()


def test_a_person_behind_a_car_is_occluded_and_a_hanging_lamp_is_not() -> None:
    """Ray-cast: a 1.5 m high box (a car) 6 m ahead hides a person's legs 3 m behind it; the
    cluster of head and shoulders floats, but is a person, not an overhang. A lamp with free
    sight lines under it stays overhead structure."""
    # seen at 45° (two faces of each box, as of a body): the car 6 m, the person 10 m away
    car = Box((3.7, 3.7, -0.5), (5.2, 5.2, 0.5))
    person = [Box((6.9, 6.9, -0.5), (7.25, 7.25, 0.95)), Box((7.0, 7.0, 0.95), (7.15, 7.15, 1.25))]
    lamp = Box((4.0, -4.4, 1.1), (4.4, -4.0, 1.4))
    pts = scan(Scene(floor_z=-0.5, boxes=[car, *person, lamp]), rings=64, fov_deg=(-30.0, 15.0),
               azimuths=2048)
    clusters = process(pts, P).clusters
    fp = FusionParams()
    shapes = {(round(c.centroid[0]), round(c.centroid[1])): (c, s)
              for c, s in zip(clusters, classify_all(clusters, fp), strict=True)}
    head, shape = shapes[(7, 7)]
    assert head.occluded_below and head.height - head.obb_size[2] > fp.overhead_min_bottom
    assert shape.label == "person"
    lamp_c, lamp_shape = shapes[(4, -4)]
    assert not lamp_c.occluded_below and lamp_shape.label == "structure"
