"""The dashboard's side of the key space: queries to the center, its change events, stats.

Everything here is a read: ``get`` on ``sar/center/<name>`` (the center's own selector
parameters pass through and the center checks them), ``sar/center/victims/<id>/image``,
the services' stats queryables, and a subscription to ``sar/center/events``. A change
event is handed to every open page's queue on its event loop; a page that does not keep
up loses events (counted), which costs it nothing but a re-read it was doing anyway.
"""

from __future__ import annotations

import asyncio
import json
import threading
from dataclasses import dataclass
from typing import Any

from common import keys
from common.messages import ServiceStats, StoreChanged
from common.node import Node

#: Selector parameters the page may pass on to the center (it validates their values).
PASSED_ON = ("robot", "kind", "since", "until", "limit", "bbox")
#: Change events a page's queue holds before newer ones are dropped.
QUEUE_DEPTH = 64


@dataclass(frozen=True)
class Answer:
    """A center reply as the web side sends it: HTTP status, body, content type."""

    status: int
    body: bytes
    media_type: str


def _error(status: int, message: str) -> Answer:
    return Answer(status, json.dumps({"error": message}).encode(), "application/json")


@dataclass(frozen=True)
class Stats:
    """What one scrape of ``/metrics`` found."""

    services: list[tuple[str, ServiceStats]]  # (robot or "center", stats)
    errors: int  # replies that were not valid ServiceStats
    center: dict[str, Any] | None  # sar/center/stats
    robots: list[dict[str, Any]]  # sar/center/robots items


class CenterLink:
    """Reads of the center through a node's session, and fan-out of its change events."""

    def __init__(self, node: Node, query_timeout_s: float, stats_timeout_s: float) -> None:
        self.node = node
        self.query_timeout_s, self.stats_timeout_s = query_timeout_s, stats_timeout_s
        self._lock = threading.Lock()
        self._pages: list[tuple[asyncio.AbstractEventLoop, asyncio.Queue[str | None]]] = []
        node.subscribe(keys.CENTER_EVENTS, policy="all")(self._on_change)

    # --- queries ------------------------------------------------------------------------

    def query(self, selector: str) -> Answer:
        """The first reply to ``selector`` (a center key with parameters), as HTTP sees it."""
        replies = self.node.get(selector, timeout=self.query_timeout_s)
        if not replies:
            return _error(503, f"no reply from the control center to {selector}")
        r = replies[0]
        if r.key is None:
            try:
                message = json.loads(r.payload).get("error", r.error)
            except (ValueError, AttributeError):
                message = r.error
            return _error(400, str(message))
        media = "application/json" if "json" in r.encoding else r.encoding.split(";")[0]
        return Answer(200, r.payload, media or "application/octet-stream")

    def center(self, name: str, params: dict[str, str]) -> Answer:
        """``sar/center/<name>`` with the page's filters."""
        passed = {k: v for k, v in params.items() if k in PASSED_ON and v != ""}
        for k, v in passed.items():
            if any(c in v for c in ";?#"):
                return _error(400, f"{k}={v!r}: ';', '?' and '#' are not allowed")
        selector = keys.center(name) + ("?" + ";".join(f"{k}={v}" for k, v in passed.items())
                                        if passed else "")
        return self.query(selector)

    def image(self, victim: str) -> Answer:
        """A victim's evidence JPEG, when the center holds one."""
        answer = self.query(keys.center("victims", victim, "image"))
        if answer.status == 503:  # no queryable answered
            return _error(404, f"the control center has no image of victim {victim}")
        if answer.status == 400:  # the center's error reply (unknown victim, no image)
            return Answer(404, answer.body, answer.media_type)
        if answer.status == 200 and not answer.body.startswith(b"\xff\xd8"):
            return _error(502, f"the image of victim {victim} is not a JPEG")
        return Answer(answer.status, answer.body, "image/jpeg" if answer.status == 200
                      else answer.media_type)

    def stats(self) -> Stats:
        """Every service's stats (robots' and the center's), the center's own, its robots.

        Each robot known to the center is also asked on its own key: behind the server's
        access control a fleet-wide ``sar/*/stats/*`` does not reach the robots
        (docs/deploy.md), ``sar/<robot>/stats/*`` does.
        """
        center = self._json(keys.center("stats"))
        robots = list((self._json(keys.center("robots") + "?limit=10000") or {}).get("items", []))
        found: dict[tuple[str, str], ServiceStats] = {}
        errors = 0
        exprs = [keys.STATS.key(robot="*", service="*"), keys.center_stats("*")]
        exprs += [keys.STATS.key(robot=r["robot"], service="*") for r in robots]
        for expr in exprs:
            for r in self.node.get(expr, ServiceStats, timeout=self.stats_timeout_s):
                if isinstance(r.value, ServiceStats) and r.key is not None:
                    found[(keys.parse(r.key).robot, r.value.service)] = r.value
                else:
                    errors += 1
        return Stats([(robot, s) for (robot, _), s in found.items()], errors, center, robots)

    def _json(self, selector: str) -> dict[str, Any] | None:
        answer = self.query(selector)
        if answer.status != 200:
            return None
        body: dict[str, Any] = json.loads(answer.body)
        return body

    # --- change events ------------------------------------------------------------------

    def listen(self) -> asyncio.Queue[str | None]:
        """A queue of change events (JSON text) for one open page, on the running loop;
        None in it means the dashboard is stopping."""
        queue: asyncio.Queue[str | None] = asyncio.Queue(QUEUE_DEPTH)
        with self._lock:
            self._pages.append((asyncio.get_running_loop(), queue))
        return queue

    def unlisten(self, queue: asyncio.Queue[str | None]) -> None:
        with self._lock:
            self._pages = [(loop, q) for loop, q in self._pages if q is not queue]

    @property
    def pages(self) -> int:
        with self._lock:
            return len(self._pages)

    def _on_change(self, event: StoreChanged) -> None:
        self._fan_out(event.model_dump_json())

    def _fan_out(self, item: str | None) -> None:
        with self._lock:
            pages = list(self._pages)
        for loop, queue in pages:
            try:
                loop.call_soon_threadsafe(self._offer, queue, item)
            except RuntimeError:  # its loop is closed: the page is gone
                self.unlisten(queue)

    def _offer(self, queue: asyncio.Queue[str | None], item: str | None) -> None:
        try:
            queue.put_nowait(item)
        except asyncio.QueueFull:
            self.node.count("events_dropped")

    def close(self) -> None:
        """End every open page's event stream."""
        self._fan_out(None)
