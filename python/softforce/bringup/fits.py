"""The air law: a line's compliance from one stroke, the washout fit over the priming cycles,
and the entrapped air that explains the compliance above the dry one."""

from __future__ import annotations

import numpy as np

#: Absolute pressure of the atmosphere (kPa): the air law's reference.
ATMOSPHERIC_KPA = 101.325


def line_compliance(volume_ml: np.ndarray, pressure_kpa: np.ndarray) -> tuple[float, float]:
    """Compliance dV/dP (ml/kPa) of one stroke's samples by a straight-line fit of P on V, and
    their mean pressure (kPa)."""
    slope = np.polyfit(volume_ml, pressure_kpa, 1)[0]
    return 1.0 / slope, float(np.mean(pressure_kpa))


def fit_washout(compliance: np.ndarray) -> tuple[float, float, float]:
    """Fit ``c_k = c_dry + b r^k`` to one channel's compliance per cycle (at least three):
    least squares in (c_dry, b) for each r of a grid over (0, 1); returns (c_dry, b, r).

    The model: each cycle moves the same volume through the line, and a washout removes the
    same fraction of the removable air per volume moved, so the air, and with it the air's
    compliance, falls geometrically; what is left as k grows is the line's and the actuator's
    own (dry) compliance, with the residual air no flushing removes."""
    k = np.arange(len(compliance))
    best: tuple[float, float, float, float] | None = None
    for r in np.linspace(0.02, 0.98, 97):
        x = np.column_stack([np.ones(len(k)), r**k])
        coef, *_ = np.linalg.lstsq(x, compliance, rcond=None)
        err = float(np.sum((x @ coef - compliance) ** 2))
        if best is None or err < best[0]:
            best = (err, float(coef[0]), float(coef[1]), float(r))
    assert best is not None
    return best[1], best[2], best[3]


def air_from_compliance(
    compliance: np.ndarray, dry: np.ndarray, pressure_kpa: np.ndarray
) -> np.ndarray:
    """The air (ml at atmospheric pressure) that explains the compliance above the dry one.

    Isothermal gas in series with the line: ``V_air(P) = V_air0 Patm / (Patm + P)``, whose
    compliance is ``-dV_air/dP = V_air0 Patm / (Patm + P)^2``, so
    ``V_air0 = (c - c_dry) (Patm + P)^2 / Patm`` (P gauge, kPa)."""
    absolute = ATMOSPHERIC_KPA + pressure_kpa
    return (compliance - dry) * absolute**2 / ATMOSPHERIC_KPA
