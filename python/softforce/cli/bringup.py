"""`softforce bringup PORT [PORT ...] {home,tare,prime,refill,all}`: the bring-up procedures of
``softforce.bringup`` on a serial pump controller (several boards: one after the other), with
their reports."""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from .. import _core
from .. import bringup as bu
from ..errors import SerialError
from ..signals import Terminated, estop_on_signals
from . import checks
from .checks import EXIT_FAULTS, EXIT_OK, UsageError
from .common import interrupt_status, save
from .outputs import distinct, output_file, read_file
from .progress import Progress

MAX_CHANNELS = 12
STEPS = (*bu.STEPS, "all")


def prompt(assume_yes: bool) -> bu.Confirm:
    """The manual steps' confirmation: the instruction on stdout, Enter on stdin goes on; "n"
    or the end of stdin aborts the step (nothing moves meanwhile)."""

    def confirm(instruction: str) -> bool:
        print(f"  manual step: {instruction}", flush=True)
        if assume_yes:
            print("  (--yes: taken as done)", flush=True)
            return True
        print("  press Enter when done, or n then Enter to abort: ", end="", flush=True)
        line = sys.stdin.readline()
        return bool(line) and line.strip().lower() not in ("n", "no")

    return confirm


def bringup(args: argparse.Namespace) -> int:
    """The steps with their reports; the tare merged into a calibration TOML (``--out``; several
    boards: one list in port order, written only when every board's tare finished). Every option
    is checked before the port is opened; a fault ends the step with the pumps stopped (exit 1);
    Ctrl-C stops the pumps and keeps the finished steps' reports (exit 130; SIGTERM the same,
    exit 143)."""
    for port in args.port:
        if not Path(port).exists():
            raise UsageError("PORT", f"{port} does not exist")
    if len(set(args.port)) != len(args.port):
        raise UsageError("PORT", "a port is named twice")
    channels = _channels(args.channels, len(args.port))
    steps = list(bu.STEPS) if args.step == "all" else [args.step]
    out = output_file("--out", args.out)
    read_file("--out", out)
    distinct({"--out": out}, {"PORT": args.port})  # --out is read and merged: its own input
    if out is not None and "tare" not in steps:
        raise UsageError("--out", "stores the tare: use it with the tare step (or all)")
    if out is not None and out.exists():
        try:
            tomllib.loads(out.read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise UsageError("--out", f"{out} is not a TOML file ({e})") from None

    tares: list[Any] = []
    status = EXIT_OK
    for k, (port, n) in enumerate(zip(args.port, channels, strict=True)):
        if len(args.port) > 1:
            print(f"softforce bringup: board {k + 1}/{len(args.port)}")
        status, tare = _board(args, port, n, steps)
        if status != EXIT_OK:
            break  # the next boards are not touched: this one's fault is for a person first
        tares.append(tare)
    finished = status == EXIT_OK and len(tares) == len(args.port)
    if out is not None and finished and all(t is not None and t.ok for t in tares):
        offsets = np.concatenate([np.atleast_1d(t.offset_kpa) for t in tares])
        if not save("--out", out, "wrote the tare to", lambda: bu.save_tare(out, offsets)):
            status = EXIT_FAULTS
    elif out is not None:
        print(f"softforce bringup: no tare finished; {out} was not changed", file=sys.stderr)
    return status


def _channels(text: str, boards: int) -> list[int]:
    """--channels: one count for every board, or one per board ("3,3")."""
    try:
        counts = [int(v) for v in str(text).split(",")]
    except ValueError:
        raise UsageError(
            "--channels", f"must be N or N,M,... (one per port); got {text!r}"
        ) from None
    if len(counts) == 1:
        counts *= boards
    if len(counts) != boards:
        raise UsageError("--channels", f"has {len(counts)} counts for {boards} ports")
    for count in counts:
        if not 1 <= count <= MAX_CHANNELS:
            raise UsageError("--channels", f"must be 1..{MAX_CHANNELS} each; got {count}")
    return counts


def _board(args: argparse.Namespace, port: str, channels: int, steps: list[str]) -> tuple[int, Any]:
    """The steps on one board: its exit status and its tare report (None if not run)."""
    from ..serial import SerialPlant

    try:
        plant = SerialPlant(
            port,
            args.baudrate,
            channels,
            watchdog_ms=args.watchdog_ms,
            link_timeout_periods=args.link_timeout_periods,
        )
    except SerialError as e:
        print(f"softforce bringup: {e}", file=sys.stderr)
        return EXIT_FAULTS, None
    caps = plant.capabilities()[1]
    have = [
        name
        for name, bit in (("home switch", bu.HOME_SWITCH), ("reservoir valve", bu.RESERVOIR_VALVE))
        if caps & bit
    ]
    print(
        f"softforce bringup: {port}, {plant.channels} channel(s), "
        f"{', '.join(have) if have else 'no home switch, no reservoir valve'}; "
        f"steps: {', '.join(steps)}"
    )
    reports: dict[str, Any] = {}
    say = Progress(0, unit="step", desc="bringup", quiet=args.quiet, bar=False)

    def finished(name: str, report: Any) -> None:
        reports[name] = report
        for line in report.lines():
            say.note(line)

    status = EXIT_OK
    try:
        # Ctrl-C, SIGTERM, SIGHUP, SIGQUIT: e-stop the plant (the drive on it ends at once),
        # even when started with SIGINT ignored (nohup, a background job)
        with say, estop_on_signals(plant, sigterm_as_interrupt=True):
            bu.run_procedures(
                plant, steps, confirm=prompt(args.yes), progress=say, on_report=finished
            )
    except KeyboardInterrupt as stop:
        if isinstance(stop, bu.BringupInterrupted) and stop.report not in reports.values():
            finished("interrupted step", stop.report)
        why = f"terminated ({stop.signame})" if isinstance(stop, Terminated) else "interrupted"
        if isinstance(stop, bu.BringupInterrupted):
            why = stop.why
        print(f"softforce bringup: {why}; the pumps were stopped", file=sys.stderr)
        status = interrupt_status(stop)
    finally:
        del plant  # STOP and close the port before anything else is reported
    if status == EXIT_OK and not all(r.ok for r in reports.values()):
        status = EXIT_FAULTS
    if status == EXIT_OK and len(reports) < len(steps):
        status = EXIT_FAULTS
    return status, reports.get("tare")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bringup",
        help="home, tare, prime and refill serial pumps before calibrating (docs/bringup.md)",
        description="The bring-up procedures on a serial pump controller: home (zero volume "
        "at the home switches, or at marks a person confirms), tare (each transducer's zero, "
        "with --out merged into a calibration TOML), prime (flush the entrapped air; report "
        "what is left, in ml; the tip must be free), refill (top the syringes up from the "
        "reservoir). `all` runs them in that order. Each stops at any fault with the pumps "
        "stopped.",
    )
    p.add_argument(
        "port",
        metavar="PORT",
        nargs="+",
        help="the serial port of the pump controller; several for a robot on several boards "
        "(each brought up in turn, the next only once the one before succeeded)",
    )
    p.add_argument("step", choices=STEPS, help="which procedure (all: every one, in order)")
    checks.add_baudrate(p, "the port's baud rate (default 115200)")
    p.add_argument(
        "--channels",
        default="3",
        metavar="N[,M...]",
        help="pump channels, 1..12 (default 3): one count for every port, or one per port",
    )
    p.add_argument(
        "--watchdog-ms",
        type=checks.count(10, _core.WATCHDOG_MAX_MS),
        default=None,
        metavar="MS",
        help="the device watchdog: it stops the pumps when the host is silent this long "
        f"(10..{_core.WATCHDOG_MAX_MS}, default 100)",
    )
    p.add_argument(
        "--link-timeout-periods",
        type=checks.count(1),
        default=None,
        metavar="N",
        help="device periods without a new sample before a drive stops as a lost link "
        "(default 10, 40 ms at 250 Hz; at most 250 ms of them, 62 at 250 Hz)",
    )
    p.add_argument(
        "--out",
        metavar="FILE",
        help="calibration TOML to store the tare in (its [tare] section; the rest is kept)",
    )
    p.add_argument(
        "--yes",
        action="store_true",
        help="take the manual steps (homing, venting, refilling by hand) as already done",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines, only the reports")
