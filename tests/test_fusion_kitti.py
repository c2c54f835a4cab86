"""Fusion on real KITTI frames through the real LiDAR pipeline and detector."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from common.datasets.kitti import iter_object_frames
from common.messages import Detection
from evaluation.fusion import Criteria, evaluate, frame_inputs, report
from services.fusion.core import Fusion
from tests.helpers import installed_model

Detect = Callable[[np.ndarray], list[Detection]]


@pytest.fixture(scope="module")
def detect() -> Detect:
    from services.vision.detector import Detector
    from services.vision.params import VisionParams

    return Detector(installed_model(), VisionParams().detector_config()).detect


def kitti(data: Path) -> Path:
    return data / "kitti" / "object"


def test_pedestrian_of_000000_is_fused_labelled_and_within_1m(data: Path, detect: Detect) -> None:
    fi = next(iter(frame_inputs(kitti(data), detect, Criteria())))
    assert fi.frame.name == "000000"
    (target,) = fi.targets
    assert target.cls == "Pedestrian" and target.n_points > 300
    objects = Fusion("r1", None, fi.calib).fuse(fi.clusters, fi.detections).objects
    assert objects is not None and objects.camera_used
    near = [o for o in objects.objects if np.hypot(*(np.array(o.position_base[:2]) - target.xy)) < 1.0]
    assert len(near) == 1
    o = near[0]
    assert o.sources == ["camera", "lidar3d"] and o.label == "person" and o.role == "victim"
    assert o.image_box is not None and o.image_box[0] < 760 < o.image_box[2]  # the label box: 712–811
    assert 8.0 < o.distance < 9.5  # the label stands 8.7 m ahead
    lidar_only = Fusion("r1", None, fi.calib).fuse(fi.clusters, None).objects
    assert lidar_only is not None
    same = min(lidar_only.objects, key=lambda x: np.hypot(*(np.array(x.position_base[:2]) - target.xy)))
    assert same.label == "person" and same.possible_victim  # no camera: the shape says person


def test_eval_fusion_meets_paper_000_on_kitti(data: Path, detect: Detect) -> None:
    assert len(list(iter_object_frames(kitti(data)))) == 8
    result = report(evaluate(frame_inputs(kitti(data), detect, Criteria())))
    fused = result["modalities"]["camera+lidar"]["overall"]
    assert fused["n"] >= 9
    assert fused["accuracy"] >= 0.93  # paper 000: 0.93 for camera + 3D LiDAR
    assert fused["median_error_m"] < 0.5
    camera = result["modalities"]["camera"]["overall"]
    assert camera["accuracy"] < fused["accuracy"]  # as in paper 000's Table 1


def test_eval_fusion_pools_folders_and_explains_every_miss_and_false_person(
    data: Path, detect: Detect
) -> None:
    from evaluation.score3d import pooled

    one = evaluate(frame_inputs(kitti(data), detect, Criteria(), explain=True), explain=True)
    fused = one["camera+lidar"]
    pool = pooled([fused, fused])
    assert pool["persons"].n == 2 * fused["persons"].n and pool["Car"].fp == 2 * fused["Car"].fp
    for modality, per in one.items():
        for group, s in per.items():
            assert len(s.missed) == s.n - s.hits, (modality, group)
            assert len(s.false) == s.fp
            assert all("nearest label" in x or "no labelled object" in x for x in s.false)
            if modality != "camera":
                assert all("lidar: " in x and "points:" in x for x in s.missed)
            if modality != "lidar":
                assert all("camera " in x for x in s.missed)
    as_json = report(one, explain=True)["modalities"]["camera+lidar"]["persons"]
    assert {"n", "hits", "accuracy", "precision", "fp", "median_error_m", "missed", "false"} <= set(as_json)
