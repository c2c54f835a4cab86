"""KITTI detector scoring rules, and ``sarbot eval vision`` on the real KITTI frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from common.datasets.kitti import KittiLabel
from common.messages import Detection
from evaluation.vision import ClassScore, ground_error, main, score_frame
from tests.helpers import installed_model


def label(kind: str, box: tuple[float, float, float, float], occluded: int = 0) -> KittiLabel:
    return KittiLabel(kind, 0.0, occluded, 0.0, box, (1.5, 1.6, 4.0), (0.0, 1.6, 10.0), 0.0)


def det(name: str, box: tuple[float, float, float, float], score: float = 0.9) -> Detection:
    return Detection(class_id=0, label=name, role="obstacle", score=score, box=box)


def test_matching_rules() -> None:
    labels = [
        label("Car", (100, 100, 200, 160)),
        label("Car", (300, 100, 330, 115)),  # 15 px high: not counted
        label("Car", (400, 100, 500, 160), occluded=2),  # heavily occluded: not counted
        label("Van", (600, 100, 700, 160)),
        label("DontCare", (800, 100, 1000, 200)),
    ]
    dets = [
        det("car", (102, 101, 199, 161), 0.9),  # TP
        det("truck", (101, 100, 201, 159), 0.8),  # duplicate of the same car: FP
        det("car", (300, 100, 331, 116)),  # on the small car (and itself small): ignored
        det("bus", (400, 100, 500, 160)),  # on the occluded car: ignored
        det("car", (600, 100, 700, 160)),  # on the Van: ignored
        det("car", (850, 120, 900, 170)),  # inside DontCare: ignored
        det("car", (10, 200, 90, 260)),  # nothing there: FP
        det("person", (120, 100, 180, 160)),  # another class
    ]
    score = ClassScore()
    score_frame(dets, labels, score, "Car", "f")
    assert (score.n, score.hits, score.fp, score.ignored) == (1, 1, 2, 4)
    assert score.precision == pytest.approx(1 / 3) and score.accuracy == 1.0


def test_cyclists_count_as_persons_and_misses_are_listed() -> None:
    labels = [label("Cyclist", (10, 10, 40, 90)), label("Pedestrian", (100, 10, 130, 90))]
    score = ClassScore()
    score_frame([det("person", (11, 12, 40, 90))], labels, score, "Pedestrian", "000001")
    assert (score.n, score.hits, score.fp) == (2, 1, 0)
    assert score.missed == ["000001:(100, 10, 130, 90)"]


def test_persons_count_sitting_people_and_explain_says_why() -> None:
    labels = [label("Person_sitting", (10, 10, 40, 90)), label("Pedestrian", (100, 10, 130, 90)),
              label("Car", (300, 10, 400, 90))]
    dets = [det("person", (11, 12, 40, 90)), det("car", (101, 10, 131, 90)),
            det("person", (500, 10, 530, 90), 0.4)]
    score = ClassScore()
    score_frame(dets, labels, score, "persons", "7", explain=True)
    assert (score.n, score.hits, score.fp) == (2, 1, 1)
    assert score.missed == ["7:(100, 10, 130, 90): best box 'car' 0.90 at IoU 0.94"]
    assert score.false == ["7:'person' 0.40 (500, 10, 530, 90): no label overlaps it"]
    pedestrian = ClassScore()
    score_frame(dets, labels, pedestrian, "Pedestrian", "7")
    assert pedestrian.n == 1 and pedestrian.ignored == 1  # sitting people are no pedestrians


def test_ground_error_is_zero_for_a_box_whose_foot_is_the_label_foot() -> None:
    P = np.array([[700.0, 0, 600, 40], [0, 700, 180, 0], [0, 0, 1, 0]])
    lab = label("Pedestrian", (0, 0, 1, 1))  # foot at (0, 1.6, 10) in the camera frame
    foot = P @ np.array([0.0, 1.6, 10.0 - 0.3, 1.0])  # the near side, 0.3 m in front
    u, v = foot[:2] / foot[2]
    assert ground_error(np.array([u - 20, v - 80, u + 20, v]), lab, P, 0.3) == pytest.approx(0, abs=1e-6)
    assert ground_error(np.array([u - 20, v - 80, u + 20, v]), lab, P, 1.3) == pytest.approx(1.0, abs=0.01)


def test_eval_vision_on_kitti_meets_the_car_target(
    data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    installed_model()
    assert main([str(data / "kitti" / "object"), "--json", "--threads", "2"]) == 0
    result = json.loads(capsys.readouterr().out)
    car, ped = result["classes"]["Car"], result["classes"]["Pedestrian"]
    assert car["n"] == 11 and ped["n"] == 1
    assert car["accuracy"] >= 0.7 and car["precision"] >= 0.8
    assert ped["accuracy"] == 1.0 and ped["median_error_m"] < 1.0
