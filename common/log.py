"""Structured log lines: ``time level service event key=value ...`` or one JSON object a line."""

from __future__ import annotations

import json
import logging
import sys
import time
from typing import Any


class _Formatter(logging.Formatter):
    def __init__(self, fmt: str) -> None:
        super().__init__()
        self.json = fmt == "json"

    def format(self, record: logging.LogRecord) -> str:
        fields: dict[str, Any] = getattr(record, "fields", {})
        ts = time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(record.created))
        ts += f".{int(record.msecs):03d}"
        if self.json:
            return json.dumps(
                {"ts": ts, "level": record.levelname.lower(), "service": record.name,
                 "event": record.getMessage(), **fields},
                default=str,
            )
        kv = " ".join(f"{k}={_fmt(v)}" for k, v in fields.items())
        line = f"{ts} {record.levelname:<7} {record.name} {record.getMessage()}"
        return f"{line} {kv}" if kv else line


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    s = str(v)
    return json.dumps(s) if (" " in s or not s) else s


class Logger:
    """A named logger whose calls take an event name and key=value fields."""

    def __init__(self, name: str) -> None:
        self._log = logging.getLogger(name)

    def _emit(self, level: int, event: str, fields: dict[str, Any]) -> None:
        if self._log.isEnabledFor(level):
            self._log.log(level, event, extra={"fields": fields})

    def debug(self, event: str, **fields: Any) -> None:
        self._emit(logging.DEBUG, event, fields)

    def info(self, event: str, **fields: Any) -> None:
        self._emit(logging.INFO, event, fields)

    def warning(self, event: str, **fields: Any) -> None:
        self._emit(logging.WARNING, event, fields)

    def error(self, event: str, **fields: Any) -> None:
        self._emit(logging.ERROR, event, fields)


def setup(level: str = "INFO", fmt: str = "text") -> None:
    """Send all sarbot log lines to stderr in the chosen format (idempotent)."""
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_sarbot", False):
            root.removeHandler(h)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Formatter(fmt))
    handler._sarbot = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(level.upper())


def get(name: str) -> Logger:
    return Logger(name)


class BurstLimiter:
    """Logs the first event of a burst and then at most one summary per ``period`` seconds."""

    def __init__(self, period: float = 5.0) -> None:
        self.period = period
        self._last = -1e18
        self._suppressed = 0

    def should_log(self) -> tuple[bool, int]:
        """(log now?, how many were suppressed since the last logged one)."""
        now = time.monotonic()
        if now - self._last >= self.period:
            n, self._suppressed, self._last = self._suppressed, 0, now
            return True, n
        self._suppressed += 1
        return False, 0
