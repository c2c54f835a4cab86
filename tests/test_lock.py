"""The locks (``make lock``) pin, with hashes, exactly what pyproject.toml asks for."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

from tests.helpers import REPO

#: lock file → the pyproject extras it was compiled with
LOCKS = {"requirements.lock": [], "requirements-dev.lock": ["dev"]}
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)")


def pins(lock: Path) -> dict[str, tuple[Version, int]]:
    """name → (pinned version, number of hashes) of a uv/pip-compile lock."""
    out: dict[str, tuple[Version, int]] = {}
    name = ""
    for line in lock.read_text().splitlines():
        m = PIN.match(line)
        if m:
            name = canonicalize_name(m.group(1))
            out[name] = (Version(m.group(2)), 0)
        elif line.strip().startswith("--hash=sha256:") and name:
            version, n = out[name]
            out[name] = (version, n + 1)
    return out


@pytest.mark.parametrize("lock_name", list(LOCKS))
def test_lock_matches_pyproject(lock_name: str) -> None:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    wanted = [Requirement(r) for r in project["dependencies"]]
    for extra in LOCKS[lock_name]:
        wanted += [Requirement(r) for r in project["optional-dependencies"][extra]]
    locked = pins(REPO / lock_name)
    for req in wanted:
        name = canonicalize_name(req.name)
        assert name in locked, f"{req.name} is in pyproject.toml but not in {lock_name}: run `make lock`"
        version, hashes = locked[name]
        assert req.specifier.contains(version, prereleases=True), (
            f"{lock_name} pins {req.name}=={version}, outside pyproject's {req.specifier}: run `make lock`")
    assert all(h > 0 for _, h in locked.values()), f"every pin of {lock_name} carries its hashes"
    header = (REPO / lock_name).read_text().splitlines()[1]
    assert "--generate-hashes" in header and all(f"--extra {e}" in header for e in LOCKS[lock_name])


def test_runtime_lock_is_part_of_the_dev_lock() -> None:
    """Set-up (dev lock) and the image (runtime lock) run the same versions."""
    runtime, dev = pins(REPO / "requirements.lock"), pins(REPO / "requirements-dev.lock")
    assert {n: v for n, (v, _) in runtime.items()} == {n: dev[n][0] for n in runtime if n in dev}
    assert set(runtime) <= set(dev)
