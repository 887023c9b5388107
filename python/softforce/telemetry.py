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
KNOT = FLAGS["KNOT"]
ONLINE = FLAGS["ONLINE"]
PRESSURE_GUARD = FLAGS["PRESSURE_GUARD"]

# Codes of the `mode` field.
MODES: dict[int, str] = dict(_core.MODES)
# Fault codes of the `fault` field (0: none).
FAULTS: dict[int, str | None] = {0: None, **dict(_core.FAULTS)}
# Unit of every telemetry field ("" for counts and codes).
UNITS: dict[str, str] = {name: unit for name, _kind, _size, unit in _core.TELEMETRY_FIELDS}


def dtype_for(fields: list[tuple[str, int, int, str]]) -> np.dtype:
    """The structured dtype of a record, laid over the core's row: each field at its slot
    (8 bytes a slot), int64 for the integer fields (their slots hold the integers' bits),
    vector fields keeping their length even when it is 1."""
    names, formats, offsets = [], [], []
    width = 0
    for name, offset, length, kind in fields:
        base = np.dtype(np.int64 if kind == "int" else np.float64)
        names.append(name)
        formats.append(base if name in _SCALARS else np.dtype((base, (length,))))
        offsets.append(8 * offset)
        width = max(width, offset + length)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": 8 * width})


# Fields with one value per record (no axis, even where n or m is 1).
_SCALARS = {name for name, _kind, size, _unit in _core.TELEMETRY_FIELDS if size == "1"}


def to_structured(rows: np.ndarray, fields: list[tuple[str, int, int, str]]) -> np.ndarray:
    """The core's (records, width) rows as a structured array, without copying: the array is a
    view of the rows' memory with the record dtype laid over it (``dtype_for``)."""
    dtype = dtype_for(fields)
    rows = np.ascontiguousarray(rows, dtype=np.float64)
    if rows.shape[1] * 8 != dtype.itemsize:
        raise ValueError(f"rows of {rows.shape[1]} slots do not fit a {dtype.itemsize}-byte record")
    return rows.view(dtype)[:, 0]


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
