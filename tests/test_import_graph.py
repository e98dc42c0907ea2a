"""The import graph of tuner/ and objectives/: no cycle, function-local imports
included; objectives/ never imports tuner/; the split modules stay small.

The graph is read from the source (``ast``), not by importing: every ``import``
and ``from ... import`` anywhere in a module counts, at module level or inside a
function, except those under ``if TYPE_CHECKING:`` (they never run).
"""

from __future__ import annotations

import ast
import functools
from collections.abc import Iterator
from pathlib import Path

from conftest import ROOT

PACKAGES = ("tuner", "objectives")
#: Where the split modules live; each stays under MAX_LINES.
SPLIT = ("tuner/report", "objectives/surrogate", "objectives/linear_analysis.py",
         "objectives/compiled.py")
MAX_LINES = 800


def module_files() -> dict[str, Path]:
    """Every module of the packages by dotted name (a package by its ``__init__``)."""
    modules = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(node: ast.AST) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import below ``node``, skipping ``if TYPE_CHECKING:`` bodies."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.If) and _is_type_checking(child.test):
            for orelse in child.orelse:
                yield from _imports(orelse)
            continue
        if isinstance(child, (ast.Import, ast.ImportFrom)):
            yield child
        yield from _imports(child)


def _targets(name: str, path: Path, node: ast.Import | ast.ImportFrom,
             modules: dict[str, Path]) -> set[str]:
    """The modules of ours that ``node`` (in module ``name``) makes Python run."""
    if isinstance(node, ast.Import):
        wanted = [alias.name for alias in node.names]
    else:
        base = node.module or ""
        if node.level:   # relative: from the importing module's package
            package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
            package = package[:len(package) - (node.level - 1)]
            base = ".".join(package + ([base] if base else []))
        # ``from a import b``: the module a.b if there is one, else a (b is a name in it)
        wanted = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base
                  for alias in node.names]
    found = set()
    for target in wanted:
        parts = target.split(".")
        # Importing a.b.c runs a and a.b first; a module inside a package is always
        # run after its package started, so that edge only counts from outside it.
        for i in range(1, len(parts) + 1):
            module = ".".join(parts[:i])
            if module in modules and module != name and not name.startswith(module + "."):
                found.add(module)
    return found


@functools.cache
def import_graph() -> dict[str, set[str]]:
    """Module -> the modules of ours it imports (function-local imports included)."""
    modules = module_files()
    graph = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), str(path))
        graph[name] = set().union(*(_targets(name, path, node, modules)
                                    for node in _imports(tree)))
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def test_the_graph_sees_function_local_imports():
    graph = import_graph()
    # tuner.cli imports the report inside its command handler only.
    assert "tuner.report" in graph["tuner.cli"]
    assert "objectives.surrogate" in graph["tuner.refine"]
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle_in_tuner_or_objectives():
    assert cycles(import_graph()) == []


def test_objectives_never_imports_tuner():
    graph = import_graph()
    backwards = {name: sorted(t for t in targets if t.split(".")[0] == "tuner")
                 for name, targets in graph.items() if name.split(".")[0] == "objectives"}
    assert {k: v for k, v in backwards.items() if v} == {}


def test_the_split_modules_stay_small():
    paths = [p for where in SPLIT for p in sorted((ROOT / where).glob("*.py"))
             or [ROOT / where]]
    assert len(paths) >= 10
    long = {str(p.relative_to(ROOT)): n for p in paths
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert long == {}
