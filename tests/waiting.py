"""Waiting on conditions with stated bounds: what the timing tests use instead of sleeping."""

from __future__ import annotations

import time
from collections.abc import Callable


def wait_for(condition: Callable[[], object], timeout_s: float) -> float | None:
    """Poll `condition` until it holds or `timeout_s` passes; the time it took, or None."""
    start = time.monotonic()
    while time.monotonic() - start < timeout_s:
        if condition():
            return time.monotonic() - start
        time.sleep(0.001)
    return None


def stays(condition: Callable[[], object], duration_s: float) -> bool:
    """True if `condition` holds at every poll for `duration_s` (a bounded observation)."""
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        if not condition():
            return False
        time.sleep(0.001)
    return True
