"""No import circle among compensation's modules, at module level or inside a function.

A circle hidden in a function (or behind `TYPE_CHECKING`) still ties two modules into
one: neither can be read, tested or moved without the other. Read from the source with
`ast`, so that an import the interpreter has not run yet counts too.
"""

from __future__ import annotations

import ast
from pathlib import Path

from tests.support.paths import ROOT as REPO

PACKAGE = "compensation"
ROOT = REPO / PACKAGE


def module_names() -> dict[str, Path]:
    """Every module of the package by its dotted name."""
    names = {}
    for path in sorted(ROOT.rglob("*.py")):
        parts = path.relative_to(ROOT.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        names[".".join(parts)] = path
    return names


def imported(tree: ast.AST, modules: set[str]) -> set[str]:
    """The package's modules that `tree` imports anywhere: at module level, in a
    function, under `if TYPE_CHECKING`. `from a import b` imports `a.b` where `b` is a
    module, else `a`."""
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {alias.name for alias in node.names if alias.name in modules}
        elif isinstance(node, ast.ImportFrom) and node.module is not None:
            assert node.level == 0, "relative import"
            for alias in node.names:
                full = f"{node.module}.{alias.name}"
                if full in modules:
                    out.add(full)
                elif node.module in modules:
                    out.add(node.module)
    return out


def import_graph() -> dict[str, set[str]]:
    modules = module_names()
    return {
        name: imported(ast.parse(path.read_text(), str(path)), set(modules)) - {name}
        for name, path in modules.items()
    }


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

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
    return found


def test_the_checker_finds_a_circle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c"]]
    tree = ast.parse("def f():\n    from compensation.x import y\n    import compensation.z\n")
    assert imported(tree, {"compensation.x", "compensation.z"}) == {
        "compensation.x",
        "compensation.z",
    }


def test_the_graph_holds_every_module() -> None:
    graph = import_graph()
    assert {"compensation.registry", "compensation.paper", "compensation.methods"} <= set(graph)
    assert "compensation.paper" in graph["compensation.paper_scalar"]


def test_compensation_has_no_import_cycle() -> None:
    assert cycles(import_graph()) == []
