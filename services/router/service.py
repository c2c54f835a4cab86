"""A zenoh session in router mode: the hub local services connect to (DESIGN §6).

No ``zenohd`` binary is installable from the registries here, so the router is this small
Python process; the official ``eclipse/zenoh`` image is a drop-in replacement that reads
the same files in ``deploy/zenoh/``.
"""

from __future__ import annotations

import json
from typing import Annotated, Literal

import zenoh
from pydantic import Field
from pydantic_settings import NoDecode

from common.config import NodeSettings
from common.node import Node

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


class RouterSettings(NodeSettings):
    mode: Literal["client", "peer", "router"] = Field(default="router", description="always router")
    listen: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description=f"endpoints to listen on (default: the zenoh config file's, else {DEFAULT_LISTEN})",
    )
    connect: Annotated[list[str] | None, NoDecode] = Field(
        default=None, description="other routers to connect to (e.g. the server's)"
    )
    scope: Literal["robot", "center"] = Field(
        default="robot", description="robot: token under sar/<robot>/; center: under sar/center/"
    )


def main(argv: list[str] | None = None) -> int:
    settings = RouterSettings.load(argv, service="router", prog="sarbot router")
    if settings.mode != "router":
        raise SystemExit("error: the router runs in mode 'router'")
    if not settings.listen and not _file_listens(settings):
        settings.listen = [DEFAULT_LISTEN]
    with Node("router", settings, scope=settings.scope) as node:
        node.log.info("listening", endpoints=settings.listen or "from config file",
                      connect=settings.connect or [])
        return node.run()


def _file_listens(settings: RouterSettings) -> bool:
    """Whether the zenoh config file given sets listen endpoints of its own."""
    if settings.zenoh_config is None:
        return False
    conf = json.loads(str(zenoh.Config.from_file(str(settings.zenoh_config))))
    return bool((conf.get("listen") or {}).get("endpoints"))
