"""The hand-written ``_core.pyi`` agrees with the compiled ``softforce._core``: the same public
names (classes, functions, constants), the same members in each class, and for every function,
method and constructor with a ``__text_signature__`` the same parameters (names in order, which
are keyword-only, which have a default). A change to the binding that the stub does not follow
fails here."""

import ast
import inspect
from pathlib import Path

import pytest

from softforce import _core

STUB = Path(_core.__file__).with_name("_core.pyi")
TREE = ast.parse(STUB.read_text())
# the stub's own imports for its annotations, not names of the module
STUB_IMPORTS = {
    alias.asname or alias.name.split(".")[0]
    for node in TREE.body
    if isinstance(node, ast.Import | ast.ImportFrom)
    for alias in node.names
}


def _stub_names(body: list[ast.stmt]) -> dict[str, ast.AST]:
    out: dict[str, ast.AST] = {}
    for node in body:
        if isinstance(node, ast.ClassDef | ast.FunctionDef):
            out.setdefault(node.name, node)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            out[node.target.id] = node
        elif isinstance(node, ast.Assign):
            out.update({t.id: node for t in node.targets if isinstance(t, ast.Name)})
    return out


STUB_TOP = _stub_names(TREE.body)
CLASSES = sorted(name for name in _core.__all__ if inspect.isclass(getattr(_core, name)))
EXCEPTIONS = {name for name in CLASSES if issubclass(getattr(_core, name), BaseException)}


def _public(names) -> set[str]:
    return {n for n in names if not n.startswith("_")}


def test_every_public_name_of_the_module_is_in_the_stub_and_back():
    module = _public(dir(_core)) | {"__version__"}
    assert set(_core.__all__) == module, "the module's __all__ and its names differ"
    stub = set(STUB_TOP) - STUB_IMPORTS
    assert sorted(module - stub) == [], "in the module, not in the stub"
    assert sorted(stub - module) == [], "in the stub, not in the module"


def test_every_name_is_the_same_kind_in_the_stub():
    for name in _core.__all__:
        obj, node = getattr(_core, name), STUB_TOP.get(name)
        if inspect.isclass(obj):
            assert isinstance(node, ast.ClassDef), name
        elif callable(obj):
            assert isinstance(node, ast.FunctionDef), name
        else:
            assert isinstance(node, ast.AnnAssign | ast.Assign), name


def _members(cls: type) -> set[str]:
    return {n for n in vars(cls) if not (n.startswith("__") and n.endswith("__"))}


@pytest.mark.parametrize("name", [c for c in CLASSES if c not in EXCEPTIONS])
def test_every_member_of_a_class_is_in_the_stub_and_back(name):
    compiled = _members(getattr(_core, name))
    node = STUB_TOP.get(name)
    assert isinstance(node, ast.ClassDef), f"{name}: no class in the stub"
    stub = set(_stub_names(node.body)) - {"__init__"}
    assert sorted(_public(compiled) - stub) == [], f"{name}: in the module, not in the stub"
    assert sorted(stub - compiled) == [], f"{name}: in the stub, not in the module"


@pytest.mark.parametrize("name", sorted(EXCEPTIONS))
def test_every_exception_has_the_same_bases_in_the_stub(name):
    node = STUB_TOP[name]
    assert isinstance(node, ast.ClassDef), name
    stub = [b.id for b in node.bases if isinstance(b, ast.Name)]
    assert stub == [b.__name__ for b in getattr(_core, name).__bases__], name


@pytest.mark.parametrize("name", [c for c in CLASSES if c not in EXCEPTIONS])
def test_a_class_python_cannot_construct_has_no_init_in_the_stub(name):
    """pyo3 gives a class without ``#[new]`` no text signature: only the binding makes one (a
    Loop its Recorder and LiveServer), and the stub must not promise a constructor."""
    cls = getattr(_core, name)
    members = _stub_names(STUB_TOP[name].body)
    if getattr(cls, "__text_signature__", None) is None:
        with pytest.raises(TypeError, match="cannot create"):
            cls()
        assert "__init__" not in members, f"{name}: the stub has an __init__"
    else:
        assert "__init__" in members, f"{name}: the stub has no __init__"


def _signature(obj) -> list[tuple[str, str, bool]] | None:
    """(name, kind, has a default) of each parameter after self, from __text_signature__."""
    text = getattr(obj, "__text_signature__", None)
    if text is None or "*args, **kwargs" in text:
        return None
    params = list(inspect.signature(obj).parameters.values())
    if text.startswith(("($self", "($type", "($cls")):
        params = params[1:]
    return [(p.name, p.kind.name, p.default is not inspect.Parameter.empty) for p in params]


def _stub_signature(fn: ast.FunctionDef) -> list[tuple[str, str, bool]]:
    a = fn.args
    positional = [*a.posonlyargs, *a.args]
    decorators = {d.id for d in fn.decorator_list if isinstance(d, ast.Name)}
    if "staticmethod" not in decorators and positional and positional[0].arg in ("self", "cls"):
        positional = positional[1:]
    # a.defaults are the last of posonlyargs + args; self never has one
    first_default = len([*a.posonlyargs, *a.args]) - len(a.defaults)
    offset = len([*a.posonlyargs, *a.args]) - len(positional)
    out = [
        (p.arg, "POSITIONAL_OR_KEYWORD", k + offset >= first_default)
        for k, p in enumerate(positional)
    ]
    out += [
        (p.arg, "KEYWORD_ONLY", d is not None)
        for p, d in zip(a.kwonlyargs, a.kw_defaults, strict=True)
    ]
    return out


def _signed() -> list[tuple[str, object, ast.FunctionDef]]:
    """Every compiled callable with a text signature, and its stub."""
    out = []
    for name in _core.__all__:
        obj = getattr(_core, name)
        if inspect.isclass(obj) and name not in EXCEPTIONS:
            node = STUB_TOP.get(name)
            members = _stub_names(node.body) if isinstance(node, ast.ClassDef) else {}
            if _signature(obj) is not None:
                out.append((f"{name}()", obj, members.get("__init__")))
            for member in sorted(_members(obj)):
                attr = getattr(obj, member)
                if callable(attr) and _signature(attr) is not None:
                    out.append((f"{name}.{member}", attr, members.get(member)))
        elif callable(obj) and not inspect.isclass(obj) and _signature(obj) is not None:
            out.append((name, obj, STUB_TOP.get(name)))
    return out


SIGNED = _signed()


def test_the_signatures_are_checked():
    assert len(SIGNED) > 50, [name for name, _obj, _stub in SIGNED]


@pytest.mark.parametrize(("name", "obj", "stub"), SIGNED, ids=[s[0] for s in SIGNED])
def test_every_signature_matches_the_stub(name, obj, stub):
    assert isinstance(stub, ast.FunctionDef), f"{name}: no def in the stub"
    assert _stub_signature(stub) == _signature(obj), name
