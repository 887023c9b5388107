"""Force control on the simulated robot, judged by the simulated force sensor (true force)."""

import numpy as np
import pytest

import softforce as sf


def clamped_step(ctl, volume_ml, setpoint_n, settle_s=2.0, hold_s=6.0, window_s=2.0):
    ctl.set_volume(volume_ml)
    ctl.run_for(settle_s)
    ctl.sim.clamp()
    ctl.set_force(setpoint_n)
    ctl.run_for(hold_s)
    tel = ctl.telemetry()
    window = tel[tel["t_s"] >= tel["t_s"][-1] - window_s + 1e-9]
    return tel, np.abs(window["force_true_n"] - np.asarray(setpoint_n)).mean(axis=0)


def test_sfa_reaches_4_n_within_0_3_n(sfa_cfg):
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        tel, err = clamped_step(ctl, [3.0], [4.0])
    assert err[0] <= 0.3, f"SFA steady-state error {err[0]:.3f} N (paper 0.26 N)"
    # It got there by pushing: the true force really is ~4 N, not an estimator artefact.
    assert 3.6 < tel["force_true_n"][-1, 0] < 4.4


def linear_model_of(plant, cfg):
    """The paper's gains with the plant's own linear model (K_V, P_0, a and H at 3.0 ml), as a
    perfect linear calibration would give: what is left of the error is the plant's unmodelled
    effects (hysteresis, stress relaxation, air, the transmission and the axes changing with
    inflation, strain-stiffening, line damping, transducer drift)."""
    lin = plant.linearised()
    cfg.k_v, cfg.p0, cfg.a, cfg.h = lin["k_v"], lin["p0"], lin["a"], lin["h"]
    return cfg


@pytest.mark.parametrize(
    "seed, setpoint_n",
    [(1, [0.0, 0.0, 7.5]), (2, [2.5, 0.0, 5.0]), (3, [0.0, -2.5, 5.0])],
    ids=["z7.5", "x2.5_z5", "y-2.5_z5"],
)
def test_see_reaches_its_demand_within_0_6_n_per_axis(see_cfg, seed, setpoint_n):
    plant = sf.SimPlant.see(seed=seed)
    with sf.Controller(linear_model_of(plant, see_cfg), plant) as ctl:
        tel, err = clamped_step(ctl, [3.0] * 3, setpoint_n)
    assert np.all(err <= 0.6), f"per-axis error {err} N (paper: 0.57-1.10 N)"
    np.testing.assert_allclose(tel["force_true_n"][-1], setpoint_n, atol=0.6)


def test_see_with_the_uncalibrated_paper_config_errs_like_the_papers_robot(see_cfg):
    """The paper's configuration (its K_V with P_0 = 0 and the assumed 30-degree H) on the
    paper-sized robot: at 7.5 N in z it errs by about what the paper's robot did (Table V:
    0.82..1.10 N at 7.5 N), because the axes lean 37..40 degrees at 60 %, not 30 (a z gain of
    about -9 %), and the transmission there is 50 kPa/N, not 48.5. With the plant's own linear
    model (the test above) the error is a third of it: the gap is the configuration's."""
    plant = sf.SimPlant.see(seed=1)
    with sf.Controller(see_cfg, plant) as ctl:
        _, err = clamped_step(ctl, [3.0] * 3, [0.0, 0.0, 7.5])
    assert 0.6 < err[2] < 2.0, f"z error {err[2]:.2f} N"
    calibrated = sf.SimPlant.see(seed=1)
    with sf.Controller(linear_model_of(calibrated, see_cfg), calibrated) as ctl:
        _, err_linear = clamped_step(ctl, [3.0] * 3, [0.0, 0.0, 7.5])
    assert err_linear[2] < err[2] / 2, (err_linear, err)


def test_without_control_the_clamp_sees_no_demanded_force(sfa_cfg):
    """The counter-test: holding volume while clamped leaves the contact force where the
    clamp found it (within 5 % of the 4 N the controller reaches), so the passing force tests
    above are the controller's doing, not the plant drifting there."""
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        ctl.set_volume([3.0])
        ctl.run_for(2.0)
        ctl.sim.clamp()
        ctl.telemetry()
        ctl.run_for(4.0)
        tel = ctl.telemetry()
    assert np.abs(tel["force_true_n"][:, 0]).max() < 0.2


def test_volume_hold_reaches_its_target(see_cfg):
    with sf.Controller(see_cfg, sf.SimPlant.see(seed=1)) as ctl:
        ctl.set_volume([2.0, 3.0, 4.0])
        ctl.run_for(3.0)
        tel = ctl.telemetry()
    np.testing.assert_allclose(tel["volume_ml"][-1], [2.0, 3.0, 4.0], atol=0.01)
    assert np.all(np.abs(tel["flow_cmd_ml_s"]) <= see_cfg.flow_limit_ml_s + 1e-12)


def test_estimate_tracks_a_known_load_on_the_free_sfa(sfa_cfg):
    """Quasi-static sensing: a 4 N weight on the free SFA is estimated from P and V alone."""
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=4)) as ctl:
        ctl.set_volume([3.0])
        ctl.run_for(2.0)
        ctl.hold()
        ctl.run_for(1.0)
        before = ctl.telemetry()["force_n"][-250:, 0].mean()
        ctl.sim.set_load(4.0)
        ctl.run_for(3.0)
        tel = ctl.telemetry()
    after = tel["force_n"][-250:, 0].mean()
    assert np.all(tel["force_true_n"][-250:, 0] == 4.0)
    assert abs((after - before) - 4.0) < 0.5, f"estimated change {after - before:.2f} N"
