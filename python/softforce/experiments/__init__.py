"""The paper's experiments (Section III) on any plant: sensing (repeatability, static and
quasi-static) and force control (Tables II-V), each with a table in the paper's layout and the
paper's figures beside ours, and an optional plot (matplotlib)."""

from .paper import (
    PAPER_QUASI_STATIC_N,
    PAPER_SEE,
    PAPER_STATIC_N,
    PAPER_TABLE_I,
    PAPER_TABLE_I_MEAN,
    PAPER_TABLE_II,
    PAPER_TABLE_II_MEAN,
    TABLE_I_LEVELS_PCT,
    VOLUME_MAX_ML,
)
from .plots import plot_repeatability, plot_sensing, plot_steps
from .protocols import (
    AXES,
    SEE_LATERAL_Z_N,
    Repeatability,
    Sensing,
    StepResult,
    quasi_static_sensing,
    repeatability,
    see_steps,
    see_table,
    see_tables,
    sfa_table,
    static_sensing,
    step_response,
)
from .registry import EXPERIMENTS, ExperimentResult, run_experiment
from .tables import format_sensing, format_table_i, format_table_ii, format_tables_iii_v

__all__ = [
    "AXES",
    "EXPERIMENTS",
    "ExperimentResult",
    "PAPER_QUASI_STATIC_N",
    "PAPER_SEE",
    "PAPER_STATIC_N",
    "PAPER_TABLE_I",
    "PAPER_TABLE_II",
    "PAPER_TABLE_II_MEAN",
    "PAPER_TABLE_I_MEAN",
    "Repeatability",
    "SEE_LATERAL_Z_N",
    "Sensing",
    "StepResult",
    "TABLE_I_LEVELS_PCT",
    "VOLUME_MAX_ML",
    "format_sensing",
    "format_table_i",
    "format_table_ii",
    "format_tables_iii_v",
    "plot_repeatability",
    "plot_sensing",
    "plot_steps",
    "quasi_static_sensing",
    "repeatability",
    "run_experiment",
    "see_steps",
    "see_table",
    "see_tables",
    "sfa_table",
    "static_sensing",
    "step_response",
]
