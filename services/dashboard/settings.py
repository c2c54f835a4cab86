"""The dashboard's settings: where it listens, who may read it, TLS, query timeouts.

Bound to loopback by default; bound anywhere else it refuses to start without a token or
a user and password, so the site's picture is never served to a network by accident.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path

from pydantic import Field, SecretStr, model_validator

from common.config import NodeSettings

#: Shortest token accepted (an empty SARBOT_TOKEN must not pass for a credential).
MIN_SECRET = 8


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
