"""The robot's outbox: every report on disk before anything else, until the center acks it.

SQLite in WAL mode with ``synchronous=FULL`` by default: a report the uplink has taken
survives not only a crash of the uplink but a flat battery (the likeliest way a rescue
robot goes down). One writer connection (the uplink's writer thread) commits in batches,
so the fsync is paid per batch. Delivered rows are kept for ``keep_delivered_s`` so that a
report seen again (a publisher's cache replayed after a restart) is recognised and not
sent twice; the center is idempotent anyway.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from common.sqlite import Database

_SCHEMA = """
CREATE TABLE IF NOT EXISTS outbox (
    seq INTEGER PRIMARY KEY,
    report_id TEXT NOT NULL UNIQUE,
    kind TEXT NOT NULL,
    received REAL NOT NULL,
    payload BLOB NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0,
    last_error TEXT,
    delivered REAL
);
CREATE INDEX IF NOT EXISTS outbox_pending ON outbox (seq) WHERE delivered IS NULL;
CREATE INDEX IF NOT EXISTS outbox_delivered ON outbox (delivered) WHERE delivered IS NOT NULL;
"""


@dataclass(frozen=True)
class Entry:
    """A newly stored report: ``payload`` is the encoded Report exactly as it was received."""

    seq: int
    report_id: str
    payload: bytes


class Outbox:
    """The on-disk queue; writes from one thread, :meth:`payload` from any thread."""

    def __init__(self, path: str | Path, synchronous: Literal["NORMAL", "FULL"] = "FULL") -> None:
        self._db = Database(path, synchronous)
        self.path = self._db.path
        self._w = self._db.writer
        self._w.executescript(_SCHEMA)
        self._lock = threading.Lock()

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def _tx(self, fn: Any, *args: Any) -> Any:
        with self._lock:
            self._w.execute("BEGIN IMMEDIATE")
            try:
                out = fn(*args)
                self._w.execute("COMMIT")
            except BaseException:
                if self._w.in_transaction:
                    self._w.execute("ROLLBACK")
                raise
            return out

    def add(self, items: Sequence[tuple[str, str, bytes]], now: float | None = None) -> list[Entry]:
        """Store ``(report_id, kind, payload)`` items in one commit; returns the new ones
        (a report id already in the outbox, delivered or not, is not added again)."""
        t = time.time() if now is None else now

        def run() -> list[Entry]:
            new = []
            for report_id, kind, payload in items:
                cur = self._w.execute(
                    "INSERT OR IGNORE INTO outbox (report_id, kind, received, payload) "
                    "VALUES (?, ?, ?, ?)", (report_id, kind, t, payload))
                if cur.rowcount == 1:
                    new.append(Entry(int(cur.lastrowid or 0), report_id, payload))
            return new

        result: list[Entry] = self._tx(run)
        return result

    def settle(self, delivered: Iterable[int], failed: Iterable[tuple[int, str]],
               now: float | None = None) -> None:
        """Record acknowledged deliveries and failed attempts in one commit."""
        t = time.time() if now is None else now
        done = [(t, seq) for seq in delivered]
        errors = [(err[:500], seq) for seq, err in failed]

        def run() -> None:
            self._w.executemany("UPDATE outbox SET delivered = ?, attempts = attempts + 1 "
                                "WHERE seq = ? AND delivered IS NULL", done)
            self._w.executemany("UPDATE outbox SET attempts = attempts + 1, last_error = ? "
                                "WHERE seq = ?", errors)

        self._tx(run)

    def prune(self, keep_s: float, now: float | None = None) -> int:
        """Forget delivered reports older than ``keep_s``; returns how many."""
        t = time.time() if now is None else now
        n: int = self._tx(lambda: self._w.execute(
            "DELETE FROM outbox WHERE delivered IS NOT NULL AND delivered < ?", (t - keep_s,)
        ).rowcount)
        return n

    def pending_seqs(self) -> list[tuple[int, str]]:
        """(seq, report_id) of undelivered reports, oldest first, without their payloads."""
        return list(self._reader().execute(
            "SELECT seq, report_id FROM outbox INDEXED BY outbox_pending "
            "WHERE delivered IS NULL ORDER BY seq"))

    def payload(self, seq: int) -> bytes | None:
        row = self._reader().execute("SELECT payload FROM outbox WHERE seq = ?", (seq,)).fetchone()
        return None if row is None else bytes(row[0])

    def counts(self) -> dict[str, Any]:
        """Pending and delivered counts, and what is known about the oldest pending one."""
        return counts(self._reader())

    def _reader(self) -> sqlite3.Connection:
        return self._db.reader()


def counts(conn: sqlite3.Connection, now: float | None = None) -> dict[str, Any]:
    """Outbox figures from any connection (``sarbot outbox`` opens the file itself)."""
    t = time.time() if now is None else now
    pending, oldest, max_attempts = conn.execute(
        "SELECT count(*), min(received), max(attempts) FROM outbox INDEXED BY outbox_pending "
        "WHERE delivered IS NULL").fetchone()
    delivered, last = conn.execute(
        "SELECT count(*), max(delivered) FROM outbox WHERE delivered IS NOT NULL").fetchone()
    err = conn.execute(
        "SELECT last_error FROM outbox WHERE delivered IS NULL AND last_error IS NOT NULL "
        "ORDER BY seq DESC LIMIT 1").fetchone()
    return {
        "pending": pending,
        "delivered": delivered,
        "oldest_pending_age_s": None if oldest is None else round(t - oldest, 3),
        "max_attempts": max_attempts or 0,
        "last_delivered": last,
        "last_error": err[0] if err else None,
    }
