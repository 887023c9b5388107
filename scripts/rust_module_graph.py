#!/usr/bin/env python3
"""The file-level import graph of one Rust crate, and its circles.

Usage: ``python3 scripts/rust_module_graph.py [SRC_DIR] [--allow-circles] [--edges]``
(``SRC_DIR`` defaults to ``crates/sfa_core/src``). Prints every strongly connected component
of more than one file (a circle) with the edges inside it, and exits 1 if there is one
(``--allow-circles``: print, exit 0). ``--edges`` also prints the whole graph.

What is counted, file by file (``lib.rs`` is ``crate``, ``a/mod.rs`` and ``a.rs`` are
``crate::a``):

- an edge A -> B for each path in A that names an item of B: ``use crate::...``,
  ``use super::...``, ``use self::...``, a ``use`` of a child module by its bare name, and the
  same paths written inline in code (``super::x::y``, ``crate::x::y``, ``child::y``);
- a path resolves to the file of the longest module prefix it names (inline ``mod x { }``
  blocks belong to their file); the item it then names is followed through that file's
  ``use`` lines (re-exports and imports) to the file that defines it, so ``crate::Fault``
  counts as an edge to ``control/fault.rs``, not to ``lib.rs``;
- a ``pub use`` of a path inside the file's own module subtree (a facade such as
  ``pub use handle::LoopHandle`` in ``runtime/mod.rs``) is not an edge of that file, and
  ``mod x;`` declarations are not edges: a parent only declaring or re-exporting its
  children is no circle;
- not counted: comments and string literals, any item under ``#[cfg(test)]`` (a ``mod
  tests { }`` block, a ``#[cfg(test)] mod tests;`` file and its children), files named
  ``tests.rs``, paths into other crates (``std``, ``sfa_proto``, ...), and edges of a file
  to itself.

Standard library only.
"""

from __future__ import annotations

import argparse
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_SRC = Path(__file__).resolve().parent.parent / "crates" / "sfa_core" / "src"


# --- lexing -----------------------------------------------------------------------------------


def strip_comments_and_strings(text: str) -> str:
    """`text` with comments and string / char literals blanked (newlines kept)."""
    out = list(text)
    n = len(text)
    i = 0

    def blank(a: int, b: int) -> None:
        for k in range(a, min(b, n)):
            if out[k] != "\n":
                out[k] = " "

    while i < n:
        c = text[i]
        if text.startswith("//", i):
            j = text.find("\n", i)
            j = n if j < 0 else j
            blank(i, j)
            i = j
        elif text.startswith("/*", i):
            depth, j = 1, i + 2
            while j < n and depth:
                if text.startswith("/*", j):
                    depth, j = depth + 1, j + 2
                elif text.startswith("*/", j):
                    depth, j = depth - 1, j + 2
                else:
                    j += 1
            blank(i, j)
            i = j
        elif raw := re.match(r'b?r(#*)"', text[i : i + 260]):
            if i > 0 and (text[i - 1].isalnum() or text[i - 1] == "_"):
                i += 1
                continue
            end = '"' + raw.group(1)
            j = text.find(end, i + raw.end())
            j = n if j < 0 else j + len(end)
            blank(i, j)
            i = j
        elif c == '"':
            j = i + 1
            while j < n and text[j] != '"':
                j += 2 if text[j] == "\\" else 1
            blank(i, j + 1)
            i = j + 1
        elif c == "'":
            # A char literal ('x', '\n', '\u{..}') or a lifetime ('a): only the former is blanked.
            if i + 1 < n and text[i + 1] == "\\":
                j = text.find("'", i + 2)
                j = n if j < 0 else j
                blank(i, j + 1)
                i = j + 1
            elif i + 2 < n and text[i + 2] == "'":
                blank(i, i + 3)
                i += 3
            else:
                i += 1
        else:
            i += 1
    return "".join(out)


CFG_TEST = re.compile(r"#\s*\[\s*cfg\s*\(\s*test\s*\)\s*\]")
ATTRIBUTE = re.compile(r"\s*#\s*!?\s*\[")
MOD_DECL = re.compile(r"\bmod\s+(\w+)\s*;")


def matching(text: str, i: int, open_: str, close: str) -> int:
    """Index just past the bracket that closes the one at `i`."""
    depth = 0
    for j in range(i, len(text)):
        if text[j] == open_:
            depth += 1
        elif text[j] == close:
            depth -= 1
            if depth == 0:
                return j + 1
    return len(text)


def strip_test_items(text: str) -> tuple[str, set[str]]:
    """`text` without the items under `#[cfg(test)]`, and the modules so declared (`mod x;`)."""
    test_mods: set[str] = set()
    out = text
    pos = 0
    while m := CFG_TEST.search(out, pos):
        j = m.end()
        while a := ATTRIBUTE.match(out, j):  # further attributes on the same item
            j = matching(out, a.end() - 1, "[", "]")
        depth, k = 0, j
        while k < len(out):
            ch = out[k]
            if ch in "([":
                depth += 1
            elif ch in ")]":
                depth -= 1
            elif ch == ";" and depth == 0:
                k += 1
                break
            elif ch == "{" and depth == 0:
                k = matching(out, k, "{", "}")
                break
            k += 1
        item = out[m.start() : k]
        if decl := MOD_DECL.search(item):
            if "{" not in item:
                test_mods.add(decl.group(1))
        out = out[: m.start()] + "".join("\n" if ch == "\n" else " " for ch in item) + out[k:]
        pos = m.start() + 1
    return out, test_mods


# --- the module tree --------------------------------------------------------------------------


@dataclass
class Module:
    path: tuple[str, ...]  # ("crate", "plant", "serial")
    file: Path
    text: str = ""  # cleaned: no comments, strings, test items
    children: dict[str, tuple[str, ...]] = field(default_factory=dict)
    # local name -> (absolute path it names, visible outside: pub use, line)
    imports: dict[str, tuple[tuple[str, ...], bool, int]] = field(default_factory=dict)
    globs: list[tuple[tuple[str, ...], int]] = field(default_factory=list)


def rel(src: Path, file: Path) -> str:
    return file.relative_to(src).as_posix()


def load_tree(src: Path) -> dict[tuple[str, ...], Module]:
    modules: dict[tuple[str, ...], Module] = {}

    def load(path: tuple[str, ...], file: Path, child_dir: Path) -> None:
        raw = file.read_text(encoding="utf-8")
        text, test_mods = strip_test_items(strip_comments_and_strings(raw))
        mod = Module(path, file, text)
        modules[path] = mod
        for decl in MOD_DECL.finditer(text):
            name = decl.group(1)
            if name in test_mods or name == "tests":
                continue
            for cand, sub_dir in (
                (child_dir / f"{name}.rs", child_dir / name),
                (child_dir / name / "mod.rs", child_dir / name),
            ):
                if cand.is_file():
                    mod.children[name] = path + (name,)
                    load(path + (name,), cand, sub_dir)
                    break

    load(("crate",), src / "lib.rs", src)
    return modules


# --- paths ------------------------------------------------------------------------------------

USE = re.compile(r"(\bpub\s*(?:\([^)]*\))?\s*)?\buse\s+([^;]*);")
INLINE = re.compile(r"(?<![\w:])(\$?crate|super|self|[a-z_]\w*)((?:\s*::\s*(?:\w+))+)")


def parse_use_tree(tree: str) -> list[tuple[list[str], str | None]]:
    """`a::b::{c, d as e, f::{self, g}}` -> [(segments, alias)], `*` kept as a segment."""
    tree = re.sub(r"\s+", "", tree)
    out: list[tuple[list[str], str | None]] = []

    def walk(s: str, prefix: list[str]) -> None:
        # split s at top-level commas
        depth, start, parts = 0, 0, []
        for k, ch in enumerate(s):
            if ch == "{":
                depth += 1
            elif ch == "}":
                depth -= 1
            elif ch == "," and depth == 0:
                parts.append(s[start:k])
                start = k + 1
        parts.append(s[start:])
        for part in filter(None, parts):
            if "{" in part:
                head, _, rest = part.partition("{")
                segs = [x for x in head.split("::") if x]
                walk(rest[: rest.rindex("}")], prefix + segs)
                continue
            segs = [x for x in part.split("::") if x]
            out.append((prefix + segs, None))

    walk(tree, [])
    return out


def parse_use(tree: str) -> list[tuple[list[str], str | None]]:
    """As `parse_use_tree`, with `x as y` aliases (`y`) kept."""
    aliased = re.sub(r"\s+as\s+", " AS ", tree)
    result = []
    for segs, _ in parse_use_tree(aliased.replace(" AS ", "@")):
        alias = None
        if segs and "@" in segs[-1]:
            last, alias = segs[-1].split("@", 1)
            segs = segs[:-1] + [last]
        result.append((segs, alias))
    return result


def absolute(mod: Module, segs: list[str]) -> tuple[str, ...] | None:
    """`segs` as seen from `mod`, made absolute; None when it leaves the crate."""
    if not segs:
        return None
    head, rest = segs[0], segs[1:]
    if head in ("crate", "$crate"):
        base: tuple[str, ...] = ("crate",)
    elif head == "self":
        base = mod.path
    elif head == "super":
        base = mod.path[:-1]
        while rest and rest[0] == "super":
            base, rest = base[:-1], rest[1:]
    elif head in mod.children:
        base, rest = mod.children[head], rest
    else:
        return None
    if not base:
        return None
    return base + tuple(rest)


def line_of(text: str, index: int) -> int:
    return text.count("\n", 0, index) + 1


def collect_uses(modules: dict[tuple[str, ...], Module]) -> dict[tuple[str, ...], list]:
    """Each module's `use` lines into its import table; returns the raw use paths per module,
    and blanks the use lines out of its text."""
    uses: dict[tuple[str, ...], list] = {}
    for mod in modules.values():
        found = []
        text = mod.text
        for m in USE.finditer(text):
            public = m.group(1) is not None
            line = line_of(text, m.start())
            for segs, alias in parse_use(m.group(2)):
                target = absolute(mod, segs)
                if target is None:
                    continue
                if segs[-1] == "*":
                    mod.globs.append((target[:-1], line))
                    found.append((target[:-1], public, line, True))
                    continue
                if segs[-1] == "self":
                    target = target[:-1]
                    name = alias or target[-1]
                else:
                    name = alias or segs[-1]
                mod.imports[name] = (target, public, line)
                found.append((target, public, line, False))
        mod.text = USE.sub(lambda m: re.sub(r"[^\n]", " ", m.group(0)), text)
        uses[mod.path] = found
    return uses


def resolve(modules: dict[tuple[str, ...], Module], target: tuple[str, ...], seen=None) -> Path:
    """The file that defines what `target` names."""
    seen = seen or set()
    k = len(target)
    while k > 1 and target[:k] not in modules:
        k -= 1
    mod = modules[target[:k]]
    rest = target[k:]
    if rest and rest[0] in mod.imports and (mod.path, rest[0]) not in seen:
        seen.add((mod.path, rest[0]))
        via, _, _ = mod.imports[rest[0]]
        return resolve(modules, via + rest[1:], seen)
    return mod.file


def inside(path: tuple[str, ...], subtree: tuple[str, ...]) -> bool:
    return path[: len(subtree)] == subtree


def build_graph(src: Path):
    modules = load_tree(src)
    modules = {p: m for p, m in modules.items() if m.file.name != "tests.rs"}
    uses = collect_uses(modules)
    edges: dict[str, dict[str, tuple[int, str]]] = {rel(src, m.file): {} for m in modules.values()}

    def add(mod: Module, target: tuple[str, ...], line: int) -> None:
        if target[: len(("crate",))] != ("crate",):
            return
        dest = resolve(modules, target)
        a, b = rel(src, mod.file), rel(src, dest)
        if a != b and b in edges:
            edges[a].setdefault(b, (line, "::".join(target)))

    for mod in modules.values():
        for target, public, line, _glob in uses[mod.path]:
            if public and inside(target, mod.path):
                continue  # a facade re-exporting its own children
            add(mod, target, line)
        for m in INLINE.finditer(mod.text):
            head = m.group(1)
            if head not in ("crate", "$crate", "super", "self") and head not in mod.children:
                continue
            segs = [head] + [s for s in re.split(r"\s*::\s*", m.group(2)) if s]
            target = absolute(mod, segs)
            if target is not None:
                add(mod, target, line_of(mod.text, m.start()))
    return edges


# --- circles ----------------------------------------------------------------------------------


def strongly_connected(graph: dict[str, dict[str, object]]) -> list[list[str]]:
    """Tarjan's components, iteratively; each sorted, largest first."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    comps: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, it = work[-1]
            for nxt in it:
                if nxt not in index:
                    index[nxt] = low[nxt] = counter
                    counter += 1
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(graph[nxt]))))
                    break
                if nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == node:
                            break
                    comps.append(sorted(comp))
    return sorted(comps, key=lambda c: (-len(c), c))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src", nargs="?", type=Path, default=DEFAULT_SRC, help="a crate's src dir")
    parser.add_argument("--allow-circles", action="store_true", help="print circles, exit 0")
    parser.add_argument("--edges", action="store_true", help="print every edge too")
    args = parser.parse_args(argv)
    src = args.src.resolve()
    if not (src / "lib.rs").is_file():
        parser.error(f"{src} has no lib.rs")
    graph = build_graph(src)
    n_edges = sum(len(v) for v in graph.values())
    print(f"{src}: {len(graph)} files, {n_edges} edges")
    if args.edges:
        for a in sorted(graph):
            for b, (line, path) in sorted(graph[a].items()):
                print(f"  {a} -> {b}  ({a}:{line} {path})")
    circles = [c for c in strongly_connected(graph) if len(c) > 1]
    for k, comp in enumerate(circles, 1):
        print(f"circle {k} ({len(comp)} files): {', '.join(comp)}")
        members = set(comp)
        for a in comp:
            for b, (line, path) in sorted(graph[a].items()):
                if b in members:
                    print(f"  {a} -> {b}  ({a}:{line} {path})")
    if not circles:
        print("no circles")
    return 1 if circles and not args.allow_circles else 0


if __name__ == "__main__":
    sys.exit(main())
