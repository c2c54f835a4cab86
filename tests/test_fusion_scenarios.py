"""The synthetic-site evaluation (paper 000's Table 2) and the 2D-LiDAR modalities."""

from __future__ import annotations

import numpy as np
import pytest

from evaluation.scenarios import MODALITIES, Criteria, run, summary, table
from services.fusion.openings import prepare
from services.fusion.params import FusionParams
from services.fusion.scan2d import locate_box, scan_objects
from services.vision.detector import Detector
from tests.helpers import installed_model
from tests.test_fusion_openings import corridor_wall
from tests.test_fusion_support import calibration, door_box, ray_scan


def test_scan_objects_are_the_small_things_not_the_walls() -> None:
    post = [((2.0, 0.3), (2.15, 0.3)), ((2.0, 0.3), (2.0, 0.45))]  # a 15 cm post: two faces seen
    scan = ray_scan([((4.0, -4.0), (4.0, 4.0)), *post], beams=1440)
    found = scan_objects(prepare(scan, calibration()))
    assert len(found) == 1
    assert np.linalg.norm(found[0] - np.array([2.05, 0.35])) < 0.1


def test_locate_box_takes_the_nearest_returns_in_the_box() -> None:
    cal = calibration()
    post = [((2.0, -0.1), (2.0, 0.1))]
    scan = ray_scan([((4.0, -4.0), (4.0, 4.0)), *post], beams=1440)
    box = door_box(cal, (2.0, 0.15), (2.0, -0.15), z=(-0.4, 0.4))  # a box a bit wider than it
    xy = locate_box(prepare(scan, cal), box)
    assert xy is not None and xy[0] == pytest.approx(2.0, abs=0.02)
    empty = ray_scan(corridor_wall(True), beams=720)
    assert locate_box(prepare(empty, cal), (0.0, 0.0, 1.0, 1.0)) is None  # outside every beam


@pytest.fixture(scope="module")
def detector() -> Detector:
    from services.vision.params import VisionParams

    return Detector(installed_model(), VisionParams().detector_config())


def test_synthetic_site_doors_and_table(detector: Detector) -> None:
    # frames where the robot faces the open door A (120) and the closed door C (216)
    res = run("day", 1, None, FusionParams(), Criteria(), detector, indices=[120, 216])
    doors = res["doors"]
    assert doors["n"] == 2
    assert doors["state_accuracy"] == 1.0  # the target
    assert doors["width_error_m"]["max"] <= 0.1  # the target
    assert doors["gaps_found"] == doors["open_doors"] == 1  # door A found without a box too
    assert doors["gap_width_error_m"]["max"] <= 0.1
    assert set(res["modalities"]) == set(MODALITIES)
    assert res["frames"] == 2
    # frame 216: the standing person 7.6 m ahead is in view; the 2D LiDAR never names a person
    assert res["modalities"]["2D LiDAR"]["person"]["detection"] == 0.0
    text = table({"day": res})
    assert "person localization" in text and "camera+3D LiDAR" in text
    targets = summary({"day": res})
    assert targets["door_state_accuracy"] == 1.0 and targets["door_width_error_max_m"] <= 0.1
