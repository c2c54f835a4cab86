"""SQLite as the center's store and the uplink's outbox use it: WAL, one writer, readers
per thread, so queries never wait for a commit."""

from __future__ import annotations

import sqlite3
import threading
from pathlib import Path
from typing import Literal

Synchronous = Literal["NORMAL", "FULL"]


class Database:
    """One writer connection (``synchronous`` as given) and a read-only connection per
    reading thread, all closed together."""

    def __init__(self, path: str | Path, synchronous: Synchronous = "FULL") -> None:
        if synchronous not in ("NORMAL", "FULL"):
            raise ValueError(f"synchronous must be NORMAL or FULL, not {synchronous!r}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.writer = self._open()
        self.writer.execute("PRAGMA journal_mode=WAL")
        self.writer.execute(f"PRAGMA synchronous={synchronous}")
        self._local = threading.local()
        self._readers: list[sqlite3.Connection] = []
        self._lock = threading.Lock()

    def _open(self) -> sqlite3.Connection:
        return sqlite3.connect(self.path, isolation_level=None, check_same_thread=False,
                               timeout=30.0)

    def reader(self) -> sqlite3.Connection:
        """This thread's read-only connection (opened on first use)."""
        conn: sqlite3.Connection | None = getattr(self._local, "conn", None)
        if conn is None:
            conn = self._open()
            conn.execute("PRAGMA query_only=1")
            self._local.conn = conn
            with self._lock:
                self._readers.append(conn)
        return conn

    def close(self) -> None:
        """Close the readers, then the writer (whose close checkpoints the WAL)."""
        with self._lock:
            for conn in self._readers:
                conn.close()
            self._readers.clear()
        self.writer.close()
