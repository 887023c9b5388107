"""The softforce command line: `softforce demo` (and `python -m softforce demo`)."""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from .config import ControllerConfig
from .controller import Controller
from .experiments import AXES, PAPER_SEE, PAPER_TABLE_II, see_table, sfa_table
from .plant import SimPlant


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
    args = parser.parse_args(argv)
    if args.command == "demo":
        return run_demo(args)
    return 2


def run_demo(args: argparse.Namespace) -> int:
    clock = "realtime" if args.realtime else "virtual"
    if args.plant == "see":
        cfg, plant = ControllerConfig.see_paper(), SimPlant.see(seed=args.seed)
    else:
        cfg, plant = ControllerConfig.sfa_paper(), SimPlant.sfa(seed=args.seed)
    print(f"softforce demo: simulated {args.plant.upper()}, {clock} clock, seed {args.seed}")
    print("steady-state error = mean |true force - demand| over the last 2 s of each step")
    wall_start = time.perf_counter()
    step_kw = {"hold_s": args.hold_s}
    with Controller(cfg, plant, clock=clock) as ctl:
        if args.plant == "see":
            results = see_table(ctl, 60, progress=print, **step_kw)
        else:
            results = sfa_table(ctl, progress=print, **step_kw)
        stats = ctl.stats()
    wall_s = time.perf_counter() - wall_start
    print()
    if args.plant == "see":
        print_see(results)
    else:
        print_sfa(results)
    speed = stats["elapsed_s"] / wall_s
    print(
        f"\n{stats['ticks']} ticks, {stats['elapsed_s']:.1f} s simulated in {wall_s:.2f} s wall "
        f"({speed:.0f}x real time); skipped {stats['skipped']}, "
        f"telemetry dropped {stats['telemetry_dropped']}, fault {stats['fault']}"
    )
    return 0


def print_see(results: list) -> None:
    print("SEE at 60 % inflation (3.0 ml per actuator), PI control, paper config")
    print(f"{'axis':>4} {'demand N':>9} {'ours N':>14} {'paper N':>8}   other axes N")
    for axis, f, r in results:
        i = AXES[axis]
        others = ", ".join(f"{a}={r.error_mean_n[j]:.2f}" for a, j in AXES.items() if j != i)
        print(
            f"{axis:>4} {f:9.2f} {r.error_mean_n[i]:7.2f}+/-{r.error_std_n[i]:.2f} "
            f"{PAPER_SEE[axis][60][f]:8.2f}   {others}"
        )
    ours = np.mean([r.error_mean_n[AXES[a]] for a, _, r in results])
    paper = np.mean([PAPER_SEE[a][60][f] for a, f, _ in results])
    print(f"mean {'':>9} {ours:7.2f}{'':>7} {paper:8.2f}")


def print_sfa(results: list) -> None:
    demands = sorted({float(r.setpoint_n[0]) for r in results})
    print("SFA steady-state error (N), PD control, paper config: ours (paper)")
    print("V_init " + "".join(f"{d:>14.0f} N" for d in demands) + f"{'mean':>14}")
    for pct in sorted({r.inflation_pct for r in results}):
        row = [r for r in results if r.inflation_pct == pct]
        cells = "".join(
            f"{r.error_mean_n[0]:>8.2f} ({PAPER_TABLE_II[int(pct)][float(r.setpoint_n[0])]:.2f})"
            for r in row
        )
        ours = np.mean([r.error_mean_n[0] for r in row])
        paper = np.mean([PAPER_TABLE_II[int(pct)][float(r.setpoint_n[0])] for r in row])
        print(f"{pct:4.0f} % {cells} {ours:>7.2f} ({paper:.2f})")
    ours = np.mean([r.error_mean_n[0] for r in results])
    print(f"mean over all steps: {ours:.2f} N (paper: 0.47 +/- 0.24 N)")


if __name__ == "__main__":
    sys.exit(main())
