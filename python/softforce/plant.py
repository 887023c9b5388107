"""The built-in simulated robot, one of the plants a Controller drives (``SerialPlant``, in
``serial.py``, is the other: pumps on a serial port)."""

from __future__ import annotations

from typing import Any

import numpy as np

from . import _core


class SimPlant:
    """The simulated robot: pumps, lines with entrapped air, SFAs with hysteresis and stress
    relaxation, a tip plate, an environment and a force/torque sensor reporting the true contact
    force. Seeded and deterministic. A SimPlant is consumed by the one Controller that drives it.

    ``SimPlant.sfa(seed=1)`` is one actuator, ``SimPlant.see(seed=1)`` the three-actuator SEE.
    Keyword overrides set any parameter of ``SimPlant.param_names()`` (a scalar applies to every
    actuator, a list gives one value each). ``variation=x`` draws every physical parameter within
    +/- x of its default: a robot nobody has measured yet.

    ``seed`` is an ``int`` in [0, 2^64) (a numpy integer will do); anything else, a ``bool``
    included, raises ``ConfigError`` with ``field == "seed"``.
    """

    def __init__(self, kind: str, seed: int = 0, variation: float = 0.0, **overrides: Any) -> None:
        self._core = _core.SimPlant(kind, seed, variation, overrides or None)

    @classmethod
    def sfa(cls, seed: int = 0, variation: float = 0.0, **overrides: Any) -> SimPlant:
        return cls("sfa", seed, variation, **overrides)

    @classmethod
    def see(cls, seed: int = 0, variation: float = 0.0, **overrides: Any) -> SimPlant:
        return cls("see", seed, variation, **overrides)

    @staticmethod
    def param_names() -> list[str]:
        return list(_core.SimPlant.param_names())

    @property
    def kind(self) -> str:
        return self._core.kind

    @property
    def seed(self) -> int:
        return self._core.seed

    @property
    def channels(self) -> int:
        return self._core.channels

    def params(self) -> dict[str, Any]:
        """Every parameter with its value(s)."""
        return dict(self._core.params())

    def linearised(self, volume_ml: list[float] | None = None) -> dict[str, Any]:
        """The linear model (k_v, p0, a, a_per_actuator, h, d_v) this plant implies, from its
        own physics at ``volume_ml`` (default 3.0 ml each): the truth for calibration tests."""
        raw = self._core.linearised(volume_ml)
        return {k: (np.asarray(v) if isinstance(v, list) else v) for k, v in raw.items()}

    def __repr__(self) -> str:
        return f"SimPlant.{self.kind}(seed={self.seed})"
