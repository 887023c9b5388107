#!/usr/bin/env python3
"""The import graph of the ``softforce`` package, and the circles in it (stdlib ``ast`` only).

Usage: ``python3 scripts/python_import_graph.py [PACKAGE_DIR] [--edges]`` (default
``python/softforce``). Exits 1 when a circle is made of top-level imports, 0 otherwise.

Each ``import`` statement of a module under PACKAGE_DIR that names another module of the package
is an edge of one of three kinds:

* **top**: run when the module is imported (module level, also inside a module-level ``if``,
  ``try`` or class body). A circle of these is an error: which module sees the other half-built
  depends on who is imported first.
* **type**: inside ``if TYPE_CHECKING:``; never run.
* **local**: inside a function body; run when the function is called, after both modules are
  whole. A weaker kind: circles that need a type or local edge are printed as notes, and do not
  fail.

``from pkg import name`` is an edge to ``pkg.name`` when that is a module, else to ``pkg``.
Importing ``a.b`` also runs ``a/__init__``, but that implied edge to a parent package is not
counted: every submodule would otherwise be in a circle with its package's ``__init__``.

Also listed (a note, not an error): imports of another module's private name (``from .x
import _y`` where ``_y`` is not a module), and of a private module from outside its package.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

KINDS = ("top", "type", "local")


@dataclass(frozen=True)
class Edge:
    source: str
    target: str
    kind: str  # one of KINDS
    line: int


def module_names(root: Path) -> dict[str, Path]:
    """Every module of the package rooted at ``root`` (a directory with ``__init__.py``):
    its sources, and its compiled extensions (``_core.abi3.so``, or their ``.pyi`` stubs) as
    modules that import nothing of the package."""
    out = {}
    for path in sorted(root.rglob("*")):
        if path.suffix not in (".py", ".pyi", ".so"):
            continue
        rel = path.relative_to(root.parent)
        parts = [*rel.parts[:-1], rel.name.split(".")[0]]
        if parts[-1] == "__init__":
            parts.pop()
        name = ".".join(parts)
        if path.suffix == ".py" or name not in out:
            out[name] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(tree: ast.Module) -> Iterator[tuple[ast.Import | ast.ImportFrom, str]]:
    """Every import statement with its kind."""

    def walk(node: ast.AST, kind: str) -> Iterator[tuple[ast.Import | ast.ImportFrom, str]]:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import | ast.ImportFrom):
                yield child, kind
            elif isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
                yield from walk(child, "local")
            elif isinstance(child, ast.If) and _is_type_checking(child.test):
                for stmt in child.body:
                    yield from walk(ast.Module(body=[stmt], type_ignores=[]), "type")
                for stmt in child.orelse:
                    yield from walk(ast.Module(body=[stmt], type_ignores=[]), kind)
            else:
                yield from walk(child, kind)

    yield from walk(tree, "top")


def _base(module: str, is_package: bool, level: int, name: str | None) -> str:
    """The absolute module a (possibly relative) ``from`` names."""
    if level == 0:
        return name or ""
    parts = module.split(".")
    if not is_package:
        parts.pop()
    if level > 1:
        parts = parts[: len(parts) - (level - 1)]
    return ".".join([*parts, name] if name else parts)


def _inside(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _private_use(module: str, target: str, name: str | None) -> str:
    """What is private about ``module`` importing ``name`` from ``target`` (or the module
    ``target`` itself when ``name`` is None), or "" when nothing is. A private module's names
    are its package's own; a private module is its package's own."""
    owner, _, leaf = target.rpartition(".")
    if leaf.startswith("_") and not leaf.startswith("__") and not _inside(module, owner):
        return f"the private module {target}"
    if name is None or not name.startswith("_") or name.startswith("__"):
        return ""
    if leaf.startswith("_") and _inside(module, owner):
        return ""
    return f"the private name {target}.{name}"


def graph(root: Path) -> tuple[list[Edge], list[str]]:
    """The edges between the package's modules, and the private-name notes."""
    modules = module_names(root)
    edges: list[Edge] = []
    private: list[str] = []
    for module, path in modules.items():
        if path.suffix != ".py":
            continue  # an extension: nothing of the package runs when it is imported
        tree = ast.parse(path.read_text(), str(path))
        is_package = path.name == "__init__.py"
        for stmt, kind in _imports(tree):
            if isinstance(stmt, ast.Import):
                for alias in stmt.names:
                    if alias.name in modules:
                        edges.append(Edge(module, alias.name, kind, stmt.lineno))
                continue
            base = _base(module, is_package, stmt.level, stmt.module)
            if base not in modules:
                continue
            for alias in stmt.names:
                sub = f"{base}.{alias.name}"
                target = sub if sub in modules else base
                edge = Edge(module, target, kind, stmt.lineno)
                if target != module and edge not in edges:
                    edges.append(edge)
                note = _private_use(module, target, alias.name if target == base else None)
                if note:
                    private.append(f"{module}:{stmt.lineno} imports {note}")
    return edges, private


def circles(nodes: list[str], edges: list[Edge]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    succ: dict[str, set[str]] = {n: set() for n in nodes}
    for e in edges:
        succ[e.source].add(e.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(succ[v]):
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

    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return sorted(out)


def a_cycle(comp: list[str], edges: list[Edge]) -> list[Edge]:
    """One closed path through a component, starting at its first module (breadth first)."""
    inside = set(comp)
    succ: dict[str, list[Edge]] = {}
    for e in edges:
        if e.source in inside and e.target in inside:
            succ.setdefault(e.source, []).append(e)
    start = comp[0]
    paths: dict[str, list[Edge]] = {start: []}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for e in sorted(succ.get(v, []), key=lambda e: e.target):
                if e.target == start:
                    return [*paths[v], e]
                if e.target not in paths:
                    paths[e.target] = [*paths[v], e]
                    nxt.append(e.target)
        frontier = nxt
    return []


def report(root: Path, show_edges: bool = False) -> tuple[list[str], int]:
    """The printed lines, and how many circles of top-level imports there are."""
    modules = sorted(module_names(root))
    edges, private = graph(root)
    lines = [
        f"{len(modules)} modules, "
        + ", ".join(f"{sum(e.kind == k for e in edges)} {k}" for k in KINDS)
        + " import edges"
    ]
    if show_edges:
        lines += [f"  {e.source} -> {e.target} ({e.kind}, line {e.line})" for e in edges]
    top = [e for e in edges if e.kind == "top"]
    errors = circles(modules, top)
    for comp in errors:
        lines.append(f"ERROR: a circle of top-level imports: {', '.join(comp)}")
        lines += [f"    {e.source} -> {e.target} (line {e.line})" for e in a_cycle(comp, top)]
    for comp in circles(modules, edges):
        if any(set(comp) <= set(c) for c in errors):
            continue
        lines.append(f"note: a circle through type or function-local imports: {', '.join(comp)}")
        lines += [
            f"    {e.source} -> {e.target} ({e.kind}, line {e.line})" for e in a_cycle(comp, edges)
        ]
    lines += [f"note: {p}" for p in private]
    lines.append(f"{len(errors)} circle(s) of top-level imports")
    return lines, len(errors)


def main(argv: list[str]) -> int:
    args = [a for a in argv if not a.startswith("--")]
    root = Path(args[0]) if args else Path(__file__).resolve().parent.parent / "python/softforce"
    lines, errors = report(root, "--edges" in argv)
    print("\n".join(lines))
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
