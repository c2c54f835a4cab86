"""The commander's screen: a web page of what the control center knows, live.

The dashboard is a client of the key space: it reads ``sar/center/**`` only (queries, and
the center's ``sar/center/events`` after each commit) plus the services' stats for
``/metrics``, so it runs on any machine that reaches the server's router. Every HTTP
endpoint is a read (GET); nothing it serves changes state. The zenoh side runs on a
:class:`~common.node.Node` (liveliness, stats, clean shutdown); uvicorn serves the page from
a thread of its own, and stops when the node does.
"""

from __future__ import annotations

import ipaddress
import threading
from pathlib import Path

import uvicorn
from pydantic import Field, SecretStr, model_validator

from common.config import NodeSettings
from common.node import Node
from services.dashboard.app import build_app
from services.dashboard.link import CenterLink

#: Shortest token accepted (an empty SARBOT_TOKEN must not pass for a credential).
MIN_SECRET = 8
#: How long shutdown waits for uvicorn to close its connections (SSE streams included).
STOP_TIMEOUT_S = 3.0


def is_loopback(host: str) -> bool:
    """True for addresses only this machine reaches (``localhost``, 127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


class DashboardSettings(NodeSettings):
    """Settings of the dashboard (``services.dashboard`` section of a config file)."""

    host: str = Field(default="127.0.0.1", description="address the web server binds")
    port: int = Field(default=8080, ge=0, le=65535, description="web server port (0: any free one)")
    token: SecretStr | None = Field(
        default=None, description="access token (Authorization: Bearer, or ?token= once)")
    user: str | None = Field(default=None, description="HTTP Basic user name")
    password: SecretStr | None = Field(default=None, description="HTTP Basic password")
    tls_cert: Path | None = Field(default=None, description="PEM certificate: serve HTTPS")
    tls_key: Path | None = Field(default=None, description="PEM private key of tls_cert")
    query_timeout_s: float = Field(default=3.0, gt=0, le=30, description="zenoh query timeout")
    stats_timeout_s: float = Field(default=1.5, gt=0, le=30,
                                   description="how long /metrics waits for services' stats")

    @model_validator(mode="after")
    def _safe(self) -> DashboardSettings:
        if self.token is not None and len(self.token.get_secret_value()) < MIN_SECRET:
            raise ValueError(f"token: at least {MIN_SECRET} characters")
        if self.password is not None and len(self.password.get_secret_value()) < 4:
            raise ValueError("password: at least 4 characters")
        if (self.user is None) != (self.password is None):
            raise ValueError("give both user and password (HTTP Basic), or neither")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("give both tls_cert and tls_key, or neither")
        if not is_loopback(self.host) and self.token is None and self.user is None:
            raise ValueError(f"host {self.host!r} is reachable from other machines: set a token "
                             "or a user and password (or bind 127.0.0.1)")
        return self

    @property
    def url(self) -> str:
        scheme = "https" if self.tls_cert else "http"
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{scheme}://{host}:{self.port}/"


def serve(node: Node, settings: DashboardSettings) -> int:
    """Serve the page until the node stops; 1 if the web server could not start."""
    link = CenterLink(node, settings.query_timeout_s, settings.stats_timeout_s)
    server = uvicorn.Server(uvicorn.Config(
        build_app(link, settings), host=settings.host, port=settings.port,
        ssl_certfile=settings.tls_cert, ssl_keyfile=settings.tls_key,
        log_level="warning", access_log=False, lifespan="on", timeout_graceful_shutdown=1))
    thread = threading.Thread(target=server.run, name="dashboard-http", daemon=True)
    thread.start()
    announced = False
    try:
        while not node.wait(0.1):
            if not thread.is_alive():
                node.log.error("dashboard_http_failed", host=settings.host, port=settings.port)
                return 1
            if server.started and not announced:
                announced = True
                port = server.servers[0].sockets[0].getsockname()[1] if settings.port == 0 else settings.port
                url = settings.model_copy(update={"port": port}).url
                node.log.info("dashboard_ready", url=url,
                              auth="token" if settings.token else "basic" if settings.user else "none")
    finally:
        link.close()
        server.should_exit = True
        thread.join(STOP_TIMEOUT_S)
    return 0


def main(argv: list[str] | None = None) -> int:
    settings = DashboardSettings.load(argv, service="dashboard", prog="sarbot dashboard")
    with Node("dashboard", settings, scope="center") as node:
        return serve(node, settings)
