"""Fit the simulated robots' presets to the paper's linear figures (how the numbers in
``SimParams::sfa()`` and ``SimParams::see()`` were found).

Given every other parameter (the named physical effects at their defaults, or as overridden
here), it solves for each actuator's ``stiffness_n_mm`` and ``area_mm2`` so that the
plant's own linearisation gives the paper's K_V diagonal at 3.0 ml (60 %) and a force
transmission whose mean over 2.5..5 ml is the paper's 48.5 kPa/N. Newton's method on finite
differences of ``SimPlant.linearised``; prints the values to paste into the presets.

    python scripts/fit_sim_presets.py see tilt_deg_per_ml=-1.5 inclination_deg=42
"""

from __future__ import annotations

import sys

import numpy as np

from softforce import ControllerConfig, SimPlant

TRANSMISSION_VOLUMES_ML = np.linspace(2.5, 5.0, 6)
TARGET_INV_A_KPA_N = 48.5


def residual(kind: str, overrides: dict, c: np.ndarray, area: np.ndarray) -> np.ndarray:
    plant = SimPlant(kind, 0, 0.0, **overrides, stiffness_n_mm=list(c), area_mm2=list(area))
    n = len(c)
    k_v = np.diag(np.asarray(plant.linearised()["k_v"], dtype=float))
    paper = np.diag(np.asarray(ControllerConfig.paper(kind).k_v, dtype=float))
    inv_a = np.mean(
        [
            1.0 / np.asarray(plant.linearised([v] * n)["a_per_actuator"])
            for v in TRANSMISSION_VOLUMES_ML
        ],
        axis=0,
    )
    return np.concatenate([k_v / paper - 1.0, inv_a / TARGET_INV_A_KPA_N - 1.0])


def fit(kind: str, overrides: dict) -> tuple[np.ndarray, np.ndarray]:
    """(stiffness_n_mm, area_mm2) per actuator."""
    base = SimPlant(kind, 0, 0.0, **overrides).params()
    c = np.atleast_1d(np.asarray(base["stiffness_n_mm"], dtype=float))
    n = len(c)
    k = np.resize(np.atleast_1d(np.asarray(base["area_mm2"], dtype=float)), n)
    for _ in range(30):
        r = residual(kind, overrides, c, k)
        if np.max(np.abs(r)) < 1e-6:
            break
        x = np.concatenate([np.log(c), np.log(k)])
        jac = np.zeros((2 * n, 2 * n))
        for j in range(2 * n):
            dx = np.zeros(2 * n)
            dx[j] = 1e-4
            xp = np.exp(x + dx)
            jac[:, j] = (residual(kind, overrides, xp[:n], xp[n:]) - r) / 1e-4
        x = x - np.linalg.solve(jac, r)
        c, k = np.exp(x[:n]), np.exp(x[n:])
    return c, k


def main(argv: list[str]) -> None:
    kind, *pairs = argv
    overrides = {}
    for pair in pairs:
        name, value = pair.split("=")
        values = [float(v) for v in value.split(",")]
        overrides[name] = values if len(values) > 1 else values[0]
    c, k = fit(kind, overrides)
    print("stiffness_n_mm    =", ", ".join(f"{v:.5f}" for v in c))
    print("area_mm2          =", ", ".join(f"{v:.4f}" for v in k))
    print("residual          =", residual(kind, overrides, c, k))


if __name__ == "__main__":
    main(sys.argv[1:])
