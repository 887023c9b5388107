"""E-stop on the signals that end a program: what a lab script or the CLI wants before it exits."""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

#: The signals that e-stop: Ctrl-C, kill, a closed terminal, Ctrl-\.
ESTOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)


class Terminated(KeyboardInterrupt):
    """SIGTERM, SIGHUP or SIGQUIT, raised like Ctrl-C's ``KeyboardInterrupt`` (see
    ``estop_on_signals``), so that code which keeps its partial results on Ctrl-C keeps them on
    these too. ``exit_status`` is the shell's 128 + the signal number (143 for SIGTERM)."""

    exit_status = 128 + signal.SIGTERM
    signame = "SIGTERM"

    def __init__(self, signum: int = signal.SIGTERM) -> None:
        super().__init__(signal.Signals(signum).name)
        self.exit_status = 128 + int(signum)
        self.signame = signal.Signals(signum).name


@contextmanager
def estop_on_signals(target: Any, *, sigterm_as_interrupt: bool = False) -> Iterator[None]:
    """Within the block, SIGINT, SIGTERM, SIGHUP and SIGQUIT e-stop ``target`` (a
    ``Controller`` or a ``SerialPlant``: anything with ``estop()``) first, then end the program
    as they normally would: SIGINT raises ``KeyboardInterrupt``, the others ``SystemExit(128 +
    signal)`` (or, with ``sigterm_as_interrupt``, ``Terminated``, a ``KeyboardInterrupt``: the
    CLI uses it to keep what was measured). A ``Controller``'s recordings then end with
    ``ended_by`` naming the signal (``Controller.note_signal``). The previous handlers come
    back afterwards. Main thread only (a Python rule).

    ``Controller.estop()`` and ``SerialPlant.estop()`` never block and take no lock, so they are
    safe inside a Python signal handler. Python runs handlers in the main thread between
    bytecodes; while the main thread waits in ``run_for`` or a bring-up drive the Rust side
    checks for signals every 20 ms with the GIL released, so the handler runs within that time.
    A drive or a loop running in another thread needs no handler at all to stop: the e-stop is
    an atomic flag they read.

    The handlers are installed whatever the signal's disposition was: a program started under
    ``nohup`` or as a background job without job control inherits SIGINT (and SIGHUP) ignored,
    and Ctrl-C or a closed terminal must still e-stop the pumps."""

    def handler(signum: int, _frame: Any) -> None:
        target.estop()
        note = getattr(target, "note_signal", None)  # a Controller's recordings say why
        if note is not None:
            note(signal.Signals(signum).name)
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        if sigterm_as_interrupt:
            raise Terminated(signum)
        raise SystemExit(128 + signum)

    previous = {sig: signal.signal(sig, handler) for sig in ESTOP_SIGNALS}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block SIGINT raises ``KeyboardInterrupt`` (even if it was ignored at start)
    and SIGTERM, SIGHUP and SIGQUIT raise ``Terminated`` (a ``KeyboardInterrupt``): code without
    anything to e-stop (a sweep's parent, whose robots e-stop in their own processes) then ends
    the same way on each. Main thread only."""

    def handler(signum: int, _frame: Any) -> None:
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise Terminated(signum)

    previous = {sig: signal.signal(sig, handler) for sig in ESTOP_SIGNALS}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
