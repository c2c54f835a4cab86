"""Shared fixtures: free ports, a real router, a session on it, service processes, the data.

Every process a test starts is killed at teardown, even when the test fails. Helpers that
tests import by name are in ``tests/helpers.py``.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from common.config import NodeSettings
from common.data import data_root
from common.net import free_port
from common.node import open_session
from tests.helpers import Proc, endpoint, python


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


@pytest.fixture
def router_port() -> int:
    return free_port()


@pytest.fixture
def router(procs: Callable[..., Proc], router_port: int) -> Proc:
    """A real router on 127.0.0.1 at a free port."""
    r = procs(python("services.router", "--listen", f"tcp/127.0.0.1:{router_port}"))
    r.wait_line("listening")
    return r


@pytest.fixture
def session(router: Proc, router_port: int) -> Iterator[zenoh.Session]:
    """A zenoh session connected to :func:`router` (closed at teardown)."""
    s = open_session(NodeSettings.build({"connect": [endpoint(router_port)], "log_level": "WARNING"}))
    assert s is not None
    yield s
    s.close()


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
