"""Which physical effect the SEE's remaining step errors come from: switch one effect of the
simulated robot off (a parameter override), calibrate that robot as a lab would
(`calibrate(seed=seed)`, on the modified plant), and run Tables III-V with both estimators.
An effect whose removal takes the compensated error down is one the compensation does not
capture; one whose removal takes only the paper's down is one it does.

    python scripts/ablate_lateral.py                      # the default SEE, about 2 min
    python scripts/ablate_lateral.py --seed 101 --variation 0.25

This is a diagnosis of the estimator against the simulator's physics, never a source of
parameters: nothing here feeds a calibration or a test.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

import softforce as sf
from softforce import calibration as cal
from softforce.experiments.protocols import flatten_steps, see_tables, step_cells

#: (label, overrides): each effect off on its own, and the baseline.
ABLATIONS = [
    ("the robot as it is", {}),
    ("no hysteresis", {"hysteresis_force_n": 0.0}),
    ("no stress relaxation", {"relaxation_fraction": 0.0}),
    ("no pressure noise or drift", {"pressure_drift_kpa": 0.0, "pressure_noise_kpa": 0.0}),
    ("no pulley friction", {"pulley_friction_fraction": 0.0}),
    ("no entrapped air", {"air_volume_ml": 0.0}),
    ("no compliance coupling", {"compliance_coupling_ml_kpa": 0.0}),
]


def means(seed: int, variation: float, overrides: dict) -> dict[str, dict[str, float]]:
    """{estimator: {axis: mean error over Tables III-V}} on this robot with `overrides`."""

    def plant() -> sf.SimPlant:
        return sf.SimPlant("see", seed, variation=variation, **overrides)

    with sf.Controller(sf.ControllerConfig.paper("see"), plant()) as ctl:
        calibrated = cal.calibrate(ctl, seed=seed).apply(sf.ControllerConfig.paper("see"))
    out = {}
    for estimator in ("paper", "compensated"):
        cfg = calibrated.copy()
        cfg.estimator = estimator
        cfg.validate()
        with sf.Controller(cfg, plant()) as ctl:
            cells = step_cells([flatten_steps(see_tables(ctl))])
        out[estimator] = {
            axis: float(np.mean([e for c in cells if c.axis == axis for e in c.errors_n]))
            for axis in "xyz"
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--variation", type=float, default=0.0)
    parser.add_argument("--json", help="also write the figures to this file")
    args = parser.parse_args()
    rows = []
    print("| effect off | paper x / y / z (N) | compensated x / y / z (N) |")
    print("|---|---|---|")
    for label, overrides in ABLATIONS:
        m = means(args.seed, args.variation, overrides)
        rows.append({"effect_off": label, "overrides": overrides, **m})
        cols = [" / ".join(f"{m[e][a]:.3f}" for a in "xyz") for e in ("paper", "compensated")]
        print(f"| {label} | {cols[0]} | {cols[1]} |", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"seed": args.seed, "variation": args.variation, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
