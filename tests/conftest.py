"""Fixtures for multi-process tests: free ports, a real router, service processes.

Every process a test starts is killed at teardown, even when the test fails.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from common.data import data_root
from common.net import free_port

REPO = Path(__file__).resolve().parent.parent



def wait_for(predicate: Callable[[], object], timeout: float, what: str, step: float = 0.02) -> None:
    """Poll ``predicate`` until true; fail the test naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}")


class Proc:
    """A child process whose output is kept (for assertions and for failure messages)."""

    def __init__(self, args: list[str], env: dict[str, str] | None = None) -> None:
        self.args = args
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.p = subprocess.Popen(
            args, cwd=REPO, env=full_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, start_new_session=True,
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))

    @property
    def output(self) -> str:
        return "\n".join(self.lines)

    def wait_line(self, needle: str, timeout: float = 15.0) -> None:
        wait_for(lambda: any(needle in ln for ln in self.lines) or self.p.poll() is not None,
                 timeout, f"{needle!r} from {self.args}")
        if not any(needle in ln for ln in self.lines):
            raise AssertionError(f"{self.args} exited {self.p.returncode} before {needle!r}:\n"
                                 f"{self.output}")

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.p.pid, sig)

    def stop(self, timeout: float = 5.0) -> int | None:
        self.kill(signal.SIGTERM)
        try:
            return self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            self.p.wait(5)
            return None


@pytest.fixture
def procs() -> Iterator[Callable[..., Proc]]:
    """Start processes with ``procs([...])``; all are killed at teardown."""
    started: list[Proc] = []

    def start(args: list[str], env: dict[str, str] | None = None) -> Proc:
        proc = Proc(args, env)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        proc.kill()
    for proc in started:
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.p.wait(5)


def python(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]


@pytest.fixture
def router_port() -> int:
    return free_port()


@pytest.fixture
def router(procs: Callable[..., Proc], router_port: int) -> Proc:
    """A real router on 127.0.0.1 at a free port."""
    r = procs(python("services.router", "--listen", f"tcp/127.0.0.1:{router_port}"))
    r.wait_line("listening")
    return r


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@pytest.fixture
def data() -> Path:
    """The real data folder; skips when absent, except under CI where absence fails."""
    root = data_root()
    if not root.is_dir():
        msg = f"real data not found at {root} (set SARBOT_DATA)"
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return root
