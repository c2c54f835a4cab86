"""Settings precedence: defaults < file < environment < command line; zenoh config."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from common.config import ConfigError, NodeSettings


class DemoSettings(NodeSettings):
    eps: float = 0.8
    tiling: bool = True


def test_precedence(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = tmp_path / "sarbot.yaml"
    cfg.write_text("robot_id: r2\nservices:\n  demo:\n    eps: 0.5\n    tiling: false\n")
    assert DemoSettings.load([]).eps == 0.8
    s = DemoSettings.load(["--config", str(cfg)], service="demo")
    assert (s.robot_id, s.eps, s.tiling) == ("r2", 0.5, False)
    monkeypatch.setenv("SARBOT_EPS", "0.4")
    monkeypatch.setenv("SARBOT_ROBOT_ID", "r3")
    s = DemoSettings.load(["--config", str(cfg)], service="demo")
    assert (s.robot_id, s.eps) == ("r3", 0.4)
    s = DemoSettings.load(["--config", str(cfg), "--eps", "0.3", "--tiling"], service="demo")
    assert (s.robot_id, s.eps, s.tiling) == ("r3", 0.3, True)


def test_endpoint_lists_from_env_and_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SARBOT_CONNECT", "tcp/127.0.0.1:1,tcp/127.0.0.1:2")
    assert NodeSettings.load([]).connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    s = NodeSettings.load(["--connect", "tcp/127.0.0.1:3", "--connect", "tcp/127.0.0.1:4"])
    assert s.connect == ["tcp/127.0.0.1:3", "tcp/127.0.0.1:4"]


def test_errors_name_the_source(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("robot_id: [unclosed\n")
    with pytest.raises(ConfigError, match="bad.yaml"):
        NodeSettings.build(config=bad)
    unknown = tmp_path / "unknown.yaml"
    unknown.write_text("robto_id: r1\n")
    with pytest.raises(ConfigError, match="robto_id"):
        NodeSettings.build(config=unknown)
    with pytest.raises(ConfigError, match="robot_id"):
        NodeSettings.build({"robot_id": "Bad Id"})
    with pytest.raises(SystemExit):
        DemoSettings.load(["--eps", "fast"])


def test_zenoh_config_defaults_and_json5_file(tmp_path: Path) -> None:
    conf = json.loads(str(NodeSettings.build().to_zenoh()))
    assert conf["mode"] == "client"
    assert conf["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert conf["scouting"]["multicast"]["enabled"] is False
    z = tmp_path / "z.json5"
    z.write_text('{ mode: "peer", // a comment\n connect: { endpoints: ["tcp/127.0.0.1:9999"] }, }')
    conf = json.loads(str(NodeSettings.build({"zenoh_config": z}).to_zenoh()))
    assert conf["mode"] == "peer"
    assert conf["connect"]["endpoints"] == ["tcp/127.0.0.1:9999"]
    assert conf["scouting"]["multicast"]["enabled"] is False
    conf = json.loads(str(NodeSettings.build({"zenoh_config": z, "mode": "client"}).to_zenoh()))
    assert conf["mode"] == "client"
