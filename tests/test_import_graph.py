"""The layers point down: no import circle among the project's modules at run time.

Every ``import`` and ``from ... import`` in ``sets/``, ``offboard/`` and ``sim/`` counts, deferred ones inside
functions included; only those under ``if TYPE_CHECKING:`` do not (they never run). An edge goes to the module
named (``from offboard.agent.reader import State`` -> ``offboard.agent.reader``; ``from offboard.link.connection import
commands`` -> ``offboard.link.commands`` when that is a submodule). A strongly connected component of more than
one module is a circle, and the test names its modules. The test also checks the rules between the three
top-level packages: ``sim`` and ``offboard`` never import each other, and ``sets`` imports neither.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sets", "offboard", "sim")


def project_modules() -> dict[str, Path]:
    mods: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _runtime_imports(tree: ast.AST):
    """Import nodes outside `if TYPE_CHECKING:` blocks (the else branch counts)."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
            continue
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def import_graph() -> dict[str, set[str]]:
    mods = project_modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        is_pkg = path.name == "__init__.py"
        for node in _runtime_imports(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                if node.level:
                    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = base[:len(base) - node.level + 1]
                    origin = ".".join(base + ([node.module] if node.module else []))
                else:
                    origin = node.module or ""
                targets = [f"{origin}.{a.name}" if f"{origin}.{a.name}" in mods else origin for a in node.names]
            for t in targets:
                while t and t not in mods:  # `import offboard.x.y` names offboard.x.y; a name inside it, its module
                    t = t.rpartition(".")[0]
                if t and t != mod:
                    graph[mod].add(t)
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components of more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_run_time_import_circle():
    found = circles(import_graph())
    assert not found, "run-time import circles (make the layers point down):\n" + "\n".join(
        " <-> ".join(c) for c in found)


def test_the_three_packages_meet_only_on_the_wire():
    graph = import_graph()
    allowed = {"sets": {"sets"}, "offboard": {"offboard", "sets"}, "sim": {"sim"}}
    wrong = sorted(f"{m} -> {t}" for m, ts in graph.items() for t in ts
                   if t.split(".")[0] not in allowed[m.split(".")[0]])
    assert not wrong, wrong


def test_the_graph_sees_deferred_imports_and_skips_type_only_ones():
    """The checker itself: a deferred import inside a function is an edge, one under TYPE_CHECKING is not."""
    tree = ast.parse("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import a\n"
                     "def f():\n    import b\n    from c import d\n")
    names = sorted(n.names[0].name if isinstance(n, ast.Import) else n.module for n in _runtime_imports(tree))
    assert names == ["b", "c", "typing"]
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": set()}) == []
