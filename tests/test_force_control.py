"""Force control on the simulated robot, judged by the simulated force sensor (true force)."""

import numpy as np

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


def test_see_z_7_5_n(see_cfg):
    with sf.Controller(see_cfg, sf.SimPlant.see(seed=1)) as ctl:
        _, err = clamped_step(ctl, [3.0] * 3, [0.0, 0.0, 7.5])
    assert np.all(err <= 0.6), f"per-axis error {err} N"


def test_see_x_2_5_n_with_z_5_n(see_cfg):
    with sf.Controller(see_cfg, sf.SimPlant.see(seed=2)) as ctl:
        _, err = clamped_step(ctl, [3.0] * 3, [2.5, 0.0, 5.0])
    assert np.all(err <= 0.6), f"per-axis error {err} N"


def test_see_y_minus_2_5_n_with_z_5_n(see_cfg):
    with sf.Controller(see_cfg, sf.SimPlant.see(seed=3)) as ctl:
        _, err = clamped_step(ctl, [3.0] * 3, [0.0, -2.5, 5.0])
    assert np.all(err <= 0.6), f"per-axis error {err} N"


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
