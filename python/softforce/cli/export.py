"""Machine-readable results: ``--json FILE`` (every number printed, the paper's figures, units,
seeds, configuration, version) and ``--csv DIR`` (the raw telemetry of each step)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..experiments.protocols import StepCell, StepResult
from ..files import write_text, write_with
from ..telemetry import UNITS


def record(command: str, options: dict[str, Any], config: Any) -> dict[str, Any]:
    """The head of every JSON file: what ran, with what, and in which units."""
    return {
        "softforce_version": __version__,
        "command": command,
        "argv": sys.argv[1:],
        "options": {k: v for k, v in options.items() if not callable(v)},
        "config": config.to_dict() if config is not None else None,
        "units": {
            "error_n": "N",
            "demand_n": "N",
            "inflation_pct": "% of 5 ml",
            "fault_time_s": "s after the force demand",
            "telemetry": dict(UNITS),
        },
    }


def cells(cells: list[StepCell], paper: dict[tuple[str, float, float], float]) -> list[dict]:
    """Every cell of a step table: its trials (seed, error, fault), our mean and std over the
    unfaulted ones, and the paper's figure (keyed by axis, inflation, demand)."""
    out = []
    for c in cells:
        out.append(
            {
                "inflation_pct": c.inflation_pct,
                "axis": c.axis,
                "demand_n": c.demand_n,
                "paper_error_n": paper.get((c.axis, c.inflation_pct, c.demand_n)),
                "mean_error_n": c.mean_n,
                "std_error_n": c.std_n,
                "trials_ok": len(c.ok),
                "trials_faulted": len(c.faults),
                "trials": [_trial(t, c.axis_index) for t in c.trials],
            }
        )
    return out


def _trial(t: StepResult, axis: int) -> dict[str, Any]:
    return {
        "seed": t.seed,
        "setpoint_n": t.setpoint_n.tolist(),
        "error_n": float(t.error_mean_n[axis]),
        "error_all_axes_n": t.error_mean_n.tolist(),
        "error_window_std_n": t.error_std_n.tolist(),
        "fault": t.fault,
        "fault_time_s": t.fault_time_s,
    }


def write_json(path: Path, data: dict[str, Any]) -> Path:
    """Write ``data`` as JSON; NaN and infinities become null (JSON has neither)."""
    return write_text(path, json.dumps(_plain(data), indent=2, allow_nan=False) + "\n")


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return _plain(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def write_csv(folder: Path, cells: list[StepCell]) -> list[Path]:
    """One CSV of raw telemetry per trial of each step, named after the step; vector fields
    become one column per element (``force_true_n[2]``); the unit is in each field's name."""
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for c in cells:
        for k, t in enumerate(c.trials):
            seed = f"seed{t.seed}" if t.seed is not None else f"trial{k}"
            name = f"{c.inflation_pct:g}pct_{c.axis}_{c.demand_n:g}N_{seed}.csv"
            written.append(_telemetry_csv(folder / name, t.telemetry))
    return written


def _telemetry_csv(path: Path, tel: np.ndarray) -> Path:
    columns, names = [], []
    for name in tel.dtype.names:
        values = tel[name]
        if values.ndim == 1:
            columns.append(values.astype(float))
            names.append(name)
        else:
            for i in range(values.shape[1]):
                columns.append(values[:, i].astype(float))
                names.append(f"{name}[{i}]")
    table = np.column_stack(columns)
    return write_with(
        path,
        lambda temp: np.savetxt(
            temp, table, delimiter=",", header=",".join(names), comments="", fmt="%.10g"
        ),
    )
