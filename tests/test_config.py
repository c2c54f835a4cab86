"""Settings precedence: defaults < file < environment < command line; nested params; zenoh config."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from pydantic import BaseModel, ConfigDict, Field, model_validator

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


class Params(BaseModel):
    """An algorithm's parameters, as a service's settings nest them."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    eps: float = Field(default=0.8, gt=0, description="a radius")
    tiling: bool = True
    radii: list[float] = Field(default_factory=lambda: [0.5, 0.4])
    lo: float = 0.0
    hi: float = 1.0

    @model_validator(mode="after")
    def _order(self) -> Params:
        if self.lo >= self.hi:
            raise ValueError("lo must be below hi")
        return self


class NestedSettings(NodeSettings):
    camera: str = "*"
    params: Params = Field(default_factory=Params)


def test_nested_params_defaults_and_flags() -> None:
    assert NestedSettings.build().params == Params()
    s = NestedSettings.load(["--eps", "0.5", "--no-tiling", "--radii", "0.3,0.2", "--radii", "0.1",
                             "--camera", "front"])
    assert s.params == Params(eps=0.5, tiling=False, radii=[0.3, 0.2, 0.1]) and s.camera == "front"
    assert NestedSettings.load(["--radii", "[0.2]", "--tiling"]).params == Params(radii=[0.2])
    help_ = NestedSettings.parser().format_help()
    assert "--eps" in help_ and "--no-tiling" in help_ and "--params" not in help_


def test_nested_params_from_env_by_short_and_full_name(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SARBOT_EPS", "0.5")
    monkeypatch.setenv("SARBOT_PARAMS__TILING", "false")
    monkeypatch.setenv("sarbot_radii", "[0.3]")
    assert NestedSettings.build().params == Params(eps=0.5, tiling=False, radii=[0.3])
    monkeypatch.setenv("SARBOT_PARAMS", '{"lo": 0.5}')  # the whole group as JSON
    assert NestedSettings.build().params == Params(eps=0.5, tiling=False, radii=[0.3], lo=0.5)


@pytest.mark.parametrize("section", [
    "    eps: 0.5\n    tiling: false\n",
    "    params:\n      eps: 0.5\n      tiling: false\n",
    "    eps: 0.5\n    params:\n      tiling: false\n",
])
def test_nested_params_from_file_flat_or_nested(tmp_path: Path, section: str) -> None:
    cfg = tmp_path / "sarbot.yaml"
    cfg.write_text("robot_id: r2\nservices:\n  demo:\n" + section)
    s = NestedSettings.build(config=cfg, service="demo")
    assert (s.robot_id, s.params) == ("r2", Params(eps=0.5, tiling=False))
    toml = tmp_path / "sarbot.toml"
    toml.write_text("[services.demo.params]\neps = 0.5\ntiling = false\n")
    assert NestedSettings.build(config=toml, service="demo").params == Params(eps=0.5, tiling=False)


def test_nested_params_precedence_field_by_field(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = tmp_path / "sarbot.yaml"
    cfg.write_text("services:\n  demo:\n    params: {eps: 0.5, lo: 0.2, hi: 0.9}\n    radii: [0.3]\n")
    s = NestedSettings.load(["--config", str(cfg)], service="demo")
    assert s.params == Params(eps=0.5, lo=0.2, hi=0.9, radii=[0.3])
    monkeypatch.setenv("SARBOT_EPS", "0.4")
    monkeypatch.setenv("SARBOT_PARAMS__LO", "0.3")
    s = NestedSettings.load(["--config", str(cfg)], service="demo")
    assert s.params == Params(eps=0.4, lo=0.3, hi=0.9, radii=[0.3])
    s = NestedSettings.load(["--config", str(cfg), "--eps", "0.2", "--no-tiling"], service="demo")
    assert s.params == Params(eps=0.2, tiling=False, lo=0.3, hi=0.9, radii=[0.3])
    assert NestedSettings.build({"params": {"hi": 0.8}}, cfg, "demo").params.hi == 0.8


def test_nested_params_errors_name_the_field_and_the_source(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = tmp_path / "sarbot.yaml"
    cfg.write_text("services:\n  demo:\n    params: {eps: -1}\n")
    with pytest.raises(ConfigError, match=r"params\.eps: .*greater than 0 \(from .*sarbot\.yaml\)"):
        NestedSettings.build(config=cfg, service="demo")
    with pytest.raises(ConfigError, match=r"params\.eps: .* \(from flags\)"):
        NestedSettings.build({"eps": "fast"}, cfg, "demo")
    with pytest.raises(SystemExit, match=r"params\.eps"):
        NestedSettings.load(["--eps", "fast"])
    cfg.write_text("services:\n  demo:\n    params: {epz: 1}\n")
    with pytest.raises(ConfigError, match=r"params\.epz: Extra inputs"):
        NestedSettings.build(config=cfg, service="demo")
    cfg.write_text("services:\n  demo:\n    eps: 0.5\n    params: {eps: 0.4}\n")
    with pytest.raises(ConfigError, match=r"services\.demo: params\.eps is given twice"):
        NestedSettings.build(config=cfg, service="demo")
    monkeypatch.setenv("SARBOT_LO", "2.0")
    with pytest.raises(ConfigError, match=r"params: Value error, lo must be below hi \(from environment\)"):
        NestedSettings.build()
    monkeypatch.setenv("SARBOT_PARAMS__LO", "0.5")
    with pytest.raises(ConfigError, match=r"environment: params\.lo is given twice"):
        NestedSettings.build()
    monkeypatch.delenv("SARBOT_PARAMS__LO")
    monkeypatch.delenv("SARBOT_LO")
    monkeypatch.setenv("SARBOT_RADII", "[0.3")
    with pytest.raises(ConfigError, match="SARBOT_RADII: cannot decode"):
        NestedSettings.build()


def test_a_short_name_two_fields_would_share_is_refused_at_class_definition() -> None:
    class Camera(BaseModel):
        camera: str = "front"

    with pytest.raises(TypeError, match=r"'camera' would mean both camera and params\.camera"):
        class Clash(NodeSettings):
            camera: str = "*"
            params: Camera = Field(default_factory=Camera)

    with pytest.raises(TypeError, match=r"'eps' would mean both a\.eps and b\.eps"):
        class TwoGroups(NodeSettings):
            a: Params = Field(default_factory=Params)
            b: Params = Field(default_factory=Params)

    with pytest.raises(TypeError, match=r"'robot_id'"):
        class Robot(BaseModel):
            robot_id: str = "x"

        class Shadow(NodeSettings):
            params: Robot = Field(default_factory=Robot)


def test_build_leaves_the_callers_overrides_as_they_were() -> None:
    given = {"eps": 0.5, "params": {"hi": 0.8}}
    assert NestedSettings.build(given).params == Params(eps=0.5, hi=0.8)
    assert given == {"eps": 0.5, "params": {"hi": 0.8}}
