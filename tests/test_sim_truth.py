"""Ground truth: consistent with the scene, reachability decides accessibility, per-frame
truth from the sensors, and the ``sarbot sim`` command."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import yaml

from common.geometry import transform
from common.messages import Calibration
from services.sim import cli
from services.sim.render import Simulator, ground_truth
from services.sim.scene import load_scene, scenario
from services.sim.truth import FLOOR_AHEAD_M, GroundTruth
from tests.test_sim_scene import SMALL, small_scene


@pytest.fixture(scope="module")
def default_sim() -> Simulator:
    return Simulator(load_scene("default"))


def test_default_truth_is_consistent_with_the_scene(default_sim: Simulator) -> None:
    scene = default_sim.scene
    gt = default_sim.ground_truth()
    by_id = {p.id: p for p in gt.people}
    for p in scene.people:
        t = by_id[p.id]
        assert t.pose == p.pose and math.dist(t.position_site[:2], p.position) < 0.05
        assert t.latitude is not None and t.longitude is not None
        if p.pose == "standing":
            assert abs(t.box.size[2] - p.height) < 0.05
        else:
            assert t.box.size[2] < 0.35 and abs(t.box.size[0] - p.height) < 0.05
    doors = {d.id: (d.state, d.accessible, d.width) for d in gt.doors}
    assert doors == {"door-a": ("OPEN", True, 0.9), "door-c": ("CLOSED", False, 0.9),
                     "door-b": ("OPEN", False, 0.45)}
    a = next(d for d in gt.doors if d.id == "door-a")
    assert scene.robot.width < a.clear_width <= a.width
    (hz,) = gt.hazards
    assert (hz.id, hz.kind, hz.clearance_m) == ("collapse-1", "collapsed_ceiling", 0.35)
    reasons = {i.id: i.reason for i in gt.inaccessible_areas}
    assert reasons.keys() == {"room-b", "room-c", "collapse-1"}
    assert reasons["room-c"] == "behind a closed door"
    assert reasons["room-b"] == "its opening is narrower than the robot"
    assert {a.id for a in gt.areas if a.accessible} == {"corridor", "room-a"}
    obstacles = {o.id: o for o in gt.obstacles}
    assert {o.id for o in scene.obstacles} | {"pile-1", "collapse-1-rubble"} == obstacles.keys()
    assert obstacles["pile-1"].parts == 6 and obstacles["pile-1"].kind == "debris_pile"
    assert abs(obstacles["cabinet-1"].top_height - 1.2) < 1e-3
    assert GroundTruth.model_validate_json(gt.model_dump_json()) == gt


@pytest.mark.parametrize("state", ["open", "closed"])
def test_door_state_decides_what_is_reachable(state: str) -> None:
    sim = Simulator(small_scene(door_state=state))
    gt = sim.ground_truth()
    room = next(a for a in gt.areas if a.id == "room")
    (door,) = gt.doors
    frame = sim.frame(0).truth
    if state == "open":
        assert room.accessible and door.accessible and not gt.inaccessible_areas
        assert frame.floor_ahead_accessible and frame.free_ahead_m > FLOOR_AHEAD_M
    else:
        assert not room.accessible and not door.accessible
        assert [i.reason for i in gt.inaccessible_areas] == ["behind a closed door"]
        # the closed door is 1.6 m ahead; the robot's centre stops half its width before it
        assert not frame.floor_ahead_accessible and 1.2 < frame.free_ahead_m < 1.45


def test_narrow_open_door_is_not_accessible() -> None:
    doors = [{**SMALL["doors"][0], "width": 0.45}]
    gt = Simulator(small_scene(doors=doors)).ground_truth()
    assert not gt.doors[0].accessible and gt.doors[0].state == "OPEN"
    assert [i.reason for i in gt.inaccessible_areas] == ["its opening is narrower than the robot"]


def test_a_hole_is_a_hazard_the_lidar_sees_into() -> None:
    sim = Simulator(small_scene(holes=[{"id": "hole", "rect": [3.0, 1.8, 4.0, 2.6]}]))
    gt = sim.ground_truth()
    assert [(h.id, h.kind) for h in gt.hazards] == [("hole", "hole")]
    assert "hole" in {i.id for i in gt.inaccessible_areas}
    f = sim.frame(0)
    p = transform(sim.T_site_base(0), f.points.points[:, :3])
    below = p[:, 2] < -0.1  # rays into the hole end on its far side or its bottom
    assert below.sum() > 10
    assert (p[below, 0] > 2.95).all() and (p[below, 0] < 4.05).all()
    assert (p[below, 1] > 1.75).all() and (p[below, 1] < 2.65).all()


def test_frames_say_what_the_sensors_saw(default_sim: Simulator) -> None:
    last = default_sim.n_frames - 1
    truth = default_sim.frame(last).truth
    standing = next(p for p in truth.people if p.id == "victim-standing")
    assert standing.pixels > 1000 and standing.image_box is not None
    assert standing.lidar3d_points > 100 and standing.lidar2d_beams > 5
    x, y, _ = default_sim.poses[last]
    assert abs(standing.distance - math.dist((x, y), (17.2, 0.5))) < 0.05
    assert abs(standing.bearing) < math.radians(20)
    early = default_sim.frame(150).truth  # driving toward the lying person
    lying = next(p for p in early.people if p.id == "victim-lying")
    assert lying.pixels > 0 and lying.lidar3d_points > 0
    assert truth.pose[:2] == pytest.approx(default_sim.poses[last, :2].tolist(), abs=1e-4)


def test_collapsed_ceiling_scenario_drives_under_the_slab() -> None:
    sim = Simulator(scenario("collapsed-ceiling"))
    x0, y0, x1, y1 = next(c.rect for c in sim.scene.collapses if c.id == "collapse-1")
    under = [i for i, (x, y, _) in enumerate(sim.poses) if x0 < x < x1 and y0 < y < y1]
    assert under
    truth = sim.frame(under[len(under) // 2]).truth
    slab = next(h for h in truth.hazards if h.id == "collapse-1")
    assert slab.lidar3d_points > 50
    assert {h.kind for h in sim.ground_truth().hazards} == {"collapsed_ceiling", "hole"}


def test_overlapping_scenario_has_overlapping_obstacles() -> None:
    sim = Simulator(scenario("overlapping-obstacles"))
    piles = [o for o in sim.ground_truth().obstacles if o.kind == "debris_pile"]
    assert len(piles) == 3 and all(p.parts >= 6 for p in piles)
    boxes = {o.id: o.box for o in sim.ground_truth().obstacles}
    a, b = boxes["locker-1"], boxes["locker-2"]
    assert math.dist(a.center[:2], b.center[:2]) < (a.size[0] + b.size[0]) / 4


def test_ground_truth_without_rendering_equals_simulator_truth() -> None:
    scene = small_scene()
    assert ground_truth(scene) == Simulator(scene).ground_truth()


def test_cli_renders_and_writes_truth(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scene_file = tmp_path / "small.yaml"
    scene_file.write_text(yaml.safe_dump(SMALL))
    out = tmp_path / "out"
    rc = cli.main([str(scene_file), "--variant", "smoke", "--frames", "3", "--out", str(out),
                   "--previews", "2", "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 3 and summary["variant"] == "smoke"
    assert {s["messages"] for s in summary["streams"].values()} == {3}
    assert summary["render_fps"] > 0
    gt = GroundTruth.model_validate_json((out / "ground_truth.json").read_text())
    assert [f.seq for f in gt.frames] == [0, 1, 2] and gt.variant == "smoke"
    assert all(f.lidar3d_spurious > 0 for f in gt.frames)
    calib = Calibration.model_validate_json((out / "calibration.json").read_text())
    assert (calib.image_width, calib.image_height) == (640, 480)
    previews = sorted(p.name for p in (out / "previews").iterdir())
    assert previews == ["camera_00000.jpg", "camera_00002.jpg", "map.png"]


def test_cli_bad_scene_exits_2_naming_the_field(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({**SMALL, "seed": -3}))
    assert cli.main([str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "bad.yaml: seed:" in err
    assert not (tmp_path / "o").exists()
