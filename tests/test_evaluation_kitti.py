"""The KITTI readers on CRLF files (kitti/more is published so), and the 3D scoring rules
shared by ``sarbot eval lidar`` and ``fusion`` (persons, false persons, DontCare)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.datasets.calib import load_kitti_object_calib
from common.datasets.kitti import read_labels
from common.geometry import project
from common.messages import Calibration
from evaluation.kitti import Labelled, Target
from evaluation.score3d import Criteria, FrameTruth, Prediction, new_scores, score_frame

CALIB = """P0: 721.5377 0 609.5593 0 0 721.5377 172.854 0 0 0 1 0
P1: 721.5377 0 609.5593 -387.5744 0 721.5377 172.854 0 0 0 1 0
P2: 721.5377 0 609.5593 44.85728 0 721.5377 172.854 0.2163791 0 0 1 0.002745884
P3: 721.5377 0 609.5593 -339.5242 0 721.5377 172.854 2.199936 0 0 1 0.002729905
R0_rect: 1 0 0 0 1 0 0 0 1
Tr_velo_to_cam: 0 -1 0 0 0 0 -1 0 1 0 0 0
Tr_imu_to_velo: 1 0 0 0 0 1 0 0 0 0 1 0
"""
LABELS = """Pedestrian 0.00 0 -0.20 712.40 143.00 810.73 307.92 1.89 0.48 1.20 1.84 1.47 8.41 0.01
DontCare -1 -1 -10 800.00 160.00 1000.00 200.00 -1 -1 -1 -1000 -1000 -1000 -10
"""


def crlf(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_bytes(text.replace("\n", "\r\n").encode())
    return path


def test_calibration_and_labels_read_the_same_with_crlf_line_ends(tmp_path: Path) -> None:
    lf, cr = tmp_path / "lf.txt", crlf(tmp_path, "crlf.txt", CALIB)
    lf.write_text(CALIB)
    a = load_kitti_object_calib(lf, (1242, 375))
    b = load_kitti_object_calib(cr, (1242, 375))
    assert np.array_equal(a.P, b.P) and np.array_equal(a.T_cam_lidar3d, b.T_cam_lidar3d)
    labels = read_labels(crlf(tmp_path, "labels.txt", LABELS))
    assert [lab.type for lab in labels] == ["Pedestrian", "DontCare"]
    assert labels[0].rotation_y == 0.01 and labels[1].bbox == (800.0, 160.0, 1000.0, 200.0)


def truth(tmp_path: Path, dontcare: np.ndarray | None = None) -> FrameTruth:
    """A frame with a counted cyclist 10 m ahead and a car that does not count."""
    calib = calibration(tmp_path)
    labels = read_labels(crlf(tmp_path, "l.txt", LABELS))
    person = Target("f", "Cyclist", np.array([10.0, 0.0, -0.8]), 200, labels[0])
    return FrameTruth("f", calib, [person],
                      [Labelled("Cyclist", person.centre), Labelled("Car", np.array([15.0, 3.0, -0.8]))],
                      np.zeros((0, 4)) if dontcare is None else dontcare)


def calibration(tmp_path: Path) -> Calibration:
    return load_kitti_object_calib(crlf(tmp_path, "c.txt", CALIB), (1242, 375))


def test_a_pedestrian_on_a_cyclist_is_a_person_and_a_person_on_a_car_is_false(tmp_path: Path) -> None:
    scores = new_scores()
    preds = [Prediction("Pedestrian", np.array([10.3, 0.1, -0.8]), "camera"),
             Prediction("Pedestrian", np.array([15.2, 3.1, -0.8]), "lidar3d", "a cluster"),
             Prediction("Pedestrian", np.array([60.0, 0.0, -0.8]), "lidar3d")]  # beyond 30 m
    score_frame(truth(tmp_path), preds, scores, Criteria(),
                why_missed=lambda t: "never", what_is=lambda p: p.what)
    persons, cyclist = scores["persons"], scores["Cyclist"]
    assert (persons.n, persons.hits, persons.fp) == (1, 1, 1)
    assert persons.as_dict()["precision"] == 0.5
    assert persons.false == ["f:Pedestrian@(15.2,3.1) [lidar3d]: a cluster"]
    assert (cyclist.n, cyclist.hits) == (1, 0) and cyclist.missed == ["f:Cyclist@(10.0,0.0): never"]
    assert scores["Pedestrian"].fp == 2  # no labelled pedestrian near either in-range one


def test_a_prediction_in_a_dontcare_region_is_not_false(tmp_path: Path) -> None:
    calib = calibration(tmp_path)
    scores = new_scores()
    pred = Prediction("Car", np.array([20.0, 0.0, -0.8]), "camera")
    score_frame(truth(tmp_path), [pred], scores, Criteria())
    assert scores["Car"].fp == 1
    uv, _ = project(calib.P, calib.T_cam_lidar3d, pred.xyz[None])
    u, v = uv[0]
    scores = new_scores()
    score_frame(truth(tmp_path, np.array([[u - 5, v - 5, u + 5, v + 5]])), [pred], scores, Criteria())
    assert scores["Car"].fp == 0
