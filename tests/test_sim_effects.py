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
NO_DRIFT = {"pressure_drift_kpa": 0.0}  # the transducer's slow zero drift, not a history effect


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
    """Both off (and the transducer's drift): what is left of sigma(P) is the transducer noise
    averaged over 0.5 s (0.3 kPa / sqrt(125) ~ 0.03 kPa), 1/50 or less of the scatter with
    them; sigma(x) all but vanishes."""
    sigma_p, sigma_x = with_every_effect
    assert sigma_p > 1.0, f"sigma(P) {sigma_p:.2f} kPa with every effect (paper 2.95)"
    quiet_p, quiet_x = table_i(**OFF["hysteresis"], **OFF["relaxation"], **NO_DRIFT)
    assert quiet_p < 0.05 and quiet_p < sigma_p / 50, (quiet_p, sigma_p)
    assert quiet_x < sigma_x / 50, (quiet_x, sigma_x)


@pytest.mark.parametrize("effect", list(OFF))
def test_each_history_effect_carries_part_of_the_scatter(effect, with_every_effect):
    """One off, the other on: sigma(P) falls clearly (the switched-off effect carried a part)
    but stays far above the noise floor (the other carries its own)."""
    sigma_p, _ = with_every_effect
    remaining, _ = table_i(**OFF[effect])
    assert 0.2 * sigma_p < remaining < 0.8 * sigma_p, (effect, remaining, sigma_p)


# ------------------------------------------------------------------ the effects of issue 11


def quasi_static_zero_load_error(**overrides: object) -> float:
    """Quasi-static sensing's mean error at 0 N (the paper: 0.39 N), 24 poses."""
    plant = sf.SimPlant.sfa(seed=1, **overrides)
    with sf.Controller(sf.ControllerConfig.sfa_paper(), plant) as ctl:
        result = ex.quasi_static_sensing(ctl, poses=24, seed=1)
    return result.by("load_n")[0.0][0]


def test_the_pre_stretched_mount_is_the_offset_the_papers_k_v_cannot_see():
    """The paper's K_V V has no intercept; the mount's preload puts the pressure ~20 kPa below
    it, ~0.4 N of error with no load at all. Without the preload the error at 0 N is a third."""
    with_it = quasi_static_zero_load_error()
    without = quasi_static_zero_load_error(preload_n=0.0)
    assert with_it > 0.3, with_it
    assert without < with_it / 3, (without, with_it)


def see_lateral_error(axis: str, **overrides: object) -> tuple[float, float]:
    """The SEE's error in ``axis`` at 0 N and at +5 N of lateral demand (z held), at 60 %."""
    plant = sf.SimPlant.see(seed=1, **overrides)
    index = ex.protocols.AXES[axis]
    out = []
    with sf.Controller(sf.ControllerConfig.see_paper(), plant) as ctl:
        for demand in (0.0, 5.0):
            setpoint = [0.0, 0.0, ex.protocols.SEE_LATERAL_Z_N]
            setpoint[index] = demand
            out.append(ex.step_response(ctl, 60, setpoint).error_mean_n[index])
    return out[0], out[1]


def test_the_see_built_off_its_assumed_geometry_is_what_makes_lateral_errors_grow():
    """Axes that lean 37..40 degrees at 60 % (and stand up as the SEE inflates) and azimuths a
    few degrees off the 120-degree spacing: the paper's 30-degree H is then only approximately
    right, and the lateral error grows with the demand (Table III: 0.36 N at 0 N, 1.12 N at
    5 N). Built as the paper's H assumes, the growth and the error at 0 N all but vanish."""
    zero, five = see_lateral_error("x")
    assert five > 0.6 and five > 3 * zero, (zero, five)
    assert zero > 0.1, zero
    exact = {"azimuth_deg": [0.0, 120.0, 240.0], "inclination_deg": 30.0, "tilt_deg_per_ml": 0.0}
    zero_exact, five_exact = see_lateral_error("x", **exact)
    assert five_exact < five / 3 and zero_exact < zero / 3, (zero_exact, five_exact, zero, five)


def transmission_kpa_n(plant: sf.SimPlant, volume_ml: float) -> float:
    a = plant.linearised([volume_ml] * plant.channels)["a_per_actuator"]
    return float(1.0 / np.mean(a))


def test_the_swelling_chamber_is_the_transmission_spread_above_2_5_ml():
    """The paper's 48.5 +/- 3.25 kPa/N above 2.5 ml: the chamber's area grows as it fills.
    Without the growth, what is left between 2.5 and 5 ml is the tail of the folds' nonlinearity
    below 2.5 ml: less than half of it."""
    spread = transmission_kpa_n(sf.SimPlant.sfa(), 2.5) - transmission_kpa_n(sf.SimPlant.sfa(), 5.0)
    assert 4.0 < spread < 9.75, spread  # 48.5 +/- 3.25 spans 6.5
    flat = sf.SimPlant.sfa(area_growth_per_ml=0.0)
    flat_spread = transmission_kpa_n(flat, 2.5) - transmission_kpa_n(flat, 5.0)
    assert abs(flat_spread) < spread / 2, (flat_spread, spread)


def test_strain_stiffening_makes_k_v_rise_with_inflation():
    """The silicone stiffens as it stretches, against the swelling area that softens it: with
    both, K_V rises from 2.5 to 5 ml; without the stiffening, it falls."""

    def k_v(plant: sf.SimPlant, volume_ml: float) -> float:
        return float(np.asarray(plant.linearised([volume_ml])["k_v"])[0, 0])

    plant = sf.SimPlant.sfa()
    assert k_v(plant, 5.0) > k_v(plant, 2.5)
    soft = sf.SimPlant.sfa(stiffening_per_mm=0.0)
    assert k_v(soft, 5.0) < k_v(soft, 2.5)


def step_scatter(**overrides: object) -> float:
    """Standard deviation over three noise seeds of one Table II step (60 %, 4 N)."""
    errors = []
    for seed in (1, 2, 3):
        plant = sf.SimPlant.sfa(seed=seed, **overrides)
        with sf.Controller(sf.ControllerConfig.sfa_paper(), plant) as ctl:
            ctl.set_volume([3.0])
            ctl.run_for(30.0)  # long enough for the drift to wander
            errors.append(ex.step_response(ctl, 60, [4.0]).error_mean_n[0])
    return float(np.std(errors))


def test_the_transducers_drift_is_the_step_to_step_scatter():
    """Repeated steps differ (the paper's Table II has a spread): the transducer's zero drifts
    (1.5 kPa, 300 s). Without the drift the steps of different seeds agree to the noise."""
    with_drift = step_scatter()
    without = step_scatter(**NO_DRIFT)
    assert with_drift > 0.005, with_drift
    assert without < with_drift / 3, (without, with_drift)


def static_signed_error_at_6_n(**overrides: object) -> float:
    """Static sensing at 60 % with 6 N hung on the cable: estimate - true (N)."""
    plant = sf.SimPlant.sfa(seed=1, **overrides)
    with sf.Controller(sf.ControllerConfig.sfa_paper(), plant) as ctl:
        result = ex.static_sensing(ctl, inflations_pct=(60,), loads_n=(6.0,))
    return float(result.estimate_n[0] - result.true_n[0])


def test_the_pulleys_friction_makes_the_loaded_estimate_read_low():
    """The load's cable runs over a pulley whose friction (1.25 % of the load) the actuator
    never feels: with it the estimate of a 6 N weight reads about 0.075 N lower than without."""
    with_it = static_signed_error_at_6_n()
    without = static_signed_error_at_6_n(pulley_friction_fraction=0.0)
    assert -0.1 < with_it - without < -0.025, (with_it, without)
