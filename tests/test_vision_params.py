"""The vision service's settings: detector, floor and quality parameters in one VisionParams,
each settable by flag, environment and file, by its own name and by its nested one."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.vision.detector import DetectorConfig
from services.vision.floor import FloorConfig
from services.vision.params import VisionParams
from services.vision.quality import QualityThresholds
from services.vision.service import VisionSettings


def test_defaults_and_detector_config() -> None:
    assert VisionSettings.build().params == VisionParams()
    assert VisionParams().floor_config == FloorConfig()
    assert VisionParams().quality == QualityThresholds()
    assert VisionParams(tiling=False, person_threshold=0.3, threads=1).detector_config() == DetectorConfig(
        score_threshold=0.25, class_thresholds={"person": 0.3}, iou_threshold=0.45, threads=1,
        tile_aspect=None, tile_size=None, input_pixels=416 * 416)


def test_flags_keep_their_names_and_reach_floor_and_quality() -> None:
    s = VisionSettings.load(["--threads", "3", "--no-floor", "--camera", "front", "--max-taper", "0.6",
                             "--smoke-haze", "0.5", "--intensity-range", "0.3,2.5", "--work-width", "256"])
    assert s.camera == "front"
    assert (s.params.threads, s.params.floor) == (3, False)
    assert s.params.floor_config == FloorConfig(max_taper=0.6, intensity_range=(0.3, 2.5), work_width=256)
    assert s.params.quality == QualityThresholds(smoke_haze=0.5)


def test_environment_and_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = tmp_path / "sarbot.yaml"
    cfg.write_text("services:\n  vision:\n    score_threshold: 0.4\n    ahead_m: 3.0\n"
                   "    params:\n      quality:\n        dark_brightness: 0.2\n")
    monkeypatch.setenv("SARBOT_MIN_SEED", "10")
    monkeypatch.setenv("SARBOT_PARAMS__QUALITY__BLUR_SHARPNESS", "5")
    monkeypatch.setenv("SARBOT_INTENSITY_RANGE", "[0.1, 4.0]")
    s = VisionSettings.load(["--config", str(cfg)], service="vision")
    assert s.params.score_threshold == 0.4
    assert s.params.floor_config == FloorConfig(ahead_m=3.0, min_seed=10, intensity_range=(0.1, 4.0))
    assert s.params.quality == QualityThresholds(dark_brightness=0.2, blur_sharpness=5.0)
    assert type(s.params) is VisionParams
