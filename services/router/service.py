"""A zenoh session in router mode: the hub local services connect to (DESIGN §6).

No ``zenohd`` binary is installable from the registries here, so the router is this small
Python process; the official ``eclipse/zenoh`` image is a drop-in replacement that reads
the same files in ``deploy/zenoh/``.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field
from pydantic_settings import NoDecode

from common.config import NodeSettings
from common.node import Node


class RouterSettings(NodeSettings):
    mode: Literal["client", "peer", "router"] = Field(default="router", description="always router")
    listen: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"], description="endpoints to listen on"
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
    with Node("router", settings, scope=settings.scope) as node:
        node.log.info("listening", endpoints=settings.listen, connect=settings.connect or [])
        return node.run()
