"""The web side: the page, its read-only JSON API, the live event stream, ``/metrics``.

Every route is a GET. With a token or a user/password configured, every request must
carry it (``Authorization: Bearer <token>`` or HTTP Basic); a browser may open
``/?token=...`` once, which sets an HttpOnly cookie for the page's own requests. Blocking
zenoh reads run in the thread pool, never on the event loop.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import hmac
from collections.abc import AsyncIterator
from pathlib import Path

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import MutableHeaders
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from common import keys
from services.dashboard import metrics
from services.dashboard.link import Answer, CenterLink
from services.dashboard.settings import DashboardSettings

STATIC = Path(__file__).with_name("static")
COOKIE = "sarbot_token"
#: An SSE comment this often keeps proxies from closing an idle stream.
HEARTBEAT_S = 15.0
#: Center keys the page reads (``/api/<name>``).
API_KEYS = ("robots", "victims", "obstacles", "openings", "areas", "hazards", "incidents", "map",
            "stats", "tracks")
assert set(API_KEYS) <= set(keys.CENTER_QUERIES)


class Auth:
    """ASGI middleware: 401 unless a request carries the configured token or user/password
    (pure ASGI, so the event stream passes through unbuffered)."""

    def __init__(self, app: ASGIApp, settings: DashboardSettings) -> None:
        self.app = app
        self.token = settings.token.get_secret_value() if settings.token else None
        self.user = settings.user
        self.password = settings.password.get_secret_value() if settings.password else None

    def _allowed(self, request: Request) -> tuple[bool, bool]:
        """(allowed, came as ?token= so a cookie should be set)."""
        scheme, _, value = request.headers.get("authorization", "").partition(" ")
        if self.token is not None:
            for given, from_query in ((value if scheme.lower() == "bearer" else None, False),
                                      (request.cookies.get(COOKIE), False),
                                      (request.query_params.get("token"), True)):
                if given and hmac.compare_digest(given.encode(), self.token.encode()):
                    return True, from_query
        if self.user is not None and self.password is not None and scheme.lower() == "basic":
            try:
                user, _, password = base64.b64decode(value, validate=True).decode().partition(":")
            except (binascii.Error, UnicodeDecodeError):
                return False, False
            ok = hmac.compare_digest(user.encode(), self.user.encode()) & hmac.compare_digest(
                password.encode(), self.password.encode())
            return ok, False
        return False, False

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request = Request(scope)
        allowed, set_cookie = self._allowed(request)
        if not allowed:
            challenge = 'Basic realm="sarbot"' if self.user else 'Bearer realm="sarbot"'
            await JSONResponse({"error": "authentication required"}, status_code=401,
                               headers={"WWW-Authenticate": challenge})(scope, receive, send)
            return
        if not set_cookie or self.token is None:
            await self.app(scope, receive, send)
            return
        carrier = Response()
        carrier.set_cookie(COOKIE, self.token, httponly=True, samesite="strict",
                           secure=request.url.scheme == "https")
        cookie = carrier.headers["set-cookie"]

        async def send_with_cookie(message: Message) -> None:
            if message["type"] == "http.response.start":
                MutableHeaders(scope=message).append("set-cookie", cookie)
            await send(message)

        await self.app(scope, receive, send_with_cookie)


def _respond(answer: Answer) -> Response:
    return Response(answer.body, status_code=answer.status, media_type=answer.media_type,
                    headers={"Cache-Control": "no-store"})


def build_app(link: CenterLink, settings: DashboardSettings) -> Starlette:
    """The Starlette application over ``link``."""

    async def index(request: Request) -> Response:
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    async def api(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in API_KEYS:
            return JSONResponse({"error": f"unknown key {name!r}; one of {', '.join(API_KEYS)}"},
                                status_code=404)
        return _respond(await run_in_threadpool(link.center, name, dict(request.query_params)))

    async def robot(request: Request) -> Response:
        try:
            selector = keys.center("robots", request.path_params["robot"])
        except keys.InvalidKey as exc:
            return JSONResponse({"error": str(exc)}, status_code=400)
        return _respond(await run_in_threadpool(link.query, selector))

    async def image(request: Request) -> Response:
        victim = request.path_params["victim"]
        try:
            keys.check_id(victim, "victim id")
        except keys.InvalidKey as exc:
            return JSONResponse({"error": str(exc)}, status_code=400)
        return _respond(await run_in_threadpool(link.image, victim))

    async def events(request: Request) -> Response:
        queue = link.listen()

        async def stream() -> AsyncIterator[str]:
            try:
                yield "retry: 1000\nevent: hello\ndata: {}\n\n"
                while True:
                    try:
                        item = await asyncio.wait_for(queue.get(), HEARTBEAT_S)
                    except TimeoutError:
                        yield ": heartbeat\n\n"
                        continue
                    if item is None:
                        return
                    yield f"event: change\ndata: {item}\n\n"
            finally:
                link.unlisten(queue)

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

    async def prometheus(request: Request) -> Response:
        stats = await run_in_threadpool(link.stats)
        return Response(await run_in_threadpool(metrics.render, stats),
                        media_type=metrics.CONTENT_TYPE)

    routes = [
        Route("/", index),
        Route("/api/robots/{robot}", robot),
        Route("/api/victims/{victim}/image", image),
        Route("/api/{name}", api),
        Route("/events", events),
        Route("/metrics", prometheus),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]
    middleware = [Middleware(Auth, settings=settings)] if settings.token or settings.user else []
    return Starlette(routes=routes, middleware=middleware)
