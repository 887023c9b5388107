"""`softforce emulate` (the simulated robot behind the serial protocol) and `softforce ports`."""

from __future__ import annotations

import argparse
import sys
import time

from ..errors import ConfigError, SensorError, SerialError
from ..plant import SimPlant
from . import checks
from .checks import EXIT_FAULTS, EXIT_OK, UsageError


def emulate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..serial import Emulator

    kind, _ = checks.plant(args.plant, ports=False)
    if not Path(args.port).exists():
        raise UsageError("--port", f"{args.port} does not exist (make a pty pair with socat)")
    try:
        emulator = Emulator(
            SimPlant(kind, seed=args.seed),
            host_clocking=not args.free_running_only,
            bringup=bringup_options(args),
            serial=args.serial,
            protocol_version=args.protocol_version,
        )
    except ConfigError as e:
        option = {"serial": "--serial", "protocol_version": "--protocol-version"}
        raise UsageError(option.get(e.field, e.field), e.rule) from e
    try:
        emulator.start(args.port, args.baudrate)
    except SerialError as e:
        print(f"softforce emulate: {e}", file=sys.stderr)
        return EXIT_FAULTS
    netft = None
    if args.netft is not None:
        try:
            netft = emulator.serve_netft(args.netft)
        except (SensorError, ConfigError) as e:
            emulator.stop()
            print(f"softforce emulate: --netft: {e}", file=sys.stderr)
            return EXIT_FAULTS
    identity = (
        f"serial {emulator.serial_number}, boot ID {emulator.boot_id:#010x}"
        if emulator.serial_number
        else "no identity"
    )
    print(
        f"softforce emulate: simulated {kind.upper()} (seed {args.seed}) on {args.port} "
        f"at {args.baudrate} baud, protocol v{emulator.protocol_version} ({identity})"
        f"{' (free-running only)' if args.free_running_only else ''}"
        f"{f', Net F/T (RDT) on {netft}' if netft else ''}; Ctrl-C stops",
        flush=True,
    )
    try:
        while emulator.running:  # until Ctrl-C, or the port goes away
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        emulator.stop()
    print(f"stopped: {emulator.stats()}")
    if netft:
        print(f"Net F/T: {emulator.netft_stats()}")
    return EXIT_OK


def add_bringup_options(p: argparse.ArgumentParser) -> None:
    """The emulated device's bring-up hardware (docs/bringup.md, protocol revision 2)."""
    p.add_argument("--home-switch", action="store_true", help="syringes with home switches")
    p.add_argument("--reservoir-valve", action="store_true", help="a valve per pump to a reservoir")
    p.add_argument(
        "--air-ml",
        type=float,
        metavar="ML",
        help="air in each line at power-up, which priming washes out (default: the robot's own)",
    )
    p.add_argument(
        "--pressure-offset-kpa",
        type=float,
        default=0.0,
        metavar="KPA",
        help="the transducers' zero error, for the tare to find (default 0)",
    )


def bringup_options(args: argparse.Namespace) -> dict[str, object]:
    if args.air_ml is not None and not 0 <= args.air_ml <= 5:
        raise UsageError("--air-ml", f"must be in 0..5 ml; got {args.air_ml}")
    if not abs(args.pressure_offset_kpa) <= 100:
        raise UsageError(
            "--pressure-offset-kpa", f"must be within +-100 kPa; got {args.pressure_offset_kpa}"
        )
    return {
        "home_switch": args.home_switch,
        "reservoir_valve": args.reservoir_valve,
        "air_ml": args.air_ml,
        "pressure_offset_kpa": args.pressure_offset_kpa,
    }


def ports(_args: argparse.Namespace) -> int:
    from ..serial import list_ports_latency

    found = list_ports_latency()
    if not found:
        print("no serial ports found")
        return EXIT_OK
    rows = [
        ("PORT", "DESCRIPTION", "HARDWARE ID", "LATENCY (at 250 Hz)"),
        *((dev, desc, hwid, lat.line()) for dev, desc, hwid, lat in found),
    ]
    widths = [max(len(str(r[i])) for r in rows) for i in range(4)]
    for row in rows:
        print("  ".join(str(c).ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
    return EXIT_OK
