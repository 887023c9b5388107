"""Force trajectories the loop plays at tick resolution: ``Controller.play(trajectory)``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import config_error


@dataclass(frozen=True)
class Trajectory:
    """Knots: ``times_s`` (k,), ``forces_n`` (k, m), ``hold`` (k,) (segment after knot i holds).

    A ``Trajectory`` is a list of knots: a time (s since the start of play) and a Cartesian
    force (N, one value per axis of H), each followed by a segment that ramps linearly to the
    next knot or holds the knot's value until it (a step); the last knot's value holds after it.
    The constructors build the usual ones::

        Trajectory.steps([0, 2, 4], [[0, 0, 2], [0, 0, 5], [0, 0, 1]])   # held values
        Trajectory.ramp([0, 0, 0], [0, 0, 6], duration_s=3)               # linear
        Trajectory.knots([0, 1, 3], [[0], [4], [4]])                      # piecewise linear
        Trajectory.sine(mean_n=[0, 0, 4], amplitude_n=[0, 0, 1], frequency_hz=0.5,
                        duration_s=4, rate_hz=cfg.rate_hz)                # sampled at the rate
        Trajectory.sampled(forces, rate_hz=cfg.rate_hz)                   # an array, one per tick

    The loop thread plays it in Rust: a busy Python thread cannot delay a knot, and each knot's
    tick carries the telemetry flag ``KNOT``. The loop checks it against its configuration
    before it starts (finite values, times increasing by at least one period, every force within
    ``force_max_n``) and raises ``ConfigError`` naming ``trajectory`` and the knot.
    """

    times_s: np.ndarray
    forces_n: np.ndarray
    hold: np.ndarray

    def __post_init__(self) -> None:
        times = _array(self.times_s, "times_s", ndim=1)
        forces = _array(self.forces_n, "forces_n", ndim=2)
        hold = np.asarray(self.hold, dtype=bool).reshape(-1)
        if len(forces) != len(times) or len(hold) != len(times):
            raise config_error(
                "trajectory",
                f"needs as many forces and hold flags as times ({len(times)}); got "
                f"{len(forces)} and {len(hold)}",
            )
        object.__setattr__(self, "times_s", times)
        object.__setattr__(self, "forces_n", forces)
        object.__setattr__(self, "hold", hold)

    @property
    def duration_s(self) -> float:
        """The last knot's time (s since the start of play)."""
        return float(self.times_s[-1]) if len(self.times_s) else 0.0

    def __len__(self) -> int:
        return len(self.times_s)

    @classmethod
    def knots(cls, times_s: Any, forces_n: Any) -> Trajectory:
        """Piecewise linear through the knots."""
        times = _array(times_s, "times_s", ndim=1)
        return cls(times, _forces(forces_n, len(times)), np.zeros(len(times), dtype=bool))

    @classmethod
    def steps(cls, times_s: Any, forces_n: Any) -> Trajectory:
        """Each force held from its time to the next (steps); the last one held after it."""
        times = _array(times_s, "times_s", ndim=1)
        return cls(times, _forces(forces_n, len(times)), np.ones(len(times), dtype=bool))

    @classmethod
    def ramp(cls, start_n: Any, end_n: Any, duration_s: float, start_s: float = 0.0) -> Trajectory:
        """From ``start_n`` (held until ``start_s``) linearly to ``end_n`` over ``duration_s``."""
        start = np.atleast_1d(np.asarray(start_n, dtype=float))
        end = np.atleast_1d(np.asarray(end_n, dtype=float))
        times = [0.0, float(start_s), float(start_s) + float(duration_s)]
        forces = [start, start, end]
        if start_s == 0:
            times, forces = times[1:], forces[1:]
        return cls.knots(times, forces)

    @classmethod
    def sampled(cls, forces_n: Any, rate_hz: float, start_s: float = 0.0) -> Trajectory:
        """One demand per tick at ``rate_hz`` (the loop's rate), row i at ``start_s + i / rate``."""
        forces = np.asarray(forces_n, dtype=float)
        if forces.ndim == 1:
            forces = forces[:, None]
        times = float(start_s) + np.arange(len(forces)) / float(rate_hz)
        return cls(times, forces, np.ones(len(forces), dtype=bool))

    @classmethod
    def sine(
        cls,
        mean_n: Any,
        amplitude_n: Any,
        frequency_hz: float,
        duration_s: float,
        rate_hz: float,
    ) -> Trajectory:
        """``mean + amplitude sin(2 pi f t)`` per axis, sampled at the loop rate for
        ``duration_s`` (inclusive of its end)."""
        t = np.arange(int(round(duration_s * rate_hz)) + 1) / float(rate_hz)
        mean = np.atleast_1d(np.asarray(mean_n, dtype=float))
        amp = np.atleast_1d(np.asarray(amplitude_n, dtype=float))
        forces = mean[None, :] + amp[None, :] * np.sin(2 * np.pi * frequency_hz * t)[:, None]
        return cls.sampled(forces, rate_hz)

    def demand_at(self, t_s: Any, rate_hz: float) -> np.ndarray:
        """What the loop plays at times ``t_s`` since the start (slot grid at ``rate_hz``): the
        reference the tests hold the loop's setpoints to. (len(t_s), m)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        knot_slots = np.maximum(np.ceil(self.times_s * rate_hz - 1e-6), 0)
        slots = np.round(t * rate_hz)
        k = np.clip(np.searchsorted(knot_slots, slots, side="right") - 1, 0, len(self) - 1)
        out = self.forces_n[k].copy()
        ramp = ~self.hold[k] & (k + 1 < len(self))
        if np.any(ramp):
            kr = k[ramp]
            t0, t1 = self.times_s[kr], self.times_s[kr + 1]
            u = np.clip((slots[ramp] / rate_hz - t0) / (t1 - t0), 0.0, 1.0)[:, None]
            out[ramp] = self.forces_n[kr] + u * (self.forces_n[kr + 1] - self.forces_n[kr])
        return out


def _array(values: Any, field: str, ndim: int) -> np.ndarray:
    try:
        a = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise config_error("trajectory", f"{field} must be numeric; got {values!r}") from None
    if a.ndim != ndim:
        raise config_error("trajectory", f"{field} must be {ndim}-D; got shape {a.shape}")
    return a


def _forces(forces_n: Any, knots: int) -> np.ndarray:
    f = _array(forces_n, "forces_n", ndim=np.ndim(forces_n))
    if f.ndim == 1 and knots and len(f) == knots:
        f = f[:, None]  # one axis (the SFA): one value per knot
    if f.ndim != 2:
        raise config_error("trajectory", f"forces_n must be knots x m; got shape {f.shape}")
    return f


__all__ = ["Trajectory"]
