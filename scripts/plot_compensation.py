"""Error against demand, the paper's estimator against the compensated one, on the default
simulated robots, each calibrated first (`calibrate(seed=1)`): Table II's SFA steps and Tables
III-V's SEE steps per axis. Writes docs/img/compensated-error-vs-demand.png (about 30 s).

    python scripts/plot_compensation.py [--out PATH]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import softforce as sf  # noqa: E402
from softforce import calibration as cal  # noqa: E402
from softforce.experiments.protocols import (  # noqa: E402
    flatten_steps,
    see_tables,
    sfa_table,
    step_cells,
)

ESTIMATORS = ("paper", "compensated")


def errors_by_demand(kind: str) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """estimator -> axis -> (demands, mean error over the inflations) for one robot."""
    with sf.Controller(sf.ControllerConfig.paper(kind), sf.SimPlant(kind, 1)) as ctl:
        calibrated = cal.calibrate(ctl, seed=1).apply(sf.ControllerConfig.paper(kind))
    out: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    for estimator in ESTIMATORS:
        cfg = calibrated.copy()
        cfg.estimator = estimator
        with sf.Controller(cfg.validate(), sf.SimPlant(kind, 1)) as ctl:
            table = sfa_table(ctl) if kind == "sfa" else see_tables(ctl)
        cells = step_cells([flatten_steps(table)])
        out[estimator] = {}
        for axis in sorted({c.axis for c in cells}):
            demands = sorted({c.demand_n for c in cells if c.axis == axis})
            means = [
                np.mean(
                    [e for c in cells if c.axis == axis and c.demand_n == d for e in c.errors_n]
                )
                for d in demands
            ]
            out[estimator][axis] = (np.array(demands), np.array(means))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/img/compensated-error-vs-demand.png")
    args = parser.parse_args()
    panels = [("sfa", "z", "SFA, Table II (z)")] + [
        ("see", axis, f"SEE, Table {num} ({axis})")
        for axis, num in (("x", "III"), ("y", "IV"), ("z", "V"))
    ]
    data = {kind: errors_by_demand(kind) for kind in ("sfa", "see")}
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.8), sharey=True)
    for ax, (kind, axis, title) in zip(axes, panels, strict=True):
        for estimator, style in zip(ESTIMATORS, ("o-", "s-"), strict=True):
            demands, means = data[kind][estimator][axis]
            ax.plot(demands, means, style, label=estimator)
        ax.set_title(title)
        ax.set_xlabel("demand (N)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("steady-state error |f_true - f_d| (N)\nmean over 50-80 % inflation")
    axes[0].legend()
    fig.suptitle(
        "Paper vs compensated estimator, default simulated robots, each after its own calibration"
    )
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
