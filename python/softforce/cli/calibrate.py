"""`softforce calibrate`: every option and path checked before a port is opened; a result that
cannot be saved is printed and written to a fallback file; faults and interrupts reported."""

from __future__ import annotations

import argparse
import datetime
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from ..calibration import Calibration
from ..calibration.procedures import calibrate as run_calibration
from ..calibration.procedures import check_sweep_points, default_load_poses, default_loads
from ..config import ControllerConfig
from ..controller import Controller
from ..errors import ConfigError, ControllerError, SensorError, SerialError
from ..plant import SimPlant
from ..signals import estop_on_signals
from . import checks, export, live
from . import record as recording
from .checks import EXIT_FAULTS, EXIT_OK, UsageError
from .common import interrupt_status, save
from .outputs import distinct, output_file, read_file
from .progress import Progress

MAX_CHANNELS = 12


def calibrate(args: argparse.Namespace) -> int:
    kind, port = checks.plant(args.plant, ports=True)
    out = output_file("--out", args.out)
    json_path = output_file("--json", args.json)
    rec_path = recording.check(args.record)
    live.check(args.live)
    # --out is read too (its tare), and rewritten: its own input, nobody else's
    read_file("--out", out)  # its tare is read
    distinct({"--out": out, "--json": json_path, "--record": rec_path}, {"--plant": port})
    # which options apply to a simulated or a serial plant: cli.applies, before dispatch
    if port is not None and not 1 <= args.channels <= MAX_CHANNELS:
        raise UsageError("--channels", f"must be 1..{MAX_CHANNELS}; got {args.channels}")
    n = ControllerConfig.paper(kind).n if kind else args.channels
    try:
        check_sweep_points(args.points, n)
    except Exception as e:  # ConfigError naming "points": say it as the option
        raise UsageError("--points", getattr(e, "rule", str(e))) from None

    if port is None:
        plant = SimPlant(kind, seed=args.seed, variation=args.variation)
        cfg = ControllerConfig.paper(kind)
        name = f"SimPlant.{kind}(seed={args.seed}, variation={args.variation:g})"
        clock = "virtual"
    else:
        from ..netft import NetFT
        from ..serial import SerialPlant

        sensor = None
        if args.netft is not None:
            try:
                sensor = NetFT(args.netft)
            except ConfigError as e:  # the address (or its port) does not parse
                raise UsageError("--netft", getattr(e, "rule", str(e))) from None
            except SensorError as e:
                print(f"softforce calibrate: {e}", file=sys.stderr)
                return EXIT_FAULTS
        try:
            plant = SerialPlant(
                port,
                args.baudrate,
                args.channels,
                link_timeout_periods=args.link_timeout_periods,
                force_sensor=sensor,
            )
        except SerialError as e:
            if sensor is not None:
                sensor.stop()
            print(f"softforce calibrate: {e}", file=sys.stderr)
            return EXIT_FAULTS
        cfg = ControllerConfig.paper("see" if plant.channels == 3 else "sfa")
        name = f"SerialPlant({port!r})" + (f" + NetFT({args.netft!r})" if args.netft else "")
        clock = "realtime"
    # A tare in --out (softforce bringup PORT tare --out FILE) is applied while calibrating, so
    # the fits see gauge pressure, and kept in the file written.
    tare = _tare_of(out)
    if tare is not None:
        cfg.pressure_offset_kpa = tare.tolist()
        print(f"softforce calibrate: the tare of {out} applied ({tare.tolist()} kPa)")
    print(f"softforce calibrate: {name}")
    wall_start = time.perf_counter()
    # one unit per item line: the sweep's poses, two flow runs per flow, the load steps at
    # every pose, and the three fit lines
    poses = len(default_load_poses(n, args.seed)) * len(default_loads(cfg.m))
    total = args.points + 2 * 10 + poses + 3
    say = Progress(total, unit="item", desc="calibrate", quiet=args.quiet)
    with Controller(cfg, plant, clock=clock) as ctl, say:
        rec = recording.start(ctl, rec_path, args)
        live.start(ctl, args, getattr(say, "note", print))
        try:
            with estop_on_signals(ctl, sigterm_as_interrupt=True):
                result = run_calibration(
                    ctl,
                    plant=name,
                    sweep_points=args.points,
                    seed=args.seed,
                    progress=say,
                )
        except KeyboardInterrupt as stop:
            print(
                "softforce calibrate: interrupted; the pumps were stopped. Nothing was fitted: "
                "the fits need all three stages (sweep, flow runs, load steps).",
                file=sys.stderr,
            )
            ctl.stop()
            recording.report(rec)
            return interrupt_status(stop)
        except ControllerError as e:
            print(f"softforce calibrate: {e}", file=sys.stderr)
            ctl.stop()
            recording.report(rec)
            return EXIT_FAULTS
        stats = ctl.stats()
    recording.report(rec)
    if tare is not None:
        result.pressure_offset_kpa = tare
    print()
    print(result.summary())
    saved = _save(result, out)
    print(
        f"\nwrote {saved} ({stats['elapsed_s']:.0f} s of robot time in "
        f"{time.perf_counter() - wall_start:.1f} s wall)"
    )
    if json_path is not None:
        record = export.record("calibrate", vars(args), cfg)
        record.update(calibration=result.to_dict(), file=str(saved), stats=stats)
        if not save(
            "--json", json_path, "results written to", lambda: export.write_json(json_path, record)
        ):
            return EXIT_FAULTS
    return EXIT_OK if saved == out else EXIT_FAULTS


def _tare_of(out: Path | None) -> Any:
    """The [tare] offsets of an existing ``out`` (None: no file, or no tare in it)."""
    if out is None or not out.exists():
        return None
    from ..bringup import read_tare

    try:
        return read_tare(out)
    except (OSError, ValueError) as e:  # tomllib.TOMLDecodeError is a ValueError
        raise UsageError("--out", f"{out} exists but is not a calibration TOML ({e})") from None


def _save(result: Calibration, out: Path) -> Path:
    """Write ``out``; if that fails (the disk filled, the folder went away), write a fallback
    file in the working folder (or the temporary one) and say where."""
    try:
        return result.to_toml(out)
    except OSError as e:
        stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
        for folder in (Path.cwd(), Path(tempfile.gettempdir())):
            fallback = folder / f"softforce-calibration-{stamp}.toml"
            try:
                result.to_toml(fallback)
            except OSError:
                continue
            print(
                f"softforce calibrate: could not write {out} ({e}); the calibration above is "
                f"saved to {fallback} instead",
                file=sys.stderr,
            )
            return fallback
        raise
