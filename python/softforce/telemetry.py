"""Telemetry records as numpy structured arrays, and small analysis helpers."""

from __future__ import annotations

import numpy as np

from . import _core

# Every code and field below is defined once, in sfa_core, and read from _core at import.

# Bits of the `flags` field: name -> bit (meanings: FLAG_MEANINGS).
FLAGS: dict[str, int] = {name: bit for name, bit, _meaning in _core.FLAGS}
FLAG_MEANINGS: dict[str, str] = {name: meaning for name, _bit, meaning in _core.FLAGS}
STALE = FLAGS["STALE"]
SATURATED = FLAGS["SATURATED"]
VOLUME_GUARD = FLAGS["VOLUME_GUARD"]
FAULT = FLAGS["FAULT"]
DEVICE = FLAGS["DEVICE"]
OVERRUN = FLAGS["OVERRUN"]

# Codes of the `mode` field.
MODES: dict[int, str] = dict(_core.MODES)
# Fault codes of the `fault` field (0: none).
FAULTS: dict[int, str | None] = {0: None, **dict(_core.FAULTS)}
# Unit of every telemetry field ("" for counts and codes).
UNITS: dict[str, str] = {name: unit for name, _kind, _size, unit in _core.TELEMETRY_FIELDS}


def dtype_for(fields: list[tuple[str, int, int, str]]) -> np.dtype:
    """The structured dtype of a record: vector fields keep their length, even when it is 1."""
    spec = []
    for name, _offset, length, kind in fields:
        base = np.int64 if kind == "int" else np.float64
        spec.append((name, base, (length,)) if name not in _SCALARS else (name, base))
    return np.dtype(spec)


# Fields with one value per record (no axis, even where n or m is 1).
_SCALARS = {name for name, _kind, size, _unit in _core.TELEMETRY_FIELDS if size == "1"}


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


def last_seconds(tel: np.ndarray, seconds: float) -> np.ndarray:
    """The records of the last ``seconds`` of ``tel``: those after ``t_s[-1] - seconds`` (the
    record exactly there is left out, so a window holds ``seconds * rate`` records)."""
    return tel[tel["t_s"] >= tel["t_s"][-1] - seconds + 1e-9]


def steady_state_error(
    tel: np.ndarray, window_s: float, setpoint_n: np.ndarray | None = None
) -> np.ndarray:
    """Mean absolute error of the TRUE contact force against the setpoint over the last
    ``window_s`` seconds of ``tel``, per axis (N)."""
    if len(tel) == 0:
        raise ValueError("telemetry is empty")
    window = last_seconds(tel, window_s)
    target = window["force_setpoint_n"] if setpoint_n is None else np.asarray(setpoint_n)
    return np.mean(np.abs(window["force_true_n"] - target), axis=0)
