"""The control center: a table of queries over the store, ingest with group commit,
robots' liveliness. The runtime (:mod:`common.node`) runs all of it.

Ingest (``sar/center/ingest/<robot>``) is a batch queryable: the runtime hands over
whatever has queued (up to ``max_batch``, waiting ``commit_window_ms`` for more); each
payload is decoded as a ``Report``, the batch is stored in one transaction, and only then
is each query acked with an ``IngestAck``. A corrupt payload gets an error reply and never
reaches the store. Ingest and the liveliness updates run on one serial executor: the
store has one writer.

Queries (``sar/center/<name>``) are :data:`QUERIES`: the selector parameters each key
takes and what answers it. They run on ``query_workers`` threads and reply as JSON
(``application/json``) or, with ``format=msgpack``, as msgpack (``application/msgpack``),
on the queryable's own key, so a wildcard query (``sar/center/*``) tells the replies apart.
Encoded replies are kept per selector until the store's next commit (:mod:`.cache`), so a
selector asked again before new reports arrive costs a lookup; selectors whose time range
is relative to now (``since=600``) and ``stats`` are computed every time.
"""

from __future__ import annotations

import gc
import sqlite3
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any, Literal

import msgpack
import zenoh
from pydantic import Field, field_validator

from common import keys
from common import log as logs
from common.codec import DecodeError, decode, encode, encoding_of
from common.config import NodeSettings
from common.messages import REPORT_KINDS, Header, IngestAck, Odometry, Report, StoreChanged
from common.node import BatchQueryable, IncomingQuery, Node
from services.center.cache import Encoded, ReplyCache
from services.center.geo import GeoOrigin
from services.center.ingest import Ingested
from services.center.queries import compact
from services.center.schema import INCIDENT_KINDS, OBJECT_QUERIES
from services.center.selector import PARAMETERS, Selector, moves_with_clock, parse_selector
from services.center.store import Store
from services.center.tracks import Tracks

JSON = zenoh.Encoding.APPLICATION_JSON
MSGPACK = zenoh.Encoding("application/msgpack")
ACK_ENCODING = zenoh.Encoding(encoding_of(IngestAck))
#: How often robots' liveliness changes are looked at (they are debounced anyway).
LIVELINESS_TICK_S = 0.05


class CenterSettings(NodeSettings):
    """Settings of the control center (``services.center`` section of a config file)."""

    db_path: Path = Field(default=Path(".sarbot/center.db"), description="SQLite database file")
    synchronous: Literal["NORMAL", "FULL"] = Field(
        default="FULL", description="FULL: an acked report survives power loss; NORMAL: a crash")
    merge_m: float = Field(default=1.0, gt=0, description="merge sightings closer than this (m)")
    geo_origin: str | None = Field(
        default=None, description="'lat,lon' of the site origin (else learnt from reports)")
    commit_window_ms: float = Field(
        default=0.0, ge=0, le=100, description="wait this long for more reports before a commit")
    max_batch: int = Field(default=512, ge=1, description="most reports in one commit")
    default_limit: int = Field(default=100, ge=1, description="rows a list query returns")
    map_limit: int = Field(default=500, ge=1, description="features sar/center/map returns")
    max_limit: int = Field(default=10_000, ge=1, description="largest limit= accepted")
    liveliness_debounce_s: float = Field(
        default=0.3, ge=0, description="group token changes this long before recording them")
    query_workers: int = Field(default=2, ge=1, le=16, description="threads answering queries")
    track_step_m: float = Field(default=0.5, gt=0, description="a robot's path keeps a point every S m")
    track_points: int = Field(default=2000, ge=2, description="points kept of each robot's path")
    reply_cache_mb: float = Field(
        default=64.0, ge=0, description="encoded replies kept until the next commit (0: none)")

    @field_validator("geo_origin")
    @classmethod
    def _geo(cls, v: str | None) -> str | None:
        if v is not None:
            GeoOrigin.parse(v)  # raises ValueError with the reason
        return v


#: What answers a query: (center, the query's key, checked selector) → a body (a dict or
#: list, or JSON text already).
Answer = Callable[["Center", str, Selector], Any]


@dataclass(frozen=True)
class Query:
    """One key of ``sar/center/*``: the selector parameters it takes, and what answers it."""

    answer: Answer
    allowed: frozenset[str] = PARAMETERS
    kinds: frozenset[str] | None = None
    #: the default ``limit`` is the settings' ``map_limit`` instead of ``default_limit``
    map_limit: bool = False
    #: replies may be kept until the next commit (unless the time range moves with the clock)
    cacheable: bool = True


def _list_head(key: str, p: Selector, fetched: int) -> dict[str, Any]:
    """A list reply but its items; ``fetched`` rows were asked with ``limit + 1``."""
    return {"key": key, "count": min(fetched, p.limit), "limit": p.limit, "more": fetched > p.limit}


def _rows(rows: Callable[[Store, Selector], list[dict[str, Any]]]) -> Answer:
    """A list reply of ``rows`` (asked with ``limit + 1`` to tell whether there are more)."""

    def answer(center: Center, key: str, p: Selector) -> Any:
        got = rows(center.store, replace(p, limit=p.limit + 1))
        return {**_list_head(key, p, len(got)), "items": got[:p.limit]}

    return answer


def _objects(name: str) -> Answer:
    """A list of merged objects; as JSON from the items the store keeps encoded."""
    as_rows = _rows(lambda store, p: store.objects(name, p))

    def answer(center: Center, key: str, p: Selector) -> Any:
        if p.format != "json":
            return as_rows(center, key, p)
        items = center.store.objects_json(name, replace(p, limit=p.limit + 1))
        head = compact(_list_head(key, p, len(items)))
        return f'{head[:-1]},"items":[{",".join(items[:p.limit])}]}}'

    return answer


def _map(center: Center, key: str, p: Selector) -> Any:
    return center.store.map_json(p) if p.format == "json" else center.store.map(p)


def _stats(center: Center, key: str, p: Selector) -> Any:
    return {"store": center.store.stats(), "ingest_backlog": center.ingest.backlog(),
            "center": center.node.metrics.snapshot(), "uptime_s": round(center.node.uptime_s, 3)}


def _tracks(center: Center, key: str, p: Selector) -> Any:
    items = center.tracks.snapshot(p.robot)
    return {"key": key, "count": len(items), "items": items}


#: Every query key of the center (``keys.CENTER_QUERIES``), in that order.
QUERIES: dict[str, Query] = {
    "robots": Query(_rows(Store.robots),
                    allowed=frozenset({"since", "until", "robot", "kind", "limit", "format"}),
                    kinds=frozenset({"online", "offline"})),
    **{name: Query(_objects(name)) for name in OBJECT_QUERIES},
    "incidents": Query(_rows(Store.incidents), kinds=INCIDENT_KINDS),
    "map": Query(_map, kinds=frozenset(REPORT_KINDS), map_limit=True),
    "stats": Query(_stats, allowed=frozenset({"format"}), cacheable=False),
    "tracks": Query(_tracks, allowed=frozenset({"robot", "format"}), cacheable=False),
}


class Center:
    """What the center declares on its node: ingest, the query table, the liveliness watch."""

    def __init__(self, node: Node, store: Store, settings: CenterSettings) -> None:
        self.node, self.store, self.settings = node, store, settings
        self._burst = logs.BurstLimiter()
        self._live: dict[str, Counter[str]] = {}
        self._due: dict[str, float] = {}
        self._live_lock = threading.Lock()
        self._replies = ReplyCache(int(settings.reply_cache_mb * 2**20))
        self.events = node.publisher(keys.CENTER_EVENTS)
        self.tracks = Tracks(settings.track_step_m, settings.track_points)
        node.subscribe(keys.ODOM.bind(robot="*"), depth=16)(self._on_odom)
        writer = node.serial()  # the store's one writer: ingest and liveliness updates
        self.ingest: BatchQueryable = node.batch_queryable(
            keys.center_ingest("*"), self._ingest, max_batch=settings.max_batch,
            window_s=settings.commit_window_ms / 1e3, executor=writer)
        pool = node.query_pool("center-query", settings.query_workers)
        for name, query in QUERIES.items():
            node.queryable(keys.center(name), partial(self._serve, name, query), pool=pool)
        node.queryable(keys.center("robots") + "/*", partial(self._serve, "robot", None),
                       complete=False, pool=pool)
        # Robots thought online before a restart: confirmed or marked offline once the
        # liveliness history has had time to arrive.
        settle = time.monotonic() + max(1.0, 2 * settings.liveliness_debounce_s)
        for robot in store.known_robots():
            self._due[robot] = settle
        node.timer(LIVELINESS_TICK_S, self._flush_liveliness, name="liveliness", executor=writer)
        node.watch_liveliness(keys.all_alive(), self._on_alive, history=True)

    # --- ingest -----------------------------------------------------------------------

    def _ingest(self, queries: list[IncomingQuery]) -> None:
        t0 = time.perf_counter()
        reports: list[tuple[IncomingQuery, Report]] = []
        for q in queries:
            report = self._decode(q)
            if report is not None:
                reports.append((q, report))
        if not reports:
            return
        try:
            results: list[Ingested | str] = list(self.store.ingest([r for _, r in reports]))
        except Exception as exc:  # isolate the report that fails, keep the others
            self.node.log.error("ingest_batch_failed", error=f"{type(exc).__name__}: {exc}",
                                n=len(reports))
            results = [self._ingest_alone(r) for _, r in reports]
        self.node.timing("batch_ms", (time.perf_counter() - t0) * 1e3)  # decode + commit
        self.node.timing("batch_size", len(reports))
        for (q, report), res in zip(reports, results, strict=True):
            if isinstance(res, str):
                q.reply_err(f"report {report.report_id} not stored: {res}")
            else:
                ack = IngestAck(
                    header=Header(stamp=time.time(), frame_id="center",
                                  robot_id=report.header.robot_id),
                    report_id=report.report_id, stored=True, duplicate=res.duplicate)
                q.reply(q.key, encode(ack), ACK_ENCODING)
                self.node.count("duplicates" if res.duplicate else "stored")
                age = ack.header.stamp - report.header.stamp
                if not res.duplicate and 0.0 <= age < 60.0:  # a live robot on this clock
                    self.node.timing("sensor_to_stored_ms", age * 1e3)
        new = [r for (_, r), res in zip(reports, results, strict=True)
               if isinstance(res, Ingested) and not res.duplicate]
        if new:
            self._changed(reports=len(new), kinds=sorted({r.kind for r in new}),
                          robots=sorted({r.header.robot_id for r in new}))

    def _ingest_alone(self, report: Report) -> Ingested | str:
        try:
            return self.store.ingest([report])[0]
        except Exception as exc:
            self.node.count("store_errors")
            return f"{type(exc).__name__}: {exc}"

    def _decode(self, q: IncomingQuery) -> Report | None:
        """The query's Report, or None after an error reply (or for a wildcard probe).

        A report is accepted only on its own robot's key, ``sar/center/ingest/<robot>``: the
        server's access control lets each robot query only its own, so no robot can
        deliver reports in another's name.
        """
        key = q.key
        try:
            robot = keys.parse(key).parts.get("robot")
        except keys.InvalidKey:
            robot = None
        if q.payload is None:
            if robot is not None:
                self._reject(q, "ingest needs an encoded Report as the query payload")
            return None  # a wildcard query such as sar/center/** is not a delivery
        if robot is None:
            self._reject(q, f"deliver reports on sar/center/ingest/<robot>, not {key}")
            return None
        try:
            report = decode(q.payload, Report)
        except DecodeError as exc:
            self._reject(q, f"report refused: {exc.reason}")
            return None
        if report.header.robot_id != robot:
            self._reject(q, f"report refused: robot {report.header.robot_id!r} delivered on "
                            f"{robot!r}'s ingest key")
            return None
        return report

    def _reject(self, q: IncomingQuery, reason: str) -> None:
        self.node.count("rejected")
        log_now, suppressed = self._burst.should_log()
        if log_now:
            self.node.log.warning("ingest_rejected", key=q.key, reason=reason,
                                  suppressed=suppressed)
        q.reply_err(reason)

    def _changed(self, **what: Any) -> None:
        """Tell watchers (the dashboard) that the store committed: they re-read at once."""
        self.events.put(StoreChanged(header=self.node.header(time.time(), frame_id="center"),
                                     generation=self.store.generation, **what))

    def _on_odom(self, odom: Odometry, key: str) -> None:
        """A robot's pose: its track, announced when the path grew (every ``track_step_m``)."""
        robot = keys.parse(key).robot
        if self.tracks.add(robot, odom, time.time()):
            self._changed(moved=[robot])

    # --- liveliness -------------------------------------------------------------------

    def _on_alive(self, key: str, alive: bool) -> None:
        try:
            parsed = keys.parse(key)
        except keys.InvalidKey:
            return
        if parsed.robot == keys.CENTER:
            return
        with self._live_lock:
            services = self._live.setdefault(parsed.robot, Counter())
            services[parsed.parts["service"]] += 1 if alive else -1
            if services[parsed.parts["service"]] <= 0:
                del services[parsed.parts["service"]]
            self._due.setdefault(parsed.robot,
                                 time.monotonic() + self.settings.liveliness_debounce_s)

    def _flush_liveliness(self) -> None:
        now = time.monotonic()
        with self._live_lock:
            ready = [r for r, due in self._due.items() if due <= now]
            snapshot = {r: list(self._live.get(r, ())) for r in ready}
            for r in ready:
                del self._due[r]
        for robot, services in snapshot.items():
            try:
                incidents = self.store.set_services(robot, services)
                for kind in incidents:
                    self.node.log.info(kind, robot=robot, services=",".join(sorted(services)))
                if incidents:
                    self._changed(robots=[robot], incidents=incidents)
            except sqlite3.Error as exc:  # retried with the next liveliness change
                self.node.log.error("liveliness_store_failed", robot=robot, error=str(exc))

    # --- queries ----------------------------------------------------------------------

    def _serve(self, name: str, query: Query | None, q: IncomingQuery) -> None:
        """Answer ``q`` (``query`` None: ``sar/center/robots/<robot>``), timing it per key."""
        t0 = time.perf_counter()
        try:
            if query is None:
                self._reply(name, q, True, partial(self._robot_replies, q.key))
            else:
                self._reply(name, q, query.cacheable, partial(self._compute, name, query))
        except Exception:
            self.node.count("query_errors")
            raise  # the runtime replies the error
        finally:
            self.node.timing(f"query_{name}_ms", (time.perf_counter() - t0) * 1e3)

    def _reply(self, name: str, q: IncomingQuery, cacheable: bool,
               compute: Callable[[dict[str, str]], list[Encoded]]) -> None:
        """The replies kept for this selector, or computed (and kept) now."""
        raw = q.parameters
        cacheable = cacheable and not moves_with_clock(raw)
        key = (name, q.key, tuple(sorted(raw.items())))
        generation = self.store.generation
        replies = self._replies.get(key, generation) if cacheable else None
        if replies is None:
            replies = compute(raw)
            if cacheable:
                self._replies.put(key, generation, replies)
        else:
            self.node.count("reply_cache_hits")
        for reply_key, payload, encoding in replies:
            q.reply(reply_key, payload, encoding)

    def _compute(self, name: str, query: Query, raw: dict[str, str]) -> list[Encoded]:
        key = keys.center(name)
        s = self.settings
        p = parse_selector(raw, key=key, allowed=query.allowed, kinds=query.kinds,
                           default_limit=s.map_limit if query.map_limit else s.default_limit,
                           max_limit=s.max_limit)
        return [(key, *_encode(query.answer(self, key, p), p))]

    def _robot_replies(self, asked: str, raw: dict[str, str]) -> list[Encoded]:
        """``sar/center/robots/<robot>``: one reply per known robot the key expression names."""
        p = parse_selector(raw, key="sar/center/robots/<robot>", allowed=frozenset({"format"}))
        if "*" not in asked:
            robot = asked.rsplit("/", 1)[1]
            return [(asked, *_encode(self.store.robot(robot), p))]
        expr = zenoh.KeyExpr(asked)
        out = []
        for robot in self.store.known_robots():
            key = keys.center("robots", robot)
            if expr.intersects(zenoh.KeyExpr(key)):
                out.append((key, *_encode(self.store.robot(robot), p)))
        return out


def _encode(body: Any, p: Selector) -> tuple[bytes, zenoh.Encoding]:
    """``body`` in the asked format; a str body is JSON text already."""
    if p.format == "msgpack":
        return msgpack.packb(body, use_bin_type=True), MSGPACK
    return (body if isinstance(body, str) else compact(body)).encode(), JSON


def main(argv: list[str] | None = None) -> int:
    settings = CenterSettings.load(argv, service="center", prog="sarbot run center")
    geo = GeoOrigin.parse(settings.geo_origin) if settings.geo_origin else None
    store = Store(settings.db_path, merge_m=settings.merge_m, synchronous=settings.synchronous,
                  geo_origin=geo)
    try:
        with Node("center", settings, scope="center") as node:
            Center(node, store, settings)
            # Everything alive now (modules, settings, the store) lives as long as the process:
            # keep it out of the cyclic collector's full passes, which showed as query-latency
            # spikes of tens of milliseconds.
            gc.freeze()
            node.log.info("center_ready", db=str(settings.db_path), synchronous=settings.synchronous,
                          reports=store.stats()["reports"])
            return node.run()
    finally:
        store.close()
