"""``sarbot up robot|server|all``: every service of a side as its own OS process.

One config file configures everything: its top level and ``services.<name>`` sections go
to every child (each child is given ``--config`` of the same file), and its ``up:``
section configures the launcher itself.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from pathlib import Path
from typing import Annotated, Literal

import zenoh
from pydantic import Field
from pydantic_settings import NoDecode

from common import keys
from common.config import ConfigError, NodeSettings
from common.node import open_session
from services.launcher.supervisor import Spec, Supervisor

Side = Literal["robot", "server", "all"]


class UpSettings(NodeSettings):
    """Launcher settings (the ``up:`` section of the config file)."""

    robot_port: int = Field(default=7447, description="robot router port (on 127.0.0.1 for 'all')")
    server_port: int = Field(default=7448, description="server router port")
    server_endpoint: str | None = Field(
        default=None, description="where the robot's router connects (default: local server port)")
    router_host: str = Field(default="127.0.0.1", description="address the routers listen on")
    source: str | None = Field(
        default="sim:deploy/scenes/default.yaml",
        description="replay source standing in for the drivers; empty: run the drivers")
    replay_args: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="extra arguments for the replay (e.g. --loop)")
    drivers: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["camera", "lidar3d", "lidar2d", "odom"],
        description="driver services when no replay source is given")
    robot_services: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["lidar", "vision", "fusion", "uplink"],
        description="perception services of the robot side")
    server_services: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["center"], description="services of the server side")
    dashboard: bool = Field(default=True, description="run the dashboard on the server side")
    dashboard_port: int = Field(default=8080, ge=1, le=65535,
                                description="the dashboard's port (on 127.0.0.1 unless configured)")
    state_dir: Path = Field(default=Path(".sarbot"), description="databases and outboxes")
    status_every: float = Field(default=0.0, ge=0, description="print a status table every S s (0: off)")


def endpoint(host: str, port: int) -> str:
    return f"tcp/{host}:{port}"


def plan(side: Side, s: UpSettings, config: Path | None) -> list[Spec]:
    """The processes of a side, in start order (routers first)."""
    py = [sys.executable, "-m"]
    common = ["--config", str(config)] if config else []
    common += ["--robot-id", s.robot_id, "--log-level", s.log_level, "--log-format", s.log_format]
    robot_ep = endpoint(s.router_host, s.robot_port)
    server_ep = endpoint(s.router_host, s.server_port)
    specs: list[Spec] = []
    if side in ("server", "all"):
        specs.append(Spec("server-router", [*py, "services.router", *common, "--scope", "center",
                                            "--listen", server_ep]))
        for name in s.server_services:
            specs.append(Spec(name, [*py, f"services.{name}", *common, "--connect", server_ep,
                                     *_state_args(name, s)]))
        if s.dashboard:
            specs.append(Spec("dashboard", [*py, "services.dashboard", *common, "--connect",
                                            server_ep, "--port", str(s.dashboard_port)]))
    if side in ("robot", "all"):
        upstream = s.server_endpoint or server_ep
        specs.append(Spec("robot-router", [*py, "services.router", *common, "--listen", robot_ep,
                                           "--connect", upstream]))
        for name in s.robot_services:
            specs.append(Spec(name, [*py, f"services.{name}", *common, "--connect", robot_ep,
                                     *_state_args(name, s)]))
        if s.source:
            specs.append(Spec("replay", [*py, "services.replay", *common, "--connect", robot_ep,
                                         "--source", s.source, *s.replay_args], restart=False))
        else:
            for name in s.drivers:
                specs.append(Spec(name, [*py, f"services.{name}", *common, "--connect", robot_ep]))
    return specs


def _state_args(name: str, s: UpSettings) -> list[str]:
    """Where stateful services keep their files, under ``state_dir``."""
    if name == "center":
        return ["--db-path", str(s.state_dir / "center.sqlite")]
    if name == "uplink":
        return ["--outbox-path", str(s.state_dir / f"outbox-{s.robot_id}.sqlite")]
    return []


class AliveWatch:
    """Service names with a liveliness token, seen through a router (opened lazily)."""

    def __init__(self, settings: NodeSettings, stop: threading.Event) -> None:
        self.alive: set[str] = set()
        self._settings, self._stop = settings, stop
        self._session: zenoh.Session | None = None
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        session = open_session(self._settings, self._stop)
        if session is None:
            return
        self._session = session

        def on(sample: object) -> None:
            key = str(sample.key_expr)  # type: ignore[attr-defined]
            name = key.rsplit("/", 1)[-1]
            if "PUT" in str(sample.kind):  # type: ignore[attr-defined]
                self.alive.add(name)
            else:
                self.alive.discard(name)

        for expr in (keys.all_alive(), keys.center_alive("*")):
            session.liveliness().declare_subscriber(expr, on, history=True)

    def close(self) -> None:
        if self._session is not None:
            self._session.close()


def parse(argv: list[str]) -> tuple[Side, UpSettings, Path | None]:
    p = UpSettings.parser(prog="sarbot up", description=__doc__)
    p.add_argument("side", choices=["robot", "server", "all"])
    args = p.parse_args(argv)
    try:
        settings = UpSettings.from_args(args, service="up")
    except ConfigError as exc:
        raise SystemExit(f"error: {exc}") from None
    return args.side, settings, args.config


def main(argv: list[str]) -> int:
    side, settings, config = parse(argv)
    settings.state_dir.mkdir(parents=True, exist_ok=True)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    sup = Supervisor(plan(side, settings, config))
    sup.start()
    watch_port = settings.server_port if side == "server" else settings.robot_port
    watch = AliveWatch(NodeSettings.build({"connect": [endpoint(settings.router_host, watch_port)],
                                           "log_level": "ERROR"}), stop)
    last_status = time.monotonic()
    try:
        while not stop.wait(0.2):
            sup.poll()
            if settings.status_every and time.monotonic() - last_status >= settings.status_every:
                last_status = time.monotonic()
                print(sup.table(watch.alive), flush=True)
    finally:
        print("stopping all services ...", file=sys.stderr, flush=True)
        sup.stop()
        watch.close()
        print(sup.table(), file=sys.stderr, flush=True)
    return 0

