"""The results as text tables in the paper's layout, the paper's figures beside ours."""

from __future__ import annotations

import numpy as np

from .paper import (
    PAPER_QUASI_STATIC_N,
    PAPER_SEE,
    PAPER_STATIC_N,
    PAPER_TABLE_I,
    PAPER_TABLE_I_MEAN,
    PAPER_TABLE_II,
    PAPER_TABLE_II_MEAN,
)
from .protocols import AXES, SEE_LATERAL_Z_N, Repeatability, Sensing, StepResult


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
