"""E-stop on SIGINT and SIGTERM: what a lab script or the CLI wants before it exits.

``Controller.estop()`` never blocks and takes no lock, so it is safe inside a Python signal
handler. Python runs handlers in the main thread between bytecodes; while the main thread waits in
``run_for`` the Rust side checks for signals every 20 ms with the GIL released, so the handler runs
within that time and the loop latches ``estop`` at its next tick.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C's ``KeyboardInterrupt`` (see ``estop_on_signals``), so that
    code which keeps its partial results on Ctrl-C keeps them on SIGTERM too."""

    exit_status = 128 + signal.SIGTERM


@contextmanager
def estop_on_signals(controller: Any, *, sigterm_as_interrupt: bool = False) -> Iterator[None]:
    """Within the block, SIGINT and SIGTERM e-stop ``controller`` first, then end the program
    as they normally would: SIGINT raises ``KeyboardInterrupt``, SIGTERM ``SystemExit(143)``
    (or, with ``sigterm_as_interrupt``, ``Terminated``, a ``KeyboardInterrupt``: the CLI uses
    it to keep what was measured). The previous handlers come back afterwards. Main thread only
    (a Python rule)."""

    def handler(signum: int, _frame: Any) -> None:
        controller.estop()
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        if sigterm_as_interrupt:
            raise Terminated
        raise SystemExit(128 + signum)

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block SIGTERM raises ``Terminated`` (a ``KeyboardInterrupt``), as Ctrl-C
    raises ``KeyboardInterrupt``: code without a controller (the bring-up drives, which stop
    their pumps on either) then ends the same way on both, and exits 143. Main thread only."""

    def handler(_signum: int, _frame: Any) -> None:
        raise Terminated

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
