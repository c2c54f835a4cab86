"""The package structure (docs/architecture.md): no import circle, no import from a lower
layer back up to a higher one. Read from the source with ``ast``, function-local imports
included (a local import that dodges a circle is still a circle)."""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
ROOTS = ("common", "services", "evaluation")
#: Service packages that compose others (and what they may compose); every other service
#: package imports only ``common`` and itself.
COMPOSERS: dict[str, set[str]] = {
    "replay": {"camera", "lidar3d", "lidar2d", "odom", "sim"},
    "launcher": {"sim"},
    "cli": {"*"},
}
PERCEPTION = ("lidar", "vision", "fusion")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _graph() -> dict[str, set[str]]:
    modules = {_module_name(p): p for root in ROOTS for p in (REPO / root).rglob("*.py")}
    graph: dict[str, set[str]] = defaultdict(set)
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            for t in targets:
                if t in modules and t != name:
                    graph[name].add(t)
        graph.setdefault(name, set())
    return graph


GRAPH = _graph()


def _package_of(module: str) -> tuple[str, str]:
    parts = module.split(".")
    return parts[0], parts[1] if len(parts) > 1 else ""


def test_the_graph_is_read() -> None:
    assert "common.node" in GRAPH and "common.messages" in GRAPH["common.node"]


def test_no_import_circle() -> None:
    # Tarjan's strongly connected components; any component of two or more is a circle.
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    circles: list[list[str]] = []
    counter = 0

    def visit(v: str) -> None:
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on.add(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    assert circles == [], f"import circles: {circles}"


@pytest.mark.parametrize("module", sorted(m for m in GRAPH if m.startswith("common")))
def test_common_imports_only_common(module: str) -> None:
    up = sorted(t for t in GRAPH[module] if not t.startswith("common"))
    assert up == [], f"{module} imports a higher layer: {up}"


@pytest.mark.parametrize("module", sorted(m for m in GRAPH if m.startswith("services.")))
def test_services_import_common_their_own_package_or_what_they_compose(module: str) -> None:
    _, pkg = _package_of(module)
    allowed = COMPOSERS.get(pkg, set())

    def upward(target: str) -> bool:
        root, other = _package_of(target)
        if root == "evaluation":
            return True
        return root == "services" and other not in (pkg, "") and "*" not in allowed and other not in allowed

    bad = [t for t in GRAPH[module] if upward(t)]
    assert bad == [], f"{module} imports another service package or a higher layer: {sorted(bad)}"


@pytest.mark.parametrize("pkg", PERCEPTION)
def test_perception_imports_no_other_service_and_no_sim(pkg: str) -> None:
    bad = sorted({t for m in GRAPH if _package_of(m) == ("services", pkg)
                  for t in GRAPH[m] if _package_of(t)[0] != "common" and _package_of(t) != ("services", pkg)})
    assert bad == []


#: ``common/`` from the bottom up (docs/architecture.md): a module imports only from the
#: groups before its own (and from inside its own package).
COMMON_ORDER: list[set[str]] = [
    {"messages", "geometry", "log", "net", "sqlite", "allocator", "data"},
    {"codec", "keys"},
    {"config", "datasets"},
    {"node"},
    {"playback"},
]


@pytest.mark.parametrize("module", sorted(m for m in GRAPH if m.startswith("common.")))
def test_common_modules_import_only_lower_ones(module: str) -> None:
    def level(name: str) -> int:
        top = name.split(".")[1]
        return next(i for i, group in enumerate(COMMON_ORDER) if top in group)

    mine = module.split(".")[1]
    up = sorted(t for t in GRAPH[module] if t.count(".") >= 1 and t.split(".")[1] != mine
                and level(t) >= level(module))
    assert up == [], f"{module} imports a module at or above its level: {up}"
