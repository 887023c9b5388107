"""The package's import graph is one-way: ``scripts/python_import_graph.py`` finds no circle,
neither of top-level imports (an error) nor through type-only or function-local ones, and no
module imports another's private name."""

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "python_import_graph.py"
PACKAGE = ROOT / "python" / "softforce"


def _script():
    spec = importlib.util.spec_from_file_location("python_import_graph", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_the_package_has_no_import_circle():
    graph = _script()
    lines, errors = graph.report(PACKAGE)
    assert errors == 0, "\n".join(lines)
    assert not [line for line in lines if "circle through" in line], "\n".join(lines)


def test_no_module_imports_another_modules_private_name():
    graph = _script()
    _edges, private = graph.graph(PACKAGE)
    assert private == []


def test_the_script_finds_a_circle_of_top_level_imports(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from .b import x\n")
    (pkg / "b.py").write_text("from . import c\nx = 1\n")
    (pkg / "c.py").write_text("from .a import x\n")
    (pkg / "d.py").write_text("def f():\n    from .e import y\n")
    (pkg / "e.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .d import f\ny = 1\n"
    )
    graph = _script()
    lines, errors = graph.report(pkg)
    assert errors == 1, lines
    assert "ERROR: a circle of top-level imports: pkg.a, pkg.b, pkg.c" in lines
    assert any(
        line.startswith("note: a circle through") and "pkg.d, pkg.e" in line for line in lines
    ), lines
    assert graph.main([str(pkg)]) == 1
