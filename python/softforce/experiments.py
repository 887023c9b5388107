"""The paper's force-control experiments (Section III-C/D) on any plant.

A step: with the tip free, inflate to the initial volume and settle; clamp the tip (on the
simulator; on hardware the fixture is the user's); demand the force and hold; the steady-state
error is the mean absolute difference between the TRUE contact force (the force/torque sensor)
and the demand over the last ``window_s`` of the hold, with its standard deviation.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from .controller import Controller

VOLUME_MAX_ML = 5.0  # 100 % inflation of the paper's SFA (*assumed*: 60 % = 3.0 ml)

# Paper Table II: SFA steady-state error (N) by initial inflation (%) and demand (N).
PAPER_TABLE_II = {
    50: {0.0: 0.48, 2.0: 0.20, 4.0: 0.13, 6.0: 0.74},
    60: {0.0: 0.67, 2.0: 0.36, 4.0: 0.26, 6.0: 0.59},
    70: {0.0: 0.27, 2.0: 0.35, 4.0: 0.18, 6.0: 0.61},
    80: {0.0: 0.93, 2.0: 0.55, 4.0: 0.18, 6.0: 1.02},
}
# Paper Tables III-V: SEE steady-state error (mean N) by inflation, axis and demand.
PAPER_SEE = {
    "x": {
        50: {-5.0: 1.66, -2.5: 0.98, 0.0: 0.47, 2.5: 0.55, 5.0: 1.56},
        60: {-5.0: 1.52, -2.5: 0.94, 0.0: 0.36, 2.5: 0.84, 5.0: 1.12},
        70: {-5.0: 1.53, -2.5: 0.89, 0.0: 0.31, 2.5: 0.65, 5.0: 1.11},
        80: {-5.0: 1.56, -2.5: 0.57, 0.0: 0.39, 2.5: 0.72, 5.0: 0.73},
    },
    "y": {
        50: {-5.0: 1.05, -2.5: 0.80, 0.0: 0.43, 2.5: 0.57, 5.0: 0.57},
        60: {-5.0: 1.39, -2.5: 0.78, 0.0: 0.41, 2.5: 0.56, 5.0: 0.60},
        70: {-5.0: 1.45, -2.5: 0.96, 0.0: 0.35, 2.5: 0.73, 5.0: 0.82},
        80: {-5.0: 0.87, -2.5: 0.40, 0.0: 0.37, 2.5: 0.43, 5.0: 0.36},
    },
    "z": {
        50: {0.0: 0.59, 3.75: 0.72, 7.5: 1.10, 11.25: 1.54, 15.0: 2.10},
        60: {0.0: 0.56, 3.75: 0.66, 7.5: 1.02, 11.25: 1.32, 15.0: 1.64},
        70: {0.0: 0.48, 3.75: 0.65, 7.5: 0.91, 11.25: 1.24, 15.0: 1.54},
        80: {0.0: 0.49, 3.75: 0.65, 7.5: 0.82, 11.25: 1.00, 15.0: 1.11},
    },
}
SEE_LATERAL_Z_N = 5.0  # z demand held during x and y steps, so every actuator keeps pushing
AXES = {"x": 0, "y": 1, "z": 2}


@dataclass
class StepResult:
    inflation_pct: float
    setpoint_n: np.ndarray
    error_mean_n: np.ndarray  # per axis, mean |f_true - f_d| over the window
    error_std_n: np.ndarray
    telemetry: np.ndarray = field(repr=False)
    fault: str | None = None  # a fault latched during the step (its error is then meaningless)


def step_response(
    ctl: Controller,
    inflation_pct: float,
    setpoint_n: Iterable[float],
    *,
    settle_s: float = 2.0,
    hold_s: float = 6.0,
    window_s: float = 2.0,
) -> StepResult:
    """One step of the paper's protocol on a running simulated controller."""
    sim = ctl.sim
    if sim is None:
        raise NotImplementedError("step_response drives the simulated clamp; use a SimPlant")
    n = ctl.config.n
    volume = inflation_pct / 100.0 * VOLUME_MAX_ML
    sim.release()
    ctl.set_volume([volume] * n)
    ctl.run_for(settle_s)
    sim.clamp()
    setpoint = np.asarray(list(setpoint_n), dtype=float)
    ctl.set_force(setpoint)
    ctl.run_for(hold_s)
    tel = ctl.telemetry()
    fault = ctl.fault
    if fault is not None:
        # Report the step as failed and go on: the fault stopped the pumps; clear it so the
        # next step starts from idle.
        ctl.clear_fault()
    window = tel[tel["t_s"] >= tel["t_s"][-1] - window_s + 1e-9]
    err = np.abs(window["force_true_n"] - setpoint)
    ctl.idle()
    return StepResult(inflation_pct, setpoint, err.mean(axis=0), err.std(axis=0), tel, fault)


def sfa_table(
    ctl: Controller,
    inflations_pct: Iterable[float] = (50, 60, 70, 80),
    demands_n: Iterable[float] = (0.0, 2.0, 4.0, 6.0),
    progress: Callable[[str], None] | None = None,
    **step_kw: float,
) -> list[StepResult]:
    """Table II: SFA step responses over initial inflation and demand."""
    results = []
    for pct in inflations_pct:
        for f in demands_n:
            r = step_response(ctl, pct, [f], **step_kw)
            results.append(r)
            if progress:
                progress(f"  SFA {pct:.0f} %  f_d {f:4.1f} N: error {r.error_mean_n[0]:.2f} N")
    return results


def see_steps(inflation_pct: float = 60) -> list[tuple[str, float, list[float]]]:
    """(axis, demand, Cartesian setpoint) for the SEE experiments at one inflation."""
    steps = []
    for f in PAPER_SEE["z"][60]:
        steps.append(("z", f, [0.0, 0.0, f]))
    for axis in ("x", "y"):
        for f in PAPER_SEE[axis][60]:
            setpoint = [0.0, 0.0, SEE_LATERAL_Z_N]
            setpoint[AXES[axis]] = f
            steps.append((axis, f, setpoint))
    return steps


def see_table(
    ctl: Controller,
    inflation_pct: float = 60,
    progress: Callable[[str], None] | None = None,
    **step_kw: float,
) -> list[tuple[str, float, StepResult]]:
    """Tables III-V at one inflation: steps in z, then x and y (with z held)."""
    results = []
    for axis, f, setpoint in see_steps(inflation_pct):
        r = step_response(ctl, inflation_pct, setpoint, **step_kw)
        results.append((axis, f, r))
        if progress:
            worst = float(np.max(r.error_mean_n))
            progress(
                f"  SEE {inflation_pct:.0f} %  {axis} {f:6.2f} N: error on {axis} "
                f"{r.error_mean_n[AXES[axis]]:.2f} N (worst axis {worst:.2f} N)"
            )
    return results
