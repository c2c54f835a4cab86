"""``sarbot run SERVICE``: the same as ``python -m services.SERVICE``."""

from __future__ import annotations

import importlib
import importlib.util
import pkgutil
import sys

import services

NOT_SERVICES = {"cli"}


def available() -> list[str]:
    """Packages under ``services/`` that have a ``service.py`` with ``main``."""
    out = []
    for info in pkgutil.iter_modules(services.__path__):
        if info.ispkg and info.name not in NOT_SERVICES:
            spec = importlib.util.find_spec(f"services.{info.name}.service")
            if spec is not None:
                out.append(info.name)
    return sorted(out)


def main(argv: list[str]) -> int:
    if not argv or argv[0].startswith("-"):
        print("usage: sarbot run SERVICE [options]\nservices: " + ", ".join(available()),
              file=sys.stderr)
        return 2
    name, rest = argv[0], argv[1:]
    if name not in available():
        print(f"sarbot run: no service {name!r}; one of: {', '.join(available())}", file=sys.stderr)
        return 2
    module = importlib.import_module(f"services.{name}.service")
    return int(module.main(rest) or 0)
