"""The control center: ingest queryable with group commit, query keys, robots' liveliness.

Ingest (``sar/center/ingest``): the zenoh callback only queues the query; one writer
thread takes whatever has queued (up to ``max_batch``), decodes each payload as a
``Report``, stores the batch in one transaction, and only then replies an ``IngestAck``
to each. A corrupt payload gets an error reply and never reaches the store. The runtime's
``node.queryable`` answers inside its handler, which would serialize commits, so ingest
and the query keys use the session directly and reply when their work is done.

Queries (``sar/center/<name>``) are answered by a small pool of threads, as JSON
(``application/json``) or, with ``format=msgpack``, as msgpack (``application/msgpack``),
on the queryable's own key, so a wildcard query (``sar/center/*``) tells the replies apart.
Encoded replies are kept per selector until the store's next commit (its ``generation``),
so a selector asked again before new reports arrive costs a lookup; selectors whose time
range is relative to now (``since=600``) and ``stats`` are computed every time.
"""

from __future__ import annotations

import gc
import json
import sqlite3
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

import msgpack
import zenoh
from pydantic import Field, field_validator

from common import keys
from common import log as logs
from common.codec import DecodeError, decode, encode, encoding_of
from common.config import NodeSettings
from common.messages import REPORT_KINDS, Header, IngestAck, Report
from common.node import Node, Window
from services.center.geo import GeoOrigin
from services.center.params import ALL_PARAMS, Params, QueryError, moves_with_clock, parse_params
from services.center.store import INCIDENT_KINDS, OBJECT_QUERIES, Ingested, Store, compact

JSON = zenoh.Encoding.APPLICATION_JSON
MSGPACK = zenoh.Encoding("application/msgpack")
ACK_ENCODING = zenoh.Encoding(encoding_of(IngestAck))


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
    reply_cache_mb: float = Field(
        default=64.0, ge=0, description="encoded replies kept until the next commit (0: none)")

    @field_validator("geo_origin")
    @classmethod
    def _geo(cls, v: str | None) -> str | None:
        if v is not None:
            GeoOrigin.parse(v)  # raises ValueError with the reason
        return v


class _Queue:
    """A FIFO filled from zenoh callbacks (copy and return) and drained by worker threads."""

    def __init__(self) -> None:
        self._items: deque[Any] = deque()
        self._cond = threading.Condition()

    def push(self, item: Any) -> None:
        with self._cond:
            self._items.append(item)
            self._cond.notify()

    def take(self, n: int, timeout: float, window: float = 0.0) -> list[Any]:
        """Up to ``n`` items; waits ``timeout`` for the first, then ``window`` for more."""
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            if self._items and window > 0 and len(self._items) < n:
                deadline = time.monotonic() + window
                while len(self._items) < n and (left := deadline - time.monotonic()) > 0:
                    self._cond.wait(left)
            return [self._items.popleft() for _ in range(min(n, len(self._items)))]

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def __len__(self) -> int:
        return len(self._items)


class Metrics:
    """Counters and timing windows shared by the center's threads (each update is locked)."""

    def __init__(self, size: int = 1024) -> None:
        self._lock = threading.Lock()
        self._size = size
        self._counts: Counter[str] = Counter()
        self._windows: dict[str, Window] = {}

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counts[name] += n

    def timing(self, name: str, value: float) -> None:
        with self._lock:
            window = self._windows.get(name)
            if window is None:
                window = self._windows[name] = Window(self._size)
            window.add(value)

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            out: dict[str, Any] = dict(self._counts)
            windows = [(name, w.quantiles(), w.count) for name, w in self._windows.items()]
        for name, (p50, p99), seen in windows:
            out[name] = {"p50": round(p50, 3), "p99": round(p99, 3), "n": seen}
        return out


#: One reply to send: key, encoded payload, encoding.
Reply = tuple[str, bytes, zenoh.Encoding]


class ReplyCache:
    """Encoded replies by selector, valid while the store's generation is the one they were
    computed under; the oldest go first when ``max_bytes`` is reached.

    A reply is tagged with the generation read *before* it was computed, so one computed
    across a commit is never taken for the newer state.
    """

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self._lock = threading.Lock()
        self._entries: dict[Any, list[Reply]] = {}
        self._sizes: dict[Any, int] = {}
        self._bytes = 0
        self._generation = -1

    def _at(self, generation: int) -> bool:
        """Move to ``generation`` if it is newer (dropping everything); False if older."""
        if generation > self._generation:
            self._entries.clear()
            self._sizes.clear()
            self._bytes = 0
            self._generation = generation
        return generation == self._generation

    def get(self, key: Any, generation: int) -> list[Reply] | None:
        with self._lock:
            return self._entries.get(key) if self._at(generation) else None

    def put(self, key: Any, generation: int, replies: list[Reply]) -> None:
        size = sum(len(payload) for _, payload, _ in replies)
        if size > self.max_bytes:
            return
        with self._lock:
            if not self._at(generation):
                return
            self._bytes -= self._sizes.pop(key, 0)
            self._entries.pop(key, None)
            while self._bytes + size > self.max_bytes:
                oldest = next(iter(self._entries))
                del self._entries[oldest]
                self._bytes -= self._sizes.pop(oldest)
            self._entries[key] = replies
            self._sizes[key] = size
            self._bytes += size


def _error(query: zenoh.Query, message: str) -> None:
    query.reply_err(json.dumps({"error": message}), encoding=JSON)


class Center:
    """Everything the center declares on a node's session; :meth:`close` undoes it."""

    def __init__(self, node: Node, store: Store, settings: CenterSettings) -> None:
        self.node, self.store, self.settings = node, store, settings
        self.metrics = Metrics()
        self._burst = logs.BurstLimiter()
        self._started = time.time()
        self._stop = threading.Event()
        self._ingest_q = _Queue()
        self._query_q = _Queue()
        self._live: dict[str, Counter[str]] = {}
        self._due: dict[str, float] = {}
        self._live_lock = threading.Lock()
        self._replies = ReplyCache(int(settings.reply_cache_mb * 2**20))
        session = node.session
        self._declared = [session.declare_queryable(keys.center_ingest("*"), self._ingest_q.push)]
        for name in keys.CENTER_QUERIES:
            self._declared.append(session.declare_queryable(
                keys.center(name), self._enqueue(name), complete=True))
        self._declared.append(
            session.declare_queryable(keys.center("robots") + "/*", self._enqueue("robot")))
        self._threads = [threading.Thread(target=self._write_loop, name="center-writer")]
        self._threads += [threading.Thread(target=self._query_loop, name=f"center-query-{i}")
                          for i in range(settings.query_workers)]
        for t in self._threads:
            t.start()
        # Robots thought online before a restart: confirmed or marked offline once the
        # liveliness history has had time to arrive.
        settle = time.monotonic() + max(1.0, 2 * settings.liveliness_debounce_s)
        for robot in store.known_robots():
            self._due[robot] = settle
        node.watch_liveliness(keys.all_alive(), self._on_alive, history=True)

    def close(self) -> None:
        """Stop answering, finish the batch in hand, and join the threads."""
        for q in self._declared:
            q.undeclare()
        self._stop.set()
        self._ingest_q.wake()
        self._query_q.wake()
        for t in self._threads:
            t.join(5.0)

    def _enqueue(self, name: str) -> Callable[[zenoh.Query], None]:
        return lambda q: self._query_q.push((name, q))

    # --- ingest -----------------------------------------------------------------------

    def _write_loop(self) -> None:
        window = self.settings.commit_window_ms / 1e3
        while not (self._stop.is_set() and not len(self._ingest_q)):
            queries = self._ingest_q.take(self.settings.max_batch, 0.05, window)
            if queries:
                self._ingest(queries)
            self._flush_liveliness()

    def _ingest(self, queries: list[zenoh.Query]) -> None:
        t0 = time.perf_counter()
        reports: list[tuple[zenoh.Query, Report]] = []
        for q in queries:
            report = self._decode(q)
            if report is None:
                q.drop()
            else:
                reports.append((q, report))
        if not reports:
            return
        try:
            results: list[Ingested | str] = list(self.store.ingest([r for _, r in reports]))
        except Exception as exc:  # isolate the report that fails, keep the others
            self.node.log.error("ingest_batch_failed", error=f"{type(exc).__name__}: {exc}",
                                n=len(reports))
            results = [self._ingest_alone(r) for _, r in reports]
        self.metrics.timing("batch_ms", (time.perf_counter() - t0) * 1e3)  # decode + commit
        self.metrics.timing("batch_size", len(reports))
        for (q, report), res in zip(reports, results, strict=True):
            if isinstance(res, str):
                _error(q, f"report {report.report_id} not stored: {res}")
            else:
                ack = IngestAck(
                    header=Header(stamp=time.time(), frame_id="center",
                                  robot_id=report.header.robot_id),
                    report_id=report.report_id, stored=True, duplicate=res.duplicate)
                q.reply(str(q.key_expr), encode(ack), encoding=ACK_ENCODING)
                self.metrics.count("duplicates" if res.duplicate else "stored")
            q.drop()

    def _ingest_alone(self, report: Report) -> Ingested | str:
        try:
            return self.store.ingest([report])[0]
        except Exception as exc:
            self.metrics.count("store_errors")
            return f"{type(exc).__name__}: {exc}"

    def _decode(self, q: zenoh.Query) -> Report | None:
        """The query's Report, or None after an error reply (or for a wildcard probe).

        A report is accepted only on its own robot's key, ``sar/center/ingest/<robot>``: the
        server's access control lets each robot query only its own, so no robot can
        deliver reports in another's name.
        """
        key = str(q.key_expr)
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
            report = decode(q.payload.to_bytes(), Report)
        except DecodeError as exc:
            self._reject(q, f"report refused: {exc.reason}")
            return None
        if report.header.robot_id != robot:
            self._reject(q, f"report refused: robot {report.header.robot_id!r} delivered on "
                            f"{robot!r}'s ingest key")
            return None
        return report

    def _reject(self, q: zenoh.Query, reason: str) -> None:
        self.metrics.count("rejected")
        log_now, suppressed = self._burst.should_log()
        if log_now:
            self.node.log.warning("ingest_rejected", key=str(q.key_expr), reason=reason,
                                  suppressed=suppressed)
        _error(q, reason)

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
        self._ingest_q.wake()

    def _flush_liveliness(self) -> None:
        now = time.monotonic()
        with self._live_lock:
            ready = [r for r, due in self._due.items() if due <= now]
            snapshot = {r: list(self._live.get(r, ())) for r in ready}
            for r in ready:
                del self._due[r]
        for robot, services in snapshot.items():
            try:
                for kind in self.store.set_services(robot, services):
                    self.node.log.info(kind, robot=robot, services=",".join(sorted(services)))
            except sqlite3.Error as exc:  # retried with the next liveliness change
                self.node.log.error("liveliness_store_failed", robot=robot, error=str(exc))

    # --- queries ----------------------------------------------------------------------

    def _query_loop(self) -> None:
        while not self._stop.is_set():
            for name, q in self._query_q.take(1, 0.1):
                t0 = time.perf_counter()
                try:
                    self._answer(name, q)
                except QueryError as exc:
                    self.metrics.count("query_errors")
                    _error(q, str(exc))
                except Exception as exc:  # a bug must not kill the worker
                    self.metrics.count("query_errors")
                    self.node.log.error("query_failed", key=str(q.key_expr),
                                        error=f"{type(exc).__name__}: {exc}")
                    _error(q, f"internal error: {type(exc).__name__}")
                finally:
                    q.drop()
                    self.metrics.timing(f"query_{name}_ms", (time.perf_counter() - t0) * 1e3)

    def _answer(self, name: str, q: zenoh.Query) -> None:
        raw: dict[str, str] = dict(q.parameters)  # type: ignore[call-overload]
        asked = str(q.key_expr)
        cacheable = name != "stats" and not moves_with_clock(raw)
        key = (name, asked, tuple(sorted(raw.items())))
        generation = self.store.generation
        replies = self._replies.get(key, generation) if cacheable else None
        if replies is None:
            replies = self._compute(name, asked, raw)
            if cacheable:
                self._replies.put(key, generation, replies)
        else:
            self.metrics.count("reply_cache_hits")
        for reply_key, payload, encoding in replies:
            q.reply(reply_key, payload, encoding=encoding)

    def _compute(self, name: str, asked: str, raw: dict[str, str]) -> list[Reply]:
        if name == "robot":
            return self._robot_replies(asked, raw)
        key = keys.center(name)
        p = parse_params(raw, key=key, **self._rules(name))
        body: Any
        if name == "stats":
            body = {"store": self.store.stats(), "ingest_backlog": len(self._ingest_q),
                    "center": self.metrics.snapshot(),
                    "uptime_s": round(time.time() - self._started, 3)}
        elif name == "map":
            body = self.store.map_json(p) if p.format == "json" else self.store.map(p)
        elif p.format == "json" and name in OBJECT_QUERIES:  # items kept encoded by the store
            items = self.store.objects_json(name, replace(p, limit=p.limit + 1))
            head = compact(_list_head(key, p, len(items)))
            body = f'{head[:-1]},"items":[{",".join(items[:p.limit])}]}}'
        else:
            rows = self._list_query(name)(replace(p, limit=p.limit + 1))
            body = {**_list_head(key, p, len(rows)), "items": rows[:p.limit]}
        return [(key, *_encode(body, p))]

    def _list_query(self, name: str) -> Callable[[Params], list[dict[str, Any]]]:
        if name in OBJECT_QUERIES:
            return lambda p: self.store.objects(name, p)
        if name == "incidents":
            return self.store.incidents
        return self.store.robots

    def _rules(self, name: str) -> dict[str, Any]:
        s = self.settings
        rules: dict[str, Any] = {"default_limit": s.default_limit, "max_limit": s.max_limit}
        if name == "stats":
            rules["allowed"] = frozenset({"format"})
        elif name == "robots":
            rules["allowed"] = frozenset({"since", "until", "robot", "kind", "limit", "format"})
            rules["kinds"] = frozenset({"online", "offline"})
        elif name == "incidents":
            rules["kinds"] = INCIDENT_KINDS
        elif name == "map":
            rules["kinds"] = frozenset(REPORT_KINDS)
            rules["default_limit"] = s.map_limit
        else:
            rules["allowed"] = ALL_PARAMS
        return rules

    def _robot_replies(self, asked: str, raw: dict[str, str]) -> list[Reply]:
        """``sar/center/robots/<robot>``: one reply per known robot the key expression names."""
        p = parse_params(raw, key="sar/center/robots/<robot>", allowed=frozenset({"format"}))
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


def _list_head(key: str, p: Params, fetched: int) -> dict[str, Any]:
    """A list reply but its items; ``fetched`` rows were asked with ``limit + 1``."""
    return {"key": key, "count": min(fetched, p.limit), "limit": p.limit, "more": fetched > p.limit}


def _encode(body: Any, p: Params) -> tuple[bytes, zenoh.Encoding]:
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
            center = Center(node, store, settings)
            # Everything alive now (modules, settings, the store) lives as long as the process:
            # keep it out of the cyclic collector's full passes, which showed as query-latency
            # spikes of tens of milliseconds.
            gc.freeze()
            node.log.info("center_ready", db=str(settings.db_path), synchronous=settings.synchronous,
                          reports=store.stats()["reports"])
            try:
                return node.run()
            finally:
                center.close()
    finally:
        store.close()
