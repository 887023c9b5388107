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
    """The paper's gains with the plant's own linear model (K_V, P_0, a at 3.0 ml), as a perfect
    linear calibration would give: what is left of the error is the plant's unmodelled effects
    (hysteresis, stress relaxation, air, the nonlinear transmission, line damping)."""
    lin = plant.linearised()
    cfg.k_v, cfg.p0, cfg.a = lin["k_v"], lin["p0"], lin["a"]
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


def test_see_with_the_uncalibrated_paper_k_v_is_off_by_the_plant_offset(see_cfg):
    """The paper's K_V with P_0 = 0 on this plant: z is biased by the plant's P_0 (about 5.5 kPa
    per actuator, i.e. 0.3 N in z) on top of the unmodelled effects. Recorded, not hidden: the
    calibration (issue 4) is what closes this gap."""
    plant = sf.SimPlant.see(seed=1)
    with sf.Controller(see_cfg, plant) as ctl:
        _, err = clamped_step(ctl, [3.0] * 3, [0.0, 0.0, 7.5])
    assert 0.6 < err[2] < 1.2, f"z error {err[2]:.2f} N"


def test_without_control_the_clamp_sees_no_demanded_force(sfa_cfg):
    """The counter-test: holding volume while clamped does not produce the 4 N, so the passing
    force tests above are the controller's doing."""
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        ctl.set_volume([3.0])
        ctl.run_for(2.0)
        ctl.sim.clamp()
        ctl.run_for(4.0)
        tel = ctl.telemetry()
    assert abs(tel["force_true_n"][-1, 0]) < 1.0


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
