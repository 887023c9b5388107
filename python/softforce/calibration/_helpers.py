"""Array checks and number formatting shared by the fits, the procedures and the model."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..errors import config_error


def _samples(values: Any, name: str, n: int | None = None) -> np.ndarray:
    """A finite 2-D float array, samples x columns (a 1-D array is one column)."""
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise config_error(name, "must be a numeric array") from None
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise config_error(name, f"must be samples x n (or 1-D); got shape {arr.shape}")
    if n is not None and arr.shape[1] != n:
        raise config_error(name, f"must have {n} column(s); got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise config_error(name, "must be finite (no NaN or inf)")
    return arr


def _matrix(values: Any, name: str, n: int | None = None, cols: int | None = None) -> np.ndarray:
    arr = _samples(values, name)
    if cols is None and arr.shape[0] != arr.shape[1]:
        raise config_error(name, f"must be square (n x n); got shape {arr.shape}")
    if n is not None and arr.shape != (n, n):
        raise config_error(name, f"must be {n} x {n}; got shape {arr.shape}")
    if cols is not None and arr.shape[1] != cols:
        raise config_error(name, f"must have {cols} columns; got shape {arr.shape}")
    return arr


def _vector(values: Any, name: str, n: int) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(values, dtype=float))
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise config_error(name, f"must be {n} finite value(s); got {values!r}")
    return arr


def _fmt(values: Any) -> str:
    arr = np.atleast_1d(np.asarray(values, dtype=float))
    return "[" + ", ".join(f"{v:.2f}" for v in arr) + "]"


def _positive(value: float, name: str) -> None:
    """Raise ConfigError naming ``name`` unless ``value`` is finite and > 0."""
    if not (math.isfinite(value) and value > 0):
        raise config_error(name, f"must be > 0 and finite; got {value}")
