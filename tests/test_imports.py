"""The dap package's imports point one way (docs/ARCHITECTURE.md): no cycle, and the
command-line layers (train, evaluate, export) never import each other downwards.

A static walk over every `import` in python/dap, function-level (lazy) imports included:
a cycle hidden behind a lazy import is still a cycle for a reader of the code."""

from __future__ import annotations

import ast
from pathlib import Path

from conftest import find_cycle

PACKAGE = Path(__file__).resolve().parents[1] / "python" / "dap"

# Edges that must not exist (importer, imported): the lower layers know nothing of the
# entry points, and evaluate / export run without the trainer.
FORBIDDEN = [
    ("dap.evaluate", "dap.train"),
    ("dap.export", "dap.train"),
    ("dap.export", "dap.evaluate"),
    ("dap.checkpoint", "dap.train"),
    ("dap.weights", "dap.model"),
    # the experiments command drives train / evaluate / export; none of them knows it
    ("dap.train", "dap.experiments"),
    ("dap.evaluate", "dap.experiments"),
    ("dap.export", "dap.experiments"),
]
LOWER = ("dap.config", "dap.geometry", "dap.weights", "dap.checkpoint", "dap.golden", "dap.losses", "dap.metrics",
         "dap.timing", "dap.data", "dap.model", "dap.baselines")
ENTRY_POINTS = ("dap.train", "dap.evaluate", "dap.export", "dap.experiments")


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in PACKAGE.rglob("*.py")}


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            # `from pkg import sub` imports the module pkg.sub when there is one.
            targets = [f"{source}.{a.name}" if f"{source}.{a.name}" in known else source for a in node.names]
        else:
            continue
        for target in targets:
            while target and target not in known:  # `import dap.data.kitti` -> that module
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def import_graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {name: imports_of(name, path, known) for name, path in mods.items()}


def reaches(graph: dict[str, set[str]], start: str, goal: str) -> bool:
    seen, todo = set(), [start]
    while todo:
        node = todo.pop()
        if node == goal:
            return True
        if node not in seen:
            seen.add(node)
            todo.extend(graph.get(node, ()))
    return False


def test_graph_is_read_from_the_tree() -> None:
    graph = import_graph()
    assert {"dap.train", "dap.evaluate", "dap.export", "dap.checkpoint", "dap.model.dap_pose"} <= set(graph)
    assert "dap.checkpoint" in graph["dap.train"] and "dap.model" in graph["dap.checkpoint"]
    assert "dap.model.gnss" in graph["dap.model"]  # relative imports resolve


def test_no_import_cycle() -> None:
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_dependencies_point_one_way() -> None:
    graph = import_graph()
    for importer, imported in FORBIDDEN:
        assert not reaches(graph, importer, imported), f"{importer} reaches {imported}"
    for low in graph:
        if low.startswith(LOWER):
            for entry in ENTRY_POINTS:
                assert not reaches(graph, low, entry), f"{low} reaches the entry point {entry}"


def test_cycle_finder_finds_a_cycle() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
