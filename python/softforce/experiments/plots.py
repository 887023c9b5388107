"""The results as figures like the paper's (matplotlib, an optional extra)."""

# ``figure_*`` build a :class:`matplotlib.figure.Figure` (no pyplot, no backend switch, so
# they are safe inside a notebook or a GUI); ``plot_*`` build and save it and return the path
# really written. Every error axis starts at 0, every error bar is a mean ± std (said in its
# label), and the paper's figures are drawn as reference marks where its tables have them.

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..files import write_with
from .paper import (
    PAPER_QUASI_STATIC_N,
    PAPER_SEE,
    PAPER_STATIC_N,
    PAPER_TABLE_I,
    PAPER_TABLE_I_MEAN,
    PAPER_TABLE_II,
)
from .protocols import SEE_LATERAL_Z_N, Repeatability, Sensing, StepCell, StepResult
from .tables import with_unit

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from ..sweep import Headline, Sweep

LINTHRESH_S = 0.1  # step time axes: linear up to here, logarithmic beyond
TIME_TICKS_S = (0.0, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0)
FAULT_COLOR = "tab:red"
PAPER_COLOR = "black"
TABLE_OF_AXIS = {"x": "III", "y": "IV", "z": "V"}  # the SEE's tables; the SFA's is II
AXIS_ORDER = "xyz"  # rows in the paper's order: Tables III (x), IV (y), V (z)
PM = "\u00b1"  # ±
MINUS = "\u2212"  # −


# --- steps ------------------------------------------------------------------------------


def figure_steps(cells: list[StepCell], title: str) -> Figure:
    """The paper's step-response figures, and its step tables as a panel row.

    Top, one row per demanded axis and one panel per initial inflation: the TRUE force on the
    demanded axis against the time since the force demand (the clamp), every trial a thin
    line in its demand's colour, the demand dashed. The time axis is linear up to
    ``LINTHRESH_S`` (0.1 s) and logarithmic beyond (matplotlib's ``symlog``), so the
    transient, over within a few tenths of a second, is as readable as the steady state of
    the rest of the hold. A trial in which a fault latched gets a red cross and the fault's
    name where it latched (``StepResult.fault_time_s``); its trace goes on dotted (pumps
    stopped). A fault that latched before the demand (during the settle) is marked at t = 0.

    Bottom row, one panel per axis: the steady-state error of every demand and inflation,
    mean ± std over the unfaulted trials (over the window of the one trial where there is
    only one, as the tables print it), the paper's mean of the same cell as an open diamond;
    a red cross at 0 where every trial of the cell faulted."""
    if not all(isinstance(c, StepCell) for c in cells):
        raise TypeError("figure_steps takes StepCell (protocols.step_cells groups StepResults)")
    if not cells:
        raise ValueError("no steps to plot")
    Figure = _figure_class()
    axes_used = sorted({c.axis for c in cells}, key=AXIS_ORDER.index)
    pcts = sorted({c.inflation_pct for c in cells})
    fig = Figure(
        figsize=(2.0 + 3.3 * max(len(pcts), len(axes_used), 2), 2.7 * len(axes_used) + 3.4),
        layout="constrained",
    )
    rows = fig.subfigures(len(axes_used) + 1, 1, height_ratios=[1.0] * len(axes_used) + [1.2])
    for row, axis in zip(rows[:-1], axes_used, strict=True):
        _steps_row(row, [c for c in cells if c.axis == axis], axis, pcts)
    _errors_row(rows[-1], cells, axes_used, pcts)
    _suptitle(fig, title)
    return fig


def plot_steps(cells: list[StepCell], path: str | Path, title: str) -> Path:
    """Save ``figure_steps(cells, title)``; returns the file written (see ``save_figure``)."""
    return _check_build_save(path, lambda: figure_steps(cells, title))


def _steps_row(sub, cells: list[StepCell], axis: str, pcts: list[float]) -> None:
    """The time panels of one axis, one per inflation, on one force scale, legend outside."""
    from matplotlib.lines import Line2D

    demands = sorted({c.demand_n for c in cells})
    colors = _palette("tab10", len(demands))
    panels = sub.subplots(1, len(pcts), squeeze=False)[0]
    lo, hi = min(0.0, *demands), max(0.0, *demands)
    hold_s = max(_hold_s(c) for c in cells)
    faults: dict[int, list[tuple[float, float, str]]] = {}
    for k, (ax, pct) in enumerate(zip(panels, pcts, strict=True)):
        for cell in (c for c in cells if c.inflation_pct == pct):
            color = colors[demands.index(cell.demand_n)]
            ax.axhline(
                cell.demand_n,
                color=color,
                ls="--",
                lw=1.0,
                alpha=0.9,
                label=f"demand {_num(cell.demand_n)} N",
            )
            for trial in cell.trials:
                t, f = _trace(trial, cell.axis_index)
                if t.size:
                    lo, hi = min(lo, f.min()), max(hi, f.max())
                if trial.fault is None:
                    ax.plot(t, f, color=color, lw=0.9, alpha=0.85)
                else:
                    faults.setdefault(k, []).append(_faulted_trace(ax, trial, t, f, color))
        _time_axis(ax, hold_s)
        _label(
            ax,
            f"f_{axis} steps, {pct:.0f} % inflation",
            f"time since the demand (s), log beyond {LINTHRESH_S:g} s",
            f"true force f_{axis} (N)",
        )
    span = hi - lo or 1.0
    # Room at the top for the fault labels: one line per distinct fault of the busiest panel.
    lines = max((len({text for *_, text in marks}) for marks in faults.values()), default=0)
    for ax in panels:
        ax.set_ylim(lo - 0.08 * span, hi + (0.08 + (0.1 + 0.09 * lines if lines else 0)) * span)
    for k, marks in faults.items():
        _fault_labels(panels[k], marks)

    handles = [
        Line2D([], [], color=c, lw=1.5, label=f"f_d = {_num(d)} N")
        for c, d in zip(colors, demands, strict=True)
    ]
    handles.append(Line2D([], [], color="0.3", ls="--", lw=1.0, label="demand f_d"))
    if faults:
        handles += [
            Line2D([], [], color=FAULT_COLOR, marker="X", ls="none", ms=8, label="fault latched"),
            Line2D([], [], color="0.3", ls=":", lw=1.0, label="after the fault\n(pumps stopped)"),
        ]
    held = f"\n(f_z held at {SEE_LATERAL_Z_N:g} N)" if axis != "z" else ""
    trials = _count_text(sorted({len(c.trials) for c in cells}), "trial")
    sub.legend(
        handles=handles,
        loc="outside right upper",
        fontsize=8,
        title=f"{trials} per demand{held}",
        title_fontsize=8,
    )


def _trace(trial: StepResult, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Time since the force demand (s) and true force on column ``i``, from the demand on
    (empty when the demand never started: a fault latched before it)."""
    tel = trial.telemetry
    force = np.flatnonzero(tel["mode"] == 2)
    if force.size == 0:
        return np.empty(0), np.empty(0)
    start = force[0]
    return tel["t_s"][start:] - tel["t_s"][start], tel["force_true_n"][start:, i]


def _faulted_trace(ax: Axes, trial: StepResult, t, f, color) -> tuple[float, float, str]:
    """Draw a faulted trial: solid up to the fault, dotted after it (pumps stopped), a cross
    where it latched (at t = 0, f = 0 when it latched before the demand). Returns the cross's
    place and its label."""
    at = trial.fault_time_s
    if t.size == 0 or at is None:
        x, y, text = 0.0, 0.0, f"{trial.fault} before the demand"
    else:
        j = min(int(np.searchsorted(t, at)), t.size - 1)
        ax.plot(t[: j + 1], f[: j + 1], color=color, lw=0.9)
        ax.plot(t[j:], f[j:], color=color, lw=0.9, ls=":")
        x, y, text = float(t[j]), float(f[j]), f"{trial.fault} at {at:.2f} s"
    ax.plot(
        [x],
        [y],
        marker="X",
        ms=9,
        color=FAULT_COLOR,
        mec="white",
        mew=0.8,
        zorder=5,
        clip_on=False,
        label=f"fault: {text}",
    )
    return x, y, text


def _fault_labels(ax: Axes, marks: list[tuple[float, float, str]]) -> None:
    """The faults of a panel in one box in its top band (kept free of data), one line per
    distinct fault and time, with a count where several trials share it."""
    texts: dict[str, int] = {}
    for _x, _y, text in marks:
        texts[text] = texts.get(text, 0) + 1
    lines = [text + (f" ({n} trials)" if n > 1 else "") for text, n in texts.items()]
    ax.text(
        0.98,
        0.97,
        "\n".join(lines),
        transform=ax.transAxes,
        ha="right",
        va="top",
        fontsize=7,
        color=FAULT_COLOR,
        bbox={"boxstyle": "round,pad=0.25", "fc": "white", "ec": FAULT_COLOR, "lw": 0.6},
        zorder=6,
    )


def _time_axis(ax: Axes, hold_s: float) -> None:
    from matplotlib.ticker import FixedLocator, NullFormatter, NullLocator

    ax.set_xscale("symlog", linthresh=LINTHRESH_S, linscale=0.8)
    ax.set_xlim(0.0, hold_s)
    ticks = [t for t in TIME_TICKS_S if t <= hold_s * 1.001]
    ax.xaxis.set_major_locator(FixedLocator(ticks))
    ax.xaxis.set_major_formatter(_tick_formatter())
    ax.xaxis.set_minor_locator(NullLocator())
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.axvline(LINTHRESH_S, color="0.6", lw=0.6, ls=(0, (1, 3)))


def _tick_formatter():
    from matplotlib.ticker import FuncFormatter

    return FuncFormatter(lambda v, _pos: _num(v))


def _hold_s(cell: StepCell) -> float:
    """Longest time from the demand to the end of the record over the cell's trials."""
    ends = [t[-1] for t, _ in (_trace(r, cell.axis_index) for r in cell.trials) if t.size]
    return float(max(ends, default=1.0))


def _errors_row(sub, cells: list[StepCell], axes_used: list[str], pcts: list[float]) -> None:
    """One error panel per axis: inflations by colour, slightly apart at each demand, ours
    filled with its bar, the paper's open beside it (Table II for the one-actuator SFA)."""
    from matplotlib.lines import Line2D

    sfa = cells[0].trials[0].error_mean_n.shape[0] == 1
    colors = _palette("viridis", len(pcts), stop=0.85)
    panels = sub.subplots(1, len(axes_used), squeeze=False)[0]
    all_faulted = some_faulted = False
    for ax, axis in zip(panels, axes_used, strict=True):
        table = "II" if sfa else TABLE_OF_AXIS[axis]
        mine = [c for c in cells if c.axis == axis]
        demands = sorted({c.demand_n for c in mine})
        spacing = float(np.min(np.diff(demands))) if len(demands) > 1 else 1.0
        for k, pct in enumerate(pcts):
            offset = (k - (len(pcts) - 1) / 2) * 0.08 * spacing
            paper = (PAPER_TABLE_II if sfa else PAPER_SEE[axis]).get(int(round(pct)), {})
            ours, refs, lost, partial = [], [], [], []
            for cell in (c for c in mine if c.inflation_pct == pct):
                x = cell.demand_n + offset
                if cell.demand_n in paper:
                    refs.append((x, paper[cell.demand_n]))
                if cell.mean_n is None:
                    lost.append(x)
                    continue
                ours.append((x, cell.mean_n, _spread(cell)))
                if cell.faults:
                    partial.append((x, cell.mean_n))
            # Labelled for a reader of the figure object; the legend uses proxies.
            where = f"{pct:.0f} %"
            if ours:
                xs, means, stds = zip(*ours, strict=True)
                ax.errorbar(
                    xs,
                    means,
                    yerr=stds,
                    fmt="o",
                    ms=5,
                    capsize=3,
                    color=colors[k],
                    label=f"ours, {where}",
                )
            if refs:
                ax.plot(
                    *zip(*refs, strict=True),
                    "D",
                    ms=6,
                    mfc="none",
                    mec=colors[k],
                    mew=1.3,
                    label=f"paper, {where}",
                )
            if partial:
                some_faulted = True
                ax.plot(
                    *zip(*partial, strict=True),
                    "o",
                    ms=10,
                    mfc="none",
                    mec=FAULT_COLOR,
                    label=f"some trials faulted, {where}",
                )
            if lost:
                all_faulted = True
                ax.plot(
                    lost,
                    [0.0] * len(lost),
                    "X",
                    ms=9,
                    color=FAULT_COLOR,
                    clip_on=False,
                    label=f"every trial faulted, {where}",
                )
        ax.set_xticks(demands)
        ax.xaxis.set_major_formatter(_tick_formatter())
        _label(
            ax,
            f"f_{axis} (paper's Table {table})",
            f"demand f_d on {axis} (N)",
            f"steady-state |f_{axis} {MINUS} f_d| (N)",
            grid="y",
        )
        ax.set_ylim(bottom=0.0, top=ax.get_ylim()[1] * 1.05)
    tables = "Table II" if sfa else "Tables " + ", ".join(TABLE_OF_AXIS[a] for a in axes_used)
    handles = [
        Line2D([], [], color=c, marker="s", ls="none", ms=7, label=f"{pct:.0f} % inflation")
        for c, pct in zip(colors, pcts, strict=True)
    ]
    handles += [
        Line2D([], [], color="0.3", marker="o", ms=5, ls="-", lw=0.8, label=f"ours, mean {PM} std"),
        Line2D(
            [], [], color="0.3", marker="D", ms=6, mfc="none", ls="none", label=f"paper ({tables})"
        ),
    ]
    if some_faulted:
        handles.append(
            Line2D(
                [],
                [],
                color=FAULT_COLOR,
                marker="o",
                ms=10,
                mfc="none",
                ls="none",
                label="some trials faulted\n(left out)",
            )
        )
    if all_faulted:
        handles.append(
            Line2D(
                [], [], color=FAULT_COLOR, marker="X", ls="none", ms=8, label="every trial faulted"
            )
        )
    sub.legend(handles=handles, loc="outside right upper", fontsize=8)
    sub.suptitle(f"Steady-state error per demand: mean {PM} std {_spread_text(cells)}", fontsize=10)


def _spread(cell: StepCell) -> float:
    """The error bar of a cell: std over its unfaulted trials, or over the window of its one
    unfaulted trial (what the tables print beside the mean)."""
    if cell.std_n is not None:
        return cell.std_n
    return float(cell.ok[0].error_std_n[cell.axis_index])


def _spread_text(cells: list[StepCell]) -> str:
    """What the error bars of ``cells`` are over (see ``_spread``)."""
    trials = sorted({len(c.ok) for c in cells if c.ok})
    if trials == [1]:
        return "over the steady-state window (one trial per demand)"
    over = f"over {_count_text(trials, 'unfaulted trial')}"
    return over + (
        " (one trial: over its steady-state window)" if trials and trials[0] == 1 else ""
    )


def _count_text(counts: list[int], what: str) -> str:
    """'1 trial', '3 trials' or '1-3 trials' for the distinct counts (sorted)."""
    if not counts:
        return f"no {what}s"
    n = str(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"
    return f"{n} {what}" + ("" if counts == [1] else "s")


# --- repeatability ------------------------------------------------------------------------


def figure_repeatability(result: Repeatability, note: str | None = None) -> Figure:
    """The paper's repeatability figure and Table I.

    Top, (a) extension and (b) pressure: every visit's settled value minus the mean of its
    volume level (the history's spread), the std of the level as a bar. Bottom, (c)
    sigma(x) and (d) sigma(P) per level, ours against Table I's (open diamonds) and its
    mean (dashed). Without a position sensor (NaN extensions) the extension panels say so."""
    Figure = _figure_class()
    fig = Figure(figsize=(11, 7.5), layout="constrained")
    grid = fig.subplots(2, 2)
    levels = result.levels_pct
    spacing = float(np.min(np.diff(levels))) if len(levels) > 1 else 10.0
    jitter = np.random.default_rng(0).uniform(-0.18, 0.18, len(result.order)) * spacing
    paper_levels = [v for v, _, _ in PAPER_TABLE_I]
    specs = (
        ("extension", "mm", result.extension_mm, result.sigma_x_mm, 1, PAPER_TABLE_I_MEAN[0]),
        ("pressure", "kPa", result.pressure_kpa, result.sigma_p_kpa, 2, PAPER_TABLE_I_MEAN[1]),
    )
    for col, (name, unit, values, sigma, paper_col, paper_mean) in enumerate(specs):
        top, bottom = grid[0][col], grid[1][col]
        letter_top, letter_bottom = "ab"[col], "cd"[col]
        symbol = "x" if name == "extension" else "P"
        volume = "volume (% of full)"
        top_title = f"({letter_top}) settled {name} of each visit"
        _label(top, top_title, volume, f"{name} {MINUS} its level's mean ({unit})")
        bottom_title = f"({letter_bottom}) sigma({symbol}) per level (Table I)"
        _label(bottom, bottom_title, volume, f"sigma({symbol}) ({unit})")
        finite = np.isfinite(values).all(axis=1)
        # Mean over actuators; NaN for a level visited fewer than twice.
        per_level = sigma.mean(axis=1)
        if finite.any():
            means = np.array(
                [
                    values[result.order == i].mean(axis=0)
                    if (result.order == i).any()
                    else np.full(values.shape[1], np.nan)
                    for i in range(len(levels))
                ]
            )
            dev = values - means[result.order]
            x = levels[result.order] + jitter
            top.plot(
                np.repeat(x[finite], values.shape[1]),
                dev[finite].ravel(),
                ".",
                ms=3,
                alpha=0.45,
                color="tab:blue",
                label=f"visits ({len(result.order)}, random order)",
            )
            top.errorbar(
                levels,
                np.zeros(len(levels)),
                yerr=np.nan_to_num(per_level),
                fmt="_",
                ms=12,
                capsize=5,
                color="tab:orange",
                lw=1.6,
                label=f"level mean (0) {PM} std",
            )
            top.axhline(0.0, color="0.5", lw=0.6)
            bottom.plot(levels, per_level, "o-", color="tab:blue", ms=5, label="ours")
            ours_mean = float(np.nanmean(per_level))
            bottom.axhline(
                ours_mean, color="tab:blue", ls=":", lw=1.0, label=f"ours, mean {ours_mean:.2f}"
            )
        else:
            for ax in (top, bottom):
                ax.text(
                    0.5,
                    0.55,
                    "no position sensor on this plant\n(extension_true_mm is NaN)",
                    transform=ax.transAxes,
                    ha="center",
                    fontsize=9,
                    color="0.4",
                )
        bottom.plot(
            paper_levels,
            [row[paper_col] for row in PAPER_TABLE_I],
            "D",
            ms=6,
            mfc="none",
            mec=PAPER_COLOR,
            mew=1.2,
            label="paper, Table I",
        )
        bottom.axhline(
            paper_mean, color=PAPER_COLOR, ls="--", lw=1.0, label=f"paper, mean {paper_mean:.2f}"
        )
        bottom.set_ylim(bottom=0.0, top=bottom.get_ylim()[1] * 1.15)
        for ax in (top, bottom):
            ax.set_xticks(levels)
            ax.xaxis.set_major_formatter(_tick_formatter())
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=8, loc="best")
    n = result.pressure_kpa.shape[1]
    _suptitle(
        fig,
        f"Repeatability after random volume changes: {len(result.order)} visits, "
        f"{len(levels)} levels" + (f", {n} actuators" if n > 1 else "") + _note(note),
    )
    return fig


def plot_repeatability(result: Repeatability, path: str | Path, note: str | None = None) -> Path:
    """Save ``figure_repeatability(result, note)``; returns the file written."""
    return _check_build_save(path, lambda: figure_repeatability(result, note))


# --- sensing ------------------------------------------------------------------------------


def figure_sensing(result: Sensing, note: str | None = None) -> Figure:
    """The paper's sensing figures: |f_est - f_true| by inflation (a) and by load (b), mean ±
    std over the loads or poses of each value; the paper's figures where its text gives them
    (per load at some loads, open diamonds with their std; overall, dashed)."""
    Figure = _figure_class()
    static = result.kind == "static"
    paper = PAPER_STATIC_N if static else PAPER_QUASI_STATIC_N
    fig = Figure(figsize=(11, 4.4), layout="constrained")
    panels = fig.subplots(1, 2)
    err = result.error_n
    ours_all = (float(err.mean()), float(err.std()))
    specs = (  # what one value's statistics are over: a static inflation holds every load
        ("inflation_pct", "(a) by initial inflation", "inflation (% of full)", "loads"),
        ("load_n", "(b) by load", "load (N)", "inflations"),
    )
    for ax, (key, title, xlabel, what) in zip(panels, specs, strict=True):
        stats = result.by(key)
        xs = list(stats)
        over = _count_text(
            sorted({n for _, _, n in stats.values()}), what[:-1] if static else "pose"
        )
        ax.errorbar(
            xs,
            [m for m, _, _ in stats.values()],
            [s for _, s, _ in stats.values()],
            fmt="o",
            ms=6,
            capsize=4,
            color="tab:blue",
            label=f"ours: mean {PM} std over {over}",
        )
        ax.axhline(
            ours_all[0],
            color="tab:blue",
            ls=":",
            lw=1.0,
            label=f"ours, overall {ours_all[0]:.2f} {PM} {ours_all[1]:.2f} N",
        )
        mean, std = paper["all"]
        ax.axhline(
            mean,
            color=PAPER_COLOR,
            ls="--",
            lw=1.0,
            label=f"paper, overall {mean:.2f} {PM} {std:.2f} N",
        )
        if key == "load_n":
            refs = [(load, m, s) for load, (m, s) in paper.items() if load != "all"]
            spacing = float(np.min(np.diff(xs))) if len(xs) > 1 else 1.0
            ax.errorbar(
                [x + 0.12 * spacing for x, _, _ in refs],
                [m for _, m, _ in refs],
                [s for _, _, s in refs],
                fmt="D",
                ms=6,
                mfc="none",
                mec=PAPER_COLOR,
                ecolor=PAPER_COLOR,
                capsize=4,
                elinewidth=0.9,
                label=f"paper: mean {PM} std (Sec. III-{'A' if static else 'B'})",
            )
            ticks = sorted({*xs, *(x for x, _, _ in refs)})
        else:
            ticks = xs
        ax.set_xticks(ticks)
        ax.xaxis.set_major_formatter(_tick_formatter())
        _label(ax, title, xlabel, f"|f_est {MINUS} f_true| (N)", grid="y")
        ax.set_ylim(0.0, 1.3 * ax.get_ylim()[1])  # room above the data for the legend
        ax.legend(fontsize=8, loc="upper left")
    _suptitle(
        fig,
        f"{'Static' if static else 'Quasi-static'} force sensing: error of the estimate "
        f"against the true load ({len(err)} {'loads' if static else 'poses'})" + _note(note),
    )
    return fig


def plot_sensing(result: Sensing, path: str | Path, note: str | None = None) -> Path:
    """Save ``figure_sensing(result, note)``; returns the file written."""
    return _check_build_save(path, lambda: figure_sensing(result, note))


# --- sweeps ------------------------------------------------------------------------------


def figure_sweep(sweep: Sweep) -> Figure:
    """A robustness sweep (``softforce.sweep``): one histogram per headline over the robots
    that have a value, with its mean (solid), p95 (dashed), the worst robot (a triangle, its
    seed named) and the paper's figure (dotted) where it has one."""
    Figure = _figure_class()
    heads = sweep.headlines
    summary = sweep.summary()
    cols = min(3, len(heads))
    rows = -(-len(heads) // cols)
    fig = Figure(figsize=(4.4 * cols, 3.5 * rows + 0.5), layout="constrained")
    panels = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, head in zip(panels, heads, strict=False):
        values = [r["headlines"][head.key] for r in sweep.records]
        _sweep_panel(
            ax, head, np.array([v for v in values if v is not None], dtype=float), summary[head.key]
        )
    for ax in panels[len(heads) :]:
        ax.set_visible(False)
    seeds = [r["seed"] for r in sweep.records]
    kind = sweep.records[0]["robot"].upper() if sweep.records else "?"
    seed_text = f"seeds {min(seeds)}..{max(seeds)}" if seeds else "no robot finished"
    config = "each calibrated first" if sweep.calibrated else "the paper's configuration"
    _suptitle(
        fig,
        f"{sweep.experiment} on {len(sweep.records)} simulated {kind}s ({seed_text}), "
        f"variation {sweep.variation:g}, {config}",
    )
    return fig


def _sweep_panel(ax: Axes, head: Headline, values: np.ndarray, stats: dict) -> None:
    """One headline's histogram; the marks stop above the bars, the legend sits over them."""
    from matplotlib.ticker import MaxNLocator

    def value(v: float) -> str:  # three digits and the unit, for the legend
        return f"{v:.3g}".replace("-", MINUS) + (f" {head.unit}" if head.unit else "")

    quantity = head.quantity.replace(" - ", f" {MINUS} ")
    _label(ax, head.label, with_unit(quantity, head.unit), "robots", grid="y")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    if not values.size:
        ax.text(0.5, 0.5, "no robot has a value", ha="center", va="center",
                transform=ax.transAxes, fontsize=9)  # fmt: skip
        return
    whole = head.key == "fault_count"  # counts: one bar per whole number, whole-number ticks
    if whole:
        most = int(values.max())
        bins = np.arange(-0.5, most + 1.5)
        ax.set_xlim(-0.6, max(most, 2) + 0.6)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    else:
        bins = np.histogram_bin_edges(values, bins=min(30, max(5, int(np.sqrt(values.size)))))
    counts, _, _ = ax.hist(values, bins=bins, rwidth=0.7 if whole else 0.92, color="tab:blue",
                           alpha=0.75, label=f"{values.size} robots")  # fmt: skip
    top = 1.1 * float(np.max(counts))
    marks = [
        (stats["mean"], {"color": "tab:orange", "lw": 1.8}, "mean"),
        (stats["p95"], {"color": "tab:red", "ls": "--", "lw": 1.4}, "p95"),
    ]
    if head.paper is not None:
        marks.append((head.paper, {"color": PAPER_COLOR, "ls": ":", "lw": 1.6}, "paper"))
    for x, style, name in marks:
        ax.vlines(x, 0, top, label=f"{name} {value(x)}", **style)
    ax.plot([stats["worst"]], [0.0], marker="^", ms=10, color="tab:red", ls="none",
            clip_on=False, zorder=5, label=_worst_label(values, stats, whole, value))  # fmt: skip
    ax.set_ylim(0.0, top / 0.55)  # the top 45 % for the legend
    ax.legend(fontsize=7, loc="upper right")


def _worst_label(values: np.ndarray, stats: dict, whole: bool, value: Callable) -> str:
    """The worst robot's legend entry. A seed is named only when one robot alone is worst: a
    fault count of 0 everywhere is "no robot faulted", and a tie names how many share it."""
    worst = stats["worst"]
    ties = int(np.sum(values == worst))
    if whole and worst == 0:
        return "worst 0: no robot faulted"
    if ties > 1:
        return f"worst {value(worst)}: {ties} robots (seed {stats['worst_seed']} first)"
    return f"worst {value(worst)}: seed {stats['worst_seed']}"


def plot_sweep(sweep: Sweep, path: str | Path) -> Path:
    """Save ``figure_sweep(sweep)``; returns the file written."""
    return _check_build_save(path, lambda: figure_sweep(sweep))


# --- recordings ---------------------------------------------------------------------------


def figure_recording(tel: np.ndarray, meta: dict, title: str) -> Figure:
    """A recording's run against time: per Cartesian axis the estimated force, the true force
    (where a reference sensor was there) and the demand (dashed, in force mode only); then the
    filtered pressure and the volume of every actuator. On every panel, the marks of what
    happened (``recording_marks``): each mode a light background span, each fault a red line
    where it latched and a hatched span while it held, its clearing a green dashed line, the
    e-stop a thick black line. Every legend is outside the panels, at the right, so none
    covers the data (the first half-second included); the marks' legend has an entry each."""
    Figure = _figure_class()
    t = tel["t_s"]
    m = tel["force_n"].shape[1]
    n = tel["volume_ml"].shape[1]
    fig = Figure(figsize=(11, 2.2 * (m + 2)), layout="constrained")
    axes = fig.subplots(m + 2, 1, sharex=True, squeeze=False)[:, 0]
    from ..telemetry import MODES

    force_code = next(code for code, name in MODES.items() if name == "force")
    demand = np.where(tel["mode"][:, None] == force_code, tel["force_setpoint_n"], np.nan)
    names = "xyz" if m == 3 else [str(i) for i in range(m)] if m > 1 else ["z"]
    outside = {"fontsize": 7, "loc": "upper left", "bbox_to_anchor": (1.01, 1.0)}
    for i, ax in enumerate(axes[:m]):
        ax.plot(t, tel["force_n"][:, i], lw=0.9, label="estimate")
        if np.any(np.isfinite(tel["force_true_n"][:, i])):
            ax.plot(t, tel["force_true_n"][:, i], lw=0.9, label="true (sensor)")
        ax.plot(t, demand[:, i], "k--", lw=0.9, label="demand")
        _label(ax, f"force {names[i]}", "", "N")
        ax.legend(**outside)
    colors = _palette("tab10", n)
    for j in range(n):
        axes[m].plot(t, tel["pressure_kpa"][:, j], lw=0.9, color=colors[j], label=f"actuator {j}")
        axes[m + 1].plot(t, tel["volume_ml"][:, j], lw=0.9, color=colors[j], label=f"actuator {j}")
    _label(axes[m], "pressure (filtered)", "", "kPa")
    _label(axes[m + 1], "volume", "t (s)", "ml")
    axes[m].legend(**outside)
    t_end = float(t[-1]) if len(t) else 0.0
    handles = _draw_marks(axes, recording_marks(meta, t_end))
    if handles:
        axes[m + 1].legend(handles=handles, title="marks", title_fontsize=7, **outside)
    _suptitle(fig, title)
    return fig


#: Each mode's background on a recording's plot (light: the data stays readable over it).
MODE_SPAN_COLORS = {
    "idle": "0.85",
    "volume": "tab:blue",
    "force": "tab:green",
    "flow": "tab:orange",
}
CLEARED_COLOR = "tab:green"
ESTOP_COLOR = "black"


def recording_marks(meta: dict, t_end: float) -> list[dict]:
    """What a recording's plot marks, from its ``/mode`` and ``/fault`` changes: a ``mode``
    span per mode held (``name``, ``t0``, ``t1``), a ``fault`` (or ``estop``) per latch with
    the span it held for, and a ``cleared`` at each clearing (``name``: the fault cleared). A
    fault that holds to the end has no ``cleared``. Pure: the plot and its tests share it."""
    marks: list[dict] = []
    modes = meta.get("modes", [])
    for k, e in enumerate(modes):
        t1 = modes[k + 1]["t_s"] if k + 1 < len(modes) else t_end
        marks.append({"kind": "mode", "name": e.get("name") or "?", "t0": e["t_s"], "t1": t1})
    faults = meta.get("faults", [])
    for k, e in enumerate(faults):
        name = e.get("name")
        if not name:
            continue
        after = faults[k + 1] if k + 1 < len(faults) else None
        t1 = after["t_s"] if after else t_end
        kind = "estop" if name == "estop" else "fault"
        marks.append({"kind": kind, "name": name, "t0": e["t_s"], "t1": t1})
        if after is not None:
            marks.append({"kind": "cleared", "name": name, "t0": t1, "t1": t1})
    return marks


def _draw_marks(axes, marks: list[dict]) -> list:
    """Draw ``recording_marks`` on every panel; the legend handles, one per kind of mark (a
    mode, a fault by name, a clearing, the e-stop). Each artist's gid is ``kind:name``."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles: dict[str, Any] = {}
    for mark in marks:
        kind, name, t0, t1 = mark["kind"], mark["name"], mark["t0"], mark["t1"]
        gid = f"{kind}:{name}"
        for ax in axes:
            if kind == "mode":
                color = MODE_SPAN_COLORS.get(name, "0.7")
                ax.axvspan(t0, t1, color=color, alpha=0.08, lw=0, zorder=0, gid=gid)
            elif kind in ("fault", "estop"):
                color = ESTOP_COLOR if kind == "estop" else FAULT_COLOR
                ax.axvline(t0, color=color, lw=2.0 if kind == "estop" else 1.2, gid=gid)
                ax.axvspan(
                    t0,
                    t1,
                    facecolor="none",
                    edgecolor=color,
                    hatch="//",
                    alpha=0.25,
                    lw=0,
                    gid=gid,
                )
            else:
                ax.axvline(t0, color=CLEARED_COLOR, ls="--", lw=1.2, gid=gid)
        if kind in ("fault", "estop"):
            axes[0].annotate(
                "e-stop" if kind == "estop" else name,
                (t0, 1.0),
                xycoords=("data", "axes fraction"),
                color=ESTOP_COLOR if kind == "estop" else FAULT_COLOR,
                fontsize=8,
                va="bottom",
            )
        if gid in handles:
            continue
        if kind == "mode":
            color = MODE_SPAN_COLORS.get(name, "0.7")
            handles[gid] = Patch(color=color, alpha=0.25, label=f"mode: {name}")
        elif kind == "estop":
            handles[gid] = Line2D([], [], color=ESTOP_COLOR, lw=2.0, label="e-stop")
        elif kind == "fault":
            handles[gid] = Line2D([], [], color=FAULT_COLOR, lw=1.2, label=f"fault: {name}")
        else:
            label = f"{'e-stop' if name == 'estop' else name} cleared"
            handles[gid] = Line2D([], [], color=CLEARED_COLOR, ls="--", lw=1.2, label=label)
    return list(handles.values())


def plot_recording(tel: np.ndarray, meta: dict, path: str | Path, title: str) -> Path:
    """Save ``figure_recording``; returns the file written."""
    return _check_build_save(path, lambda: figure_recording(tel, meta, title))


# --- saving -------------------------------------------------------------------------------


def output_path(path: str | Path) -> Path:
    """The file a plot of ``path`` is written to: ``path`` itself when its suffix is a format
    matplotlib writes, ``path`` + ``.png`` when it has no suffix. Any other suffix is refused
    with a ``RuntimeError`` naming the supported ones (before anything is drawn)."""
    Figure = _figure_class()
    path = Path(path)
    if not path.suffix:
        return path.with_name(path.name + ".png")
    supported = Figure().canvas.get_supported_filetypes()
    if path.suffix[1:].lower() not in supported:
        raise RuntimeError(
            f"cannot save a plot as {path.suffix!r} ({path}); supported: "
            + ", ".join(f".{ext}" for ext in sorted(supported))
        )
    return path


def save_figure(fig: Figure, path: str | Path) -> Path:
    """Write ``fig`` to ``output_path(path)`` and return that path."""
    path = output_path(path)
    # the format named, since the temporary file's suffix is not the only one it has
    return write_with(path, lambda temp: fig.savefig(temp, dpi=120, format=path.suffix[1:].lower()))


def _check_build_save(path: str | Path, build: Callable[[], Figure]) -> Path:
    """Check the path first (a wrong suffix costs no drawing), then build and save."""
    output_path(path)
    return save_figure(build(), path)


# --- helpers ------------------------------------------------------------------------------


def _label(ax: Axes, title: str, xlabel: str, ylabel: str, grid: str = "both") -> None:
    """Title, axis labels and tick sizes of every panel, and a light grid."""
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel, fontsize=8 if len(xlabel) > 30 else 9)
    ax.set_ylabel(ylabel, fontsize=9)
    ax.tick_params(labelsize=8)
    ax.grid(axis=grid, alpha=0.25, lw=0.5)


def _note(note: str | None) -> str:
    """A title's second line: what the estimate came from (the CLI's estimator and
    calibration), when the caller says."""
    return f"\n{note}" if note else ""


def _suptitle(fig: Figure, text: str) -> None:
    fig.suptitle(text, fontsize=12, fontweight="bold")


def _figure_class():
    """matplotlib's Figure, or a RuntimeError saying how to install it."""
    try:
        import matplotlib  # noqa: F401  (first: a cached submodule would hide its absence)
        from matplotlib.figure import Figure
    except ImportError:
        raise RuntimeError(
            'saving a plot needs matplotlib, an optional extra: pip install ".[plot]"'
        ) from None
    return Figure


def _palette(name: str, n: int, stop: float = 1.0) -> list:
    from matplotlib import colormaps

    cmap = colormaps[name]
    if name == "tab10":
        return [cmap(i % 10) for i in range(n)]
    return [cmap(v) for v in np.linspace(0.0, stop, max(n, 1))]


def _num(v: float) -> str:
    """A tick or demand in at most 4 digits, minus as a minus sign."""
    text = f"{v:.4g}"
    return text.replace("-", MINUS)
