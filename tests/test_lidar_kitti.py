"""The LiDAR stage on the real KITTI frames, and ``sarbot eval lidar``."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from common.datasets.kitti import iter_object_frames
from evaluation.lidar import CLASSES, main
from services.lidar.pipeline import process
from tests.helpers import require


def test_the_pedestrian_of_frame_000000_is_found_within_1_m(data: Path) -> None:
    frame = next(f for f in iter_object_frames(data / "kitti" / "object") if f.name == "000000")
    (person,) = [lb for lb in frame.labels() if lb.type == "Pedestrian"]
    truth = frame.label_center_velo(person)
    result = process(frame.points())
    nearest = min(result.clusters, key=lambda c: math.dist(c.center[:2], truth[:2]))
    assert math.dist(nearest.center[:2], truth[:2]) < 1.0
    assert 1.6 < nearest.height < 2.1  # a 1.89 m person
    assert nearest.range == pytest.approx(math.hypot(*truth), abs=0.6)


def test_eval_json_has_exactly_the_promised_shape_and_meets_the_target(
    data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([str(data / "kitti" / "object"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"classes", "overall", "frames", "ground_agree"}
    assert set(out["classes"]) == {*CLASSES, "persons"}
    for figures in [*out["classes"].values(), out["overall"]]:
        assert set(figures) == {"n", "hits", "accuracy", "precision", "fp", "median_error_m",
                                "hits_by_source", "clustered"}
    assert out["classes"]["Car"]["n"] == 8 and out["classes"]["Pedestrian"]["n"] == 1
    assert out["overall"]["n"] == 9 and out["ground_agree"] == [8, 8]
    assert out["overall"]["clustered"] >= 0.9 and out["overall"]["accuracy"] >= 0.9
    assert out["overall"]["median_error_m"] < 0.5
    assert out["classes"]["persons"]["fp"] > 0  # size alone takes many things for people


def test_eval_of_two_folders_reports_each_and_pooled_and_explains_misses(
    data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    one, two = data / "kitti" / "object", require(data / "kitti" / "more")
    assert main([str(one), str(two), "--json", "--explain"]) == 0
    out = json.loads(capsys.readouterr().out)
    folders = out["folders"]
    assert set(folders) == {str(one), str(two)}
    for group in (*CLASSES, "persons"):
        assert out["classes"][group]["n"] == sum(f["classes"][group]["n"] for f in folders.values())
        assert out["classes"][group]["fp"] == sum(f["classes"][group]["fp"] for f in folders.values())
    persons = out["classes"]["persons"]
    assert len(persons["missed"]) == persons["n"] - persons["hits"]
    assert len(persons["false"]) == persons["fp"]
    # every miss says what became of the object's points
    assert all("points:" in line for line in persons["missed"])


def test_eval_table_reports_the_ground_check(
    data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([str(data / "kitti" / "object")]) == 0
    text = capsys.readouterr().out
    assert "overall" in text and "ground plane vs planes/" in text
    assert "8/8 frames agree" in text


def test_eval_of_a_folder_that_is_not_kitti_fails_with_a_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([str(tmp_path)]) == 2
    assert "not a KITTI object folder" in capsys.readouterr().err
