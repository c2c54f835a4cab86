"""Scene files: loading, ``extends``, and errors that name the file and the field."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest
import yaml

from services.sim.render import Simulator
from services.sim.scene import (
    SCENARIOS,
    SCENES_DIR,
    Scene,
    SceneError,
    load_scene,
    parse_scene,
    scenario,
)

#: A small site: a corridor, a room north of it behind one door, a standing person, and a
#: robot that starts 0.5 m south of the corridor's centre line facing the door.
SMALL: dict[str, Any] = {
    "seed": 7,
    "corridors": [{"id": "hall", "rect": [-1.0, -1.2, 8.0, 1.2]}],
    "rooms": [{"id": "room", "rect": [2.0, 1.2, 6.0, 3.5], "walls": ["north", "east", "west"]}],
    "doors": [{"id": "door", "wall": "hall.north", "offset": 4.0, "width": 0.9,
               "state": "open"}],
    "people": [{"id": "p1", "pose": "standing", "position": [6.5, 0.0], "heading_deg": 180}],
    "path": {"waypoints": [[3.45, -0.5], [3.45, -0.4]], "speed": 0.5,
             "looks": [{"waypoint": 1, "yaw_deg": 90, "dwell_s": 1.0}]},
}


def small_scene(**changes: Any) -> Scene:
    """The small site, with top-level fields replaced (``door_state`` sets the door)."""
    data = copy.deepcopy(SMALL)
    state = changes.pop("door_state", None)
    if state is not None:
        data["doors"][0]["state"] = state
    data.update(changes)
    return parse_scene(data, "small.yaml")


def _write(tmp_path: Path, data: dict[str, Any] | str, name: str = "bad.yaml") -> Path:
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return p


def test_default_scene_has_what_the_main_job_needs() -> None:
    scene = load_scene(SCENES_DIR / "default.yaml")
    assert {p.pose for p in scene.people} == {"lying", "standing"}
    assert {d.state for d in scene.doors} == {"open", "closed"}
    assert any(d.state == "open" and d.width > scene.robot.width for d in scene.doors)
    assert scene.obstacles and scene.debris and scene.collapses
    sim = Simulator(scene)
    assert 20 <= sim.trajectory.duration <= 40
    assert scene.rate_hz == 10


def test_bare_name_finds_shipped_scene_and_variant_overrides() -> None:
    scene = load_scene("default", variant="night")
    assert scene.variant == "night"
    assert Path(scene.source) == SCENES_DIR / "default.yaml"
    assert scene.with_variant("smoke").variant == "smoke"
    with pytest.raises(SceneError, match="variant"):
        scene.with_variant("fog")


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_every_scenario_loads_and_renders(name: str) -> None:
    sim = Simulator(scenario(name))
    frame = sim.frame(sim.n_frames // 2)
    assert frame.points.points.shape[0] > 1000
    assert sim.scene.variant == SCENARIOS[name][1]


def test_extends_merges_mappings_and_replaces_lists(tmp_path: Path) -> None:
    base = _write(tmp_path, SMALL, "base.yaml")
    child = _write(tmp_path, {"extends": base.name, "variant": "smoke", "seed": 9,
                              "path": {"speed": 0.25}}, "child.yaml")
    scene = load_scene(child)
    assert (scene.variant, scene.seed, scene.path.speed) == ("smoke", 9, 0.25)
    assert scene.path.waypoints == [(3.45, -0.5), (3.45, -0.4)]  # merged from the base
    assert [d.id for d in scene.doors] == ["door"]
    assert scene.name == "child"


def _error(tmp_path: Path, data: dict[str, Any] | str) -> str:
    with pytest.raises(SceneError) as info:
        load_scene(_write(tmp_path, data))
    return str(info.value)


def test_bad_value_names_file_and_field(tmp_path: Path) -> None:
    data = copy.deepcopy(SMALL)
    data["doors"][0]["width"] = -1
    msg = _error(tmp_path, data)
    assert "bad.yaml" in msg and "doors[0].width" in msg and "greater than" in msg


def test_unknown_wall_names_field_and_lists_walls(tmp_path: Path) -> None:
    data = copy.deepcopy(SMALL)
    data["doors"][0]["wall"] = "hall.up"
    msg = _error(tmp_path, data)
    assert "bad.yaml: doors[0].wall: no wall 'hall.up'" in msg and "hall.north" in msg


def test_door_past_wall_end_and_duplicate_ids(tmp_path: Path) -> None:
    data = copy.deepcopy(SMALL)
    data["doors"][0]["offset"] = 8.5
    data["people"][0]["id"] = "door"
    msg = _error(tmp_path, data)
    assert "doors[0].offset" in msg and "past the end" in msg
    assert "people[0].id" in msg and "already used" in msg


def test_yaml_syntax_error_names_line(tmp_path: Path) -> None:
    msg = _error(tmp_path, "seed: 1\npath:\n  waypoints: [[0, 0], [1, 0]\n")
    assert msg.startswith(str(tmp_path / "bad.yaml") + ":")
    assert "invalid YAML" in msg
    line = int(msg.split(":")[1])
    assert line >= 3


def test_missing_and_unknown_fields(tmp_path: Path) -> None:
    data = {k: v for k, v in SMALL.items() if k != "path"}
    data["ceiling"] = 3
    msg = _error(tmp_path, data)
    assert "bad.yaml: path: Field required" in msg
    assert "bad.yaml: ceiling: Extra inputs are not permitted" in msg


def test_unreadable_file_and_non_mapping(tmp_path: Path) -> None:
    with pytest.raises(SceneError, match="missing.yaml: cannot read scene"):
        load_scene(tmp_path / "missing.yaml")
    assert "must be a mapping" in _error(tmp_path, "- 1\n- 2\n")
    msg = _error(tmp_path, {"extends": "nowhere.yaml"})
    assert msg.startswith(f"{tmp_path / 'bad.yaml'}: extends: ") and "nowhere.yaml" in msg


def test_path_into_an_obstacle_names_waypoint_and_obstacle() -> None:
    scene = small_scene(obstacles=[{"id": "crate", "center": [3.45, -0.05],
                                    "size": [0.6, 0.6, 0.6]}])
    with pytest.raises(SceneError) as info:
        Simulator(scene)
    msg = str(info.value)
    assert "small.yaml: path.waypoints[0]" in msg and "'crate'" in msg


def test_scenes_ship_as_package_data_and_load_from_any_folder(tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """``sarbot demo`` outside the repository: the scenes are in the package, found by bare name."""
    import tomllib

    repo = Path(__file__).resolve().parent.parent
    data = tomllib.loads((repo / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    patterns = data.get("services.sim", [])
    shipped = {p.relative_to(SCENES_DIR.parent) for pat in patterns for p in SCENES_DIR.parent.glob(pat)}
    assert {p.relative_to(SCENES_DIR.parent) for p in SCENES_DIR.glob("*.yaml")} <= shipped
    assert SCENES_DIR.parent == repo / "services" / "sim"
    monkeypatch.chdir(tmp_path)
    assert Path(load_scene("default.yaml").source) == SCENES_DIR / "default.yaml"
    assert load_scene("collapsed-ceiling").collapses
