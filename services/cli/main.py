"""``sarbot``: one entry point that dispatches to each tool's own ``main(argv)``.

Tools are imported only when used, so ``sarbot schema`` does not load onnxruntime.
"""

from __future__ import annotations

import importlib
import sys

#: command → (module:function, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("services.cli.run:main", "run one service: sarbot run SERVICE [options]"),
    "router": ("services.router.service:main", "run this machine's zenoh router"),
    "echo": ("services.cli.tools:echo", "print decoded samples of a key expression"),
    "hz": ("services.cli.tools:hz", "message rate and bandwidth of a key expression"),
    "get": ("services.cli.tools:get", "send a query and print the replies"),
    "services": ("services.cli.tools:services", "alive services and their stats"),
    "schema": ("services.cli.tools:schema", "JSON Schema of a message kind (or all kinds)"),
    "replay": ("services.replay.cli:main", "inject a recording (KITTI, CARMEN, MCAP, sim:SCENE)"),
    "record": ("services.cli.interop:record", "record key expressions into an MCAP file (--foxglove too)"),
    "export": ("services.export.cli:main", "a recording as Foxglove MCAP, Rerun .rrd or a ROS 2 bag"),
    "foxglove": ("services.export.live:main", "serve the key space to Foxglove (WebSocket, 127.0.0.1)"),
    "info": ("services.record.cli:info", "summarize a recording"),
    "sim": ("services.sim.cli:main", "render the synthetic disaster site"),
    "models": ("services.cli.models:main", "install / list / verify the detector models"),
    "eval": ("services.cli.main:evaluate",
             "accuracy: sarbot eval lidar|vision|fusion|scenarios|victims|floor"),
    "query": ("services.center.cli:main", "query the control center (table or --json)"),
    "dashboard": ("services.dashboard.service:main", "the commander's web page and /metrics"),
    "outbox": ("services.uplink.cli:main", "pending and delivered reports of the uplink"),
    "up": ("services.launcher.cli:main", "start every service of robot|server|all"),
    "demo": ("services.launcher.demo:main", "the main job: everything locally on the synthetic site"),
    "certs": ("services.cli.certs:main", "test CA, certificates and credentials for the secured link"),
}

#: ``sarbot eval WHAT`` → module:function
EVALS: dict[str, str] = {
    "lidar": "evaluation.lidar:main",
    "vision": "evaluation.vision:main",
    "fusion": "evaluation.fusion:main",
    "scenarios": "evaluation.scenarios:main",
    "victims": "evaluation.victims:main",
    "floor": "evaluation.floor:main",
}


def evaluate(argv: list[str]) -> int:
    if not argv or argv[0] not in EVALS:
        print(f"usage: sarbot eval {{{'|'.join(EVALS)}}} [options]", file=sys.stderr)
        return 2
    return _call(EVALS[argv[0]], argv[1:])


def version() -> str:
    """The installed distribution's version (pyproject.toml's, when run from a checkout)."""
    from importlib import metadata

    try:
        return metadata.version("sarbot")
    except metadata.PackageNotFoundError:
        import tomllib
        from pathlib import Path

        pyproject = Path(__file__).resolve().parents[2] / "pyproject.toml"
        return str(tomllib.loads(pyproject.read_text())["project"]["version"])


def _usage() -> str:
    lines = ["usage: sarbot COMMAND [options]   (sarbot COMMAND --help for each; sarbot --version)", "",
             "commands:"]
    lines += [f"  {name:<10} {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def _call(target: str, argv: list[str]) -> int:
    module, _, func = target.partition(":")
    rc = getattr(importlib.import_module(module), func)(argv)
    return int(rc or 0)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] in ("-V", "--version", "version"):
        print(f"sarbot {version()}")
        return 0
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        print(f"sarbot: unknown command {command!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    try:
        return _call(COMMANDS[command][0], rest)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
