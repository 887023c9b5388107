"""No crate's file-level import graph has a circle (`scripts/rust_module_graph.py`)."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "rust_module_graph.py"


def run(*args):
    return subprocess.run(
        [sys.executable, str(SCRIPT), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize("crate", ["sfa_core", "sfa_sim", "sfa_proto", "sfa_py", "sfa_live"])
def test_no_crate_has_an_import_circle(crate):
    result = run(ROOT / "crates" / crate / "src")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "no circles" in result.stdout


def test_control_imports_nothing_of_runtime_or_plant():
    """The law sits below the machinery around it: sfa_core's control/ files import only each
    other and the crate root's sample.rs, telemetry.rs and error.rs."""
    result = run(ROOT / "crates" / "sfa_core" / "src", "--edges")
    edges = [line.split("(")[0] for line in result.stdout.splitlines() if " -> " in line]
    from_control = [e for e in edges if e.strip().startswith("control/")]
    assert from_control, result.stdout
    upward = [e for e in from_control if "-> runtime/" in e or "-> plant/" in e]
    assert not upward, upward


def write_crate(src, files):
    for name, text in files.items():
        path = src / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_a_circle_is_found_and_a_facade_is_not_one(tmp_path):
    write_crate(
        tmp_path,
        {
            "lib.rs": "pub mod a;\npub mod b;\npub use a::A;\n",
            # a/mod.rs only declares and re-exports its child: no edge of its own
            "a/mod.rs": "mod inner;\npub use inner::A;\npub struct Top;\n",
            "a/inner.rs": "use super::Top;\npub struct A(Top, crate::b::B);\n",
            "b.rs": "// use crate::a::A; in a comment is not an edge\n"
            'const S: &str = "crate::a::A";\n'
            "pub struct B;\n"
            "pub fn f(_a: crate::A) {}\n"
            "#[cfg(test)]\nmod tests {\n    use crate::a::Top;\n}\n",
        },
    )
    result = run(tmp_path)
    assert result.returncode == 1, result.stdout + result.stderr
    # crate::A is followed through the re-exports to the file that defines it
    assert "circle 1 (2 files): a/inner.rs, b.rs" in result.stdout
    assert "a/mod.rs" not in result.stdout.split("circle 1")[1]
    assert run(tmp_path, "--allow-circles").returncode == 0


def test_test_modules_and_comments_are_not_edges(tmp_path):
    write_crate(
        tmp_path,
        {
            "lib.rs": "pub mod a;\npub mod b;\n",
            "a.rs": "use crate::b::B;\npub struct A(B);\n",
            "b.rs": "/* crate::a::A */ pub struct B;\n#[cfg(test)]\nmod tests;\n",
            "b/tests.rs": "use crate::a::A;\n",
        },
    )
    result = run(tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "3 files, 1 edges" in result.stdout
