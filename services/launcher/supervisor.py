"""Run a set of services as child processes: prefixed logs, restart with backoff, clean stop.

Plain process management, no zenoh: the launcher CLI adds liveliness on top.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import IO, Literal

State = Literal["starting", "running", "backoff", "stopped", "exited"]
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the child, before exec: get SIGTERM when the launcher dies, even by SIGKILL, so no
    service outlives the process that would restart it (Linux; elsewhere a no-op)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


COLORS = ("36", "33", "35", "32", "34", "31", "96", "93", "95", "92")


@dataclass
class Spec:
    """One child: a name for the log prefix and the command that runs it."""

    name: str
    argv: list[str]
    env: dict[str, str] = field(default_factory=dict)
    restart: bool = True  # a one-shot job (e.g. a finite replay) sets False


@dataclass
class Child:
    spec: Spec
    color: str
    proc: subprocess.Popen[str] | None = None
    state: State = "starting"
    restarts: int = 0
    in_row: int = 0  # restarts since the child was last stable
    started_at: float = 0.0
    next_start: float = 0.0
    last_rc: int | None = None


class Supervisor:
    """Start children, restart crashed ones with exponential backoff, stop all on request.

    Backoff doubles from ``backoff_min`` up to ``backoff_max`` and resets once a child
    has stayed up for ``stable_s``.
    """

    def __init__(self, specs: list[Spec], out: IO[str] | None = None, color: bool | None = None,
                 backoff_min: float = 0.5, backoff_max: float = 30.0, stable_s: float = 30.0,
                 on_line: Callable[[str, str], None] | None = None) -> None:
        self.children = [Child(s, COLORS[i % len(COLORS)]) for i, s in enumerate(specs)]
        self.out = out or sys.stdout
        self.color = self.out.isatty() if color is None else color
        self.backoff_min, self.backoff_max, self.stable_s = backoff_min, backoff_max, stable_s
        self.on_line = on_line
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._width = max((len(s.name) for s in specs), default=4)

    def _prefix(self, child: Child) -> str:
        name = child.spec.name.ljust(self._width)
        return f"\x1b[{child.color}m{name} |\x1b[0m " if self.color else f"{name} | "

    def emit(self, child: Child, line: str) -> None:
        with self._lock:
            self.out.write(self._prefix(child) + line + "\n")
            self.out.flush()
        if self.on_line:
            self.on_line(child.spec.name, line)

    def _start(self, child: Child) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **child.spec.env}
        child.proc = subprocess.Popen(
            child.spec.argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            start_new_session=True, bufsize=1, preexec_fn=_die_with_parent,
        )
        child.state, child.started_at = "running", time.monotonic()
        threading.Thread(target=self._pump, args=(child, child.proc), daemon=True).start()

    def _pump(self, child: Child, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self.emit(child, line.rstrip("\n"))

    def start(self) -> None:
        for child in self.children:
            self._start(child)

    def poll(self) -> None:
        """Notice exits and (re)start children whose backoff has passed; call periodically."""
        now = time.monotonic()
        for child in self.children:
            if self._stopping.is_set():
                return
            if child.state == "running" and child.proc is not None and child.proc.poll() is not None:
                child.last_rc = child.proc.returncode
                up_for = now - child.started_at
                if not child.spec.restart:
                    child.state = "exited"
                    self.emit(child, f"[launcher] exited with code {child.last_rc}")
                    continue
                if up_for >= self.stable_s:
                    child.in_row = 0
                delay = min(self.backoff_max, self.backoff_min * (2 ** child.in_row))
                child.in_row += 1
                child.state, child.next_start = "backoff", now + delay
                self.emit(child, f"[launcher] exited with code {child.last_rc} after {up_for:.1f}s; "
                                 f"restarting in {delay:.1f}s")
            elif child.state == "backoff" and now >= child.next_start:
                child.restarts += 1
                self._start(child)
                self.emit(child, f"[launcher] restarted (restart #{child.restarts})")

    def pid(self, name: str) -> int | None:
        for child in self.children:
            if child.spec.name == name and child.proc is not None and child.proc.poll() is None:
                return child.proc.pid
        return None

    def child(self, name: str) -> Child:
        return next(c for c in self.children if c.spec.name == name)

    def stop(self, timeout: float = 5.0) -> None:
        """SIGTERM every child (last started first), then SIGKILL what is left after ``timeout``."""
        self._stopping.set()
        running = [c for c in reversed(self.children) if c.proc is not None and c.proc.poll() is None]
        for child in running:
            assert child.proc is not None
            with contextlib.suppress(ProcessLookupError):
                os.killpg(child.proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for child in running:
            assert child.proc is not None
            try:
                child.proc.wait(max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(child.proc.pid, signal.SIGKILL)
                child.proc.wait(5)
                self.emit(child, "[launcher] killed (did not stop in time)")
        for child in self.children:
            child.state = "stopped" if child.state != "exited" else child.state

    def table(self, alive: set[str] | None = None) -> str:
        """A status table; ``alive`` is the set of service names with a liveliness token."""
        rows = [f"{'SERVICE':<{self._width}}  {'STATE':<8} {'PID':>7} {'RESTARTS':>8} {'UP':>7}"
                + ("  ALIVE" if alive is not None else "")]
        now = time.monotonic()
        for c in self.children:
            pid = c.proc.pid if c.proc is not None and c.state == "running" else "-"
            up = f"{now - c.started_at:.0f}s" if c.state == "running" else "-"
            mark = ("  yes" if c.spec.name.split("-")[-1] in alive else "  no") if alive is not None else ""
            rows.append(f"{c.spec.name:<{self._width}}  {c.state:<8} {pid!s:>7} {c.restarts:>8} "
                        f"{up:>7}{mark}")
        return "\n".join(rows)
