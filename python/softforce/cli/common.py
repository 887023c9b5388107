"""What the commands share once their work ran: writing the JSON and the plot, and the exit
status from the faults and the interrupt (the checks before the work are in ``checks``)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from . import export
from .checks import EXIT_FAULTS, EXIT_OK


def write_outputs(outputs: dict, record: dict[str, Any], plot: Any) -> None:
    """``--json`` (the record) and ``--plot`` (``plot(path)``), where they were asked for."""
    if outputs.get("json") is not None:
        print(f"results written to {export.write_json(outputs['json'], record)}")
    if outputs.get("plot") is not None:
        print(f"plot saved to {plot(outputs['plot'])}")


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
