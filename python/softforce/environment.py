"""SimEnvironment: what touches the simulated robot's tip (the lab around it).

Used by ``Controller.sim`` (the simulator inside the loop) and ``Emulator.sim`` (the simulator
behind the serial protocol). Changes take effect at the next tick.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .config import _config_error


class SimEnvironment:
    """Changes to a simulated environment (shared by Controller.sim and Emulator.sim)."""

    def __init__(self, target: Any) -> None:
        self._target = target

    def clamp(self) -> None:
        """Fix the tip where it is, through a stiff fixture and the force sensor."""
        self._target.sim("clamp")

    def release(self) -> None:
        """Nothing touches the tip."""
        self._target.sim("free")

    free = release

    def set_load(self, force_n: Any) -> None:
        """A constant external load (N): a number along the SFA's axis (z), or (x, y, z)."""
        self._target.sim("load", _xyz(force_n, "force_n"))

    def displace(self, offset_mm: Any) -> None:
        """Push the tip through the fixture to (clamp point or current position) + offset (mm)."""
        self._target.sim("displace", _xyz(offset_mm, "offset_mm"))

    def set_air_volume(self, ml: float) -> None:
        """Change the air entrapped in every line (ml at atmospheric pressure)."""
        self._target.sim("air", [float(ml)])


def _xyz(values: Any, field: str) -> list[float]:
    v = np.atleast_1d(np.asarray(values, dtype=float)).tolist()
    if len(v) == 1:
        return [0.0, 0.0, v[0]]
    if len(v) != 3:
        raise _config_error(field, f"needs one value (z) or three (x, y, z); got {len(v)}")
    return v
