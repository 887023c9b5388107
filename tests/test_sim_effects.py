"""Counter-tests of the simulated robot's effects: the error an effect causes goes away when
that effect is switched off. They show that Table I's scatter comes from the physics the paper
names (hysteresis and stress relaxation of the silicone carrying the history of earlier
volumes), not from noise: the paper's algorithm, the paper's procedure, one effect at a time."""

from __future__ import annotations

import numpy as np
import pytest

import softforce as sf
from softforce import experiments as ex

OFF = {"hysteresis": {"hysteresis_force_n": 0.0}, "relaxation": {"relaxation_fraction": 0.0}}


def table_i(**overrides: float) -> tuple[float, float]:
    """Mean sigma(P) (kPa) and sigma(x) (mm) of Table I's protocol, 48 visits in random order."""
    plant = sf.SimPlant.sfa(seed=1, **overrides)
    with sf.Controller(sf.ControllerConfig.sfa_paper(), plant) as ctl:
        result = ex.repeatability(ctl, visits=48, seed=2)
    return float(np.nanmean(result.sigma_p_kpa)), float(np.nanmean(result.sigma_x_mm))


@pytest.fixture(scope="module")
def with_every_effect() -> tuple[float, float]:
    return table_i()


def test_without_hysteresis_and_relaxation_table_i_has_only_the_noise_floor(with_every_effect):
    """Both off: what is left of sigma(P) is the transducer noise averaged over 0.5 s (0.3 kPa
    / sqrt(125) ~ 0.03 kPa), 1/50 or less of the scatter with them; sigma(x) all but vanishes."""
    sigma_p, sigma_x = with_every_effect
    assert sigma_p > 1.0, f"sigma(P) {sigma_p:.2f} kPa with every effect (paper 2.95)"
    quiet_p, quiet_x = table_i(**OFF["hysteresis"], **OFF["relaxation"])
    assert quiet_p < 0.05 and quiet_p < sigma_p / 50, (quiet_p, sigma_p)
    assert quiet_x < sigma_x / 50, (quiet_x, sigma_x)


@pytest.mark.parametrize("effect", list(OFF))
def test_each_history_effect_carries_part_of_the_scatter(effect, with_every_effect):
    """One off, the other on: sigma(P) falls clearly (the switched-off effect carried a part)
    but stays far above the noise floor (the other carries its own)."""
    sigma_p, _ = with_every_effect
    remaining, _ = table_i(**OFF[effect])
    assert 0.2 * sigma_p < remaining < 0.8 * sigma_p, (effect, remaining, sigma_p)
