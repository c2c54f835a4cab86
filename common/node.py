"""The service runtime on top of zenoh (DESIGN §5).

A service declares what it consumes and produces; the runtime decodes, validates, calls
the handler on a worker thread, and publishes. Rules enforced here, each from a measured
zenoh pitfall (``ZENOH-NOTES.md``):

- zenoh callbacks only copy the payload into a per-subscription queue; a worker thread
  decodes and calls the handler (a blocked callback stalls the whole session);
- ``latest`` subscriptions keep a ring of 1–2 samples and count what they drop; ``all``
  subscriptions are FIFO, fed by publishers declared with congestion control BLOCK;
- fleet-wide ``get``s use consolidation NONE so no reply is merged away;
- every service holds a liveliness token and answers a stats query;
- the session is always closed (an open one hangs the interpreter at exit), on
  SIGINT/SIGTERM too, within 2 s;
- a service starts in any order (it retries until its router answers) and survives a
  router restart (zenoh reconnects; the retry period is tuned in :mod:`common.config`).
"""

from __future__ import annotations

import inspect
import json
import os
import queue
import signal
import threading
import time
import typing
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from types import FrameType, TracebackType
from typing import Any, Generic, Literal, Self, TypeVar

import numpy as np
import zenoh
import zenoh.ext

from common import keys
from common import log as logs
from common.codec import DecodeError, decode, encode, encoding_of, kind_from_encoding
from common.config import NodeSettings
from common.messages import (
    Header,
    Message,
    PublicationStats,
    ServiceStats,
    SubscriptionStats,
)

M = TypeVar("M", bound=Message)
Policy = Literal["latest", "all"]
QoS = Literal["sensor", "events"]

#: How long close() waits for a handler that is still running (a vision frame takes up to
#: ~1 s on a loaded 2-core machine); the whole shutdown must fit in 2 s.
JOIN_TIMEOUT_S = 1.5
#: Samples an ``all`` subscription may hold before it starts counting drops.
MAX_BACKLOG = 100_000


class QueryError(Exception):
    """Raise in a query handler to answer with an error reply saying what is wrong."""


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


class Publisher(Generic[M]):
    """A typed publisher: ``sensor`` QoS drops under congestion and is express; ``events``
    blocks and is reliable, so nothing is lost silently."""

    def __init__(self, node: Node, key: str, kind: type[M], qos: QoS, history: int = 0) -> None:
        if "*" in key or "$" in key:
            raise keys.InvalidKey(f"cannot publish on a wildcard key {key!r}")
        self.key, self.kind, self.qos = key, kind, qos
        self._node = node
        sensor = qos == "sensor"
        options: dict[str, Any] = {
            "encoding": zenoh.Encoding(encoding_of(kind)),
            "congestion_control": zenoh.CongestionControl.DROP if sensor else zenoh.CongestionControl.BLOCK,
            "express": sensor,
            "reliability": zenoh.Reliability.BEST_EFFORT if sensor else zenoh.Reliability.RELIABLE,
            "priority": zenoh.Priority.DATA if sensor else zenoh.Priority.DATA_HIGH,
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
    """A queue fed from zenoh callbacks and drained by one thread (never in the callback).

    Items sit in a deque (bounded for ``latest``); a C-level ``SimpleQueue`` only wakes the
    thread. Measured: a ``threading.Condition`` hand-off per sample halved the rate a typed
    subscriber sustained at 2 MiB, this one does not.
    """

    def __init__(self, name: str, node: Node, depth: int | None) -> None:
        self.name = name
        self._node = node
        self._queue: deque[Any] = deque(maxlen=depth)
        self._depth = depth
        self._wake: queue.SimpleQueue[None] = queue.SimpleQueue()
        self.received = 0
        self.dropped = 0
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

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
        self._wake.put(None)

    def join(self, timeout: float) -> None:
        if self._thread.is_alive():
            self._thread.join(timeout)

    def process(self, item: Any) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


class Subscription(_Worker, Generic[M]):
    """Typed subscription: bad samples are counted, logged once per burst, and dropped."""

    def __init__(self, node: Node, key: str, kind: type[M], policy: Policy,
                 handler: Callable[..., Any], publish: Publisher[Any] | None, depth: int) -> None:
        if policy not in ("latest", "all"):
            raise ValueError(f"policy must be 'latest' or 'all', not {policy!r}")
        super().__init__(f"sub:{key}", node, depth if policy == "latest" else None)
        self.key, self.kind, self.policy = key, kind, policy
        self._handler = handler
        self._wants_key = len(inspect.signature(handler).parameters) >= 2
        self._publish = publish
        self.decode_errors = 0
        self.handled = 0
        self.handler_errors = 0
        self.last_error: str | None = None
        self.window = Window()
        self._burst = logs.BurstLimiter()
        self._sub = node.session.declare_subscriber(key, self._on_sample)
        self.start()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # zenoh thread: only hand the sample over. The payload is copied out by the worker,
        # which keeps zenoh's receive thread free (measured: copying here cost ~25 % of the
        # rate at 2 MiB) and never copies a frame the ``latest`` ring drops anyway.
        if sample.kind == zenoh.SampleKind.PUT:
            self.push(sample)

    def _fail(self, what: str, key: str, reason: str) -> None:
        self.last_error = f"{what}: {reason}"
        self._node._last_error = f"{key}: {self.last_error}"
        ok, suppressed = self._burst.should_log()
        if ok:
            self._node.log.warning(what, key=key, reason=reason, suppressed=suppressed)

    def process(self, sample: zenoh.Sample) -> None:
        item = Incoming(str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding),
                        time.time())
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
            result = self._handler(msg, item.key) if self._wants_key else self._handler(msg)
            if result is not None and self._publish is not None:
                self._publish.put(result)
        except Exception as exc:  # a handler bug must not kill the service
            self.handler_errors += 1
            self._fail("handler_error", item.key, f"{type(exc).__name__}: {exc}")
        finally:
            self.handled += 1
            self.window.add((time.perf_counter() - t0) * 1e3)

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


@dataclass
class IncomingQuery:
    """A query handed to a handler on a worker thread."""

    key: str
    parameters: dict[str, str]
    payload: bytes | None
    encoding: str
    _query: zenoh.Query = field(repr=False)

    def param(self, name: str, default: str | None = None) -> str | None:
        return self.parameters.get(name, default)


Reply = Message | dict[str, Any] | list[Any] | bytes | str | None


class Queryable(_Worker):
    """A queryable whose handler runs on a worker thread; see :meth:`Node.queryable`."""

    def __init__(self, node: Node, key: str, handler: Callable[[IncomingQuery], Reply],
                 complete: bool, workers: int = 1) -> None:
        super().__init__(f"q:{key}", node, None)
        self.key = key
        self._handler = handler
        self.served = 0
        self.errors = 0
        self._q = node.session.declare_queryable(key, self._on_query, complete=complete)
        self.start()

    def _on_query(self, query: zenoh.Query) -> None:
        self.push(query)

    def process(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        try:
            payload = query.payload.to_bytes() if query.payload is not None else None
            incoming = IncomingQuery(
                key=key, parameters=dict(query.parameters), payload=payload,  # type: ignore[call-overload]
                encoding=str(query.encoding) if query.encoding is not None else "",
                _query=query,
            )
            result = self._handler(incoming)
            if result is not None:
                concrete = "*" not in self.key and "$" not in self.key
                reply_with(query, self.key if concrete else key, result)
            self.served += 1
        except QueryError as exc:
            self.errors += 1
            query.reply_err(json.dumps({"error": str(exc)}), encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as exc:
            self.errors += 1
            self._node._last_error = f"query {key}: {type(exc).__name__}: {exc}"
            self._node.log.error("query_error", key=key, error=f"{type(exc).__name__}: {exc}")
            query.reply_err(json.dumps({"error": f"internal error: {type(exc).__name__}"}),
                            encoding=zenoh.Encoding.APPLICATION_JSON)
        finally:
            query.drop()

    def undeclare(self) -> None:
        self._q.undeclare()


def reply_with(query: zenoh.Query, key: str, result: Reply) -> None:
    """Reply a typed message as msgpack, anything else as JSON (bytes as they are)."""
    if isinstance(result, Message):
        query.reply(key, encode(result), encoding=zenoh.Encoding(encoding_of(result)))
    elif isinstance(result, bytes):
        query.reply(key, result)
    else:
        query.reply(key, json.dumps(result, default=str), encoding=zenoh.Encoding.APPLICATION_JSON)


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


class Node:
    """One sarbot service: a zenoh session, its token, its stats, its subscriptions.

    Use as a context manager (``with Node("lidar", settings) as node: ... node.run()``);
    the session opens on entry (waiting for the router if need be) and always closes.
    ``scope="center"`` puts the token and stats under ``sar/center/`` instead of the robot.
    """

    def __init__(self, service: str, settings: NodeSettings,
                 scope: Literal["robot", "center"] = "robot") -> None:
        self.service = keys.check_id(service, "service name")
        self.settings = settings
        self.robot_id = settings.robot_id
        self.scope = scope
        logs.setup(settings.log_level, settings.log_format)
        self.log = logs.get(service)
        self._stop = threading.Event()
        self._session: zenoh.Session | None = None
        self._token: Any = None
        self._subs: list[Subscription[Any]] = []
        self._pubs: list[Publisher[Any]] = []
        self._queryables: list[Queryable] = []
        self._watches: list[_LivelinessWatch] = []
        self._timings: dict[str, Window] = {}
        self._counters: dict[str, float] = {}
        self._health_lock = threading.Lock()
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

    def __enter__(self) -> Self:
        self._install_signals()
        self._session = open_session(self.settings, self._stop, self.log)
        if self._session is None:  # stopped while waiting for the router
            raise SystemExit(0)
        self._token = self.session.liveliness().declare_token(self.alive_key)
        self._queryables.append(Queryable(self, self.stats_key, lambda q: self.stats(), True))
        self.log.info("started", robot=self.robot_id, pid=os.getpid(),
                      connect=self.settings.connect or "default", mode=self.settings.mode)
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
        """Undeclare everything and close the session; idempotent, bounded in time."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        workers: list[_Worker] = [*self._subs, *self._queryables, *self._watches]
        for w in workers:
            w.wake()
        deadline = time.monotonic() + JOIN_TIMEOUT_S
        for w in workers:
            w.join(max(0.0, deadline - time.monotonic()))
        if self._session is not None:
            try:
                self._session.close()
            except zenoh.ZError as exc:
                self.log.warning("close_error", error=str(exc))
        for sig, old in self._old_handlers.items():
            signal.signal(sig, old)
        self.log.info("stopped", uptime_s=round(time.time() - self._started, 1))

    # --- declarations ---------------------------------------------------------------------

    def publisher(self, key: str, kind: type[M], qos: QoS = "sensor", history: int = 0) -> Publisher[M]:
        """A typed publisher; ``history > 0`` caches that many samples for late subscribers."""
        pub = Publisher(self, key, kind, qos, history)
        self._pubs.append(pub)
        return pub

    def subscribe(
        self, key: str, kind: type[M] | None = None, *, policy: Policy = "latest",
        publish: Publisher[Any] | None = None, depth: int = 1,
    ) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
        """Decorator: call the handler with each decoded sample on ``key``.

        The kind comes from ``kind`` or the handler's first parameter annotation. A handler
        may take ``(msg)`` or ``(msg, key)``; a non-None return value goes to ``publish``.
        """

        def decorate(handler: Callable[..., Any]) -> Callable[..., Any]:
            cls = kind or _first_param_kind(handler)
            self._subs.append(Subscription(self, key, cls, policy, handler, publish, depth))
            return handler

        return decorate

    def queryable(self, key: str, handler: Callable[[IncomingQuery], Reply],
                  complete: bool = True) -> Queryable:
        """Answer queries on ``key`` from a worker thread; raise QueryError for error replies."""
        q = Queryable(self, key, handler, complete)
        self._queryables.append(q)
        return q

    def watch_liveliness(self, keyexpr: str, callback: Callable[[str, bool], None],
                         history: bool = True) -> None:
        """``callback(key, alive)`` for every token appearing (True) or vanishing (False)."""
        self._watches.append(_LivelinessWatch(self, keyexpr, callback, history))

    def get(self, selector: str, expect: type[Message] | None = None,
            payload: Message | bytes | None = None, timeout: float = 5.0) -> list[GetReply]:
        return get(self.session, selector, expect, payload, timeout)

    # --- health ----------------------------------------------------------------------------

    def timing(self, name: str, ms: float) -> None:
        """Record a duration (e.g. a pipeline stage); stats report its p50 and p99."""
        with self._health_lock:
            self._timings.setdefault(name, Window()).add(ms)

    def count(self, name: str, n: float = 1) -> None:
        with self._health_lock:
            self._counters[name] = self._counters.get(name, 0) + n

    def header(self, stamp: float, frame_id: str = "base", seq: int = 0) -> Header:
        return Header(stamp=stamp, frame_id=frame_id, seq=seq, robot_id=self.robot_id)

    def stats(self) -> ServiceStats:
        with self._health_lock:
            extra = dict(self._counters)
            windows = list(self._timings.items())
        for name, w in windows:
            p50, p99 = w.quantiles()
            extra[f"{name}_p50"] = p50
            extra[f"{name}_p99"] = p99
        return ServiceStats(
            header=self.header(time.time(), frame_id=self.service),
            service=self.service, pid=os.getpid(), uptime_s=time.time() - self._started,
            subscriptions=[s.stats() for s in self._subs],
            publications=[p.stats() for p in self._pubs],
            queries_served=sum(q.served for q in self._queryables),
            query_errors=sum(q.errors for q in self._queryables),
            last_error=self._last_error, extra=extra,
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
