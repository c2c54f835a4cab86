"""Hazards on the path ahead, on ray-cast scenes whose truth is known."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.datasets.kitti import iter_object_frames
from common.messages import Hazard
from services.lidar.pipeline import LidarResult, process
from tests.lidar_scenes import Box, Scene, scan


def _run(scene: Scene) -> LidarResult:
    return process(scan(scene, azimuths=1536))


def _kinds(hazards: list[Hazard]) -> list[str]:
    return sorted(h.kind for h in hazards)


def test_open_floor_and_a_normal_room_have_no_hazards() -> None:
    for scene in (Scene(), Scene(ceiling_z=1.6)):
        r = _run(scene)
        assert r.hazards_known and r.hazards == [], scene


def test_a_low_ceiling_is_a_low_clearance() -> None:
    r = _run(Scene(floor_z=-0.5, ceiling_z=0.4))
    assert _kinds(r.hazards) == ["low_clearance"]
    assert r.hazards[0].clearance_m == pytest.approx(0.9, abs=0.05)
    assert 0 < r.hazards[0].severity <= 1


def test_a_slab_hanging_from_the_ceiling_is_a_collapsed_ceiling() -> None:
    slab = Box((6.0, -1.0, 0.3), (7.5, 1.0, 1.5))  # 0.8 m above the floor, up to the ceiling
    r = _run(Scene(floor_z=-0.5, ceiling_z=1.5, boxes=[slab]))
    assert _kinds(r.hazards) == ["collapsed_ceiling"]
    h = r.hazards[0]
    assert h.clearance_m == pytest.approx(0.8, abs=0.1)
    assert 5.8 <= h.position[0] <= 7.6


def test_a_beam_across_the_path_without_ceiling_is_a_low_clearance() -> None:
    beam = Box((5.0, -3.0, 0.2), (5.3, 3.0, 0.5))  # 0.7 m of free space beneath
    r = _run(Scene(floor_z=-0.5, boxes=[beam]))
    assert _kinds(r.hazards) == ["low_clearance"]
    assert r.hazards[0].clearance_m == pytest.approx(0.7, abs=0.1)


def test_a_box_standing_on_the_floor_is_no_overhead_hazard() -> None:
    r = _run(Scene(floor_z=-0.5, ceiling_z=1.5, boxes=[Box((5.0, -0.4, -0.5), (5.8, 0.4, 0.4))]))
    assert "low_clearance" not in _kinds(r.hazards)
    assert "collapsed_ceiling" not in _kinds(r.hazards)


def test_a_missing_stretch_of_floor_is_a_hole() -> None:
    r = _run(Scene(floor_z=-0.5, holes=[(3.0, 4.5, -1.5, 1.5)]))
    holes = [h for h in r.hazards if h.kind == "hole"]
    assert len(holes) == 1
    assert 2.8 <= holes[0].position[0] <= 5.5
    assert holes[0].extent >= 1.0


def test_a_pit_seen_to_its_bottom_is_a_certain_hole() -> None:
    r = _run(Scene(floor_z=-0.5, holes=[(2.0, 5.0, -1.5, 1.5)], hole_depth=0.5))
    holes = [h for h in r.hazards if h.kind == "hole"]
    assert len(holes) == 1 and holes[0].severity == 1.0
    depth = float(holes[0].description.split("drops ")[1].split(" m")[0])
    assert depth == pytest.approx(0.5, abs=0.02)  # the refined ground plane is a fit, ±1 cm


def test_the_shadow_of_an_obstacle_is_no_hole() -> None:
    r = _run(Scene(floor_z=-0.5, boxes=[Box((2.5, -1.0, -0.5), (3.0, 1.0, 0.6))]))
    assert "hole" not in _kinds(r.hazards)


def test_no_ground_means_hazards_unknown() -> None:
    r = _run(Scene(floor_z=None, ceiling_z=1.5, boxes=[Box((6, -5, -2), (6.3, 5, 1.5))]))
    assert not r.hazards_known and r.hazards == [] and r.clusters == []
    assert "no ground" in r.note


def test_kitti_roads_raise_no_holes_or_collapses(data: Path) -> None:
    for frame in iter_object_frames(data / "kitti" / "object"):
        r = process(frame.points())
        assert r.hazards_known, frame.name
        kinds = _kinds(r.hazards)
        assert "hole" not in kinds and "collapsed_ceiling" not in kinds, (frame.name, r.hazards)
