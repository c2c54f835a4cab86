"""The service runtime on top of zenoh (DESIGN §5).

A service declares what it consumes and produces; the runtime decodes, validates, calls
the handler on a worker thread, and publishes. Rules enforced here, each from a measured
zenoh pitfall (``ZENOH-NOTES.md``):

- zenoh callbacks only copy the payload into a per-subscription queue; a worker thread
  decodes and calls the handler (a blocked callback stalls the whole session);
- ``latest`` subscriptions keep a ring of 1–2 samples and count what they drop; ``all``
  subscriptions are FIFO, fed by publishers declared with congestion control BLOCK;
- fleet-wide ``get``s use consolidation NONE so no reply is merged away;
- every service holds a liveliness token and answers a stats query from its one
  :class:`Metrics` (counters, timings) and its subscriptions' and queryables' own counts;
- every query handed to a handler is finished (dropped) exactly once, on error and at
  shutdown too, so no querier waits for its timeout;
- the session is always closed (an open one hangs the interpreter at exit), on
  SIGINT/SIGTERM too, within 2 s;
- a service starts in any order (it retries until its router answers) and survives a
  router restart (zenoh reconnects; the retry period is tuned in :mod:`common.config`).

Services declare their inputs and outputs as typed topics (:class:`common.keys.Topic`):
``node.publisher(keys.CLUSTERS)``, ``@node.subscribe(keys.LIDAR3D_POINTS.bind(lidar="*"),
publish=(clusters, grid))``, and a handler returns what it publishes (string keys remain
for tools that handle arbitrary key expressions: echo, record, replay). Timers
(:meth:`Node.timer`), batched queryables whose replies come after the batch's work
(:meth:`Node.batch_queryable`), the history-keeping subscription (``history="all"``),
the robot's calibration (:meth:`Node.calibration`) and a one-at-a-time executor
(:meth:`Node.serial`) are the runtime's too, so no service writes its own threads.
``Node(..., local=True)`` runs on an in-process zenoh session with no network at all,
so a service's handlers are tested without a router.
"""

from __future__ import annotations

import contextlib
import inspect
import json
import os
import queue
import signal
import threading
import time
import typing
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from types import FrameType, TracebackType
from typing import Any, Generic, Literal, Protocol, Self, TypeVar, overload

import numpy as np
import zenoh
import zenoh.ext

from common import keys
from common import log as logs
from common.codec import DecodeError, decode, encode, encoding_of, kind_from_encoding
from common.config import NodeSettings
from common.keys import QoS, Topic
from common.messages import (
    Calibration,
    Header,
    Message,
    PublicationStats,
    ServiceStats,
    SubscriptionStats,
)

M = TypeVar("M", bound=Message)
Policy = Literal["latest", "all"]
#: What a subscription recovers besides live samples: nothing; samples lost later (zenoh-ext
#: heartbeat recovery); or that and everything the caching publishers hold (see Subscription).
History = Literal["none", "lost", "all"]

#: How long close() waits for a handler that is still running (a vision frame takes up to
#: ~1 s on a loaded 2-core machine); the whole shutdown must fit in 2 s.
JOIN_TIMEOUT_S = 1.5
#: Samples an ``all`` subscription may hold before it starts counting drops.
MAX_BACKLOG = 100_000
#: Liveliness tokens of zenoh-ext advanced publishers' caches under a key expression; the
#: token's own key is the cache's queryable (zenoh-ext 1.x layout).
CACHE_TOKENS = "/@adv/pub/**"
JSON = zenoh.Encoding.APPLICATION_JSON


class QueryError(ValueError):
    """Raise in a query handler to answer with an error reply saying what is wrong; the
    message is meant for the person who sent the query."""


def open_session(settings: NodeSettings, stop: threading.Event | None = None,
                 log: logs.Logger | None = None) -> zenoh.Session | None:
    """Open a zenoh session, retrying until the router answers or ``stop`` is set.

    Each try waits at most 1 s, so a signal is acted on promptly. Returns None if stopped.
    """
    conf = settings.to_zenoh()
    if settings.mode != "router":
        conf.insert_json5("connect/timeout_ms", "1000")
        conf.insert_json5("connect/exit_on_failure", "true")
    attempt = 0
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            if settings.mode == "router":
                raise
            attempt += 1
            if attempt in (1, 5) or attempt % 30 == 0:
                (log or logs.get("sarbot")).warning(
                    "waiting_for_router", endpoints=settings.connect, attempt=attempt,
                    error=str(exc).split(" at ")[0],
                )
            if stop is None:
                if attempt >= 3:
                    raise
            elif stop.wait(0.2):
                return None


def local_config() -> zenoh.Config:
    """A zenoh config for an in-process session: no listener, no endpoint, no scouting.

    Such a session delivers its own publications, queries and liveliness to itself, which
    is all a handler's unit test needs, and touches no network.
    """
    conf = zenoh.Config()
    for key, value in (("mode", "peer"), ("listen/endpoints", []), ("connect/endpoints", []),
                       ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", False)):
        conf.insert_json5(key, json.dumps(value))
    return conf


class Window:
    """The last ``size`` durations (ms) in a numpy ring, for p50/p99 without unbounded memory.

    Quantiles are numpy's default (linear) percentiles, taken by a partial sort of a copy:
    a stats reply asks for a dozen windows at once, and ``np.percentile`` on a list per
    window made the center's ``stats`` cost 3.7 ms, ten times its store's part.
    """

    def __init__(self, size: int = 1024) -> None:
        self._values = np.empty(size)
        self.count = 0

    def add(self, ms: float) -> None:
        self._values[self.count % len(self._values)] = ms
        self.count += 1

    def quantiles(self) -> tuple[float, float]:
        values = self._values[:min(self.count, len(self._values))].copy()
        n = len(values)
        if n == 0:
            return 0.0, 0.0
        spots = [(int(q * (n - 1)), q * (n - 1)) for q in (0.5, 0.99)]
        values.partition(sorted({i for lo, _ in spots for i in (lo, min(lo + 1, n - 1))}))
        p50, p99 = (float(values[lo] + (values[min(lo + 1, n - 1)] - values[lo]) * (pos - lo))
                    for lo, pos in spots)
        return p50, p99


class Metrics:
    """One service's counters and timing windows (each update locked), behind its stats.

    ``extra()`` is the flat form of ``ServiceStats.extra`` (``<name>_p50``/``_p99``);
    ``snapshot()`` the nested form a JSON reply shows (``{"p50", "p99", "n"}``). A component
    that keeps its own counters (the fusion core) is :meth:`include`-d: read at each
    snapshot, never mirrored.
    """

    def __init__(self, size: int = 1024) -> None:
        self._lock = threading.Lock()
        self._size = size
        self._counts: dict[str, float] = {}
        self._windows: dict[str, Window] = {}
        self._included: list[Mapping[str, float]] = []

    def count(self, name: str, n: float = 1) -> None:
        with self._lock:
            self._counts[name] = self._counts.get(name, 0) + n

    def timing(self, name: str, value: float) -> None:
        """Record a duration in ms (or any sample whose p50/p99 matter, e.g. a batch size)."""
        with self._lock:
            window = self._windows.get(name)
            if window is None:
                window = self._windows[name] = Window(self._size)
            window.add(value)

    def include(self, counters: Mapping[str, float]) -> None:
        """Report ``counters`` (a live mapping its owner keeps counting in) with these."""
        with self._lock:
            self._included.append(counters)

    def _read(self) -> tuple[dict[str, float], list[tuple[str, tuple[float, float], int]]]:
        with self._lock:
            counts = dict(self._counts)
            for counters in self._included:
                for name, n in dict(counters).items():
                    counts[name] = counts.get(name, 0) + n
            windows = [(name, w.quantiles(), w.count) for name, w in self._windows.items()]
        return counts, windows

    def extra(self) -> dict[str, float]:
        counts, windows = self._read()
        for name, (p50, p99), _ in windows:
            counts[f"{name}_p50"] = p50
            counts[f"{name}_p99"] = p99
        return counts

    def snapshot(self) -> dict[str, Any]:
        counts, windows = self._read()
        out: dict[str, Any] = counts
        for name, (p50, p99), seen in windows:
            out[name] = {"p50": round(p50, 3), "p99": round(p99, 3), "n": seen}
        return out


class Serial:
    """A one-at-a-time executor: handlers and timers given the same ``Serial`` never run
    at the same time (a service whose state several inputs touch needs no lock of its own)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()

    def __enter__(self) -> None:
        self._lock.acquire()

    def __exit__(self, *exc: object) -> None:
        self._lock.release()


#: The executor of handlers that may run alongside the others.
_CONCURRENT: contextlib.nullcontext[None] = contextlib.nullcontext()


class Publisher(Generic[M]):
    """A typed publisher: ``sensor`` and ``state`` QoS drop under congestion and are express
    (``state`` one priority higher: zenoh keeps a transmit queue per priority); ``events``
    blocks and is reliable, so nothing is lost silently."""

    def __init__(self, node: Node, key: str, kind: type[M], qos: QoS, history: int = 0) -> None:
        if "*" in key or "$" in key:
            raise keys.InvalidKey(f"cannot publish on a wildcard key {key!r}")
        self.key, self.kind, self.qos = key, kind, qos
        self._node = node
        sensor = qos != "events"
        options: dict[str, Any] = {
            "encoding": zenoh.Encoding(encoding_of(kind)),
            "congestion_control": zenoh.CongestionControl.DROP if sensor else zenoh.CongestionControl.BLOCK,
            "express": sensor,
            "reliability": zenoh.Reliability.BEST_EFFORT if sensor else zenoh.Reliability.RELIABLE,
            "priority": zenoh.Priority.DATA if qos == "sensor" else zenoh.Priority.DATA_HIGH,
        }
        self._pub: Any
        if history > 0:
            # A zenoh-ext advanced publisher keeps the last ``history`` samples, so a subscriber
            # with history (the uplink) that (re)joins late still gets what it missed.
            self._pub = zenoh.ext.declare_advanced_publisher(
                node.session, key, cache=zenoh.ext.CacheConfig(max_samples=history),
                sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=1.0),
                publisher_detection=True,
                **options)
        else:
            self._pub = node.session.declare_publisher(key, **options)
        self.published = 0
        self.bytes = 0

    def put(self, msg: M) -> None:
        if not isinstance(msg, self.kind):
            raise TypeError(f"{self.key} publishes {self.kind.KIND}, not {type(msg).__name__}")
        self.put_payload(encode(msg))

    def put_payload(self, payload: bytes) -> None:
        """Publish an already encoded payload (replay uses this to keep bytes identical)."""
        self._pub.put(payload)
        self.published += 1
        self.bytes += len(payload)

    def stats(self) -> PublicationStats:
        return PublicationStats(key=self.key, kind=self.kind.KIND, published=self.published,
                                bytes=self.bytes)

    def undeclare(self) -> None:
        self._pub.undeclare()


@dataclass
class Incoming:
    """A raw sample as taken out of the zenoh callback."""

    key: str
    payload: bytes
    encoding: str
    received: float


class _Worker:
    """A queue fed from zenoh callbacks and drained by its threads (never in the callback).

    Items sit in a deque (bounded for ``latest``); a C-level ``SimpleQueue`` only wakes a
    thread. Measured: a ``threading.Condition`` hand-off per sample halved the rate a typed
    subscriber sustained at 2 MiB, this one does not.
    """

    def __init__(self, name: str, node: Node, depth: int | None, threads: int = 1) -> None:
        self.name = name
        self._node = node
        self._queue: deque[Any] = deque(maxlen=depth)
        self._depth = depth
        self._wake: queue.SimpleQueue[None] = queue.SimpleQueue()
        self.received = 0
        self.dropped = 0
        self._threads = [threading.Thread(target=self._loop, name=name if threads == 1 else f"{name}-{i}",
                                          daemon=True) for i in range(threads)]

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def push(self, item: Any) -> None:
        q = self._queue
        if self._depth is not None:
            if len(q) >= self._depth:
                self.dropped += 1  # the deque's maxlen drops the oldest
        elif len(q) >= MAX_BACKLOG:
            self.dropped += 1
            q.popleft()
        q.append(item)
        self.received += 1
        self._wake.put(None)

    def backlog(self) -> int:
        return len(self._queue)

    def _loop(self) -> None:
        stop = self._node._stop
        while not stop.is_set():
            try:
                self._wake.get(timeout=0.1)
            except queue.Empty:
                continue
            while not stop.is_set():
                try:
                    item = self._queue.popleft()
                except IndexError:
                    break
                self.process(item)

    def wake(self) -> None:
        for _ in self._threads:
            self._wake.put(None)

    def join(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        for t in self._threads:
            if t.is_alive():
                t.join(max(0.0, deadline - time.monotonic()))

    def abandon(self) -> None:
        """After the threads stopped: let go of what is still queued (queries are finished)."""
        self._queue.clear()

    def process(self, item: Any) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


class Subscription(_Worker, Generic[M]):
    """Typed subscription: bad samples are counted, logged once per burst, and dropped.

    The handler's return value (a message, or a tuple/list of them, None entries skipped)
    is published on the output of its kind among ``outputs``. With ``raw`` the handler gets
    the :class:`Incoming` sample undecoded (the uplink stores reports as they came).

    ``history`` other than ``none`` makes it a zenoh-ext advanced subscriber that recovers
    samples lost later on (heartbeats of the advanced publishers). ``all`` also takes what
    the caching publishers (``Publisher(history=N)``) published before it subscribed: it
    watches their cache tokens (``<key>/@adv/pub/...``, with history, so publishers already
    running count) and queries each cache itself, all of it, after the live subscription is
    in place. zenoh-ext's own history retrieval is not used: in zenoh-ext 1.10 a live
    sample that reaches the advanced subscriber before the cached ones makes it drop every
    older sample of that publisher without a trace (measured: 3 of 12 late joins lost
    everything published before them). Between the live subscription and the caches every
    sample is seen at least once; telling repeats apart is the handler's (report ids).
    """

    def __init__(self, node: Node, key: str, kind: type[M], policy: Policy,
                 handler: Callable[..., Any], outputs: Sequence[Publisher[Any]], depth: int,
                 executor: Serial | None = None, history: History = "none",
                 history_timeout_s: float = 10.0, raw: bool = False) -> None:
        if policy not in ("latest", "all"):
            raise ValueError(f"policy must be 'latest' or 'all', not {policy!r}")
        super().__init__(f"sub:{key}", node, depth if policy == "latest" else None)
        self.key, self.kind, self.policy = key, kind, policy
        self._handler = handler
        self._wants_key = not raw and len(inspect.signature(handler).parameters) >= 2
        self._raw = raw
        self._outputs: dict[type[Message], Publisher[Any]] = {}
        for pub in outputs:
            if pub.kind in self._outputs:
                raise ValueError(f"{key}: two outputs publish {pub.kind.KIND}; give each its handler")
            self._outputs[pub.kind] = pub
        self._executor: contextlib.AbstractContextManager[None] = executor or _CONCURRENT
        self._history_timeout_s = history_timeout_s
        self.decode_errors = 0
        self.handled = 0
        self.handler_errors = 0
        self.last_error: str | None = None
        self.window = Window()
        self._burst = logs.BurstLimiter()
        self._sub: Any
        if history == "none":
            self._sub = node.session.declare_subscriber(key, self._on_sample)
        else:
            self._sub = zenoh.ext.declare_advanced_subscriber(
                node.session, key, self._on_sample,
                recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
                subscriber_detection=True)
        self.start()
        if history == "all":  # after the subscription: a sample is in a cache or arrives live
            node.watch_liveliness(key + CACHE_TOKENS, self._fetch_cache, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # zenoh thread: only hand the sample over. The payload is copied out by the worker,
        # which keeps zenoh's receive thread free (measured: copying here cost ~25 % of the
        # rate at 2 MiB) and never copies a frame the ``latest`` ring drops anyway.
        if sample.kind == zenoh.SampleKind.PUT:
            self.push(sample)

    def _fetch_cache(self, token: str, alive: bool) -> None:
        """Take every sample a caching publisher holds: it has just appeared, or we have.

        Runs on the liveliness watch's thread, one publisher at a time. Replies carry the
        samples' own keys, hence ``ReplyKeyExpr.ANY``.
        """
        node = self._node
        if not alive or node.stopped:
            return
        wanted = zenoh.KeyExpr(self.key)
        n = 0
        try:
            replies = node.session.get(
                token, consolidation=zenoh.ConsolidationMode.NONE,
                accept_replies=zenoh.ReplyKeyExpr.ANY, timeout=self._history_timeout_s)
            for reply in replies:
                sample = reply.ok
                if (sample is not None and sample.kind == zenoh.SampleKind.PUT
                        and wanted.intersects(sample.key_expr)):
                    self.push(sample)
                    n += 1
        except zenoh.ZError as exc:  # the publisher went away meanwhile: so did its cache
            node.log.warning("cache_fetch_failed", publisher=token, error=str(exc))
        node.count("cache_fetched", n)
        node.log.info("cache_fetched", publisher=token, samples=n)

    def _fail(self, what: str, key: str, reason: str) -> None:
        self.last_error = f"{what}: {reason}"
        self._node._last_error = f"{key}: {self.last_error}"
        ok, suppressed = self._burst.should_log()
        if ok:
            self._node.log.warning(what, key=key, reason=reason, suppressed=suppressed)

    def process(self, sample: zenoh.Sample) -> None:
        item = Incoming(str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding),
                        time.time())
        msg: Any = item
        if not self._raw:
            tagged = kind_from_encoding(item.encoding)
            try:
                if tagged is not None and tagged[0] != self.kind.KIND:
                    raise DecodeError(f"wrong kind {tagged[0]} (encoding), expected {self.kind.KIND}")
                msg = decode(item.payload, self.kind)
            except DecodeError as exc:
                self.decode_errors += 1
                self._fail("decode_error", item.key, exc.reason)
                return
        t0 = time.perf_counter()
        try:
            with self._executor:
                result = self._handler(msg, item.key) if self._wants_key else self._handler(msg)
            if result is not None and self._outputs:
                self._publish(result)
        except Exception as exc:  # a handler bug must not kill the service
            self.handler_errors += 1
            self._fail("handler_error", item.key, f"{type(exc).__name__}: {exc}")
        finally:
            self.handled += 1
            self.window.add((time.perf_counter() - t0) * 1e3)

    def _publish(self, result: Message | Sequence[Message | None]) -> None:
        for msg in (result if isinstance(result, tuple | list) else (result,)):
            if msg is None:
                continue
            pub = self._outputs.get(type(msg))
            if pub is None:
                raise TypeError(f"the handler returned a {type(msg).__name__}; its outputs "
                                f"publish {', '.join(k.KIND for k in self._outputs)}")
            pub.put(msg)

    def stats(self) -> SubscriptionStats:
        p50, p99 = self.window.quantiles()
        return SubscriptionStats(
            key=self.key, kind=self.kind.KIND, policy=self.policy, received=self.received,
            dropped=self.dropped, decode_errors=self.decode_errors, handled=self.handled,
            handler_errors=self.handler_errors, handler_p50_ms=p50, handler_p99_ms=p99,
            last_error=self.last_error,
        )

    def undeclare(self) -> None:
        self._sub.undeclare()


Reply = Message | dict[str, Any] | list[Any] | bytes | str | None


@dataclass
class IncomingQuery:
    """A query handed to a handler on a worker thread.

    The handler returns its reply (see :meth:`answer`) or replies itself, once or many
    times (``reply``, ``reply_err``); the runtime finishes the query when the handler is
    done, whatever happened, so the querier learns at once that no more replies come.
    """

    key: str
    parameters: dict[str, str]
    payload: bytes | None
    encoding: str
    _query: zenoh.Query = field(repr=False)
    replied: bool = False
    _finished: bool = field(default=False, repr=False)

    @classmethod
    def of(cls, query: zenoh.Query) -> IncomingQuery:
        return cls(
            key=str(query.key_expr), parameters=dict(query.parameters),  # type: ignore[call-overload]
            payload=query.payload.to_bytes() if query.payload is not None else None,
            encoding=str(query.encoding) if query.encoding is not None else "", _query=query)

    def reply(self, key: str, payload: bytes, encoding: zenoh.Encoding | None = None) -> None:
        """One reply on ``key`` (an encoded payload, sent as it is)."""
        if encoding is None:
            self._query.reply(key, payload)
        else:
            self._query.reply(key, payload, encoding=encoding)
        self.replied = True

    def answer(self, key: str, result: Reply) -> None:
        """Reply ``result`` as :func:`reply_with` encodes it."""
        reply_with(self._query, key, result)
        self.replied = True

    def reply_err(self, message: str) -> None:
        """An error reply ``{"error": message}`` (JSON)."""
        self._query.reply_err(json.dumps({"error": message}), encoding=JSON)
        self.replied = True

    def finish(self) -> None:
        """No more replies (idempotent)."""
        if not self._finished:
            self._finished = True
            self._query.drop()


def reply_with(query: zenoh.Query, key: str, result: Reply) -> None:
    """Reply a typed message as msgpack, anything else as JSON (bytes as they are)."""
    if isinstance(result, Message):
        query.reply(key, encode(result), encoding=zenoh.Encoding(encoding_of(result)))
    elif isinstance(result, bytes):
        query.reply(key, result)
    else:
        query.reply(key, json.dumps(result, default=str), encoding=JSON)


class _Answering(Protocol):
    def answer_one(self, query: IncomingQuery) -> None: ...


def _handle_failure(node: Node, queryable: Queryable | BatchQueryable, query: IncomingQuery,
                    exc: Exception) -> None:
    """The error reply for a failed handler: QueryError says what is wrong, anything else is
    an internal error (logged, with the query's key)."""
    queryable.errors += 1
    if isinstance(exc, QueryError):
        query.reply_err(str(exc))
        return
    node._last_error = f"query {query.key}: {type(exc).__name__}: {exc}"
    node.log.error("query_error", key=query.key, error=f"{type(exc).__name__}: {exc}")
    query.reply_err(f"internal error: {type(exc).__name__}")


class QueryPool(_Worker):
    """Threads answering the queries of the queryables declared with this pool."""

    def __init__(self, node: Node, name: str, threads: int) -> None:
        super().__init__(name, node, None, threads)
        self.start()

    def process(self, item: tuple[_Answering, zenoh.Query]) -> None:
        queryable, query = item
        queryable.answer_one(IncomingQuery.of(query))

    def abandon(self) -> None:
        while self._queue:
            self._queue.popleft()[1].drop()


class Queryable:
    """A queryable whose handler runs on a worker thread (its own, or a pool's); see
    :meth:`Node.queryable`."""

    def __init__(self, node: Node, key: str, handler: Callable[[IncomingQuery], Reply],
                 complete: bool, pool: QueryPool) -> None:
        self.key = key
        self._node = node
        self._handler = handler
        self._pool = pool
        self._concrete = "*" not in key and "$" not in key
        self.served = 0
        self.errors = 0
        self._q = node.session.declare_queryable(key, self._on_query, complete=complete)

    def _on_query(self, query: zenoh.Query) -> None:
        self._pool.push((self, query))

    def answer_one(self, query: IncomingQuery) -> None:
        try:
            result = self._handler(query)
            if result is not None:
                query.answer(self.key if self._concrete else query.key, result)
            self.served += 1
        except Exception as exc:
            _handle_failure(self._node, self, query, exc)
        finally:
            query.finish()

    def undeclare(self) -> None:
        self._q.undeclare()


class _Batches:
    """A FIFO filled from zenoh callbacks (append and return) and taken in batches."""

    def __init__(self) -> None:
        self._items: deque[zenoh.Query] = deque()
        self._cond = threading.Condition()

    def push(self, item: zenoh.Query) -> None:
        with self._cond:
            self._items.append(item)
            self._cond.notify()

    def take(self, n: int, timeout: float, window: float = 0.0) -> list[zenoh.Query]:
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


class BatchQueryable:
    """A queryable whose handler takes whatever queries have queued (up to ``max_batch``,
    waiting ``window_s`` for more) and replies to each when the batch's work is done: the
    center's ingest acks after its group commit. See :meth:`Node.batch_queryable`.

    A failing handler's queries that got no reply get an error reply; at shutdown the
    batch in hand is finished and the queries still queued are finished unanswered (an
    uplink delivers those again).
    """

    def __init__(self, node: Node, key: str, handler: Callable[[list[IncomingQuery]], None],
                 max_batch: int, window_s: float, executor: Serial | None) -> None:
        self.key = key
        self._node = node
        self._handler = handler
        self._max_batch, self._window_s = max_batch, window_s
        self._executor: contextlib.AbstractContextManager[None] = executor or _CONCURRENT
        self._queue = _Batches()
        self.served = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._loop, name=f"batch:{key}", daemon=True)
        self._q = node.session.declare_queryable(key, self._queue.push)
        self._thread.start()

    def backlog(self) -> int:
        return len(self._queue)

    def _loop(self) -> None:
        stop = self._node._stop
        while not stop.is_set():
            queries = self._queue.take(self._max_batch, 0.1, self._window_s)
            if queries:
                self._process([IncomingQuery.of(q) for q in queries])

    def _process(self, queries: list[IncomingQuery]) -> None:
        try:
            with self._executor:
                self._handler(queries)
            self.served += len(queries)
        except Exception as exc:
            for q in queries:
                if not q.replied:
                    _handle_failure(self._node, self, q, exc)
        finally:
            for q in queries:
                q.finish()

    def wake(self) -> None:
        self._queue.wake()

    def join(self, timeout: float) -> None:
        if self._thread.is_alive():
            self._thread.join(timeout)

    def abandon(self) -> None:
        for q in self._queue.take(len(self._queue), 0):
            q.drop()

    def undeclare(self) -> None:
        self._q.undeclare()


@dataclass
class GetReply:
    """One reply of :meth:`Node.get`: ``value`` is the decoded message, or ``error`` says why not."""

    key: str | None
    value: Message | None
    error: str | None
    payload: bytes
    encoding: str


def collect_replies(replies: Any, expect: type[Message] | None) -> list[GetReply]:
    out = []
    for reply in replies:
        if reply.ok is not None:
            s = reply.ok
            payload, enc = s.payload.to_bytes(), str(s.encoding)
            value: Message | None = None
            error = None
            if expect is not None or enc.startswith("application/msgpack;sarbot."):
                try:
                    value = decode(payload, expect)
                except DecodeError as exc:
                    error = exc.reason
            out.append(GetReply(str(s.key_expr), value, error, payload, enc))
        else:
            err = reply.err
            out.append(GetReply(None, None, err.payload.to_string(), err.payload.to_bytes(),
                                str(err.encoding)))
    return out


def get(session: zenoh.Session, selector: str, expect: type[Message] | None = None,
        payload: Message | bytes | None = None, timeout: float = 5.0) -> list[GetReply]:
    """Query with consolidation NONE (every replier's answer is kept)."""
    kwargs: dict[str, Any] = {}
    if isinstance(payload, Message):
        kwargs = {"payload": encode(payload), "encoding": zenoh.Encoding(encoding_of(payload))}
    elif payload is not None:
        kwargs = {"payload": payload}
    replies = session.get(selector, consolidation=zenoh.ConsolidationMode.NONE,
                          timeout=timeout, **kwargs)
    return collect_replies(replies, expect)


class _LivelinessWatch(_Worker):
    def __init__(self, node: Node, keyexpr: str, callback: Callable[[str, bool], None],
                 history: bool) -> None:
        super().__init__(f"alive:{keyexpr}", node, None)
        self._callback = callback
        self._sub = node.session.liveliness().declare_subscriber(
            keyexpr, lambda s: self.push((str(s.key_expr), s.kind == zenoh.SampleKind.PUT)),
            history=history,
        )
        self.start()

    def process(self, item: tuple[str, bool]) -> None:
        try:
            self._callback(*item)
        except Exception as exc:
            self._node.log.error("liveliness_handler_error", key=item[0], error=repr(exc))

    def undeclare(self) -> None:
        self._sub.undeclare()


class Timer:
    """Calls ``callback`` every ``period_s`` on its own thread until the node stops; an error
    is counted (``<name>_errors``) and logged (``<name>_error``) like a handler's, and the
    timer goes on. See :meth:`Node.timer`."""

    def __init__(self, node: Node, name: str, period_s: float, callback: Callable[[], None],
                 executor: Serial | None) -> None:
        if not period_s > 0:
            raise ValueError(f"a timer's period must be > 0, not {period_s}")
        self.name = name
        self._node = node
        self._period_s = period_s
        self._callback = callback
        self._executor: contextlib.AbstractContextManager[None] = executor or _CONCURRENT
        self._thread = threading.Thread(target=self._loop, name=f"timer:{name}", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        node = self._node
        while not node.wait(self._period_s):
            try:
                with self._executor:
                    self._callback()
            except Exception as exc:  # a bug or a closing session must not stop the timer
                if node.stopped:
                    return
                error = f"{type(exc).__name__}: {exc}"
                node.count(f"{self.name}_errors")
                node._last_error = f"timer {self.name}: {error}"
                node.log.error(f"{self.name}_error", error=error)

    def wake(self) -> None:
        """The node's stop event wakes it."""

    def join(self, timeout: float) -> None:
        if self._thread.is_alive():
            self._thread.join(timeout)

    def abandon(self) -> None:
        """Nothing is queued."""


class Calibrations:
    """The robot's latest calibration: asked for on its key (a ``get``, retried and logged
    until the owner answers) and, with ``follow``, taken from every one published there
    (a replay sends one with its frames). ``on_update`` is called with each (through the
    executor); :meth:`wait` blocks until the first. See :meth:`Node.calibration`."""

    def __init__(self, node: Node, retry_s: float, follow: bool,
                 on_update: Callable[[Calibration], None] | None, executor: Serial | None) -> None:
        self._node = node
        self._retry_s = retry_s
        self._on_update = on_update
        self._executor: contextlib.AbstractContextManager[None] = executor or _CONCURRENT
        self.key = keys.CALIB.key(robot=node.robot_id)
        self.value: Calibration | None = None
        self._got = threading.Event()
        if follow:
            node.subscribe(keys.CALIB, policy="latest", executor=executor)(self._update)
        self._thread = threading.Thread(target=self._fetch, name="calibration", daemon=True)
        self._thread.start()

    def _update(self, calibration: Calibration) -> None:
        if self._on_update is not None:
            self._on_update(calibration)
        self.value = calibration
        self._got.set()

    def _fetch(self) -> None:
        node, attempt = self._node, 0
        while not node.stopped and not self._got.is_set():
            for reply in node.get(self.key, expect=Calibration, timeout=min(self._retry_s, 2.0)):
                if isinstance(reply.value, Calibration):
                    node.log.info("calibration", source=reply.value.source or reply.key,
                                  image=f"{reply.value.image_width}x{reply.value.image_height}")
                    try:
                        with self._executor:
                            self._update(reply.value)
                    except Exception as exc:
                        node._last_error = f"{self.key}: handler_error: {exc!r}"
                        node.log.error("handler_error", key=self.key, reason=repr(exc))
                    return
                if reply.error:
                    node.log.warning("calibration_error", key=reply.key, error=reply.error)
            attempt += 1
            if attempt in (1, 5) or attempt % 30 == 0:
                node.log.warning("waiting_for_calibration", key=self.key, attempt=attempt)
            node.wait(self._retry_s)

    def wait(self) -> Calibration | None:
        """The first calibration, as soon as there is one; None if the node stops first."""
        while not self._got.wait(0.1):
            if self._node.stopped:
                return None
        return self.value

    def wake(self) -> None:
        """The node's stop event wakes it."""

    def join(self, timeout: float) -> None:
        if self._thread.is_alive():
            self._thread.join(timeout)

    def abandon(self) -> None:
        """Nothing is queued."""


class _Stoppable(Protocol):
    def wake(self) -> None: ...
    def join(self, timeout: float) -> None: ...
    def abandon(self) -> None: ...


class Node:
    """One sarbot service: a zenoh session, its token, its stats, its subscriptions.

    Use as a context manager (``with Node("lidar", settings) as node: ... node.run()``);
    the session opens on entry (waiting for the router if need be) and always closes.
    ``scope="center"`` puts the token and stats under ``sar/center/`` instead of the robot;
    ``local=True`` opens an in-process session with no network (:func:`local_config`), on
    which the node's own publications reach its own subscriptions: for tests.
    """

    def __init__(self, service: str, settings: NodeSettings,
                 scope: Literal["robot", "center"] = "robot", local: bool = False) -> None:
        self.service = keys.check_id(service, "service name")
        self.settings = settings
        self.robot_id = settings.robot_id
        self.scope = scope
        self.local = local
        logs.setup(settings.log_level, settings.log_format)
        self.log = logs.get(service)
        self.metrics = Metrics()
        self._stop = threading.Event()
        self._session: zenoh.Session | None = None
        self._token: Any = None
        self._subs: list[Subscription[Any]] = []
        self._pubs: list[Publisher[Any]] = []
        self._queryables: list[Queryable | BatchQueryable] = []
        self._workers: list[_Stoppable] = []
        self._last_error: str | None = None
        self._started = time.time()
        self._closed = False
        self._old_handlers: dict[int, Any] = {}

    # --- lifecycle ---------------------------------------------------------------------

    @property
    def alive_key(self) -> str:
        if self.scope == "center":
            return keys.center_alive(self.service)
        return keys.alive(self.robot_id, self.service)

    @property
    def stats_key(self) -> str:
        if self.scope == "center":
            return keys.center_stats(self.service)
        return keys.stats(self.robot_id, self.service)

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("node is not open: use 'with Node(...) as node:'")
        return self._session

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    @property
    def uptime_s(self) -> float:
        return time.time() - self._started

    def __enter__(self) -> Self:
        self._install_signals()
        self._session = (zenoh.open(local_config()) if self.local
                         else open_session(self.settings, self._stop, self.log))
        if self._session is None:  # stopped while waiting for the router
            raise SystemExit(0)
        self._token = self.session.liveliness().declare_token(self.alive_key)
        self.queryable(self.stats_key, lambda q: self.stats())
        self.log.info("started", robot=self.robot_id, pid=os.getpid(),
                      connect="local" if self.local else self.settings.connect or "default",
                      mode=self.settings.mode)
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _install_signals(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old_handlers[sig] = signal.signal(sig, self._on_signal)

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.log.info("stopping", signal=signal.Signals(signum).name)
        self._stop.set()

    def stop(self) -> None:
        self._stop.set()

    def wait(self, seconds: float) -> bool:
        """Sleep up to ``seconds``; True as soon as the node is asked to stop."""
        return self._stop.wait(seconds)

    def run(self) -> int:
        """Block until SIGINT/SIGTERM (or :meth:`stop`); returns the exit code 0."""
        while not self._stop.wait(0.2):
            pass
        return 0

    def close(self) -> None:
        """Stop taking queries, let the threads finish what they hold, finish every query
        still queued, and close the session; idempotent, bounded in time."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        for q in self._queryables:
            try:
                q.undeclare()
            except zenoh.ZError as exc:
                self.log.warning("close_error", error=str(exc))
        for w in self._workers:
            w.wake()
        deadline = time.monotonic() + JOIN_TIMEOUT_S
        for w in self._workers:
            w.join(max(0.0, deadline - time.monotonic()))
        for w in self._workers:
            w.abandon()
        if self._session is not None:
            try:
                self._session.close()
            except zenoh.ZError as exc:
                self.log.warning("close_error", error=str(exc))
        for sig, old in self._old_handlers.items():
            signal.signal(sig, old)
        self.log.info("stopped", uptime_s=round(self.uptime_s, 1))

    # --- declarations ---------------------------------------------------------------------

    def _resolve(self, what: Topic[Any] | str) -> str:
        """A topic's key (on this robot unless the topic is bound to another), or a raw key."""
        if isinstance(what, Topic):
            return what.key(robot=self.robot_id) if "robot" in what.parts else what.key()
        return what

    @overload
    def publisher(self, what: Topic[M], kind: None = None, qos: QoS | None = None,
                  history: int = 0) -> Publisher[M]: ...

    @overload
    def publisher(self, what: str, kind: type[M], qos: QoS | None = None,
                  history: int = 0) -> Publisher[M]: ...

    def publisher(self, what: Topic[M] | str, kind: type[M] | None = None, qos: QoS | None = None,
                  history: int = 0) -> Publisher[M]:
        """A typed publisher on a topic (its kind and QoS) or, for tools that publish on
        arbitrary keys, a raw key with its kind. ``history > 0`` caches that many samples
        for late subscribers (``history="all"`` subscriptions)."""
        key = self._resolve(what)
        if isinstance(what, Topic):
            kind, qos = what.kind, qos or what.qos
        if kind is None:
            raise TypeError(f"publisher on {key!r}: give the message kind")
        pub = Publisher(self, key, kind, qos or "sensor", history)
        self._pubs.append(pub)
        return pub

    def subscribe(
        self, what: Topic[Any] | str, kind: type[Message] | None = None, *,
        policy: Policy = "latest", publish: Publisher[Any] | Sequence[Publisher[Any]] = (),
        depth: int = 1, executor: Serial | None = None, history: History = "none",
        history_timeout_s: float = 10.0, raw: bool = False,
    ) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
        """Decorator: call the handler with each decoded sample of a topic (or raw key);
        ``keys.LIDAR3D_POINTS.bind(lidar="*")`` subscribes to every LiDAR of the robot.

        The kind comes from the topic, ``kind`` or the handler's first parameter
        annotation. A handler may take ``(msg)`` or ``(msg, key)``; what it returns (a
        message or a tuple of them) goes to the publisher of its kind in ``publish``.
        ``executor`` (:meth:`serial`) runs it one at a time with the others given the same;
        ``history`` and ``raw``: see :class:`Subscription`.
        """
        key = self._resolve(what)
        outputs = (publish,) if isinstance(publish, Publisher) else tuple(publish)

        def decorate(handler: Callable[..., Any]) -> Callable[..., Any]:
            cls = what.kind if isinstance(what, Topic) else kind or _first_param_kind(handler)
            sub = Subscription(self, key, cls, policy, handler, outputs, depth, executor,
                               history, history_timeout_s, raw)
            self._subs.append(sub)
            self._workers.append(sub)
            return handler

        return decorate

    def serial(self) -> Serial:
        """A one-at-a-time executor for handlers and timers that share state."""
        return Serial()

    def timer(self, period_s: float, callback: Callable[[], None], *, name: str = "timer",
              executor: Serial | None = None) -> Timer:
        """Call ``callback()`` every ``period_s`` on a runtime thread, until the node stops."""
        t = Timer(self, name, period_s, callback, executor)
        self._workers.append(t)
        return t

    def query_pool(self, name: str, threads: int) -> QueryPool:
        """``threads`` threads shared by the queryables declared with ``pool=`` this."""
        pool = QueryPool(self, name, threads)
        self._workers.append(pool)
        return pool

    def queryable(self, key: str, handler: Callable[[IncomingQuery], Reply],
                  complete: bool = True, pool: QueryPool | None = None) -> Queryable:
        """Answer queries on ``key`` from a worker thread (its own, or ``pool``'s).

        The handler returns the reply (on the queryable's key, or the asked one for a
        wildcard queryable) or replies itself; raise QueryError for an error reply.
        """
        q = Queryable(self, key, handler, complete, pool or self.query_pool(f"q:{key}", 1))
        self._queryables.append(q)
        return q

    def batch_queryable(self, key: str, handler: Callable[[list[IncomingQuery]], None], *,
                        max_batch: int, window_s: float = 0.0,
                        executor: Serial | None = None) -> BatchQueryable:
        """Answer the queries on ``key`` in batches: ``handler(queries)`` replies to each
        (typically after committing their work in one go); see :class:`BatchQueryable`."""
        q = BatchQueryable(self, key, handler, max_batch, window_s, executor)
        self._queryables.append(q)
        self._workers.append(q)
        return q

    def calibration(self, retry_s: float, *, follow: bool = False,
                    on_update: Callable[[Calibration], None] | None = None,
                    executor: Serial | None = None) -> Calibrations:
        """The robot's calibration, asked for until answered (and followed with ``follow``);
        ``.wait()`` blocks until the first, ``.value`` is the latest."""
        c = Calibrations(self, retry_s, follow, on_update, executor)
        self._workers.append(c)
        return c

    def watch_liveliness(self, keyexpr: str, callback: Callable[[str, bool], None],
                         history: bool = True) -> None:
        """``callback(key, alive)`` for every token appearing (True) or vanishing (False)."""
        self._workers.append(_LivelinessWatch(self, keyexpr, callback, history))

    def get(self, selector: str, expect: type[Message] | None = None,
            payload: Message | bytes | None = None, timeout: float = 5.0) -> list[GetReply]:
        return get(self.session, selector, expect, payload, timeout)

    # --- health ----------------------------------------------------------------------------

    def timing(self, name: str, ms: float) -> None:
        """Record a duration (e.g. a pipeline stage); stats report its p50 and p99."""
        self.metrics.timing(name, ms)

    def count(self, name: str, n: float = 1) -> None:
        self.metrics.count(name, n)

    def header(self, stamp: float, frame_id: str = "base", seq: int = 0) -> Header:
        return Header(stamp=stamp, frame_id=frame_id, seq=seq, robot_id=self.robot_id)

    def stats(self) -> ServiceStats:
        return ServiceStats(
            header=self.header(time.time(), frame_id=self.service),
            service=self.service, pid=os.getpid(), uptime_s=self.uptime_s,
            subscriptions=[s.stats() for s in self._subs],
            publications=[p.stats() for p in self._pubs],
            queries_served=sum(q.served for q in self._queryables),
            query_errors=sum(q.errors for q in self._queryables),
            last_error=self._last_error, extra=self.metrics.extra(),
        )


def _first_param_kind(handler: Callable[..., Any]) -> type[Message]:
    hints = typing.get_type_hints(handler)
    params = list(inspect.signature(handler).parameters)
    cls = hints.get(params[0]) if params else None
    if not (isinstance(cls, type) and issubclass(cls, Message)):
        raise TypeError(f"{handler.__name__}: annotate the first parameter with a message kind")
    return cls


def iter_samples(session: zenoh.Session, keyexpr: str, stop: threading.Event,
                 depth: int = 1024) -> Iterator[Incoming]:
    """Raw samples of ``keyexpr`` (for tools like echo/hz/record), ring-buffered, until stop."""
    ring: deque[Incoming] = deque(maxlen=depth)
    cond = threading.Condition()

    def on_sample(s: zenoh.Sample) -> None:
        with cond:
            ring.append(Incoming(str(s.key_expr), s.payload.to_bytes(), str(s.encoding), time.time()))
            cond.notify()

    sub = session.declare_subscriber(keyexpr, on_sample)
    try:
        while not stop.is_set():
            with cond:
                if not ring:
                    cond.wait(0.1)
                items = list(ring)
                ring.clear()
            yield from items
    finally:
        sub.undeclare()
