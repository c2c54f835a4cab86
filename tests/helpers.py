"""What tests import: polling, child processes, command lines, endpoints, the detector model.

Fixtures live in ``conftest.py`` (pytest finds them there); anything a test calls by name is
here, so no test imports from ``conftest``.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from services.vision import models

REPO = Path(__file__).resolve().parent.parent
#: Under CI what a test needs (data, the model) must be there: its absence fails instead of skipping.
CI = os.environ.get("CI", "").lower() == "true"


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


def python(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def require(path: Path) -> Path:
    """``path`` of the real data; skip when it is absent, fail under CI."""
    if not path.exists():
        if CI:
            pytest.fail(f"{path} is missing")
        pytest.skip(f"{path} is missing (set SARBOT_DATA)")
    return path


def installed_model() -> Path:
    """The installed ONNX model; skip (or fail under CI) when it is not installed."""
    try:
        return models.model_path()
    except models.ModelError as exc:
        if CI:
            raise
        pytest.skip(f"model not installed ({exc})")
