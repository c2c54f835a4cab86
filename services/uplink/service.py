"""The robot's uplink: reports → on-disk outbox → the center, until each one is acked.

Flow: the subscription's zenoh callback only queues the payload; the writer thread
validates it as a ``Report``, commits it to the outbox (batched, fsynced) and only then
hands it to the senders. Each sender delivers one report at a time with a ``get`` on
``sar/center/ingest`` (payload = the report's bytes as received, consolidation NONE) and
the report counts as delivered only on an ``IngestAck`` for its id, which the center sends
after its own commit. ``max_in_flight`` senders pipeline deliveries.

Failures: no reply at all (center or link down, timeout) backs off the whole link
exponentially up to ``backoff_max_s`` and sends one probe at a time meanwhile; the
center's liveliness token reappearing ends the backoff at once. An error reply (the
center refused the report or could not store it) retries that report alone, with its own
capped backoff. Nothing is ever given up.

Reports published while the uplink was down are fetched from the caching publishers
(``zenoh.ext`` advanced publishers, fusion's reports): the subscription is the runtime's
history-keeping one (``history="all"``, :class:`common.node.Subscription`), which takes
every report a caching publisher holds once its live subscription is in place, and
recovers reports lost later on from the publishers' heartbeats. Between the live
subscription and the caches every report is seen at least once; report ids already in the
outbox are ignored, so none is taken twice.
"""

from __future__ import annotations

import heapq
import threading
import time
from collections import deque
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Literal

import zenoh
from pydantic import Field

from common import keys
from common import log as logs
from common.codec import DecodeError, decode
from common.config import NodeSettings
from common.messages import IngestAck, Report
from common.node import GetReply, Incoming, Node
from services.uplink.outbox import Outbox

#: Payloads up to this size stay in memory for delivery; larger ones are read back.
KEEP_IN_MEMORY = 64 * 1024


class UplinkSettings(NodeSettings):
    """Settings of the uplink (``services.uplink`` section of a config file)."""

    outbox_path: Path | None = Field(
        default=None, description="outbox SQLite file (default .sarbot/outbox-<robot>.db)")
    synchronous: Literal["NORMAL", "FULL"] = Field(
        default="FULL", description="FULL: a taken report survives power loss; NORMAL: a crash")
    ack_timeout_s: float = Field(default=5.0, gt=0, description="wait this long for an ack")
    max_in_flight: int = Field(default=64, ge=1, le=256, description="deliveries in parallel")
    backoff_initial_s: float = Field(default=0.2, gt=0, description="first retry delay")
    backoff_max_s: float = Field(default=5.0, gt=0, description="longest retry delay")
    keep_delivered_s: float = Field(
        default=7 * 86400.0, ge=0, description="remember delivered report ids this long")
    history: bool = Field(
        default=True, description="fetch reports missed while down from caching publishers")
    history_timeout_s: float = Field(
        default=10.0, gt=0, description="wait this long for a publisher's cache to answer")

    def outbox(self) -> Path:
        return self.outbox_path or Path(f".sarbot/outbox-{self.robot_id}.db")


class Backoff:
    """Exponential delay, doubled on each failure up to a cap, reset on success."""

    def __init__(self, initial: float, cap: float) -> None:
        self.initial, self.cap = initial, max(cap, initial)
        self.failures = 0

    def fail(self) -> float:
        delay = min(self.cap, self.initial * 2.0 ** min(self.failures, 60))
        self.failures += 1
        return delay

    def reset(self) -> None:
        self.failures = 0


class _Item:
    """One report waiting to be sent; ``payload`` None means read it from the outbox."""

    __slots__ = ("seq", "report_id", "payload", "backoff")

    def __init__(self, seq: int, report_id: str, payload: bytes | None, backoff: Backoff) -> None:
        self.seq, self.report_id, self.payload, self.backoff = seq, report_id, payload, backoff


class _Backlog(Mapping[str, float]):
    """``outbox_pending`` for the stats: reports taken but not acked yet (queued to store,
    waiting, refused for now, or in flight), read live at each stats query."""

    def __init__(self, uplink: Uplink) -> None:
        self._uplink = uplink

    def __getitem__(self, name: str) -> float:
        if name != "outbox_pending":
            raise KeyError(name)
        u = self._uplink
        return float(len(u._incoming) + len(u._ready) + len(u._later) + u._in_flight)

    def __iter__(self) -> Iterator[str]:
        return iter(("outbox_pending",))

    def __len__(self) -> int:
        return 1


class Uplink:
    """Subscription, writer and senders on a node's session; :meth:`close` stops them."""

    def __init__(self, node: Node, outbox: Outbox, settings: UplinkSettings) -> None:
        self.node, self.outbox, self.settings = node, outbox, settings
        self.log = node.log
        self._stop = threading.Event()
        self._closing = False
        self._cond = threading.Condition()
        # writer inputs
        self._incoming: deque[bytes] = deque()
        self._acked: list[int] = []
        self._failed: list[tuple[int, str]] = []
        # sender inputs
        self._ready: deque[_Item] = deque()
        self._later: list[tuple[float, int, _Item]] = []  # heap of reports refused for now
        self._link = Backoff(settings.backoff_initial_s, settings.backoff_max_s)
        self._link_retry_at = 0.0
        self._probing = False
        self._in_flight = 0
        self._burst = logs.BurstLimiter()
        for seq, report_id in outbox.pending_seqs():
            self._ready.append(self._item(seq, report_id, None))
        if self._ready:
            self.log.info("resuming", pending=len(self._ready))
        node.metrics.include(_Backlog(self))
        self._writer = threading.Thread(target=self._write_loop, name="uplink-writer")
        # Senders may be waiting on an ack at shutdown: they are not waited for (the report
        # stays pending and is sent again on the next start; the center deduplicates).
        self._senders = [threading.Thread(target=self._send_loop, name=f"uplink-send-{i}",
                                          daemon=True) for i in range(settings.max_in_flight)]
        for t in (self._writer, *self._senders):
            t.start()
        node.subscribe(keys.REPORT.bind(kind="*"), policy="all", raw=True,
                       history="all" if settings.history else "lost",
                       history_timeout_s=settings.history_timeout_s)(self._on_report)
        node.watch_liveliness(keys.center_alive("center"), self._on_center, history=True)

    def _item(self, seq: int, report_id: str, payload: bytes | None) -> _Item:
        keep = payload if payload is not None and len(payload) <= KEEP_IN_MEMORY else None
        return _Item(seq, report_id, keep,
                     Backoff(self.settings.backoff_initial_s, self.settings.backoff_max_s))

    def close(self) -> None:
        """Stop the senders, and commit what was taken and what was acked."""
        with self._cond:
            self._stop.set()
            self._cond.notify_all()
        deadline = time.monotonic() + 0.5
        for t in self._senders:
            t.join(max(0.0, deadline - time.monotonic()))
        with self._cond:
            self._closing = True  # the writer commits the last acks, then returns
            self._cond.notify_all()
        self._writer.join(10.0)

    # --- taking reports -------------------------------------------------------------

    def _on_report(self, sample: Incoming) -> None:
        """A report as published (live or from a cache): the writer validates and stores it."""
        with self._cond:
            self._incoming.append(sample.payload)
            self._cond.notify_all()

    def _write_loop(self) -> None:
        """The only writer of the outbox: new reports first, then delivery outcomes."""
        last_prune = 0.0
        while True:
            with self._cond:
                while not (self._incoming or self._acked or self._failed or self._closing):
                    self._cond.wait(1.0)
                    if time.monotonic() - last_prune > 60:
                        break
                incoming = [self._incoming.popleft() for _ in range(len(self._incoming))]
                acked, self._acked = self._acked, []
                failed, self._failed = self._failed, []
                stopping = self._closing
            if incoming:
                self._store(incoming)
            if acked or failed:
                self.outbox.settle(acked, failed)
                self.node.count("delivered", len(acked))
            if time.monotonic() - last_prune > 60:
                last_prune = time.monotonic()
                if n := self.outbox.prune(self.settings.keep_delivered_s):
                    self.log.info("pruned", delivered=n)
            if stopping:
                return

    def _store(self, payloads: list[bytes]) -> None:
        items = []
        for payload in payloads:
            try:
                report = decode(payload, Report)
            except DecodeError as exc:
                self.node.count("decode_errors")
                ok, suppressed = self._burst.should_log()
                if ok:
                    self.log.warning("decode_error", reason=exc.reason, suppressed=suppressed)
                continue
            if report.header.robot_id != self.settings.robot_id:
                self.node.count("foreign_reports")
            items.append((report.report_id, report.kind, payload))
        new = self.outbox.add(items)
        self.node.count("received", len(payloads))
        self.node.count("stored", len(new))
        with self._cond:
            self._ready.extend(self._item(e.seq, e.report_id, e.payload) for e in new)
            self._cond.notify_all()

    # --- delivering -----------------------------------------------------------------

    def _on_center(self, key: str, alive: bool) -> None:
        if alive:
            with self._cond:
                self._link.reset()
                self._link_retry_at = 0.0
                self._cond.notify_all()

    def _next(self) -> tuple[_Item, bool] | None:
        """The next report to send and whether it is a link probe; None when stopping."""
        with self._cond:
            while not self._stop.is_set():
                now = time.monotonic()
                if self._later and self._later[0][0] <= now:
                    self._ready.appendleft(heapq.heappop(self._later)[2])
                wait = 1.0
                link_down = self._link.failures > 0
                if link_down and (self._probing or now < self._link_retry_at):
                    wait = max(0.0, self._link_retry_at - now) if not self._probing else 1.0
                elif self._ready:
                    self._probing = link_down
                    self._in_flight += 1
                    return self._ready.popleft(), link_down
                if self._later:
                    wait = min(wait, max(0.0, self._later[0][0] - now))
                self._cond.wait(wait)
            return None

    def _send_loop(self) -> None:
        while (job := self._next()) is not None:
            item, probe = job
            outcome = self._deliver(item)
            with self._cond:
                self._in_flight -= 1
                if probe:
                    self._probing = False
                if outcome is None:  # acked
                    self._link.reset()
                    self._acked.append(item.seq)
                elif outcome[0] == "link":
                    if self._link.failures == 0 or probe:
                        self._link_retry_at = time.monotonic() + self._link.fail()
                    self._ready.appendleft(item)
                    self._failed.append((item.seq, outcome[1]))
                    self.node.count("link_failures")
                else:  # the center answered, but not with an ack: retry this one later
                    self._link.reset()
                    self._failed.append((item.seq, outcome[1]))
                    due = time.monotonic() + item.backoff.fail()
                    heapq.heappush(self._later, (due, item.seq, item))
                    self.node.count("refused")
                self._cond.notify_all()
            if outcome is not None:
                ok, suppressed = self._burst.should_log()
                if ok:
                    self.log.warning("delivery_failed", report_id=item.report_id, why=outcome[0],
                                     error=outcome[1], suppressed=suppressed)

    def _deliver(self, item: _Item) -> tuple[str, str] | None:
        """None when acked; ("link", why) when nobody answered; ("refused", why) otherwise."""
        payload = item.payload if item.payload is not None else self.outbox.payload(item.seq)
        if payload is None:  # pruned meanwhile: nothing left to send
            return None
        try:
            replies = self.node.get(keys.center_ingest(self.settings.robot_id), IngestAck, payload,
                                    timeout=self.settings.ack_timeout_s)
        except zenoh.ZError as exc:
            return "link", f"get failed: {exc}"
        return _judge(replies, item.report_id)


def _judge(replies: list[GetReply], report_id: str) -> tuple[str, str] | None:
    """Delivered if any reply is an ack that the center stored this very report."""
    errors = []
    for r in replies:
        ack = r.value
        if isinstance(ack, IngestAck) and ack.report_id == report_id and ack.stored:
            return None
        errors.append(r.error or f"unexpected reply {type(ack).__name__} for {report_id}")
    if not errors:
        return "link", "no reply (center unreachable or timed out)"
    return "refused", "; ".join(errors)[:500]


def main(argv: list[str] | None = None) -> int:
    settings = UplinkSettings.load(argv, service="uplink", prog="sarbot run uplink")
    outbox = Outbox(settings.outbox(), settings.synchronous)
    try:
        with Node("uplink", settings) as node:
            uplink = Uplink(node, outbox, settings)
            node.log.info("uplink_ready", outbox=str(settings.outbox()), **outbox.counts())
            try:
                return node.run()
            finally:
                uplink.close()
    finally:
        outbox.close()
