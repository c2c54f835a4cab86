"""Victims at the center, every service its own process: precision and recall of the
confirmed victims on a short piece of the synthetic site, at night (LiDAR only: the hardest
case for phantoms, the camera cannot veto one)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from services.sim.scene import SCENES_DIR

pytestmark = pytest.mark.slow

#: The default site up to the lying person and room B: 26 s of replay. The standing person
#: (17.2, 0.5) is seen from 6 m at the end; the cabinet and the locker's end, phantoms of
#: the old rule, are in view all along.
SHORT = f"""
extends: {SCENES_DIR / "default.yaml"}
name: default-short
path:
  waypoints: [[0.0, 0.0], [5.45, 0.0], [8.45, 0.0], [11.0, 0.3]]
  speed: 0.5
  turn_rate_deg: 90
  looks:
    - {{waypoint: 2, yaw_deg: -90, dwell_s: 1.0}}
  dwell_s: 3.0
"""


def test_demo_confirms_every_person_and_no_phantom_at_night(tmp_path: Path) -> None:
    scene = tmp_path / "short.yaml"
    scene.write_text(SHORT)
    res = subprocess.run([sys.executable, "-m", "services.cli.main", "demo", "--scene", str(scene),
                          "--variant", "night", "--json", "--state-dir", str(tmp_path / "state"),
                          # half speed: the services keep up with every scan even on a loaded
                          # machine, so this checks the victim logic, not the machine's speed
                          "--speed", "0.5", "--timeout", "150"],
                         capture_output=True, text=True, timeout=200)
    out = json.loads(res.stdout)
    assert out["recall"] == 1.0 and all(c["found"] for c in out["people_check"]), out["people_check"]
    assert out["precision"] is not None and out["precision"] >= 0.9, out["false_victims"]
    assert res.returncode == 0, res.stderr[-2000:]
    confirmed = [v for v in out["victims"] if v["state"] == "confirmed"]
    assert len(confirmed) >= 2
    for v in out["victims"]:
        assert v["state"] in ("candidate", "confirmed", "withdrawn")
        assert v["image"] is False  # no camera at night: no picture
        e = v["evidence"]
        assert e["sources"] == ["lidar3d"] and e["person_sightings"] <= e["sightings"]
    for v in confirmed:
        e = v["evidence"]
        assert e["viewpoints"] >= 2 and e["shape"] in ("person", "person_lying")
    people = {c["person"]: c for c in out["people_check"]}
    lying = next(v for v in confirmed if v["id"] == people["victim-lying"]["victim"])
    assert math.dist(lying["position"][:2], people["victim-lying"]["position"][:2]) <= 1.0
    assert "vehicle" not in {o["label"] for o in out["obstacles"]}  # indoors: no cars
    assert "cyclist" not in {o["label"] for o in out["obstacles"]}
