"""The results as text tables in the paper's layout, the paper's figures beside ours."""

from __future__ import annotations

from collections import Counter

import numpy as np

from .paper import (
    PAPER_QUASI_STATIC_N,
    PAPER_SEE,
    PAPER_STATIC_N,
    PAPER_TABLE_I,
    PAPER_TABLE_I_MEAN,
    PAPER_TABLE_II,
)
from .protocols import SEE_LATERAL_Z_N, Repeatability, Sensing, StepCell, StepResult, step_cells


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
    finite_p = result.sigma_p_kpa[np.isfinite(result.sigma_p_kpa)]
    mean_p_text = f"{finite_p.mean():9.2f}" if finite_p.size else f"{'n/a':>9}"
    lines.append(f"{'mu':>9} {mean_x_text} ({sx:4.2f}) {mean_p_text} ({sp:4.2f})")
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
    # What one row counts: static holds each inflation and adds the loads in turn; quasi-static
    # draws a pose (inflation and load) at a time.
    static = result.kind == "static"
    per_inflation, per_load = ("loads", "inflations") if static else ("poses", "poses")
    if len(result.error_n) == 0:
        return "\n".join([*lines, "  (no measurements)"])
    lines.append("  by inflation (paper: figure only; overall beside)")
    for pct, (mean, std, count) in result.by("inflation_pct").items():
        lines.append(f"    {pct:5.1f} %  {mean:5.2f} +/- {std:4.2f}  ({count} {per_inflation})")
    lines.append("  by load")
    for load, (mean, std, count) in result.by("load_n").items():
        ref = paper.get(load)
        cell = f"({ref[0]:.2f} +/- {ref[1]:.2f})" if ref else "(figure only)"
        lines.append(
            f"    {load:5.1f} N  {mean:5.2f} +/- {std:4.2f}  {cell:<15}  ({count} {per_load})"
        )
    err = result.error_n
    ref = paper["all"]
    lines.append(
        f"  overall   {err.mean():5.2f} +/- {err.std():4.2f}  ({ref[0]:.2f} +/- {ref[1]:.2f})"
    )
    return "\n".join(lines)


StepInput = list[StepCell] | list[StepResult] | dict[float, list[tuple[str, float, StepResult]]]


def as_cells(steps: StepInput) -> list[StepCell]:
    """Cells from any form the step protocols return: a list of cells (repeated runs already
    grouped), one ``sfa_table`` run (``[StepResult]``, axis z) or one ``see_tables`` run."""
    if isinstance(steps, dict):
        return step_cells([[t for results in steps.values() for t in results]])
    steps = list(steps)
    if steps and isinstance(steps[0], StepResult):
        return step_cells([[("z", float(r.setpoint_n[0]), r) for r in steps]])
    return steps


def format_table_ii(steps: StepInput) -> str:
    """Table II's layout: SFA steady-state error by initial inflation and demand."""
    cells = as_cells(steps)
    paper = {(float(p), d): e for p, row in PAPER_TABLE_II.items() for d, e in row.items()}
    title = "Table II: SFA steady-state error (N), ours (paper)"
    return _step_table(title, cells, "z", paper)


def format_tables_iii_v(steps: StepInput) -> str:
    """Tables III (x), IV (y), V (z): steady-state error on the demanded axis by initial
    inflation and demand, the paper's figure beside each."""
    cells = as_cells(steps)
    out = []
    for number, axis in (("III", "x"), ("IV", "y"), ("V", "z")):
        extra = f", z held at {SEE_LATERAL_Z_N:g} N" if axis != "z" else ""
        title = f"Table {number}: SEE steady-state error in {axis} (N){extra}, ours (paper)"
        paper = {(float(p), d): e for p, row in PAPER_SEE[axis].items() for d, e in row.items()}
        out.append(_step_table(title, [c for c in cells if c.axis == axis], axis, paper))
        out.append("")
    return "\n".join(out).rstrip()


def _step_table(
    title: str,
    cells: list[StepCell],
    axis: str,
    paper: dict[tuple[float, float], float],
) -> str:
    """Rows of initial inflation, columns of demand, a mu column and row; each cell our mean
    error over the unfaulted trials (+/- their std with two or more), '!' where a trial faulted,
    the paper's figure in parentheses. Faulted trials are left out of every mean and listed."""
    cells = [c for c in cells if c.axis == axis]
    if not cells:
        return f"{title}\n  (no steps run)"
    demands = sorted({c.demand_n for c in cells})
    pcts = sorted({c.inflation_pct for c in cells})
    by_key = {(c.inflation_pct, c.demand_n): c for c in cells}
    trials = max(len(c.trials) for c in cells)
    header = ["V_init"] + [f"{d:g} N" for d in demands] + ["mu"]
    rows = []
    for pct in pcts:
        row = [f"{pct:.0f} %"]
        ours, refs = [], []
        for d in demands:
            c = by_key.get((pct, d))
            ref = paper.get((pct, d))
            row.append(_cell(c, ref, trials) if c else "")
            if c is not None and c.mean_n is not None:
                ours.append(c.mean_n)
                if ref is not None:
                    refs.append(ref)
        row.append(_mean_cell(ours, refs))
        rows.append(row)
    mu = ["mu"]
    for d in demands:
        col = [by_key[(p, d)] for p in pcts if (p, d) in by_key]
        ours = [c.mean_n for c in col if c.mean_n is not None]
        refs = [
            paper[(c.inflation_pct, d)]
            for c in col
            if c.mean_n is not None and (c.inflation_pct, d) in paper
        ]
        mu.append(_mean_cell(ours, refs))
    every = [c.mean_n for c in cells if c.mean_n is not None]
    # like for like: the paper's figures of the cells we have a mean for (over a whole Table II
    # that is the paper's own mu, 0.47)
    keys = [(c.inflation_pct, c.demand_n) for c in cells if c.mean_n is not None]
    mu.append(_mean_cell(every, [paper[k] for k in keys if k in paper]))
    rows.append(mu)
    lines = [title, *_columns([header, *rows])]
    lines.append(
        f"  mean +/- std over {trials} trials per cell (different noise seeds); mu: the mean "
        "over the cells (the paper's over the same cells)"
        if trials > 1
        else "  one trial per step (no +/-: --repeats N gives a std); mu: the mean over the cells "
        "(the paper's over the same cells)"
    )
    faulted = [
        f"{c.inflation_pct:.0f} % {c.axis} {c.demand_n:g} N: {_counted(c.faults)}"
        for c in cells
        if c.faults
    ]
    if faulted:
        count = sum(len(c.faults) for c in cells)
        lines.append(
            f"  ! {count} faulted trial(s) excluded from every mean (the fault stopped the pumps;"
        )
        lines.append("    the error is not a steady state): " + "; ".join(faulted))
    return "\n".join(lines)


def _counted(names: list[str]) -> str:
    """'under_pressure' or 'under_pressure x2, overrun'."""
    counts = Counter(names)
    return ", ".join(f"{n} x{k}" if k > 1 else n for n, k in counts.items())


def _cell(cell: StepCell, paper: float | None, trials: int) -> str:
    """'0.12 (0.36)', '0.12 +/-0.03 (0.36)' with repeats, '!' after a cell with a faulted
    trial, 'fault!' where every trial faulted."""
    ref = f"({paper:.2f})" if paper is not None else "(-)"
    mark = "!" if cell.faults else ""
    if cell.mean_n is None:
        return f"fault! {ref}"
    spread = f" +/-{cell.std_n:.2f}" if cell.std_n is not None else (" +/- -" if trials > 1 else "")
    return f"{cell.mean_n:.2f}{spread}{mark} {ref}"


def _mean_cell(ours: list[float], refs: list[float]) -> str:
    mine = f"{np.mean(ours):.2f}" if ours else "-"
    ref = f"({np.mean(refs):.2f})" if refs else "(-)"
    return f"{mine} {ref}"


def _columns(rows: list[list[str]]) -> list[str]:
    """Rows of cells as fixed-width text: the first column left-aligned, the rest right-aligned,
    two spaces between columns, so no two cells ever touch."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return [
        "  ".join(
            cell.ljust(w) if i == 0 else cell.rjust(w)
            for i, (cell, w) in enumerate(zip(row, widths, strict=True))
        ).rstrip()
        for row in rows
    ]


def with_unit(text: str, unit: str) -> str:
    """``text (unit)``, or ``text`` alone for a count."""
    return f"{text} ({unit})" if unit else text
