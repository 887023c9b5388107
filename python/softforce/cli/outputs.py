"""Outputs never overwrite inputs: before any work, every path a command writes is checked
against every path it reads and every other path it writes (symlinks followed, hard links
caught), and tried for writing, so that a result is never lost after the work is done.

The commands check each path (``output_file``, ``output_dir``, ``plot_file``; ``record.check``
for --record), then call ``distinct`` with all of them. The writing itself is
``softforce.files`` (a temporary file beside the output, then a rename)."""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Iterable
from pathlib import Path

from ..files import in_place, sync, temporary_beside
from . import checks
from .checks import UsageError

Paths = str | Path | Iterable[str | Path] | None


def output_file(option: str, path: str | None) -> Path | None:
    """A file the command will write at the end: its folder must exist and be writable now
    (tried: ``writable``), so that no work is done for a result that cannot be saved."""
    if path is None:
        return None
    p = Path(path)
    if p.is_dir():
        raise UsageError(option, f"{path} is a directory; give a file name")
    folder = p.parent if str(p.parent) else Path(".")
    if not folder.is_dir():
        raise UsageError(option, f"folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise UsageError(option, f"folder {folder} is not writable")
    if p.exists() and not os.access(p, os.W_OK):
        raise UsageError(option, f"{path} exists and is not writable")
    writable(option, p)
    return p


def output_dir(option: str, path: str | None) -> Path | None:
    """A folder the command will fill: it exists and is writable, or its parent is (tried:
    ``writable_dir``)."""
    if path is None:
        return None
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise UsageError(option, f"{path} exists and is not a folder")
        if not os.access(p, os.W_OK):
            raise UsageError(option, f"folder {path} is not writable")
        writable_dir(option, p)
        return p
    parent = p.parent if str(p.parent) else Path(".")
    if not (parent.is_dir() and os.access(parent, os.W_OK)):
        raise UsageError(option, f"cannot create {path}: {parent} is not a writable folder")
    writable_dir(option, p)
    return p


def plot_file(option: str, path: str | None) -> Path | None:
    """A plot to save: matplotlib importable, a format it writes, a writable folder."""
    if path is None:
        return None
    checks.extra(option, "matplotlib", "saving a plot", "plot")
    from ..experiments.plots import output_path

    try:
        final = output_path(path)
    except RuntimeError as e:
        raise UsageError(option, str(e)) from None
    return output_file(option, str(final))


def read_file(option: str, path: str | Path | None) -> None:
    """A file the command reads (``--calibration``, or an ``--out`` it merges into) must be a
    regular file where it exists: ``/dev/zero`` would be read for ever."""
    if path is not None and in_place(Path(path)):
        raise UsageError(option, f"{path} is not a regular file")


def writable(option: str, path: Path) -> None:
    """``path`` can really be written (tried, not guessed from mode bits, which root passes):
    a device is opened for appending and written zero bytes (``/dev/full`` says ENOSPC; a
    pipe is left untried); anywhere else a probe file is created beside it, written, flushed
    to the disk and removed (a read-only or full file system, or ``/proc``, says so)."""
    if in_place(path):
        _probe_in_place(option, path)
        return
    folder = path.parent if str(path.parent) else Path(".")
    try:
        probe = temporary_beside(path)
    except OSError as e:
        raise UsageError(
            option, f"cannot write {path}: {folder} refuses a new file ({_why(e)})"
        ) from None
    try:
        fd = os.open(probe, os.O_WRONLY)
        try:
            os.write(fd, b"\0")
            sync(fd)
        finally:
            os.close(fd)
    except OSError as e:
        raise UsageError(option, f"cannot write {path}: {_why(e)}") from None
    finally:
        with contextlib.suppress(OSError):
            os.unlink(probe)


def writable_dir(option: str, path: Path) -> None:
    """The folder ``path`` can be filled: an existing one takes a probe file, or its parent
    takes a new folder (made and removed), so it can be created at the end."""
    if path.is_dir():
        writable(option, path / "probe")
        return
    parent = path.parent if str(path.parent) else Path(".")
    try:
        os.rmdir(tempfile.mkdtemp(dir=parent, prefix=f".{path.name}."))
    except OSError as e:
        raise UsageError(option, f"cannot create {path} in {parent} ({_why(e)})") from None


def distinct(outputs: dict[str, Paths], inputs: dict[str, Paths]) -> None:
    """No output is an input, nor another option's output: ``outputs`` and ``inputs`` map
    each option to its path or paths (None: not given). Raises ``UsageError`` naming the
    output's option, e.g. "--record: cal.toml is also --calibration's input"."""
    seen: list[tuple[str, Path]] = []
    for option, paths in outputs.items():
        for path in _each(paths):
            for other, known in _pairs(inputs):
                if _same(path, known):
                    raise UsageError(option, f"{path} is also {other}'s input")
            for other, known in seen:
                if _same(path, known):
                    what = "written twice" if other == option else f"also {other}'s output"
                    raise UsageError(option, f"{path} is {what}")
            seen.append((option, path))


def _pairs(options: dict[str, Paths]) -> list[tuple[str, Path]]:
    return [(option, p) for option, paths in options.items() for p in _each(paths)]


def _each(paths: Paths) -> list[Path]:
    if paths is None:
        return []
    if isinstance(paths, str | Path):
        return [Path(paths)]
    return [Path(p) for p in paths if p is not None]


def _same(a: Path, b: Path) -> bool:
    """The same file: one resolved path (symlinks followed), or, both existing, one inode."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist (yet)
        return False


def _probe_in_place(option: str, path: Path) -> None:
    if stat.S_ISFIFO(os.stat(path).st_mode):
        # a pipe is not tried: closing the probe would end its reader's input (EOF)
        return
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_NONBLOCK)
    except OSError as e:
        raise UsageError(option, f"cannot write {path} ({_why(e)})") from None
    try:
        os.write(fd, b"")
    except OSError as e:
        raise UsageError(option, f"cannot write {path} ({_why(e)})") from None
    finally:
        os.close(fd)


def _why(e: OSError) -> str:
    return e.strerror or str(e)
