"""The import graph of tuner/ and objectives/ has no cycle, function-local imports included.

Self-contained: it reads the sources with :mod:`ast` (every ``import`` and
``from ... import``, at any depth, ``TYPE_CHECKING`` blocks too) and imports
nothing of the package.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("tuner", "objectives")


def modules(root: Path = ROOT) -> dict[str, Path]:
    """Every module of :data:`PACKAGES` by dotted name (a package by its own name)."""
    found = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join(parts)] = path
    return found


def imported(name: str, path: Path, known: set[str]) -> set[str]:
    """The modules of ``known`` that module ``name`` imports anywhere in its source.

    ``from a import b`` counts as ``a``, and also as ``a.b`` when that is a
    module; a relative import is resolved against ``name``'s package.
    """
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    edges = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([node.module] if node.module else []))
            targets = [base] + [f"{base}.{alias.name}" for alias in node.names]
        else:
            continue
        # Only the modules named: a package's __init__ that imports its own
        # modules would otherwise close a cycle with each of them.
        edges.update(targets)
    return {module for module in edges if module in known and module != name}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """Module -> the modules of tuner/ and objectives/ it imports."""
    found = modules(root)
    return {name: imported(name, path, set(found)) for name, path in found.items()}


def test_no_import_cycle():
    graph = import_graph()
    assert "tuner.search" in graph and "objectives.evaluate" in graph   # the sources were read
    found = cycles(graph)
    edges = [f"{a} -> {b}" for component in found for a in component
             for b in sorted(graph[a]) if b in component]
    assert not found, f"import cycles: {found}; edges: {edges}"


def test_the_check_finds_a_function_local_cycle(tmp_path):
    """A cycle hidden by an import inside a function is still one."""
    (tmp_path / "tuner").mkdir()
    (tmp_path / "objectives").mkdir()
    (tmp_path / "tuner" / "__init__.py").write_text("")
    (tmp_path / "objectives" / "__init__.py").write_text("")
    (tmp_path / "tuner" / "a.py").write_text("from tuner.b import f\n")
    (tmp_path / "tuner" / "b.py").write_text("def f():\n    from . import a\n")
    (tmp_path / "tuner" / "c.py").write_text("import tuner.a\n")
    graph = import_graph(tmp_path)
    assert graph["tuner.b"] == {"tuner", "tuner.a"}
    assert cycles(graph) == [["tuner.a", "tuner.b"]]
