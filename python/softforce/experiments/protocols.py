"""The paper's experiments (Section III) on any plant: sensing (repeatability, static and
quasi-static) and force control (Tables II-V), each with a table in the paper's layout and the
paper's figures beside ours, and an optional plot (matplotlib). ``run_experiment(name, ctl)``
runs one of ``EXPERIMENTS`` (the CLI's `softforce experiment NAME`).

A step: with the tip free, inflate to the initial volume and settle; clamp the tip (on the
simulator; on hardware the fixture is the user's); demand the force and hold; the steady-state
error is the mean absolute difference between the TRUE contact force (the force/torque sensor)
and the demand over the last ``window_s`` of the hold, with its standard deviation.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..controller import Controller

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


# =============================================================================================
# The paper's sensing experiments (Section III-A/B), table formatting, plots and the registry
# behind `softforce experiment NAME`.
# =============================================================================================

# Paper Table I: (volume %, sigma(x) mm, sigma(P) kPa) over 500 repetitions in random order.
PAPER_TABLE_I = [
    (0.0, 0.15, 3.12),
    (14.29, 0.22, 3.81),
    (28.57, 0.25, 4.02),
    (42.90, 0.29, 4.01),
    (57.14, 0.24, 3.30),
    (71.43, 0.19, 2.49),
    (85.71, 0.14, 2.01),
    (100.0, 0.12, 0.88),
]
PAPER_TABLE_I_MEAN = (0.20, 2.95)  # sigma(x) mm, sigma(P) kPa
# Paper Sec. III-A/B, (mean, std) of |f_est - f_true| in N; the rest is in its figures only.
PAPER_STATIC_N = {"all": (0.15, 0.18), 2.0: (0.18, 0.11), 6.0: (0.26, 0.36)}
PAPER_QUASI_STATIC_N = {"all": (0.56, 0.66), 0.0: (0.39, 0.53), 6.0: (0.77, 0.94)}
PAPER_TABLE_II_MEAN = (0.47, 0.24)
TABLE_I_LEVELS_PCT = tuple(100.0 * k / 7 for k in range(8))


@dataclass
class Repeatability:
    """Settled pressure after repeated volume changes in random order (paper Table I)."""

    levels_pct: np.ndarray  # volume levels (% of VOLUME_MAX_ML)
    order: np.ndarray  # level index of each visit, in the order run
    pressure_kpa: np.ndarray  # visits x n: settled filtered pressure of each visit
    sigma_p_kpa: np.ndarray  # levels x n: standard deviation over the visits of each level
    visits: np.ndarray  # visits per level
    extension_mm: np.ndarray  # visits x n: settled extension (the lab's position sensor; NaN
    #                           where the plant has none, as on serial pumps)
    sigma_x_mm: np.ndarray  # levels x n


def repeatability(
    ctl: Controller,
    *,
    visits: int = 500,
    levels_pct: Iterable[float] = TABLE_I_LEVELS_PCT,
    settle_s: float = 3.0,
    average_s: float = 0.5,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> Repeatability:
    """Drive every pump to volume levels in random order, ``visits`` times in all, with the
    tip free; after ``settle_s`` at each, average the filtered pressure over ``average_s``.
    sigma(P) per level is what hysteresis and stress relaxation leave from the history;
    sigma(x) the same for the extension, from the reference position sensor
    (``extension_true_mm``, the paper's rail potentiometer; NaN where the plant has none)."""
    levels = np.asarray(list(levels_pct), dtype=float)
    n = ctl.config.n
    rng = np.random.default_rng(seed)
    order = rng.integers(0, len(levels), size=visits)
    pressure = np.zeros((visits, n))
    extension = np.zeros((visits, n))
    sim = ctl.sim
    if sim is not None:
        sim.release()
    for k, level in enumerate(order):
        ctl.set_volume([levels[level] / 100.0 * VOLUME_MAX_ML] * n)
        ctl.run_for(settle_s)
        tel = ctl.telemetry()
        settled = tel[tel["t_s"] >= tel["t_s"][-1] - average_s + 1e-9]
        pressure[k] = settled["pressure_kpa"].mean(0)
        extension[k] = settled["extension_true_mm"].mean(0)
        if progress and (k + 1) % max(1, visits // 10) == 0:
            progress(f"  repeatability: {k + 1}/{visits} visits")
    counts = np.bincount(order, minlength=len(levels))
    sigma = np.full((len(levels), n), np.nan)
    sigma_x = np.full((len(levels), n), np.nan)
    for i in range(len(levels)):
        if counts[i] >= 2:
            sigma[i] = pressure[order == i].std(axis=0, ddof=1)
            sigma_x[i] = extension[order == i].std(axis=0, ddof=1)
    return Repeatability(levels, order, pressure, sigma, counts, extension, sigma_x)


@dataclass
class Sensing:
    """Force estimates against the simulated force sensor, one row per load (N, along z)."""

    kind: str  # "static" or "quasi-static"
    inflation_pct: np.ndarray
    load_n: np.ndarray
    estimate_n: np.ndarray
    true_n: np.ndarray

    @property
    def error_n(self) -> np.ndarray:
        return np.abs(self.estimate_n - self.true_n)

    def by(self, key: str) -> dict[float, tuple[float, float, int]]:
        """(mean, std, count) of the error for each value of "inflation_pct" or "load_n"."""
        values = getattr(self, key)
        return {
            float(v): (
                float(self.error_n[values == v].mean()),
                float(self.error_n[values == v].std()),
                int((values == v).sum()),
            )
            for v in np.unique(values)
        }


def static_sensing(
    ctl: Controller,
    *,
    inflations_pct: Iterable[float] = (50, 60, 70, 80, 90, 100),
    loads_n: Iterable[float] = (2.0, 4.0, 6.0),
    settle_s: float = 3.0,
    average_s: float = 1.0,
    progress: Callable[[str], None] | None = None,
) -> Sensing:
    """Static sensing (paper Sec. III-A): at each inflation, held, weights are added in turn;
    the estimate is the change of the loop's force estimate from the unloaded pose (a times the
    pressure change: the configuration is ignored), against the true load."""
    sim = _need_sim(ctl, "static_sensing")
    n, axis = ctl.config.n, ctl.config.m - 1
    rows = []
    for pct in inflations_pct:
        sim.release()
        ctl.set_volume([pct / 100.0 * VOLUME_MAX_ML] * n)
        ctl.run_for(settle_s)
        before = _tail_mean(ctl.telemetry(), "force_n", average_s)[axis]
        for load in loads_n:
            sim.set_load(float(load))
            ctl.run_for(settle_s)
            tel = ctl.telemetry()
            estimate = _tail_mean(tel, "force_n", average_s)[axis] - before
            true = _tail_mean(tel, "force_true_n", average_s)[axis]
            rows.append((pct, load, estimate, true))
            if progress:
                progress(
                    f"  static {pct:5.1f} %  {load:4.1f} N: error {abs(estimate - true):.2f} N"
                )
    sim.release()
    return Sensing("static", *(np.array(c, dtype=float) for c in zip(*rows, strict=True)))


def quasi_static_sensing(
    ctl: Controller,
    *,
    poses: int = 100,
    inflations_pct: Iterable[float] = (50, 60, 70, 80, 90, 100),
    loads_n: Iterable[float] = (0.0, 2.0, 4.0, 6.0),
    settle_s: float = 3.0,
    average_s: float = 1.0,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> Sensing:
    """Quasi-static sensing (paper Sec. III-B): a random sequence of ``poses`` inflations, a
    random load attached once each pose has settled; the estimate is the loop's own force
    estimate (K_V, P_0 and a of its config), against the true load."""
    sim = _need_sim(ctl, "quasi_static_sensing")
    n, axis = ctl.config.n, ctl.config.m - 1
    rng = np.random.default_rng(seed)
    inflations = rng.choice(np.asarray(list(inflations_pct), dtype=float), size=poses)
    loads = rng.choice(np.asarray(list(loads_n), dtype=float), size=poses)
    rows = []
    for k, (pct, load) in enumerate(zip(inflations, loads, strict=True)):
        sim.release()
        ctl.set_volume([pct / 100.0 * VOLUME_MAX_ML] * n)
        ctl.run_for(settle_s)
        sim.set_load(float(load))
        ctl.run_for(settle_s)
        tel = ctl.telemetry()
        estimate = _tail_mean(tel, "force_n", average_s)[axis]
        true = _tail_mean(tel, "force_true_n", average_s)[axis]
        rows.append((pct, load, estimate, true))
        if progress and (k + 1) % max(1, poses // 10) == 0:
            progress(f"  quasi-static: {k + 1}/{poses} poses")
    sim.release()
    return Sensing("quasi-static", *(np.array(c, dtype=float) for c in zip(*rows, strict=True)))


def see_tables(
    ctl: Controller,
    inflations_pct: Iterable[float] = (50, 60, 70, 80),
    progress: Callable[[str], None] | None = None,
    **step_kw: float,
) -> dict[float, list[tuple[str, float, StepResult]]]:
    """Tables III-V: ``see_table`` at each initial inflation."""
    return {pct: see_table(ctl, pct, progress=progress, **step_kw) for pct in inflations_pct}


# --------------------------------------------------------------------------- tables


def format_table_i(result: Repeatability) -> str:
    """Table I's layout: sigma(x) and sigma(P) per volume, ours with the paper's beside."""
    lines = [
        f"Table I: state estimation accuracy, {len(result.order)} visits in random order",
        f"{'Volume %':>9} {'sigma(x) mm':>14} {'sigma(P) kPa':>16} {'visits':>7}",
        f"{'':>9} {'ours (paper)':>14} {'ours (paper)':>16}",
    ]
    paper = {round(v, 1): (sx, sp) for v, sx, sp in PAPER_TABLE_I}

    def cell(sigma: np.ndarray, width: int) -> str:
        return f"{np.mean(sigma):{width}.2f}" if np.all(np.isfinite(sigma)) else f"{'n/a':>{width}}"

    for level, sigma, sigma_x, count in zip(
        result.levels_pct, result.sigma_p_kpa, result.sigma_x_mm, result.visits, strict=True
    ):
        sx, sp = paper.get(round(level, 1), (float("nan"), float("nan")))
        lines.append(
            f"{level:9.2f} {cell(sigma_x, 7)} ({sx:4.2f}) {cell(sigma, 9)} ({sp:4.2f}) {count:7d}"
        )
    sx, sp = PAPER_TABLE_I_MEAN
    finite_x = result.sigma_x_mm[np.isfinite(result.sigma_x_mm)]
    mean_x_text = f"{finite_x.mean():7.2f}" if finite_x.size else f"{'n/a':>7}"
    mean_sigma = float(np.nanmean(result.sigma_p_kpa))
    lines.append(f"{'mu':>9} {mean_x_text} ({sx:4.2f}) {mean_sigma:9.2f} ({sp:4.2f})")
    lines.append(
        "sigma(x) from the lab's position sensor (extension_true_mm; n/a without one), "
        "sigma(P) from the filtered line pressure; both the mean over actuators"
    )
    return "\n".join(lines)


def format_sensing(result: Sensing) -> str:
    """Error by inflation and by load (the paper's figure panels a and b) and overall."""
    paper = PAPER_STATIC_N if result.kind == "static" else PAPER_QUASI_STATIC_N
    title = "Static" if result.kind == "static" else "Quasi-static"
    lines = [f"{title} force sensing: |f_est - f_true| (N), mean +/- std, ours (paper)"]
    lines.append("  by inflation (paper: figure only; overall beside)")
    for pct, (mean, std, count) in result.by("inflation_pct").items():
        lines.append(f"    {pct:5.1f} %  {mean:5.2f} +/- {std:4.2f}  ({count} loads)")
    lines.append("  by load")
    for load, (mean, std, count) in result.by("load_n").items():
        ref = paper.get(load)
        cell = f"({ref[0]:.2f} +/- {ref[1]:.2f})" if ref else "(figure only)"
        lines.append(f"    {load:5.1f} N  {mean:5.2f} +/- {std:4.2f}  {cell}  ({count} poses)")
    err = result.error_n
    ref = paper["all"]
    lines.append(
        f"  overall   {err.mean():5.2f} +/- {err.std():4.2f}  ({ref[0]:.2f} +/- {ref[1]:.2f})"
    )
    return "\n".join(lines)


def format_table_ii(results: list[StepResult]) -> str:
    """Table II's layout: SFA steady-state error by initial inflation and demand."""
    demands = sorted({float(r.setpoint_n[0]) for r in results})
    lines = [
        "Table II: SFA steady-state error (N), ours (paper)",
        "V_init " + "".join(f"{d:>13.0f} N" for d in demands) + f"{'mu':>15}",
    ]
    for pct in sorted({r.inflation_pct for r in results}):
        steps = {float(r.setpoint_n[0]): r for r in results if r.inflation_pct == pct}
        row = {d: r.error_mean_n[0] for d, r in steps.items()}
        paper = PAPER_TABLE_II.get(int(pct), {})
        cells = "".join(
            f"{row[d]:>6.2f}{_mark(steps[d])}({paper.get(d, float('nan')):.2f})" for d in demands
        )
        ref = np.mean([paper[d] for d in demands if d in paper]) if paper else float("nan")
        lines.append(f"{pct:4.0f} % {cells} {np.mean(list(row.values())):>7.2f} ({ref:.2f})")
    cols = "".join(
        f"{np.mean([r.error_mean_n[0] for r in results if r.setpoint_n[0] == d]):>7.2f} "
        f"({np.mean([PAPER_TABLE_II[p][d] for p in PAPER_TABLE_II]):.2f})"
        for d in demands
    )
    ours = np.mean([r.error_mean_n[0] for r in results])
    lines.append(f"{'mu':>6} {cols} {ours:>7.2f} ({PAPER_TABLE_II_MEAN[0]:.2f})")
    return "\n".join(lines)


def format_tables_iii_v(tables: dict[float, list[tuple[str, float, StepResult]]]) -> str:
    """Tables III (x), IV (y), V (z): steady-state error on the demanded axis by initial
    inflation and demand, mean +/- std, the paper's mean beside."""
    out = []
    for number, axis in (("III", "x"), ("IV", "y"), ("V", "z")):
        demands = list(PAPER_SEE[axis][60])
        extra = f", z held at {SEE_LATERAL_Z_N:g} N" if axis != "z" else ""
        out.append(f"Table {number}: SEE steady-state error in {axis} (N){extra}, ours (paper)")
        out.append("V_init " + "".join(f"{d:>18.2f} N" for d in demands) + f"{'mu':>15}")
        for pct, results in tables.items():
            row = {f: r for a, f, r in results if a == axis}
            paper = PAPER_SEE[axis].get(int(pct), {})
            cells = "".join(
                f"{row[d].error_mean_n[AXES[axis]]:>5.2f}{_mark(row[d])}"
                f"+/-{row[d].error_std_n[AXES[axis]]:.2f} ({paper.get(d, float('nan')):.2f})"
                for d in demands
                if d in row
            )
            ours = np.mean([row[d].error_mean_n[AXES[axis]] for d in demands if d in row])
            ref = np.mean(list(paper.values())) if paper else float("nan")
            out.append(f"{pct:4.0f} % {cells} {ours:>7.2f} ({ref:.2f})")
        out.append("")
    faulted = [
        f"{r.inflation_pct:.0f} % {a} {f:g} N: {r.fault}"
        for results in tables.values()
        for a, f, r in results
        if r.fault
    ]
    if faulted:
        out.append("! a fault latched in the step (pumps stopped; its error is not a steady")
        out.append("  state): " + "; ".join(faulted))
    return "\n".join(out).rstrip()


def _mark(result: StepResult) -> str:
    """'!' after a cell whose step latched a fault, else a space."""
    return "!" if result.fault else " "


# --------------------------------------------------------------------------- plots


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise RuntimeError(
            "saving a plot needs matplotlib, an optional extra: pip install 'softforce[plot]'"
        ) from None
    return plt


def plot_steps(results: list[tuple[str, StepResult]], path: str | Path, title: str) -> Path:
    """True force on the demanded axis against time since the clamp, one panel per initial
    inflation (columns) and axis (rows), demands dashed: the paper's step-response figures."""
    plt = _pyplot()
    axes_used = list(dict.fromkeys(a for a, _ in results))
    pcts = sorted({r.inflation_pct for _, r in results})
    fig, grid = plt.subplots(
        len(axes_used), len(pcts), figsize=(3.2 * len(pcts), 2.6 * len(axes_used)), squeeze=False
    )
    for axis, r in results:
        ax = grid[axes_used.index(axis)][pcts.index(r.inflation_pct)]
        tel = r.telemetry
        clamped = tel[tel["mode"] == 2]
        if len(clamped) == 0:
            continue
        t = clamped["t_s"] - clamped["t_s"][0]
        i = AXES.get(axis, 0) if tel["force_true_n"].shape[1] > 1 else 0
        (line,) = ax.plot(t, clamped["force_true_n"][:, i], lw=1)
        ax.axhline(float(r.setpoint_n[i]), color=line.get_color(), ls="--", lw=0.8)
        ax.set_title(f"{r.inflation_pct:.0f} %, f_{axis}", fontsize=9)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("force (N)")
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path, plt)


def plot_repeatability(result: Repeatability, path: str | Path) -> Path:
    """Settled pressure of every visit against its volume level, sigma(P) beside."""
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    levels = result.levels_pct[result.order]
    left.plot(levels, result.pressure_kpa.mean(axis=1), ".", ms=3)
    left.set_xlabel("volume (%)")
    left.set_ylabel("settled pressure (kPa)")
    right.plot(result.levels_pct, np.nanmean(result.sigma_p_kpa, axis=1), "o-", label="ours")
    right.plot(
        [v for v, _, _ in PAPER_TABLE_I], [s for _, _, s in PAPER_TABLE_I], "s--", label="paper"
    )
    right.set_xlabel("volume (%)")
    right.set_ylabel("sigma(P) (kPa)")
    right.legend()
    fig.tight_layout()
    return _save(fig, path, plt)


def plot_sensing(result: Sensing, path: str | Path) -> Path:
    """Error by inflation (a) and by load (b), mean and std: the paper's sensing figures."""
    plt = _pyplot()
    fig, panels = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, label in zip(
        panels, ("inflation_pct", "load_n"), ("inflation (%)", "load (N)"), strict=True
    ):
        stats = result.by(key)
        ax.errorbar(
            list(stats),
            [m for m, _, _ in stats.values()],
            [s for _, s, _ in stats.values()],
            fmt="o",
            capsize=3,
        )
        ax.set_xlabel(label)
        ax.set_ylabel("|f_est - f_true| (N)")
    fig.suptitle(f"{result.kind} force sensing")
    fig.tight_layout()
    return _save(fig, path, plt)


def _save(fig, path: str | Path, plt) -> Path:
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- registry


@dataclass
class ExperimentResult:
    """What `softforce experiment NAME` prints and plots."""

    name: str
    table: str
    data: object = field(repr=False)
    _plot: Callable[[str | Path], Path] = field(repr=False)

    def save_plot(self, path: str | Path) -> Path:
        """Save the time series / error plot as an image (needs matplotlib)."""
        return self._plot(path)


EXPERIMENTS: dict[str, tuple[str, str]] = {
    "repeatability": ("sfa", "Table I: sigma(P) after random volume changes (500 visits)"),
    "static": ("sfa", "static sensing: loads of 2/4/6 N at 50..100 % inflation"),
    "quasi-static": ("sfa", "quasi-static sensing: 100 random poses with 0/2/4/6 N"),
    "sfa-steps": ("sfa", "Table II: SFA force steps at 50..80 % inflation"),
    "see-steps": ("see", "Tables III-V: SEE force steps in x, y, z at 50..80 % inflation"),
}


def run_experiment(
    name: str,
    ctl: Controller,
    *,
    progress: Callable[[str], None] | None = None,
    **kw: object,
) -> ExperimentResult:
    """Run one of ``EXPERIMENTS`` on a running controller; ``kw`` goes to the experiment's
    function (e.g. ``visits=50`` for repeatability, ``poses=20`` for quasi-static,
    ``inflations_pct=(60,)`` or ``hold_s=4.0`` for the step tables)."""
    if name == "repeatability":
        rep = repeatability(ctl, progress=progress, **kw)
        return ExperimentResult(
            name, format_table_i(rep), rep, lambda p: plot_repeatability(rep, p)
        )
    if name in ("static", "quasi-static"):
        fn = static_sensing if name == "static" else quasi_static_sensing
        sens = fn(ctl, progress=progress, **kw)
        return ExperimentResult(name, format_sensing(sens), sens, lambda p: plot_sensing(sens, p))
    if name == "sfa-steps":
        steps = sfa_table(ctl, progress=progress, **kw)
        return ExperimentResult(
            name,
            format_table_ii(steps),
            steps,
            lambda p: plot_steps([("z", r) for r in steps], p, "SFA step responses"),
        )
    if name == "see-steps":
        tables = see_tables(ctl, progress=progress, **kw)
        flat = [(a, r) for results in tables.values() for a, _, r in results]
        return ExperimentResult(
            name,
            format_tables_iii_v(tables),
            tables,
            lambda p: plot_steps(flat, p, "SEE step responses"),
        )
    raise ValueError(f"unknown experiment {name!r}; known: {', '.join(EXPERIMENTS)}")


def _need_sim(ctl: Controller, what: str):
    sim = ctl.sim
    if sim is None:
        raise NotImplementedError(f"{what} applies its loads through the simulator; use a SimPlant")
    return sim


def _tail_mean(tel: np.ndarray, name: str, seconds: float) -> np.ndarray:
    return tel[name][tel["t_s"] >= tel["t_s"][-1] - seconds + 1e-9].mean(axis=0)
