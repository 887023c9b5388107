"""Telemetry records as numpy structured arrays, and small analysis helpers."""

from __future__ import annotations

import numpy as np

from . import _core

# Bits of the `flags` field (see sfa_core::telemetry::flags).
STALE = 1 << 0
SATURATED = 1 << 1
VOLUME_GUARD = 1 << 2
FAULT = 1 << 3
DEVICE = 1 << 4
OVERRUN = 1 << 5

MODES = {0: "idle", 1: "volume", 2: "force", 3: "flow"}
# Fault codes of the `fault` field, from the one list in sfa_core (0: none).
FAULTS: dict[int, str | None] = {0: None, **dict(_core.FAULTS)}


def dtype_for(fields: list[tuple[str, int, int, str]]) -> np.dtype:
    """The structured dtype of a record: vector fields keep their length, even when it is 1."""
    spec = []
    for name, _offset, length, kind in fields:
        base = np.int64 if kind == "int" else np.float64
        spec.append((name, base, (length,)) if name not in _SCALARS else (name, base))
    return np.dtype(spec)


_SCALARS = {"t_s", "tick", "mode", "flags", "fault", "lateness_ns", "compute_ns"}


def to_structured(rows: np.ndarray, fields: list[tuple[str, int, int, str]]) -> np.ndarray:
    """Turn the core's (records, width) float64 rows into a structured array."""
    out = np.empty(rows.shape[0], dtype=dtype_for(fields))
    for name, offset, length, _kind in fields:
        column = rows[:, offset : offset + length]
        if name in _SCALARS:
            column = column[:, 0]
        out[name] = column
    return out


def concat(parts: list[np.ndarray]) -> np.ndarray:
    """Join telemetry arrays from several calls."""
    return np.concatenate(parts) if parts else np.empty(0)


def steady_state_error(
    tel: np.ndarray, window_s: float, setpoint_n: np.ndarray | None = None
) -> np.ndarray:
    """Mean absolute error of the TRUE contact force against the setpoint over the last
    ``window_s`` seconds of ``tel``, per axis (N)."""
    if len(tel) == 0:
        raise ValueError("telemetry is empty")
    t = tel["t_s"]
    window = tel[t >= t[-1] - window_s + 1e-12]
    target = window["force_setpoint_n"] if setpoint_n is None else np.asarray(setpoint_n)
    return np.mean(np.abs(window["force_true_n"] - target), axis=0)
