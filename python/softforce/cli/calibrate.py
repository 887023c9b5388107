"""`softforce calibrate`: every option and path checked before a port is opened; a result that
cannot be saved is printed and written to a fallback file; faults and interrupts reported."""

from __future__ import annotations

import argparse
import datetime
import functools
import signal
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from ..calibration import Calibration
from ..calibration.durations import protocol_seconds
from ..calibration.procedures import calibrate as run_calibration
from ..calibration.procedures import check_sweep_points, make_fits, partial_calibration
from ..calibration.stages import (
    StageFolder,
    Stages,
    differences,
    partial_folder,
    stage_identity,
)
from ..config import ControllerConfig
from ..controller import Controller
from ..errors import ConfigError, ControllerError, SensorError, SerialError
from ..models import is_model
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
    model = None
    if is_model(args.plant):
        kind, model = checks.python_model(args.plant, args.seed, "calibration")
        port = None
    else:
        kind, port = checks.plant(args.plant, ports=True)
    out = output_file("--out", args.out)
    json_path = output_file("--json", args.json)
    rec_path = recording.check(args.record)
    live.check(args.live)
    # --out is read too (its tare), and rewritten: its own input, nobody else's
    read_file("--out", out)  # its tare is read
    distinct(
        {"--out": out, "--json": json_path, "--record": rec_path},
        {"--plant": port if model is None else model.path},
    )
    # which options apply to a simulated or a serial plant: cli.applies, before dispatch
    if port is not None and not 1 <= args.channels <= MAX_CHANNELS:
        raise UsageError("--channels", f"must be 1..{MAX_CHANNELS}; got {args.channels}")
    n = ControllerConfig.paper(kind).n if kind else args.channels
    try:
        check_sweep_points(args.points, n)
    except Exception as e:  # ConfigError naming "points": say it as the option
        raise UsageError("--points", getattr(e, "rule", str(e))) from None

    sensor = None
    if model is not None:
        plant = model.build(args.seed)
        cfg = ControllerConfig.paper(kind)
        name = f"PythonPlant({model.text}, seed={args.seed})"
        clock = "virtual"
    elif port is None:
        plant = SimPlant(kind, seed=args.seed, variation=args.variation)
        cfg = ControllerConfig.paper(kind)
        name = f"SimPlant.{kind}(seed={args.seed}, variation={args.variation:g})"
        clock = "virtual"
    else:
        from ..netft import NetFT
        from ..serial import SerialPlant

        if args.netft is not None:
            try:
                sensor = NetFT(args.netft, http_port=args.netft_http_port)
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
    identity = stage_identity(
        cfg,
        points=args.points,
        sim=(kind, args.seed, args.variation) if kind is not None and model is None else None,
        plant=plant if kind is None else None,
        model=(model.text, args.seed, model.file_sha256()) if model is not None else None,
        reference_sensor=args.netft is not None,
    )
    try:
        folder, saved = _saved_stages(args, out, identity)
    except UsageError:
        if sensor is not None:
            sensor.stop()
        raise
    if tare is not None:
        print(f"softforce calibrate: the tare of {out} applied ({tare.tolist()} kPa)")
    print(f"softforce calibrate: {name}")
    if saved:
        print(
            f"softforce calibrate: resuming from {folder.folder}: {', '.join(saved)} saved, "
            "not measured again"
        )
    wall_start = time.perf_counter()
    protocol = protocol_seconds(cfg.n, cfg.m, args.points)
    robot_clock = RobotClock(protocol, saved)
    record = Stages(data=dict(saved), on_stage=_keeper(folder, identity, robot_clock))
    keep = functools.partial(
        _keep, args, cfg, record, folder, out, json_path, tare, identity=identity
    )
    with Controller(cfg, plant, clock=clock) as ctl:
        robot_clock.attach(ctl)
        say = Progress(
            round(sum(protocol.values())),
            unit="s",
            desc="calibrate (robot s)",
            quiet=args.quiet,
            count=robot_clock.count,
            initial=robot_clock.shown,
        )
        with say:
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
                        prompt=say.ask,  # the load steps on pumps: off the bar's line
                        stages=record,
                    )
            except KeyboardInterrupt as stop:
                ctl.stop()
                say.close()
                recording.report(rec)
                with _shielded():
                    keep(f"interrupted ({getattr(stop, 'signame', 'SIGINT')})")
                return interrupt_status(stop)
            except ControllerError as e:
                # a model's exception is in the message (plant_error: PythonPlant.error)
                print(f"softforce calibrate: {e}", file=sys.stderr)
                ctl.stop()
                say.close()
                recording.report(rec)
                keep("stopped by the fault")
                return EXIT_FAULTS
            stats = ctl.stats()
    recording.report(rec)
    if tare is not None:
        result.pressure_offset_kpa = tare
    print()
    print(result.summary())
    saved_to = _save(result, out)
    print(
        f"\nwrote {saved_to} ({stats['elapsed_s']:.0f} s of robot time in "
        f"{time.perf_counter() - wall_start:.1f} s wall"
        + (f"; {len(saved)} stage(s) resumed from {folder.folder}" if saved else "")
        + ")"
    )
    if json_path is not None:
        data = export.record("calibrate", vars(args), cfg)
        data.update(
            calibration=result.to_dict(),
            file=str(saved_to),
            stats=stats,
            **_status(record, result),
        )
        if not save(
            "--json", json_path, "results written to", lambda: export.write_json(json_path, data)
        ):
            return EXIT_FAULTS
    if saved_to == out:
        folder.remove()  # the calibration is whole: its stages are in it
    return EXIT_OK if saved_to == out else EXIT_FAULTS


@contextmanager
def _shielded() -> Iterator[None]:
    """SIGINT and SIGTERM ignored while what was measured is written (well under a second):
    a second Ctrl-C then cannot leave the calibration half kept. The pumps are already
    stopped."""
    previous = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


class RobotClock:
    """The progress bar in robot seconds of the protocol (``durations.protocol_seconds``), so
    its ETA on pumps is the protocol's seconds left, not a count of unequal items: a finished
    stage counts its computed seconds; the stage running counts the robot seconds since it
    began, up to its own computed length (a person's time at a prompt is not protocol time).
    ``count`` is the ``Progress`` callback: the seconds gained since the last line."""

    def __init__(self, protocol: dict[str, float], done: Any) -> None:
        self.protocol = protocol
        self.done = set(done)
        self.ctl: Any = None
        self.start = 0.0
        self.shown = round(self.position())

    def attach(self, ctl: Any) -> None:
        self.ctl = ctl
        self.start = self._elapsed()

    def stage_done(self, name: str) -> None:
        self.done.add(name)
        self.start = self._elapsed()

    def position(self) -> float:
        base = sum(s for name, s in self.protocol.items() if name in self.done)
        running = next((name for name in self.protocol if name not in self.done), None)
        if running is None or self.ctl is None:
            return base
        return base + min(max(self._elapsed() - self.start, 0.0), self.protocol[running])

    def count(self, _line: str) -> int:
        now = round(self.position())
        step, self.shown = now - self.shown, max(now, self.shown)
        return max(step, 0)

    def _elapsed(self) -> float:
        return float(self.ctl.stats()["elapsed_s"]) if self.ctl is not None else 0.0


#: Each identity key, as the user would change it.
_IDENTITY_OPTIONS = {
    "plant": "--plant",
    "seed": "--seed",
    "variation": "--variation",
    "points": "--points",
    "channels": "--channels",
    "serial_numbers": "the device on --plant (its serial numbers)",
    "reference_sensor": "--netft",
    "config_sha256": "the configuration (the paper's, with the tare in --out)",
    "model_sha256": "the model's file (its SHA-256)",
}


def _saved_stages(
    args: argparse.Namespace, out: Path, identity: dict[str, Any]
) -> tuple[StageFolder, dict[str, Any]]:
    """The stage folder beside ``out`` and, with --resume, the stages saved in it (refused if
    there are none or they were measured on another robot or configuration). Without
    --resume an existing folder is refused: starting over would overwrite what it holds."""
    folder = StageFolder(partial_folder(out))
    if not args.resume:
        if folder.exists():
            raise UsageError(
                "--out",
                f"{folder.folder} holds the stages of an interrupted calibration: --resume "
                "continues it (or remove that folder to start over)",
            )
        return folder, {}
    if not folder.exists():
        raise UsageError("--resume", f"no saved stages at {folder.folder}")
    try:
        saved_identity = folder.identity()
    except (OSError, ValueError) as e:
        raise UsageError("--resume", f"{folder.folder} has no readable identity ({e})") from None
    differ = [
        f"{_IDENTITY_OPTIONS.get(key, key)} differs ({text})"
        for key, text in differences(saved_identity, identity)
    ]
    if differ:
        raise UsageError(
            "--resume",
            f"the stages in {folder.folder} were measured on another robot or configuration: "
            + "; ".join(differ),
        )
    return folder, folder.load()


def _keeper(folder: StageFolder, identity: dict[str, Any], robot_clock: RobotClock | None) -> Any:
    """The ``Stages.on_stage`` callback: save each finished stage (the folder and its identity
    made at the first) and move the progress bar to the stage's end."""

    def keep(name: str, value: Any) -> None:
        if not folder.exists():
            folder.start(identity)
        folder.save(name, value)
        if robot_clock is not None:
            robot_clock.stage_done(name)

    return keep


def _status(record: Stages, result: Calibration | None) -> dict[str, Any]:
    """The stages done and not done, the robot seconds each took now, and what was fitted."""
    fits_made = [k for k in ("stiffness", "damping", "force", "compensation") if k in record.fits]
    if "play" in record.fits and "relaxation" in record.fits:
        fits_made.append("play_and_relaxation")
    return {
        "stages_done": record.done(),
        "stages_not_done": record.not_done(),
        "stages_measured_now": list(record.measured),
        "stages_robot_s": dict(record.robot_s),
        "fits_made": fits_made,
        "fitted": _fitted(record.fits),
        "calibration_complete": result is not None
        and not record.not_done()
        and ("play_and_relaxation" in fits_made or record.data["clamped_pushes"] is None),
    }


def _fitted(fits: dict[str, Any]) -> dict[str, Any]:
    """The fitted values of each fit made, for the JSON (a TOML needs all of stages 1-3)."""
    out: dict[str, Any] = {}
    if "stiffness" in fits:
        s = fits["stiffness"]
        out["stiffness"] = {"k_v": s.k_v, "p0": s.p0, "rms_kpa": s.rms_kpa, "r2": s.r2}
    if "damping" in fits:
        d = fits["damping"]
        out["damping"] = {"d_v": d.d_v, "rms_kpa": d.rms_kpa, "r2": d.r2}
    if "force" in fits:
        f = fits["force"]
        out["force"] = {"a": f.a, "h": f.h, "rms_n": f.mapping.rms_n}
    return out


def _keep(
    args: argparse.Namespace,
    cfg: Any,
    record: Stages,
    folder: StageFolder,
    out: Path,
    json_path: Path | None,
    tare: Any,
    why: str,
    *,
    identity: dict[str, Any],
) -> None:
    """After an interrupt or a fault: the calibration of the stages that were complete (in
    --out, if stages 1-3 were), the stages done and not done (in the stage folder's
    status.json and in --json), and one line saying what was kept."""
    for name in record.done():  # one the interrupt caught between measuring and saving it
        if name in record.measured and not (folder.folder / f"{name}.npz").exists():
            _keeper(folder, identity, None)(name, record.data[name])
    try:
        make_fits(record, cfg)  # those the interrupt came before (each well under a second)
    except (ConfigError, ValueError, np.linalg.LinAlgError) as e:  # keep the rest regardless
        print(f"softforce calibrate: a fit of the saved data failed: {e}", file=sys.stderr)
    result = partial_calibration(record)
    kept = []
    if record.done():
        kept.append(f"the data of {', '.join(record.done())} in {folder.folder}")
    written = None
    if result is not None:
        if tare is not None:
            result.pressure_offset_kpa = tare
        if record.not_done():
            result.metadata["stages_not_done"] = record.not_done()
        written = _save(result, out)
        which = (
            "1-5" if "play" in record.fits else "1-4" if "compensation" in record.fits else "1-3"
        )
        kept.append(f"the calibration of stages {which} in {written}")
    status = _status(record, result)
    if folder.exists():
        folder.write_status({**status, "calibration": result.to_dict() if result else None})
    if json_path is not None:
        data = export.record("calibrate", vars(args), cfg)
        data.update(
            interrupted=why,
            calibration=result.to_dict() if result is not None else None,
            file=str(written) if written is not None else None,
            **status,
        )
        export.write_json(json_path, data)
        kept.append(f"the stages done and not done in {json_path}")
    left = record.not_done()
    print(
        f"softforce calibrate: {why}; the pumps were stopped. "
        + (f"Kept {'; '.join(kept)}. " if kept else "Nothing was measured to keep. ")
        + (f"Not done: {', '.join(left)}. " if left else "Every stage was measured. ")
        + (
            "`softforce calibrate --resume` with the same options continues."
            if record.done()
            else ""
        ),
        file=sys.stderr,
    )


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
