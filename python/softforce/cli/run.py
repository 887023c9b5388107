"""`softforce demo` and `softforce experiment NAME`: check everything, run, report every
fault, keep what was done when interrupted, export."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..config import ControllerConfig
from ..controller import Controller
from ..environment import PromptEnvironment
from ..errors import ConfigError, SensorError, SerialError
from ..experiments import plots
from ..experiments.paper import (
    PAPER_QUASI_STATIC_N,
    PAPER_STATIC_N,
    PAPER_TABLE_I,
    PAPER_TABLE_I_MEAN,
)
from ..experiments.protocols import (
    Interrupted,
    Repeatability,
    Sensing,
    check_count,
    check_step_timing,
    quasi_static_sensing,
    repeatability,
    static_sensing,
)
from ..experiments.tables import format_sensing, format_table_i
from ..models import is_model
from ..plant import SimPlant
from ..signals import estop_on_signals
from . import checks, export, live
from . import record as recording
from .checks import EXIT_FAULTS, ROBOT_CHANNELS, UsageError
from .common import exit_status, save, unless_unsaved, write_outputs
from .outputs import distinct, output_dir, output_file, plot_file, read_file
from .progress import Progress, fraction_lines
from .steps import PROTOCOLS, StepRuns, run_step_protocol, step_protocol, steps_per_run

STEP_EXPERIMENTS = {"sfa-steps": "sfa", "see-steps": "see"}


# ------------------------------------------------------------------------------------ demo


def demo(args: argparse.Namespace) -> int:
    kind, _ = checks.plant(args.plant, ports=False)
    outputs = _outputs(args, steps=True)
    check_step_timing(hold_s=args.hold_s)
    cfg = _config(kind, args.calibration, args.estimator)
    clock = "realtime" if args.realtime else "virtual"
    rec_path = outputs["record"]
    seeds = [args.seed + k for k in range(args.repeats)]
    print(
        f"softforce demo: simulated {kind.upper()}, {clock} clock, {_seeds_text(seeds)}, "
        f"{args.estimator} estimator"
    )
    print(f"protocol: {PROTOCOLS['demo-' + kind]}")
    print(
        f"steady-state error = mean |true force - demand| over the last 2 s of each "
        f"{args.hold_s:g} s step"
    )
    total = steps_per_run("demo", kind) * len(seeds)
    with Progress(total, unit="step", desc="demo", quiet=args.quiet) as say:
        runs = run_step_protocol(
            kind,
            cfg,
            seeds,
            step_protocol("demo", kind, args.hold_s, args.allow_faults),
            clock=clock,
            progress=say,
            record=rec_path,
            args=args,
        )
    label = "a calibrated config" if args.calibration else "the paper's config"
    print(f"\nSteps on the simulated {kind.upper()} with {label}:")
    return _finish_steps("demo", args, runs, cfg, outputs, f"softforce demo: {kind.upper()} steps")


# ------------------------------------------------------------------------------ experiment


def experiment(args: argparse.Namespace) -> int:
    from ..experiments import EXPERIMENTS

    robot = args.plant or f"sim-{EXPERIMENTS[args.name][0]}"
    model = None
    if is_model(robot):
        kind, model = checks.python_model(
            robot, args.seed, f"experiment {args.name}", reference=args.name != "repeatability"
        )
        port = None
    else:
        kind, port = checks.plant(robot, ports=True)
    steps = args.name in STEP_EXPERIMENTS
    # which options apply to this experiment and plant: cli.applies, before dispatch
    kind = _robot(args.name, kind, port, args.channels)
    if port is not None and args.netft is None and args.name != "repeatability":
        raise UsageError(
            "--netft", f"{args.name} on a serial plant needs the reference force sensor"
        )
    outputs = _outputs(args, steps=steps)
    if steps:
        check_step_timing(hold_s=args.hold_s)
    elif args.name == "repeatability" and args.points is not None:
        check_count("--points", args.points, 16, "two visits per volume level, 8 levels")
    cfg = _config(kind, args.calibration, args.estimator)
    robot_text = (
        f"the model {model.text} ({kind.upper()} configuration), seed {args.seed}"
        if model is not None
        else f"simulated {kind.upper()}, seed {args.seed}, variation {args.variation:g}"
        if port is None
        else f"{kind.upper()} on {port}"
        + (f" with the Net F/T at {args.netft}" if args.netft else "")
    )
    print(f"softforce experiment {args.name}: {robot_text}, {args.estimator} estimator")
    if steps:
        seeds = [args.seed + k for k in range(args.repeats)]
        on = _seeds_text(seeds) if port is None else f"on {port}"
        print(f"protocol: {PROTOCOLS[args.name]} {on}.")
        serial = None
        if port is not None:
            print(
                "each step asks at the terminal for the tip to be released, then clamped "
                "against the force sensor; the loop holds the inflation meanwhile"
            )
            try:
                serial = _serial_plant(port, cfg, args)
            except (SerialError, SensorError) as e:
                print(f"softforce experiment: {e}", file=sys.stderr)
                return EXIT_FAULTS
        total = steps_per_run(args.name, kind) * len(seeds)
        with Progress(total, unit="step", desc=args.name, quiet=args.quiet) as say:
            runs = run_step_protocol(
                kind,
                cfg,
                seeds,
                step_protocol(args.name, kind, args.hold_s, args.allow_faults),
                variation=args.variation,
                progress=say,
                record=outputs["record"],
                args=args,
                serial=serial,
                model=model,
            )
        print()
        return _finish_steps(args.name, args, runs, cfg, outputs, f"{args.name}: step responses")
    return _other_experiment(args, kind, cfg, outputs, port, model)


def _robot(name: str, kind: str | None, port: str | None, channels: int | None) -> str:
    """The robot experiment ``name`` runs on: the simulated ``kind``, or on a port the robot
    with ``channels`` pumps (default: the paper's for ``name``). The step experiments are one
    robot's tables (sfa-steps Table II, see-steps Tables III-V), so the robot must be that one;
    the sensing experiments run on either."""
    from ..experiments import EXPERIMENTS

    paper = EXPERIMENTS[name][0]
    if port is None:
        option, got = "--plant", f"sim-{kind}"
    elif channels is None:
        return paper
    else:
        by_channels = {n: robot for robot, n in ROBOT_CHANNELS.items()}
        if channels not in by_channels:
            raise UsageError(
                "--channels",
                f"the experiments run the paper's robots: 1 (the SFA) or 3 (the SEE); got "
                f"{channels}",
            )
        kind, option, got = by_channels[channels], "--channels", str(channels)
    if name in STEP_EXPERIMENTS and kind != paper:
        raise UsageError(
            option,
            f"{name} runs on the {paper.upper()} (--plant sim-{paper}, or a port with "
            f"--channels {ROBOT_CHANNELS[paper]}); got {got}",
        )
    assert kind is not None
    return kind


def _serial_plant(port: str, cfg: ControllerConfig, args: argparse.Namespace) -> Any:
    """The pumps on `port` (cfg.n channels, at --baudrate) with the Net F/T at --netft as the
    reference, as `softforce calibrate` opens them."""
    from ..netft import NetFT
    from ..serial import SerialPlant

    sensor = None
    if args.netft is not None:
        try:
            sensor = NetFT(args.netft, http_port=args.netft_http_port)
        except ConfigError as e:  # the address does not parse
            raise UsageError("--netft", getattr(e, "rule", str(e))) from None
    try:
        return SerialPlant(
            port,
            args.baudrate,
            channels=cfg.n,
            link_timeout_periods=args.link_timeout_periods,
            force_sensor=sensor,
        )
    except BaseException:
        if sensor is not None:
            sensor.stop()
        raise


def _other_experiment(
    args: argparse.Namespace,
    kind: str,
    cfg: ControllerConfig,
    outputs: dict,
    port: str | None = None,
    model: Any = None,
) -> int:
    """repeatability, static and quasi-static: one run; Ctrl-C keeps the visits or poses done.
    ``model``: a ``softforce.models.ModelSpec`` to build the robot from, instead of the
    simulator."""
    if args.name == "static":
        say = Progress(18, unit="load", desc="static", quiet=args.quiet)  # 6 inflations x 3
    else:
        # "k/N visits" or "k/N poses" lines, about ten; the bar's total is N
        total = args.points or (500 if args.name == "repeatability" else 100)
        unit = "visit" if args.name == "repeatability" else "pose"
        say = Progress(total, unit=unit, desc=args.name, quiet=args.quiet, count=fraction_lines())
    kw: dict[str, Any] = {"progress": say}
    if args.name == "repeatability":
        fn, fmt, plot = repeatability, format_table_i, plots.plot_repeatability
        kw["seed"] = args.seed
        if args.points is not None:
            kw["visits"] = args.points
    else:
        fn = static_sensing if args.name == "static" else quasi_static_sensing
        fmt, plot = format_sensing, plots.plot_sensing
        if args.name == "quasi-static":
            kw["seed"] = args.seed
            if args.points is not None:
                kw["poses"] = args.points
    interrupted = None
    start = time.perf_counter()
    if model is not None:
        plant: Any = model.build(args.seed)
        clock = "virtual"
    elif port is None:
        plant = SimPlant(kind, seed=args.seed, variation=args.variation)
        clock = "virtual"
    else:
        try:
            plant = _serial_plant(port, cfg, args)
        except (SerialError, SensorError) as e:
            print(f"softforce experiment: {e}", file=sys.stderr)
            return EXIT_FAULTS
        clock = "realtime"
        if args.name != "repeatability":  # a person applies the loads: asked off the bar's line
            kw["environment"] = PromptEnvironment(prompt=say.ask)
    with Controller(cfg, plant, clock=clock) as ctl, say:
        rec = recording.start(ctl, outputs["record"], args)
        live.start(ctl, args, getattr(say, "note", print))
        with estop_on_signals(ctl, sigterm_as_interrupt=True):
            try:
                data = fn(ctl, **kw)
            except Interrupted as stop:
                data, interrupted = stop.partial, stop
        stats, fault, reason = ctl.stats(), ctl.fault, ctl.fault_reason
    recording.report(rec)
    if reason:
        print(f"softforce experiment: {fault}: {reason}", file=sys.stderr)
    print()
    print(fmt(data))
    ran = "simulated" if port is None else "on the robot"
    print(f"\n{stats['elapsed_s']:.0f} s {ran} in {time.perf_counter() - start:.2f} s wall")
    # the e-stop of an interrupt is said as "interrupted", not as a fault of the measurement
    faults = [fault] if fault and not (interrupted and fault == "estop") else []
    _say_faults(faults, interrupted, what="the measurements after it are not valid")
    record = export.record(f"experiment {args.name}", vars(args), cfg)
    record.update(_other_json(data), stats=stats, faults=faults, interrupted=bool(interrupted))
    saved = write_outputs(outputs, record, lambda path: plot(data, path, _method(args)))
    return unless_unsaved(exit_status(args, faults, interrupted), saved)


def _other_json(data: Repeatability | Sensing) -> dict[str, Any]:
    if isinstance(data, Repeatability):
        paper = {round(v, 1): (sx, sp) for v, sx, sp in PAPER_TABLE_I}
        levels = [
            {
                "volume_pct": float(level),
                "visits": int(count),
                "sigma_p_kpa": float(np.mean(sp)) if np.all(np.isfinite(sp)) else None,
                "sigma_p_kpa_per_actuator": sp.tolist(),
                "sigma_x_mm": float(np.mean(sx)) if np.all(np.isfinite(sx)) else None,
                "paper_sigma_x_mm": paper.get(round(float(level), 1), (None, None))[0],
                "paper_sigma_p_kpa": paper.get(round(float(level), 1), (None, None))[1],
            }
            for level, sp, sx, count in zip(
                data.levels_pct, data.sigma_p_kpa, data.sigma_x_mm, data.visits, strict=True
            )
        ]
        finite = data.sigma_p_kpa[np.isfinite(data.sigma_p_kpa)]
        return {
            "table": "I",
            "levels": levels,
            "visits_done": int(len(data.order)),
            "mean_sigma_p_kpa": float(finite.mean()) if finite.size else None,
            "paper_mean": dict(zip(("sigma_x_mm", "sigma_p_kpa"), PAPER_TABLE_I_MEAN, strict=True)),
        }
    paper = PAPER_STATIC_N if data.kind == "static" else PAPER_QUASI_STATIC_N
    err = data.error_n
    measured = err.size > 0
    return {
        "kind": data.kind,
        "rows": [
            {"inflation_pct": p, "load_n": ld, "estimate_n": e, "true_n": t, "error_n": abs(e - t)}
            for p, ld, e, t in zip(
                data.inflation_pct, data.load_n, data.estimate_n, data.true_n, strict=True
            )
        ],
        "by_inflation": _by(data, "inflation_pct") if measured else {},
        "by_load": _by(data, "load_n") if measured else {},
        "overall_error_n": {"mean": err.mean(), "std": err.std()} if measured else None,
        "paper_error_n": {str(k): {"mean": m, "std": s} for k, (m, s) in paper.items()},
    }


def _by(data: Sensing, key: str) -> dict[str, dict[str, float]]:
    return {
        f"{k:g}": {"mean_error_n": m, "std_error_n": s, "count": c}
        for k, (m, s, c) in data.by(key).items()
    }


# ------------------------------------------------------------------------------- shared


def _outputs(args: argparse.Namespace, *, steps: bool) -> dict[str, Path | None]:
    """Every output path, checked before any work: writable, and none of them an input
    (--calibration, a serial --plant) or another output (each --repeats run's recording)."""
    out = {
        "json": output_file("--json", args.json),
        "plot": plot_file("--plot", args.plot),
        "csv": output_dir("--csv", getattr(args, "csv", None)) if steps else None,
        "record": recording.check(args.record),
        "live": live.check(getattr(args, "live", None)),
    }
    read_file("--calibration", args.calibration)
    runs = getattr(args, "repeats", 1) if steps else 1
    distinct(
        {
            "--json": out["json"],
            "--plot": out["plot"],
            "--csv": out["csv"],
            "--record": [recording.path_of_run(out["record"], k) for k in range(runs)],
        },
        {"--calibration": args.calibration, "--plant": _port_of(args.plant)},
    )
    return out


def _port_of(plant: str | None) -> str | None:
    """The file a --plant names (a serial port, or a Python model's file), not for sim-see or
    sim-sfa."""
    if is_model(plant):
        return str(plant).removeprefix("python:").rpartition(":")[0]
    return plant if plant is not None and plant not in checks.SIM_PLANTS else None


def _method(args: argparse.Namespace) -> str:
    """What the estimate came from, for a plot's title: the estimator and the calibration."""
    source = f"calibration {args.calibration}" if args.calibration else "the paper's calibration"
    return f"{args.estimator} estimator, {source}"


def _config(kind: str, calibration: str | None, estimator: str = "paper") -> ControllerConfig:
    cfg = ControllerConfig.paper(kind)
    cfg.estimator = estimator
    if not calibration:  # --estimator compensated needs one: cli.applies
        return cfg
    from ..calibration import Calibration

    try:
        cal = Calibration.from_toml(calibration)
        out = cal.apply(cfg)
    except ConfigError as e:
        raise UsageError("--calibration", f"{calibration} is invalid: {e}") from None
    except (OSError, ValueError) as e:
        raise UsageError("--calibration", f"{calibration} is unreadable: {e}") from None
    if estimator == "compensated" and not cal.has_compensation:
        raise UsageError(
            "--estimator",
            f"compensated needs the [compensation] tables, and {calibration} has none "
            "(calibrate again with softforce calibrate --out FILE); without, it would be the "
            "paper's",
        )
    meta = cal.metadata
    print(
        f"calibration {calibration} applied (from {meta.get('plant', '?')}, "
        f"{meta.get('date', '?')})"
    )
    return out


def _seeds_text(seeds: list[int]) -> str:
    if len(seeds) == 1:
        return f"seed {seeds[0]}"
    return f"{len(seeds)} trials, seeds {seeds[0]}..{seeds[-1]}"


def _finish_steps(
    command: str,
    args: argparse.Namespace,
    runs: StepRuns,
    cfg: ControllerConfig,
    outputs: dict,
    title: str,
) -> int:
    print(runs.table())
    ticks = sum(s["ticks"] for s in runs.stats)
    elapsed = sum(s["elapsed_s"] for s in runs.stats)
    ran = "simulated" if runs.port is None else f"on the robot on {runs.port}"
    print(
        f"\n{ticks} ticks, {elapsed:.1f} s {ran} in {runs.wall_s:.2f} s wall "
        f"({elapsed / max(runs.wall_s, 1e-9):.0f}x real time); skipped "
        f"{sum(s['skipped'] for s in runs.stats)}, telemetry dropped "
        f"{sum(s['telemetry_dropped'] for s in runs.stats)}"
    )
    faults = runs.faults
    _say_faults(faults, runs.interrupted, what="excluded from the means")
    held = runs.pressure_limited
    if held:
        print(
            f"held at the pressure guard: {len(held)} steps (in the means; the demand needs a "
            "pressure within the guard's band of pressure_max_kpa or beyond, so the error is "
            "what the robot gives under the limit): " + "; ".join(held)
        )
    if runs.fault_stop is not None:
        stop = runs.fault_stop
        print(
            f"stopped: {stop.fault} latched in the step {stop.step}, and only a person may "
            "clear it: the steps after it were not run (the finished ones are above)",
            file=sys.stderr,
        )
    record = export.record(command, vars(args), cfg)
    record.update(
        robot=runs.kind,
        seeds=runs.seeds,
        table=runs.table(),
        cells=export.cells(runs.cells, runs.paper()),
        stats=runs.stats,
        faults=faults,
        pressure_limited=held,
        interrupted=runs.interrupted is not None,
        stopped_by_fault=None
        if runs.fault_stop is None
        else {"fault": runs.fault_stop.fault, "step": runs.fault_stop.step},
    )
    title = f"{title}\n{_method(args)}"
    saved = write_outputs(outputs, record, lambda path: plots.plot_steps(runs.cells, path, title))
    if outputs.get("csv") is not None:
        folder = outputs["csv"]
        saved &= save(
            "--csv",
            folder,
            "telemetry of the steps written to",
            lambda: f"{folder}/ ({len(export.write_csv(folder, runs.cells))} files)",
        )
    status = exit_status(args, faults, runs.interrupted, fault_stop=runs.fault_stop is not None)
    return unless_unsaved(status, saved)


def _say_faults(faults: list[str], interrupted: KeyboardInterrupt | None, what: str) -> None:
    """The faults of the run, and the interrupt's e-stop beside them: an interrupted run that
    said "faults latched: none" hid the e-stop that ended it (it is not in ``faults``, which
    hold what the measurements latched, so the means and the exit status keep their rules)."""
    if faults:
        said = f"{len(faults)} ({what}): " + "; ".join(faults)
    else:
        said = "none"
    if interrupted is not None:
        signame = getattr(interrupted, "signame", "SIGINT")
        said = f"estop ({signame}, which ended the run); before it: {said}"
    print(f"faults latched: {said}")
    if interrupted is not None:
        print(
            "interrupted: the robot was e-stopped; the results above are what was measured "
            "before it",
            file=sys.stderr,
        )
