"""Number formatting, argument checks and progress lines shared by the bring-up modules."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ..errors import config_error

Progress = Callable[[str], None] | None


def _fmt(values: Any, digits: int = 3) -> str:
    return " ".join(f"{v:.{digits}f}" for v in np.atleast_1d(np.asarray(values, dtype=float)))


def _say(progress: Progress, line: str) -> None:
    if progress is not None:
        progress(line)


def _positive(value: float, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise config_error(name, f"must be a number > 0; got {value!r}")
    return float(value)
