"""deploy/Dockerfile and .dockerignore: what can be checked without a Docker engine."""

from __future__ import annotations

import fnmatch
import re
import shlex

from tests.helpers import REPO

DOCKERFILE = REPO / "deploy" / "Dockerfile"


def instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuation lines joined and comments dropped."""
    out: list[tuple[str, str]] = []
    pending = ""
    for raw in DOCKERFILE.read_text().splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        full = pending + line
        pending = ""
        word, _, rest = full.partition(" ")
        out.append((word.upper(), rest.strip()))
    return out


def dockerignored(path: str) -> bool:
    """Docker's rule: the last matching pattern wins; a pattern matching a parent folder
    matches everything below it; ``!`` re-includes."""
    ignored = False
    for raw in (REPO / ".dockerignore").read_text().splitlines():
        pattern = raw.strip()
        if not pattern or pattern.startswith("#"):
            continue
        negate = pattern.startswith("!")
        pattern = pattern.lstrip("!").rstrip("/")
        parts = path.split("/")
        if any(fnmatch.fnmatchcase("/".join(parts[:i]), pattern) for i in range(1, len(parts) + 1)):
            ignored = not negate
    return ignored


def test_base_image_entrypoint_and_model_cache() -> None:
    ins = instructions()
    word, base = ins[0]
    assert word == "FROM" and base.startswith("python:3.11-slim"), base
    assert re.fullmatch(r"[^@]+@sha256:[0-9a-f]{64}", base), f"base image not pinned by digest: {base}"
    env = " ".join(args for word, args in ins if word == "ENV")
    assert "SARBOT_MODELS=/opt/sarbot/models" in env
    assert ("ENTRYPOINT", '["sarbot"]') in ins
    runs = [args for word, args in ins if word == "RUN"]
    assert any("pip install --no-deps ." in r for r in runs), "the image installs this repo"
    assert any("pip install --require-hashes -r requirements.lock" in r for r in runs), "deps from the lock"
    assert any("sarbot models install" in r for r in runs), "the detector is baked in at build time"
    users = [args for word, args in ins if word == "USER"]
    assert users and users[-1] != "root", "services do not run as root"


def test_copied_paths_exist_and_reach_the_build_context() -> None:
    copied = []
    for word, args in instructions():
        if word == "COPY":
            *sources, _dest = shlex.split(args)
            copied += [s for s in sources if not s.startswith("--")]
    assert {"pyproject.toml", "README.md", "requirements.lock", "common", "services", "evaluation",
            "deploy"} <= set(copied)
    for source in copied:
        assert (REPO / source).exists(), source
        assert not dockerignored(source), f"{source} is excluded by .dockerignore"
    # What pip needs to build the package, and the replay's default scene.
    for needed in ("common/keys.py", "services/cli/main.py", "evaluation/kitti.py",
                   "services/sim/scenes/default.yaml", "deploy/zenoh/secure/server-router.json5"):
        assert not dockerignored(needed), needed


def test_secrets_and_local_state_never_reach_the_builder() -> None:
    for path in ("secrets/server/usrpwd.txt", "deploy/secrets/ca/ca.key", "deploy/x/server.key",
                 "deploy/x/usrpwd.txt", ".venv/bin/python", ".git/config", ".sarbot/center.db",
                 "services/cli/__pycache__/main.cpython-311.pyc", "tests/test_codec.py"):
        assert dockerignored(path), path


def test_dependency_step_installs_the_runtime_lock() -> None:
    """The image installs requirements.lock, which tests/test_lock.py holds to pyproject.toml."""
    step = next(args for word, args in instructions() if word == "RUN" and "requirements.lock" in args)
    assert shlex.split(step) == ["pip", "install", "--require-hashes", "-r", "requirements.lock"]

