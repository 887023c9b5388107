"""The softforce command line: `softforce demo` (and `python -m softforce demo`)."""

from __future__ import annotations

import argparse
import sys
import time

from .config import ControllerConfig
from .controller import Controller
from .experiments import format_table_ii, format_tables_iii_v, see_table, sfa_table
from .plant import SimPlant
from .signals import estop_on_signals


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="softforce", description="Intrinsic force sensing and control for soft robots."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser(
        "demo",
        help="force-control steps on the simulated robot, errors beside the paper's",
        description="Inflate the simulated robot, clamp its tip, step the force as in the "
        "paper's experiments and print each step's steady-state error against the simulated "
        "force sensor, with the paper's figure beside it.",
    )
    demo.add_argument("--plant", choices=["see", "sfa"], default="see")
    demo.add_argument("--realtime", action="store_true", help="run in wall time (slow)")
    demo.add_argument("--seed", type=int, default=1)
    demo.add_argument("--hold-s", type=float, default=6.0, help="seconds per force step")
    demo.add_argument(
        "--calibration",
        metavar="FILE",
        help="a calibration TOML (softforce calibrate) applied to the paper config first",
    )
    add_calibrate_parser(sub)
    add_experiment_parser(sub)
    emulate = sub.add_parser(
        "emulate",
        help="serve the simulated robot behind the serial protocol on a port (Ctrl-C stops)",
        description="A pump controller without pumps: the simulated robot behind the protocol "
        "of docs/protocol.md, with its device watchdog, on PORT (e.g. one end of a socat pty "
        "pair; open the other end with softforce.SerialPlant).",
    )
    emulate.add_argument("--port", required=True, metavar="PATH")
    emulate.add_argument("--plant", choices=["see", "sfa"], default="see")
    emulate.add_argument("--seed", type=int, default=1)
    emulate.add_argument("--baudrate", type=int, default=115200)
    sub.add_parser("ports", help="list the serial ports on this machine (pyserial)")
    args = parser.parse_args(argv)
    try:
        return dispatch(args)
    except KeyboardInterrupt:
        # demo, calibrate and experiment e-stopped the robot in their signal handler.
        print("softforce: interrupted (Ctrl-C); the pumps were stopped", file=sys.stderr)
        return 130


def dispatch(args: argparse.Namespace) -> int:
    if args.command == "emulate":
        return run_emulate(args)
    if args.command == "ports":
        return run_ports()
    if args.command == "demo":
        return run_demo(args)
    if args.command == "calibrate":
        return run_calibrate(args)
    if args.command == "experiment":
        return run_experiment_command(args)
    return 2


def run_demo(args: argparse.Namespace) -> int:
    clock = "realtime" if args.realtime else "virtual"
    if args.plant == "see":
        cfg, plant = ControllerConfig.see_paper(), SimPlant.see(seed=args.seed)
    else:
        cfg, plant = ControllerConfig.sfa_paper(), SimPlant.sfa(seed=args.seed)
    print(f"softforce demo: simulated {args.plant.upper()}, {clock} clock, seed {args.seed}")
    if args.calibration:
        cfg = apply_calibration_file(args.calibration, cfg)
        if cfg is None:
            return 2
    print("steady-state error = mean |true force - demand| over the last 2 s of each step")
    wall_start = time.perf_counter()
    step_kw = {"hold_s": args.hold_s}
    with Controller(cfg, plant, clock=clock) as ctl, estop_on_signals(ctl):
        if args.plant == "see":
            results = see_table(ctl, 60, progress=print, **step_kw)
        else:
            results = sfa_table(ctl, progress=print, **step_kw)
        stats = ctl.stats()
    wall_s = time.perf_counter() - wall_start
    print()
    label = "a calibrated config" if args.calibration else "the paper's config"
    print(f"Steps on the simulated {args.plant.upper()} with {label}:")
    if args.plant == "see":
        print(format_tables_iii_v({60: results}))
    else:
        print(format_table_ii(results))
    speed = stats["elapsed_s"] / wall_s
    print(
        f"\n{stats['ticks']} ticks, {stats['elapsed_s']:.1f} s simulated in {wall_s:.2f} s wall "
        f"({speed:.0f}x real time); skipped {stats['skipped']}, "
        f"telemetry dropped {stats['telemetry_dropped']}, fault {stats['fault']}"
    )
    return 0


def run_emulate(args: argparse.Namespace) -> int:
    from .serial import Emulator

    plant = SimPlant.see(seed=args.seed) if args.plant == "see" else SimPlant.sfa(seed=args.seed)
    emulator = Emulator(plant)
    print(
        f"softforce emulate: simulated {args.plant.upper()} (seed {args.seed}) on {args.port} "
        f"at {args.baudrate} baud; Ctrl-C stops"
    )
    try:
        emulator.serve(args.port, args.baudrate)
    except KeyboardInterrupt:
        pass
    finally:
        emulator.stop()
    print(f"stopped: {emulator.stats()}")
    return 0


def run_ports() -> int:
    from .serial import list_ports

    ports = list_ports()
    if not ports:
        print("no serial ports found")
    for device, description, hwid in ports:
        print(f"{device}\t{description}\t{hwid}")
    return 0


# ------------------------------------------------------------------ calibrate and experiment


def add_calibrate_parser(sub: argparse._SubParsersAction) -> None:
    cal = sub.add_parser(
        "calibrate",
        help="calibrate K_V, D_V, a and H on a robot and write them to a TOML file",
        description="Volume sweep, constant-flow runs and load steps on the robot (the "
        "simulated SFA or SEE, or a serial pump controller), then the least-squares fits of "
        "K_V and P_0, D_V (linear and piecewise), a and H. `softforce demo --calibration FILE` "
        "uses the file.",
    )
    cal.add_argument("--plant", required=True, metavar="sim-see|sim-sfa|PORT")
    cal.add_argument("--out", required=True, metavar="FILE", help="calibration TOML to write")
    cal.add_argument("--seed", type=int, default=1, help="simulator seed (default 1, as demo)")
    cal.add_argument(
        "--variation",
        type=float,
        default=0.0,
        help="draw the simulated robot within +/- this fraction of every default parameter",
    )
    cal.add_argument("--points", type=int, default=30, help="poses of the volume sweep")
    cal.add_argument("--baudrate", type=int, default=115200, help="serial plants only")
    cal.add_argument("--channels", type=int, default=3, help="serial plants only: pump count")
    cal.add_argument("--quiet", action="store_true", help="no progress output")


def add_experiment_parser(sub: argparse._SubParsersAction) -> None:
    from .experiments import EXPERIMENTS

    exp = sub.add_parser(
        "experiment",
        help="one of the paper's experiments on the simulated robot, beside the paper's figures",
        description="Run one of the paper's experiments and print its table with the paper's "
        "figures beside ours: "
        + "; ".join(f"{name}: {text}" for name, (_, text) in EXPERIMENTS.items()),
    )
    exp.add_argument("name", choices=list(EXPERIMENTS))
    exp.add_argument(
        "--plant",
        choices=["sim-sfa", "sim-see"],
        help="robot (default: the one the paper used for this experiment)",
    )
    exp.add_argument("--seed", type=int, default=1)
    exp.add_argument("--variation", type=float, default=0.0)
    exp.add_argument("--calibration", metavar="FILE", help="calibration TOML applied first")
    exp.add_argument("--plot", metavar="FILE.png", help="save a plot (needs matplotlib)")
    exp.add_argument(
        "--points", type=int, help="visits (repeatability) or poses (quasi-static) to run"
    )
    exp.add_argument("--quiet", action="store_true", help="no progress output")


def apply_calibration_file(path: str, cfg: ControllerConfig) -> ControllerConfig | None:
    """The config with the calibration in ``path`` applied, or None (message printed)."""
    from .calibration import Calibration
    from .errors import ConfigError

    try:
        calibration = Calibration.from_toml(path)
        out = calibration.apply(cfg)
    except (OSError, ValueError) as e:
        kind = "invalid" if isinstance(e, ConfigError) else "unreadable"
        print(f"softforce: calibration {path} is {kind}: {e}", file=sys.stderr)
        return None
    plant = calibration.metadata.get("plant", "?")
    print(f"calibration {path} applied (from {plant}, {calibration.metadata.get('date', '?')})")
    return out


def _sim_plant(name: str, seed: int, variation: float) -> tuple[ControllerConfig, SimPlant]:
    if name == "sim-see":
        return ControllerConfig.see_paper(), SimPlant.see(seed=seed, variation=variation)
    return ControllerConfig.sfa_paper(), SimPlant.sfa(seed=seed, variation=variation)


def run_calibrate(args: argparse.Namespace) -> int:
    from . import calibration

    if args.plant in ("sim-see", "sim-sfa"):
        cfg, plant = _sim_plant(args.plant, args.seed, args.variation)
        name = f"SimPlant.{args.plant[4:]}(seed={args.seed}, variation={args.variation})"
        clock = "virtual"
    else:
        from .errors import SerialError
        from .serial import SerialPlant

        try:
            plant = SerialPlant(args.plant, args.baudrate, args.channels)
        except SerialError as e:
            print(f"softforce calibrate: {e}", file=sys.stderr)
            return 2
        cfg = ControllerConfig.see_paper() if plant.channels == 3 else ControllerConfig.sfa_paper()
        name = f"SerialPlant({args.plant!r})"
        clock = "realtime"
    progress = None if args.quiet else print
    print(f"softforce calibrate: {name}")
    wall_start = time.perf_counter()
    with Controller(cfg, plant, clock=clock) as ctl, estop_on_signals(ctl):
        result = calibration.calibrate(
            ctl, plant=name, sweep_points=args.points, seed=args.seed, progress=progress
        )
        stats = ctl.stats()
    path = result.to_toml(args.out)
    print()
    print(result.summary())
    print(
        f"\nwrote {path} ({stats['elapsed_s']:.0f} s of robot time in "
        f"{time.perf_counter() - wall_start:.1f} s wall)"
    )
    return 0


def run_experiment_command(args: argparse.Namespace) -> int:
    from .experiments import EXPERIMENTS, run_experiment

    robot = args.plant or f"sim-{EXPERIMENTS[args.name][0]}"
    cfg, plant = _sim_plant(robot, args.seed, args.variation)
    print(
        f"softforce experiment {args.name}: simulated {robot[4:].upper()}, seed {args.seed}, "
        f"variation {args.variation}"
    )
    if args.calibration:
        cfg = apply_calibration_file(args.calibration, cfg)
        if cfg is None:
            return 2
    kw: dict = {}
    if args.name in ("repeatability", "quasi-static"):
        kw["seed"] = args.seed
        if args.points is not None:
            kw["visits" if args.name == "repeatability" else "poses"] = args.points
    wall_start = time.perf_counter()
    with Controller(cfg, plant) as ctl, estop_on_signals(ctl):
        result = run_experiment(args.name, ctl, progress=None if args.quiet else print, **kw)
        stats = ctl.stats()
    print()
    print(result.table)
    print(
        f"\n{stats['elapsed_s']:.0f} s simulated in {time.perf_counter() - wall_start:.2f} s wall"
    )
    if args.plot:
        try:
            print(f"plot saved to {result.save_plot(args.plot)}")
        except RuntimeError as e:
            print(f"softforce: no plot: {e}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
