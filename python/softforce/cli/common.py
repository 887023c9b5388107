"""What the commands share once their work ran: writing the JSON and the plot, and the exit
status from the faults and the interrupt (the checks before the work are in ``checks``)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

from . import export
from .checks import EXIT_FAULTS, EXIT_OK


def write_outputs(outputs: dict, record: dict[str, Any], plot: Any) -> bool:
    """``--json`` (the record) and ``--plot`` (``plot(path)``), where they were asked for;
    False if one could not be written (said on stderr; the other is still written)."""
    ok = True
    if outputs.get("json") is not None:
        path = outputs["json"]
        ok &= save("--json", path, "results written to", lambda: export.write_json(path, record))
    if outputs.get("plot") is not None:
        path = outputs["plot"]
        ok &= save("--plot", path, "plot saved to", lambda: plot(path))
    return ok


def save(option: str, path: Any, said: str, write: Callable[[], Any]) -> bool:
    """``write()``, then "``said`` PATH"; a write that fails after the work (the paths were
    tried before it, so the disk filled or the folder went away meanwhile) is one line on
    stderr naming the option, and False: the file is written whole or not at all
    (``softforce.files``), so whatever was at ``path`` before is still there."""
    try:
        written = write()
    except OSError as e:
        print(
            f"softforce: {option}: could not write {path} ({e.strerror or e}); any file there "
            "before is unchanged",
            file=sys.stderr,
        )
        return False
    print(f"{said} {written}")
    return True


def unless_unsaved(status: int, saved: bool) -> int:
    """The exit status: 1 instead of 0 when an output could not be written."""
    return EXIT_FAULTS if status == EXIT_OK and not saved else status


def interrupt_status(stop: BaseException) -> int:
    """The exit status of an interrupt: its signal's (130 SIGINT, 143 SIGTERM)."""
    return getattr(stop, "exit_status", 130)


def exit_status(
    args: argparse.Namespace, faults: list[str], interrupted: Any, fault_stop: bool = False
) -> int:
    """The exit status: an interrupt's; 1 for a fault that stopped the work (whatever
    ``--allow-faults`` says: it was not one to step past) or any fault without it; else 0."""
    if interrupted is not None:
        return interrupt_status(interrupted)
    if fault_stop:
        return EXIT_FAULTS
    if faults and not args.allow_faults:
        print(
            f"softforce: {len(faults)} fault(s) latched; exit status 1 (--allow-faults accepts "
            "them)",
            file=sys.stderr,
        )
        return EXIT_FAULTS
    return EXIT_OK
