"""The commander's screen: a web page of what the control center knows, live.

The dashboard is a client of the key space: it reads ``sar/center/**`` only (queries, and
the center's ``sar/center/events`` after each commit) plus the services' stats for
``/metrics``, so it runs on any machine that reaches the server's router. Every HTTP
endpoint is a read (GET); nothing it serves changes state. The zenoh side runs on a
:class:`~common.node.Node` (liveliness, stats, clean shutdown); uvicorn serves the page from
a thread of its own, and stops when the node does.
"""

from __future__ import annotations

import threading

import uvicorn

from common.node import Node
from services.dashboard.app import build_app
from services.dashboard.link import CenterLink
from services.dashboard.settings import DashboardSettings

#: How long shutdown waits for uvicorn to close its connections (SSE streams included).
STOP_TIMEOUT_S = 3.0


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
