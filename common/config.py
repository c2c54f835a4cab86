"""Settings: defaults < config file < environment (``SARBOT_*``) < command line.

One YAML/JSON/TOML file can configure every service: top-level keys are the common
settings (robot id, endpoints, ...), and ``services: {<name>: {...}}`` holds each
service's own. Each subclass of :class:`NodeSettings` gains command-line flags for its
fields automatically (``--robot-id r2``, ``--eps 0.5``, ``--no-tiling``).

A service holds its algorithm's parameters as one nested model field
(``params: LidarParams``). Each field inside such a group keeps its short name, so it is set
as if it were the service's own: ``--eps 0.5``, ``SARBOT_EPS=0.5``,
``services: {lidar: {eps: 0.5}}``; the nested spellings ``SARBOT_PARAMS__EPS=0.5`` and
``services: {lidar: {params: {eps: 0.5}}}`` work as well. Short names are therefore unique
across a settings class and its groups: a clash is refused when the class is defined.
"""

from __future__ import annotations

import argparse
import contextvars
import json
import tomllib
import types
import typing
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, Self

import yaml
import zenoh
from pydantic import BaseModel, Field, ValidationError, field_validator
from pydantic.fields import FieldInfo
from pydantic_settings import (
    BaseSettings,
    EnvSettingsSource,
    NoDecode,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

from common.keys import InvalidKey, check_id
from common.messages import DEFAULT_ROBOT_ID

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
_FILE_DATA: contextvars.ContextVar[dict[str, Any] | None] = contextvars.ContextVar(
    "sarbot_file", default=None
)
#: Top-level sections of a shared config file that are not NodeSettings fields.
SECTIONS = ("services", "up")
#: Joins the levels of a grouped field's nested environment name (``SARBOT_PARAMS__EPS``).
ENV_NESTED = "__"
_UNSET = object()


class ConfigError(ValueError):
    """A setting is invalid; the message names the source (file, variable, flag)."""


def _split_list(v: Any) -> Any:
    if isinstance(v, str):
        v = v.strip()
        if v.startswith("["):
            return json.loads(v)
        return [p.strip() for p in v.split(",") if p.strip()]
    return v


def _group(field: FieldInfo) -> type[BaseModel] | None:
    """The model a field nests (its fields are settings in their own right), else None."""
    ann = field.annotation
    return ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None


def _inside(model: type[BaseModel], at: tuple[str, ...]) -> list[tuple[str, ...]]:
    """The path of every field inside a group, at any depth."""
    out: list[tuple[str, ...]] = []
    for name, field in model.model_fields.items():
        out.append((*at, name))
        inner = _group(field)
        if inner is not None:
            out.extend(_inside(inner, (*at, name)))
    return out


def _put(data: dict[str, Any], path: tuple[str, ...], value: Any, source: str) -> None:
    """Set ``data[path[0]][path[1]]... = value`` (copying the mappings on the way, so the
    caller's stay as they were); a value already there was given twice."""
    node = data
    for part in path[:-1]:
        child = node.get(part, {})
        if not isinstance(child, dict):
            break
        node[part] = dict(child)
        node = node[part]
    else:
        if path[-1] not in node:
            node[path[-1]] = value
            return
    raise ConfigError(f"{source}: {'.'.join(path)} is given twice (by its short and its full name)")


def _nest(cls: type[NodeSettings], data: dict[str, Any], source: str) -> dict[str, Any]:
    """``data`` with each grouped field's short name moved to its path (``eps`` → ``params.eps``)."""
    out = {k: v for k, v in data.items() if k not in cls.grouped}
    for name, path in cls.grouped.items():
        if name in data:
            _put(out, path, data[name], source)
    return out


class _EnvSource(EnvSettingsSource):
    """``SARBOT_*``: the class's own fields as pydantic-settings reads them, and each grouped
    field by its short name (``SARBOT_EPS``) or its path (``SARBOT_PARAMS__EPS``)."""

    def __call__(self) -> dict[str, Any]:
        data = super().__call__()
        settings: type[NodeSettings] = self.settings_cls  # type: ignore[assignment]
        for name, path in settings.grouped.items():
            field = settings.field_at(path)
            for spelling, at in ((ENV_NESTED.join(path), path), (name, (name,))):
                var = self._apply_case_sensitive(self.env_prefix + spelling)
                raw = self.env_vars.get(var)
                if raw is None:
                    continue
                try:
                    value = self.prepare_field_value(path[-1], field, raw, False)
                except ValueError as exc:
                    raise ConfigError(f"{var.upper()}: cannot decode {raw!r}: {exc}") from None
                _put(data, at, value, "environment")
        return _nest(settings, data, "environment")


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

    robot_id: str = Field(default=DEFAULT_ROBOT_ID, description="this robot's id (one key chunk)")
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

    #: Short name → path of every field inside a nested model (``eps`` → ``params.eps``).
    grouped: ClassVar[dict[str, tuple[str, ...]]] = {}

    _split = field_validator("connect", "listen", mode="before")(_split_list)

    @classmethod
    def __pydantic_init_subclass__(cls, **kwargs: Any) -> None:
        """Index the grouped fields; refuse a short name that two fields would share."""
        super().__pydantic_init_subclass__(**kwargs)
        owner: dict[str, tuple[str, ...]] = {name: (name,) for name in cls.model_fields}
        grouped: dict[str, tuple[str, ...]] = {}
        for name, field in cls.model_fields.items():
            inner = _group(field)
            for path in _inside(inner, (name,)) if inner is not None else []:
                short = path[-1]
                if short in owner:
                    raise TypeError(f"{cls.__name__}: setting {short!r} would mean both "
                                    f"{'.'.join(owner[short])} and {'.'.join(path)}")
                owner[short] = grouped[short] = path
        cls.grouped = grouped

    @classmethod
    def field_at(cls, path: tuple[str, ...]) -> FieldInfo:
        """The field a path names (``("params", "eps")``)."""
        model: type[BaseModel] = cls
        for part in path[:-1]:
            inner = _group(model.model_fields[part])
            assert inner is not None, path
            model = inner
        return model.model_fields[path[-1]]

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
        return (init_settings, _EnvSource(settings_cls), _FileSource(settings_cls))

    # --- loading ---------------------------------------------------------------------

    @classmethod
    def parser(cls, prog: str | None = None, description: str | None = None) -> argparse.ArgumentParser:
        """An argparse parser with ``--config`` and one flag per field (grouped ones included)."""
        p = argparse.ArgumentParser(prog=prog, description=description or cls.__doc__)
        cls.add_arguments(p)
        return p

    @classmethod
    def add_arguments(cls, p: argparse.ArgumentParser) -> None:
        p.add_argument("--config", type=Path, help="YAML/JSON/TOML settings file")
        for path in [(name,) for name in cls.model_fields] + list(cls.grouped.values()):
            name, field = path[-1], cls.field_at(path)
            if _group(field) is not None:
                continue  # its fields have flags of their own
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
        cli = {k: v for k, v in vars(args).items() if k in cls.model_fields or k in cls.grouped}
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
        """Settings from defaults, ``config`` file, the environment and ``overrides``.

        Grouped fields may be given by short name or nested, in ``overrides`` as in the file.
        """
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
            where = f"{config}: {service}" if service in SECTIONS else f"{config}: services.{service}"
            data.update(_nest(cls, section, where))
        given = _nest(cls, overrides or {}, "flags")
        token = _FILE_DATA.set(data)
        try:
            return cls(**given)
        except ValidationError as exc:
            layers = [("flags", given), ("environment", _EnvSource(cls)()),
                      (str(config or "no file"), data)]
            raise ConfigError(_explain(exc, layers)) from None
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


def _sources(loc: tuple[Any, ...], layers: list[tuple[str, dict[str, Any]]]) -> list[str]:
    """Where the value at ``loc`` came from: the winning source of a leaf, every source
    that set part of a group (a model-level error), or the defaults."""
    found = []
    for label, data in layers:  # highest precedence first
        node: Any = data
        for part in loc:
            if not isinstance(node, dict):
                break  # a list or a value: this source set it
            if part not in node:
                node = _UNSET
                break
            node = node[part]
        if node is _UNSET or node == {}:
            continue
        found.append(label)
        if not isinstance(node, dict):
            break
    return found or ["defaults"]


def _explain(exc: ValidationError, layers: list[tuple[str, dict[str, Any]]]) -> str:
    """One line per error: the field, what is wrong, and the source(s) that set it."""
    parts = []
    for err in exc.errors(include_url=False):
        loc = ".".join(str(p) for p in err["loc"])
        parts.append(f"{loc}: {err['msg']} (from {', '.join(_sources(err['loc'], layers))})")
    return "invalid settings: " + "; ".join(parts)
