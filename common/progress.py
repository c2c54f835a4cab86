"""Progress of a long command on stderr (``sarbot models install``, ``sarbot eval``).

One helper so every command shows it the same way: on a terminal one line rewritten in
place, throttled; otherwise (logs, CI) a line at each tenth of the work and at stage
changes, so a pipe is not flooded. stdout stays the command's result alone.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import TextIO, TypeVar

T = TypeVar("T")

#: Least seconds between two rewrites of the terminal line.
MIN_INTERVAL_S = 0.2


class Progress:
    """Counts steps of ``what`` (``total`` when known) and numbered stages."""

    def __init__(self, what: str, total: int | None = None, stream: TextIO | None = None) -> None:
        self.what = what
        self.total = total
        self.done = 0
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self._started = time.monotonic()
        self._shown = 0.0
        self._tenth = -1

    def _emit(self, text: str, final: bool = False) -> None:
        line = f"{self.what}: {text}"
        if self.tty:
            self.stream.write(f"\r\x1b[K{line}" + ("\n" if final else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def stage(self, index: int, count: int, name: str) -> None:
        """Stage ``index`` of ``count`` begins (a step of unknown length: download, convert)."""
        self._emit(f"[{index}/{count}] {name}", final=not self.tty)

    def advance(self, n: int = 1, note: str = "") -> None:
        """``n`` more steps done."""
        self.done += n
        now = time.monotonic()
        if self.total:
            tenth = min(10, self.done * 10 // self.total)
            if self.tty and now - self._shown < MIN_INTERVAL_S and self.done < self.total:
                return
            if not self.tty and tenth == self._tenth:
                return
            self._tenth = tenth
            text = f"{self.done}/{self.total} ({100 * self.done / self.total:.0f} %)"
        else:
            if now - self._shown < (MIN_INTERVAL_S if self.tty else 10.0):
                return
            text = f"{self.done}"
        self._shown = now
        self._emit(f"{text} {note}".rstrip())

    def finish(self, note: str = "") -> None:
        took = time.monotonic() - self._started
        count = f"{self.done} " if self.done else ""
        self._emit(f"done {count}in {took:.1f} s {note}".rstrip(), final=True)


def track(items: Iterable[T], what: str, total: int | None = None,
          stream: TextIO | None = None) -> Iterator[T]:
    """Yield ``items``, showing how many are done (``total`` defaults to ``len(items)``)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    progress = Progress(what, total, stream)
    for item in items:
        yield item
        progress.advance()
    progress.finish()
