"""Settings: defaults < config file < environment (``SARBOT_*``) < command line.

One YAML/JSON/TOML file can configure every service: top-level keys are the common
settings (robot id, endpoints, ...), and ``services: {<name>: {...}}`` holds each
service's own. Each subclass of :class:`NodeSettings` gains command-line flags for its
fields automatically (``--robot-id r2``, ``--eps 0.5``, ``--no-tiling``).
"""

from __future__ import annotations

import argparse
import contextvars
import json
import tomllib
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal, Self

import yaml
import zenoh
from pydantic import Field, ValidationError, field_validator
from pydantic.fields import FieldInfo
from pydantic_settings import (
    BaseSettings,
    NoDecode,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

from common.keys import InvalidKey, check_id

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
_FILE_DATA: contextvars.ContextVar[dict[str, Any] | None] = contextvars.ContextVar(
    "sarbot_file", default=None
)
#: Top-level sections of a shared config file that are not NodeSettings fields.
SECTIONS = ("services", "up")


class ConfigError(ValueError):
    """A setting is invalid; the message names the source (file, variable, flag)."""


def _split_list(v: Any) -> Any:
    if isinstance(v, str):
        v = v.strip()
        if v.startswith("["):
            return json.loads(v)
        return [p.strip() for p in v.split(",") if p.strip()]
    return v


class _FileSource(PydanticBaseSettingsSource):
    def get_field_value(self, field: FieldInfo, field_name: str) -> tuple[Any, str, bool]:
        return (_FILE_DATA.get() or {}).get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(_FILE_DATA.get() or {})


def read_config_file(path: Path) -> dict[str, Any]:
    """Parse a YAML, JSON or TOML file into a dict; errors name the file."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config file: {exc.strerror}") from exc
    try:
        if path.suffix == ".toml":
            data: Any = tomllib.loads(text)
        elif path.suffix == ".json":
            data = json.loads(text)
        else:
            data = yaml.safe_load(text)
    except (yaml.YAMLError, json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: not valid {path.suffix.lstrip('.') or 'yaml'}: {exc}") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping")
    return data


class NodeSettings(BaseSettings):
    """What every sarbot process needs to join the zenoh network."""

    model_config = SettingsConfigDict(
        env_prefix="SARBOT_", extra="forbid", validate_default=True, case_sensitive=False
    )

    robot_id: str = Field(default="r1", description="this robot's id (one key chunk)")
    mode: Literal["client", "peer", "router"] = Field(
        default="client", description="zenoh mode; services are clients of their machine's router"
    )
    connect: Annotated[list[str] | None, NoDecode] = Field(
        default=None, description=f"zenoh endpoints to connect to (default {DEFAULT_ENDPOINT})"
    )
    listen: Annotated[list[str], NoDecode] = Field(default_factory=list, description="endpoints to listen on")
    zenoh_config: Path | None = Field(default=None, description="a zenoh JSON5/YAML config file")
    multicast_scouting: bool = Field(default=False, description="zenoh multicast scouting")
    lease_ms: int | None = Field(default=None, ge=500, description="transport lease (frozen peers)")
    log_level: str = Field(default="INFO", description="DEBUG, INFO, WARNING, ERROR")
    log_format: Literal["text", "json"] = Field(default="text", description="log line format")

    _split = field_validator("connect", "listen", mode="before")(_split_list)

    @field_validator("robot_id")
    @classmethod
    def _robot(cls, v: str) -> str:
        try:
            return check_id(v)
        except InvalidKey as exc:
            raise ValueError(str(exc)) from None

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (init_settings, env_settings, _FileSource(settings_cls))

    # --- loading ---------------------------------------------------------------------

    @classmethod
    def parser(cls, prog: str | None = None, description: str | None = None) -> argparse.ArgumentParser:
        """An argparse parser with ``--config`` and one flag per field."""
        p = argparse.ArgumentParser(prog=prog, description=description or cls.__doc__)
        cls.add_arguments(p)
        return p

    @classmethod
    def add_arguments(cls, p: argparse.ArgumentParser) -> None:
        p.add_argument("--config", type=Path, help="YAML/JSON/TOML settings file")
        for name, field in cls.model_fields.items():
            flag = "--" + name.replace("_", "-")
            help_ = field.description or ""
            ann = field.annotation
            if ann is bool:
                p.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction,
                               default=argparse.SUPPRESS, help=help_)
            elif _is_list(ann):
                p.add_argument(flag, dest=name, action="append", default=argparse.SUPPRESS,
                               help=help_ + " (repeat or comma-separate)")
            else:
                p.add_argument(flag, dest=name, default=argparse.SUPPRESS, help=help_)

    @classmethod
    def from_args(cls, args: argparse.Namespace, service: str | None = None) -> Self:
        cli = {k: v for k, v in vars(args).items() if k in cls.model_fields}
        for k, v in cli.items():
            if isinstance(v, list):
                cli[k] = [p for item in v for p in _split_list(item)]
        return cls.build(cli, getattr(args, "config", None), service)

    @classmethod
    def load(
        cls, argv: list[str] | None = None, service: str | None = None, prog: str | None = None
    ) -> Self:
        """Parse the command line (``sys.argv[1:]`` if None) and build the settings."""
        args = cls.parser(prog=prog or (f"sarbot run {service}" if service else None)).parse_args(argv)
        try:
            return cls.from_args(args, service)
        except ConfigError as exc:
            raise SystemExit(f"error: {exc}") from None

    @classmethod
    def build(
        cls, overrides: dict[str, Any] | None = None, config: Path | None = None,
        service: str | None = None,
    ) -> Self:
        """Settings from defaults, ``config`` file, the environment and ``overrides``."""
        data: dict[str, Any] = {}
        if config is not None:
            raw = read_config_file(Path(config))
            unknown = [k for k in raw if k not in NodeSettings.model_fields and k not in SECTIONS]
            if unknown:
                raise ConfigError(f"{config}: unknown setting(s) {', '.join(unknown)}")
            data = {k: v for k, v in raw.items() if k in NodeSettings.model_fields}
            if service in SECTIONS:
                section = raw.get(service) or {}
            else:
                section = (raw.get("services") or {}).get(service or "", {}) or {}
            if not isinstance(section, dict):
                raise ConfigError(f"{config}: services.{service} must be a mapping")
            data.update(section)
        token = _FILE_DATA.set(data)
        try:
            return cls(**(overrides or {}))
        except ValidationError as exc:
            raise ConfigError(_explain(exc, config)) from None
        finally:
            _FILE_DATA.reset(token)

    # --- zenoh ----------------------------------------------------------------------

    def to_zenoh(self) -> zenoh.Config:
        """The zenoh Config: the JSON5 file if given, then these settings on top."""
        file = self.zenoh_config
        conf = zenoh.Config.from_file(str(file)) if file else zenoh.Config()

        def put(key: str, value: Any) -> None:
            conf.insert_json5(key, json.dumps(value))

        if not file or "mode" in self.model_fields_set:
            put("mode", self.mode)
        if self.connect is not None:
            put("connect/endpoints", self.connect)
        elif not file and self.mode != "router":
            put("connect/endpoints", [DEFAULT_ENDPOINT])
        if self.listen:
            put("listen/endpoints", self.listen)
        in_file = json.loads(str(conf)).get("scouting", {}).get("multicast", {}).get("enabled")
        if in_file is None or "multicast_scouting" in self.model_fields_set:
            put("scouting/multicast/enabled", self.multicast_scouting)
        if self.lease_ms is not None:
            put("transport/link/tx/lease", self.lease_ms)
        # Retry quickly after a router restart (measured: back in ~0.5 s instead of ~5 s).
        put("connect/retry", {"period_init_ms": 100, "period_max_ms": 1000,
                              "period_increase_factor": 1.5})
        return conf


def _is_list(ann: Any) -> bool:
    origins = {typing.get_origin(a) for a in (ann, *typing.get_args(ann))}
    return list in origins or ann is list or (
        isinstance(ann, types.UnionType) and any(typing.get_origin(a) is list for a in ann.__args__)
    )


def _explain(exc: ValidationError, config: Path | None) -> str:
    parts = []
    for err in exc.errors(include_url=False):
        loc = ".".join(str(p) for p in err["loc"])
        parts.append(f"{loc}: {err['msg']}")
    where = f" (from defaults, {config or 'no file'}, SARBOT_* or flags)"
    return "invalid settings" + where + ": " + "; ".join(parts)
