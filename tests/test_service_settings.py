"""The LiDAR and fusion services' settings: each parameter settable by flag, environment and
file, by its own name as before and by its nested one; the services hand on plain params."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.config import ConfigError
from services.fusion.params import FusionParams
from services.fusion.service import FusionSettings
from services.lidar.params import LidarParams
from services.lidar.service import LidarSettings


def test_lidar_params_from_flags_env_and_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert LidarSettings.build().params == LidarParams()
    s = LidarSettings.load(["--eps", "0.6", "--no-dust-filter", "--recluster-eps", "0.5,0.3",
                            "--robot-id", "r2"])
    assert s.robot_id == "r2"
    assert s.params == LidarParams(eps=0.6, dust_filter=False, recluster_eps=[0.5, 0.3])
    cfg = tmp_path / "sarbot.yaml"
    cfg.write_text("services:\n  lidar:\n    voxel_size: 0.2\n    params:\n      seed: 3\n")
    monkeypatch.setenv("SARBOT_MAX_POINTS", "5000")
    monkeypatch.setenv("SARBOT_PARAMS__WALL_REMOVAL", "false")
    s = LidarSettings.load(["--config", str(cfg), "--seed", "4"], service="lidar")
    assert s.params == LidarParams(voxel_size=0.2, seed=4, max_points=5000, wall_removal=False)
    assert type(s.params) is LidarParams


def test_lidar_params_errors_name_the_field(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"params: Value error, roi_x_min .* \(from flags\)"):
        LidarSettings.build({"roi_x_min": 50.0})
    cfg = tmp_path / "sarbot.yaml"
    cfg.write_text("services:\n  lidar:\n    max_points: 10\n")
    with pytest.raises(ConfigError, match=r"params\.max_points: .*1000 \(from .*sarbot\.yaml\)"):
        LidarSettings.build(config=cfg, service="lidar")


def test_fusion_params_from_flags_env_and_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert FusionSettings.build().params == FusionParams()
    s = FusionSettings.load(["--sync-slop", "0.03", "--opening-kinds", "door", "--no-gaps-all-round",
                             "--camera", "front", "--tick-s", "0.05"])
    assert (s.camera, s.tick_s) == ("front", 0.05)
    assert s.params == FusionParams(sync_slop=0.03, opening_kinds=["door"], gaps_all_round=False)
    assert s.params.slop() == 0.03
    cfg = tmp_path / "sarbot.toml"
    cfg.write_text("[services.fusion]\nlidar2d = \"rear\"\nmin_iou = 0.2\n"
                   "[services.fusion.params]\nframe_period = 0.05\n")
    monkeypatch.setenv("SARBOT_OPEN_THRESHOLD", "0.5")
    s = FusionSettings.load(["--config", str(cfg)], service="fusion")
    assert s.lidar2d == "rear"
    assert s.params == FusionParams(min_iou=0.2, frame_period=0.05, open_threshold=0.5)
    assert s.params.slop() == 0.025
