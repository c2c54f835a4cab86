"""Bounded waits for a router, for commands a person types (``--wait S``).

A service waits for its router as long as it takes (it may start first); a command run by
hand must not: it says in one line that nobody answered, and exits non-zero.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
from pathlib import Path

import zenoh

from common import log as logs
from common.config import DEFAULT_ENDPOINT, ConfigError, NodeSettings
from common.node import open_session

#: Seconds a command waits for its router by default.
DEFAULT_WAIT_S = 10.0


class NoRouter(ConnectionError):
    """No zenoh router answered in time; the message is the one line a person reads."""


#: What a command's set-up may fail with: no router, bad settings, an unusable path or value.
SETUP_ERRORS = (NoRouter, ConfigError, OSError, ValueError)


def setup_failure(exc: BaseException) -> int:
    """Say in one line why a command could not start; its exit code: 1 when no router
    answered, 2 for bad settings, paths or values."""
    print(f"error: {exc}", file=sys.stderr)
    return 1 if isinstance(exc, NoRouter) else 2


def add_wait_argument(parser: argparse.ArgumentParser, default: float = DEFAULT_WAIT_S) -> None:
    parser.add_argument("--wait", type=float, default=default, metavar="S",
                        help=f"seconds to wait for a router before giving up (default {default:g})")


def router_session(settings: NodeSettings, wait_s: float, command: str) -> zenoh.Session:
    """A session once a router answers; :class:`NoRouter` after ``wait_s`` s or on Ctrl-C."""
    if wait_s <= 0:
        raise ValueError("--wait must be > 0 seconds")
    stop = threading.Event()
    timer = threading.Timer(wait_s, stop.set)
    timer.daemon = True
    timer.start()
    interrupted = threading.Event()

    def on_sigint(*_: object) -> None:
        interrupted.set()
        stop.set()

    old = None
    if threading.current_thread() is threading.main_thread():
        old = signal.signal(signal.SIGINT, on_sigint)
    try:
        session = open_session(settings, stop, logs.get(command.replace(" ", "-")))
    finally:
        timer.cancel()
        if old is not None:
            signal.signal(signal.SIGINT, old)
    if session is None:
        where = ", ".join(settings.connect or [DEFAULT_ENDPOINT])
        why = "interrupted while waiting" if interrupted.is_set() else f"within {wait_s:g} s"
        raise NoRouter(f"{command}: no zenoh router answered at {where} ({why}); "
                       "start one with 'sarbot router' or give --connect")
    return session


def wait_for_router(settings: NodeSettings, wait_s: float, command: str) -> None:
    """Return once a router answers (for a command that then opens its own :class:`Node`)."""
    session = router_session(settings, wait_s, command)
    with contextlib.suppress(zenoh.ZError):
        session.close()


def writable_output(path: Path, what: str = "output") -> Path:
    """``path`` if a file can be created there (its folder exists or can be made, and is
    writable): checked before any wait, so a typo fails at once."""
    folder = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise OSError(f"{what} {path} is a folder; give a file name")
    probe = folder
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise OSError(f"{what} {path}: {probe} is not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise OSError(f"{what} {path}: cannot write in {probe}")
    return path
