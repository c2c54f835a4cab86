"""``sarbot eval victims``: the offline chain on a short scene, checked with the demo's rules."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from evaluation import victims
from services.fusion.params import FusionParams
from services.sim.scene import SCENES_DIR
from services.vision.params import VisionParams
from services.vision.persons import build
from tests.helpers import installed_model

pytestmark = pytest.mark.slow

#: One person standing 3.5–5 m ahead in daylight, nothing else near: 5 s of frames.
ONE = f"""
extends: {SCENES_DIR / "default.yaml"}
name: one-ahead
obstacles: []
debris: []
people:
  - {{id: ahead, pose: standing, position: [5.0, 0.3], heading_deg: 180, height: 1.7}}
path:
  waypoints: [[0.0, 0.0], [1.5, 0.0]]
  speed: 0.5
  looks: []
  dwell_s: 2.0
"""


def test_a_person_standing_ahead_in_daylight_is_one_confirmed_victim(tmp_path: Path) -> None:
    installed_model()
    scene = tmp_path / "one.yaml"
    scene.write_text(ONE)
    vp = VisionParams(frame_budget_ms=None)
    r = victims.run(scene, "day", FusionParams(), vp, build(vp))
    (person,) = r["people_check"]
    assert person["found"], r["victims"]
    found = next(v for v in r["victims"] if v["id"] == person["victim"])
    assert found["state"] == "confirmed" and found["nearest_person_m"] <= 1.0
    assert "camera" in found["evidence"]["sources"] and found["evidence"]["camera_agreements"] >= 2
    assert r["ok"] == (r["precision"] is not None and r["precision"] >= 0.9)
    assert r["frames"] > 0 and "one-ahead" in victims.table([r])
    json.dumps(r)  # what --json prints


def test_the_command_rejects_an_unknown_scene(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        victims.main(["--scene", "no-such-scene"])
    assert "invalid choice" in capsys.readouterr().err
