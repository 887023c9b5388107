"""The paper's estimator against the compensated one, robot by robot: each robot (the default
ones with --variation 0, or drawn ones) is calibrated by `calibrate(seed=seed)`, then runs
quasi-static sensing and Table II (SFA) and Tables III-V (SEE) with each estimator. Prints
one JSON line per robot and, at the end, the markdown table of docs/calibration.md.

    python scripts/compare_estimators.py --seeds 1 --variation 0        # the default robots
    python scripts/compare_estimators.py --seeds 101-150 --variation 0.25 --out drawn.jsonl

About 30 s a robot on the virtual clock.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

import softforce as sf
from softforce import calibration as cal
from softforce.experiments.protocols import (
    flatten_steps,
    quasi_static_sensing,
    see_tables,
    sfa_table,
    step_cells,
)

HEADLINES = {
    "qs": "quasi-static sensing, overall",
    "qs0": "quasi-static, 0 N",
    "qs2": "quasi-static, 2 N",
    "qs4": "quasi-static, 4 N",
    "qs6": "quasi-static, 6 N",
    "t2": "Table II mean (SFA steps)",
    "x": "Table III x mean, 50-80 %",
    "y": "Table IV y mean, 50-80 %",
    "z": "Table V z mean, 50-80 %",
    "x_growth": "x growth, 5 N over 0 N",
    "y_growth": "y growth, 5 N over 0 N",
    "z_growth": "z growth, 15 N over 0 N",
}


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def robot(seed: int, variation: float) -> dict[str, list[float | None]]:
    """{headline: [paper, compensated]} for one SFA and one SEE of this seed."""
    out: dict[str, list[float | None]] = {k: [None, None] for k in HEADLINES}
    for kind in ("sfa", "see"):
        with sf.Controller(
            sf.ControllerConfig.paper(kind), sf.SimPlant(kind, seed, variation=variation)
        ) as ctl:
            calibrated = cal.calibrate(ctl, seed=seed).apply(sf.ControllerConfig.paper(kind))
        for column, estimator in enumerate(("paper", "compensated")):
            cfg = calibrated.copy()
            cfg.estimator = estimator
            cfg.validate()

            # each experiment on a fresh robot, as the tests run them (the history matters)
            def fresh(cfg: sf.ControllerConfig = cfg, kind: str = kind) -> sf.Controller:
                return sf.Controller(cfg, sf.SimPlant(kind, seed, variation=variation))

            if kind == "sfa":
                with fresh() as ctl:
                    qs = quasi_static_sensing(ctl)
                out["qs"][column] = float(qs.error_n.mean())
                for load, (mean, _std, _count) in qs.by("load_n").items():
                    out[f"qs{load:g}"][column] = mean
                with fresh() as ctl:
                    cells = step_cells([flatten_steps(sfa_table(ctl))])
                out["t2"][column] = _mean([e for c in cells for e in c.errors_n])
                continue
            with fresh() as ctl:
                cells = step_cells([flatten_steps(see_tables(ctl))])
            for axis in "xyz":
                mine = [c for c in cells if c.axis == axis]
                largest = max(abs(c.demand_n) for c in mine)
                out[axis][column] = _mean([e for c in mine for e in c.errors_n])
                big = _mean([e for c in mine if abs(c.demand_n) == largest for e in c.errors_n])
                zero = _mean([e for c in mine if c.demand_n == 0 for e in c.errors_n])
                if big is not None and zero is not None:
                    out[f"{axis}_growth"][column] = big - zero
    return out


def table(rows: list[dict]) -> str:
    """The markdown table over robots: means, ratio of the means, median ratio, robots halved
    (a robot's cell whose every step faulted is left out of that headline)."""
    lines = [
        "| headline | mean paper / compensated | ratio of the means | median ratio "
        "| robots halved |",
        "|---|---|---|---|---|",
    ]
    for key, name in HEADLINES.items():
        pairs = [r[key] for r in rows if None not in r[key] and np.all(np.isfinite(r[key]))]
        p = np.array([a for a, _ in pairs])
        c = np.array([b for _, b in pairs])
        lines.append(
            f"| {name} | {p.mean():.3f} / {c.mean():.3f} N | {c.mean() / p.mean():.2f}x | "
            f"{np.median(c / p):.2f}x | {int(np.sum(c <= 0.5 * p))} of {len(pairs)} |"
        )
    return "\n".join(lines)


def seeds(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=seeds, default=seeds("1"), help="N or N-M")
    parser.add_argument("--variation", type=float, default=0.0)
    parser.add_argument("--out", help="also append each robot's JSON line to this file")
    parser.add_argument("--table", help="only print the table of an --out file")
    args = parser.parse_args()
    if args.table:
        with open(args.table) as f:
            print(table([json.loads(line) for line in f]))
        return
    rows = []
    for seed in args.seeds:
        row = {"seed": seed, "variation": args.variation, **robot(seed, args.variation)}
        rows.append(row)
        line = json.dumps(row)
        print(line, flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(line + "\n")
    print(table(rows), file=sys.stderr)


if __name__ == "__main__":
    main()
