"""``run_experiment``: one of the experiments by name (``EXPERIMENTS``, from ``paper``), with
its table and plot: what the CLI runs."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ..controller import Controller
from .paper import EXPERIMENTS
from .plots import plot_repeatability, plot_sensing, plot_steps
from .protocols import (
    flatten_steps,
    quasi_static_sensing,
    repeatability,
    see_tables,
    sfa_table,
    static_sensing,
    step_cells,
)
from .tables import format_sensing, format_table_i, format_table_ii, format_tables_iii_v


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


def run_experiment(
    name: str,
    ctl: Controller,
    *,
    progress: Callable[[str], None] | None = None,
    **kw: object,
) -> ExperimentResult:
    """Run one of ``EXPERIMENTS`` on a running controller; ``kw`` goes to the experiment's
    function (e.g. ``visits=50`` for repeatability, ``poses=20`` for quasi-static,
    ``inflations_pct=(60,)`` or ``hold_s=4.0`` for the step tables).

    ``run_experiment(name, ctl)`` runs one of ``EXPERIMENTS`` (the CLI's `softforce experiment
    NAME`)."""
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
        cells = step_cells([flatten_steps(steps)])
        return ExperimentResult(
            name,
            format_table_ii(steps),
            steps,
            lambda p: plot_steps(cells, p, "SFA step responses (paper: Table II)"),
        )
    if name == "see-steps":
        tables = see_tables(ctl, progress=progress, **kw)
        cells = step_cells([flatten_steps(tables)])
        return ExperimentResult(
            name,
            format_tables_iii_v(tables),
            tables,
            lambda p: plot_steps(cells, p, "SEE step responses (paper: Tables III-V)"),
        )
    raise ValueError(f"unknown experiment {name!r}; known: {', '.join(EXPERIMENTS)}")
