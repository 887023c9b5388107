"""Files written whole or not at all: every file softforce writes (JSON, CSV, TOML, plots,
recordings) is first written to a temporary file beside it, then renamed over it, so a full
disk or an interrupt never leaves half a file where the old one was."""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
import stat
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

TEMP_SUFFIX = ".tmp"


def in_place(path: Path) -> bool:
    """True for an existing path that is not a regular file (``/dev/null``, a pipe, a
    terminal): written where it is, since a rename would replace the device with a file."""
    try:
        return not stat.S_ISREG(os.stat(path).st_mode)
    except FileNotFoundError:
        return False


def temporary_beside(path: str | Path) -> Path:
    """Create an empty, new temporary file in ``path``'s folder and return its name:
    ``.NAME.XXXXXXXX.tmp.SUFFIX`` (hidden, the suffix kept for the writers that go by it),
    with the mode ``path`` has, or a new file's (0666 less the umask)."""
    path = Path(path)
    try:
        mode = stat.S_IMODE(os.stat(path).st_mode)
    except FileNotFoundError:
        mode = 0o666  # the umask applies
    for _ in range(100):
        temp = path.with_name(f".{path.stem}.{secrets.token_hex(4)}{TEMP_SUFFIX}{path.suffix}")
        try:
            fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
        except FileExistsError:
            continue
        if mode != 0o666:
            os.fchmod(fd, mode)
        os.close(fd)
        return temp
    raise FileExistsError(f"no free temporary name beside {path}")


def finish(temp: Path, path: Path) -> None:
    """Flush ``temp`` to the disk, then rename it to ``path`` (replacing it): the one step
    where ``path`` changes, and it changes whole."""
    fd = os.open(temp, os.O_RDONLY)
    try:
        sync(fd)  # a full disk is told here, before the old file is replaced
    finally:
        os.close(fd)
    os.replace(temp, path)


def sync(fd: int) -> None:
    """``os.fsync``, where the file system has it (EINVAL: it has not, nothing to wait for)."""
    try:
        os.fsync(fd)
    except OSError as e:
        if e.errno != errno.EINVAL:
            raise


@contextlib.contextmanager
def replacing(path: str | Path) -> Iterator[Path]:
    """``with replacing(path) as temp:`` write ``temp``; on leaving the block ``temp`` is
    renamed to ``path``, and on an exception removed (``path`` untouched). A ``path`` that is
    a device or a pipe is yielded itself (written in place)."""
    path = Path(path)
    if in_place(path):
        yield path
        return
    temp = temporary_beside(path)
    try:
        yield temp
        finish(temp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(temp)
        raise


def write_with(path: str | Path, write: Callable[[Path], Any]) -> Path:
    """``write(temp)`` then rename ``temp`` to ``path``; returns ``path``."""
    path = Path(path)
    with replacing(path) as temp:
        write(temp)
    return path


def write_text(path: str | Path, text: str) -> Path:
    """``path.write_text(text)``, whole or not at all."""
    return write_with(path, lambda temp: temp.write_text(text))
