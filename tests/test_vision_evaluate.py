"""KITTI detector scoring rules, and ``sarbot eval vision`` on the real KITTI frames."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from common.datasets.kitti import KittiLabel
from common.messages import Detection
from evaluation.vision import ClassScore, main, score_frame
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
    assert (score.n, score.tp, score.fp, score.ignored) == (1, 1, 2, 4)
    assert score.precision == pytest.approx(1 / 3) and score.recall == 1.0


def test_cyclists_count_as_persons_and_misses_are_listed() -> None:
    labels = [label("Cyclist", (10, 10, 40, 90)), label("Pedestrian", (100, 10, 130, 90))]
    score = ClassScore()
    score_frame([det("person", (11, 12, 40, 90))], labels, score, "Pedestrian", "000001")
    assert (score.n, score.tp, score.fp) == (2, 1, 0)
    assert score.missed == ["000001:(100, 10, 130, 90)"]


def test_eval_vision_on_kitti_meets_the_car_target(
    data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    installed_model()
    assert main([str(data / "kitti" / "object"), "--json", "--threads", "2"]) == 0
    result = json.loads(capsys.readouterr().out)
    car, ped = result["classes"]["Car"], result["classes"]["Pedestrian"]
    assert car["n"] == 11 and ped["n"] == 1
    assert car["recall"] >= 0.7 and car["precision"] >= 0.8
    assert ped["recall"] == 1.0
