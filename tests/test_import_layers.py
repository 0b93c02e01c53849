"""No import cycles between giftcli's packages: a lower layer never imports one above it.

The graph is read from the source with ``ast`` (no module is imported), counting every
import: at module level, inside functions and under ``TYPE_CHECKING`` alike. Its nodes
are giftcli's subpackages (``giftcli.io``, ``giftcli.cluster``, ...) and top-level
modules (``giftcli.dispatch``, ...). The root package ``giftcli`` itself is left out:
it is the facade that imports the public API of every package, and the packages read
``__version__`` from it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import giftcli

ROOT = Path(giftcli.__file__).parent


def node_of(module: str) -> str | None:
    """The package (or top-level module) a dotted ``giftcli...`` module belongs to."""
    parts = module.split(".")
    if parts[0] != "giftcli" or len(parts) < 2:
        return None
    return ".".join(parts[:2])


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path) -> set[str]:
    """The absolute names of the modules ``path`` imports (``from X import y`` also
    counts ``X.y``, which may be a submodule)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for stmt in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(stmt, ast.Import):
            found.update(alias.name for alias in stmt.names)
        elif isinstance(stmt, ast.ImportFrom):
            if stmt.level:
                base = package.split(".")
                base = base[: len(base) - stmt.level + 1]
                parent = ".".join(base + ([stmt.module] if stmt.module else []))
            else:
                parent = stmt.module or ""
            found.add(parent)
            found.update(f"{parent}.{alias.name}" for alias in stmt.names)
    return found


def package_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for path in sorted(ROOT.rglob("*.py")):
        source = node_of(module_name(path))
        if source is None:
            continue
        targets = graph.setdefault(source, set())
        for module in imported_modules(path):
            target = node_of(module)
            if target is not None and target != source:
                targets.add(target)
    known = set(graph)  # ("giftcli.io.hdf5.x" style names resolve to real nodes only)
    return {node: targets & known for node, targets in graph.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as its nodes in order (first repeated last), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for target in sorted(graph.get(node, ())):
            if state.get(target) == 1:
                return path[path.index(target) :] + [target]
            if target not in state and (cycle := visit(target)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_giftcli_packages_import_each_other_without_cycles():
    graph = package_graph()
    assert {"giftcli.cluster", "giftcli.features", "giftcli.matching", "giftcli.io"} <= set(graph)
    assert "giftcli.io" in graph["giftcli.features"]  # the graph sees real imports
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle between giftcli packages: " + " -> ".join(cycle)


def test_the_cycle_finder_finds_cycles():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"a"}}) == ["a", "a"]
