"""What a person meets first at the command line: the version, bounded waits for a router
that is not there (one clear line, non-zero exit), output paths checked before any wait."""

from __future__ import annotations

import subprocess
import time
import tomllib
from pathlib import Path

import pytest

from common.net import free_port
from tests.helpers import REPO, endpoint, python


def sarbot(*args: str, timeout: float = 30.0) -> tuple[int, str, float]:
    started = time.monotonic()
    done = subprocess.run(python("services.cli.main", *args), cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)
    return done.returncode, done.stdout + done.stderr, time.monotonic() - started


def test_version_is_the_projects() -> None:
    rc, out, _ = sarbot("--version")
    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    assert rc == 0 and out.strip() == f"sarbot {version}"


@pytest.mark.parametrize("command", [
    ["record", "sar/**", "-o", "{tmp}/x.mcap"],
    ["replay", "sim:default"],
    ["echo", "sar/**"],
    ["hz", "sar/**"],
    ["get", "sar/r1/calib"],
    ["services"],
    ["query", "sar/center/victims"],
])
def test_no_router_is_one_clear_line_and_a_non_zero_exit(command: list[str], tmp_path: Path) -> None:
    dead = endpoint(free_port())  # nothing listens there
    args = [c.replace("{tmp}", str(tmp_path)) for c in command]
    rc, out, took = sarbot(*args, "--connect", dead, "--wait", "1.5")
    assert rc == 1, out
    errors = [line for line in out.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "no zenoh router answered at" in errors[0] and dead in errors[0], out
    assert took < 20  # bounded: --wait, not forever (generous for a loaded machine)


def test_output_path_is_checked_before_waiting(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("")
    rc, out, _ = sarbot("record", "sar/**", "-o", str(tmp_path / "file" / "x.mcap"),
                        "--connect", endpoint(free_port()), "--wait", "60")
    assert rc == 2 and "is not a folder" in out and "no zenoh router" not in out, out
