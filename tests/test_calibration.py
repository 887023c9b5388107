"""Calibration: the fits on synthetic data with a known answer, and the whole procedure on a
simulated SEE drawn at random (variation 0.2), judged against the plant's own linear model
(plant.linearised()) and against the simulated force sensor, never against the estimator."""

import numpy as np
import pytest

import softforce as sf
from softforce import calibration as cal
from softforce.cli import main

SEED = 3  # a plant on which the paper's config is clearly off (its K_V is 28 % away)
SETPOINTS_N = [[0.0, 0.0, 7.5], [2.5, 0.0, 5.0], [0.0, -2.5, 5.0]]


def relative(estimate, truth):
    return float(np.linalg.norm(np.asarray(estimate) - truth) / np.linalg.norm(truth))


@pytest.fixture(scope="module")
def drawn():
    """(truth, plant parameters, calibration) of SimPlant.see(seed=SEED, variation=0.2)."""
    plant = sf.SimPlant.see(seed=SEED, variation=0.2)
    truth, params = plant.linearised(), plant.params()
    with sf.Controller(sf.ControllerConfig.see_paper(), plant) as ctl:
        calibration = cal.calibrate(ctl, plant=repr(plant), seed=SEED)
    return truth, params, calibration


# ------------------------------------------------------------------ against the plant's truth


@pytest.mark.slow
def test_k_v_within_5_percent(drawn):
    truth, _, c = drawn
    err = relative(c.k_v, truth["k_v"])
    assert err <= 0.05, f"K_V {c.k_v} vs {truth['k_v']}: {err:.1%}"
    paper = relative(sf.ControllerConfig.see_paper().k_v, truth["k_v"])
    assert paper > 0.15, f"the drawn plant is not far from the paper's K_V ({paper:.1%})"


def test_a_within_5_percent(drawn):
    truth, _, c = drawn
    assert abs(c.a / truth["a"] - 1) <= 0.05, f"a {c.a:.5f} vs {truth['a']:.5f} N/kPa"
    per = np.asarray(c.metadata["a_per_actuator"])
    np.testing.assert_allclose(per, truth["a_per_actuator"], rtol=0.05)


def test_linear_d_v_within_10_percent(drawn):
    truth, _, c = drawn
    err = relative(c.d_v, truth["d_v"])
    assert err <= 0.10, f"D_V {np.diag(c.d_v)} vs {np.diag(truth['d_v'])}: {err:.1%}"
    assert np.all(c.d_v[~np.eye(3, dtype=bool)] == 0)


def test_piecewise_damping_matches_the_plant_line_law(drawn):
    _, params, c = drawn
    np.testing.assert_allclose(c.offset_in_kpa, params["damping_offset_in_kpa"], rtol=0.10)
    np.testing.assert_allclose(c.offset_out_kpa, params["damping_offset_out_kpa"], rtol=0.10)
    np.testing.assert_allclose(c.slope_in, params["damping_slope_in"], rtol=0.15)
    np.testing.assert_allclose(c.slope_out, params["damping_slope_out"], rtol=0.15)


def test_h_times_a_matches_the_actuator_axes(drawn):
    """Only H a is observable from Cartesian loads: compare it with the plant's axes scaled by
    each actuator's transmission."""
    truth, _, c = drawn
    err = relative(c.h * c.a, truth["h"] * truth["a_per_actuator"])
    assert err <= 0.05, f"H a off by {err:.1%}"


def test_transmission_range_holds_the_operating_volumes(drawn):
    """The range the transmission is fitted over holds the operating volumes (2.5..3 ml) and
    leaves out the folds' strongly nonlinear region below 1.5 ml (1/a 20 % and more above its
    plateau at 1 ml): a fit that kept it would fail the lower bound."""
    lo, hi = drawn[2].metadata["transmission_volume_ml"]
    assert 1.5 <= lo <= 2.5 and hi >= 3.0, (lo, hi)


def clamped_errors(cfg, setpoint_n):
    with sf.Controller(cfg, sf.SimPlant.see(seed=SEED, variation=0.2)) as ctl:
        ctl.set_volume([3.0] * 3)
        ctl.run_for(2.0)
        ctl.sim.clamp()
        ctl.set_force(setpoint_n)
        ctl.run_for(6.0)
        tel = ctl.telemetry()
        assert ctl.fault is None
    window = tel[tel["t_s"] >= tel["t_s"][-1] - 2.0 + 1e-9]
    return np.abs(window["force_true_n"] - np.asarray(setpoint_n)).mean(axis=0)


def test_force_control_with_the_calibration_within_0_6_n_and_better_than_paper(drawn):
    calibrated = drawn[2].apply(sf.ControllerConfig.see_paper())
    ours = np.array([clamped_errors(calibrated, sp) for sp in SETPOINTS_N])
    paper = np.array([clamped_errors(sf.ControllerConfig.see_paper(), sp) for sp in SETPOINTS_N])
    assert np.all(ours <= 0.6), f"calibrated per-axis errors (N):\n{ours}"
    assert paper.max() > 0.6, f"paper config per-axis errors (N):\n{paper}"
    assert paper.mean() > 2 * ours.mean(), f"paper {paper.mean():.2f} vs ours {ours.mean():.2f} N"


# ------------------------------------------------------------------ the Calibration object


def test_toml_round_trip_is_exact(drawn, tmp_path):
    c = drawn[2]
    back = cal.Calibration.from_toml(c.to_toml(tmp_path / "c.toml"))
    assert back == c
    for key in ("k_v", "p0", "d_v", "h", "offset_in_kpa", "slope_out"):
        assert np.array_equal(getattr(back, key), getattr(c, key)), key
    assert back.a == c.a and back.metadata == c.metadata
    cfg = sf.ControllerConfig.see_paper()
    assert back.apply(cfg) == c.apply(cfg)


def test_a_file_with_one_play_compliance_gives_it_to_every_actuator(drawn, tmp_path):
    """Files written before each actuator had its own c_i hold one value; it loads for all.
    A list of the wrong length is refused naming the field."""
    c = drawn[2]
    text = c.to_toml(tmp_path / "c.toml").read_text()
    line = next(x for x in text.splitlines() if x.startswith("hysteresis_compliance_ml_kpa"))
    old = tmp_path / "old.toml"
    old.write_text(text.replace(line, "hysteresis_compliance_ml_kpa = 0.0008"))
    back = cal.Calibration.from_toml(old)
    assert back.hysteresis_compliance_ml_kpa.tolist() == [0.0008] * 3
    assert back.apply(sf.ControllerConfig.see_paper()).hysteresis_compliance_ml_kpa == [0.0008] * 3
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(line, "hysteresis_compliance_ml_kpa = [0.0008, 0.0009]"))
    with pytest.raises(sf.ConfigError) as e:
        cal.Calibration.from_toml(bad)
    assert e.value.field == "hysteresis_compliance_ml_kpa", e.value


def test_apply_sets_the_fitted_fields_and_nothing_else(drawn):
    c = drawn[2]
    paper = sf.ControllerConfig.see_paper()
    out = c.apply(paper)
    np.testing.assert_array_equal(out.k_v, c.k_v)
    np.testing.assert_array_equal(out.h, c.h)
    assert out.a == c.a and out.g_p == paper.g_p and out.rate_hz == paper.rate_hz
    assert paper == sf.ControllerConfig.see_paper(), "apply changed its argument"
    with pytest.raises(sf.ConfigError) as e:
        c.apply(sf.ControllerConfig.sfa_paper())
    assert e.value.field == "calibration"


def test_the_sweep_spans_the_actuator_space_not_the_diagonal(drawn):
    v = drawn[2].fits["sweep"].volume_ml
    assert np.std(v[:, 0] - v[:, 1]) > 0.2 and np.std(v[:, 1] - v[:, 2]) > 0.2
    assert v.min() < 2.6 and v.max() > 3.9


def test_a_sweep_to_the_full_syringe_still_approaches_every_pose_from_both_sides():
    """A pose within 0.1 ml of the pumps' 5 ml could only be approached from below: its
    pressure would carry the hysteresis (and the relaxation of a move up) into the free P(V).
    The sweep keeps its poses inside, so each shows the hysteresis as the gap between its two
    approaches; the default SFA's is about 3 kPa. (Ten strata over 4-5 ml: before, the top
    one was 4.9-5 ml, where the approach from above was clipped to 5 ml.)"""
    with sf.Controller(sf.ControllerConfig.sfa_paper(), sf.SimPlant.sfa(seed=1)) as ctl:
        sweep = cal.volume_sweep(ctl, points=10, volume_range_ml=(4.0, 5.0), settle_s=3.0)
        assert sweep.volume_ml.max() <= 4.9 + 0.01
        assert np.all(sweep.hysteresis_kpa > 1.0), sweep.hysteresis_kpa.ravel()
        with pytest.raises(sf.ConfigError) as e:
            cal.volume_sweep(ctl, points=10, volume_range_ml=(4.95, 5.0))
        assert e.value.field == "volume_range_ml" and "both sides" in str(e.value)


# ------------------------------------------------------------------ fits on synthetic data

K_TRUE = np.array([[40.0, 2.0, 1.0], [1.5, 45.0, 1.2], [0.5, 1.0, 42.0]])
P0_TRUE = np.array([3.0, -2.0, 5.0])


def synthetic_sweep(points=30, seed=0, noise_kpa=0.0):
    rng = np.random.default_rng(seed)
    v = rng.uniform(2.5, 4.0, size=(points, 3))
    return v, v @ K_TRUE.T + P0_TRUE + noise_kpa * rng.standard_normal((points, 3))


def test_fit_stiffness_recovers_a_known_matrix():
    v, p = synthetic_sweep()
    fit = cal.fit_stiffness(v, p)
    np.testing.assert_allclose(fit.k_v, K_TRUE, atol=1e-9)
    np.testing.assert_allclose(fit.p0, P0_TRUE, atol=1e-9)
    assert fit.samples == 30 and fit.rms_kpa < 1e-9 and fit.r2 == pytest.approx(1.0)


@pytest.mark.parametrize(
    "make, rule",
    [
        (lambda v, p: (v[:4], p[:4]), "too few samples"),
        (lambda v, p: (np.full_like(v, 3.0), p), "all volumes of actuator 0 are equal"),
        (lambda v, p: (np.repeat(v[:, :1], 3, axis=1), p), "rank-deficient"),
        (lambda v, p: (np.where(np.eye(30, 3, dtype=bool), np.nan, v), p), "finite"),
    ],
    ids=["few", "equal", "diagonal-only", "nan"],
)
def test_fit_stiffness_refuses_degenerate_volumes(make, rule):
    v, p = make(*synthetic_sweep())
    with pytest.raises(sf.ConfigError) as e:
        cal.fit_stiffness(v, p)
    assert e.value.field == "volume_ml" and rule in e.value.rule


def test_fit_stiffness_refuses_mismatched_pressure():
    v, p = synthetic_sweep()
    with pytest.raises(sf.ConfigError) as e:
        cal.fit_stiffness(v, p[:-1])
    assert e.value.field == "pressure_kpa"


def paper_damping(q):
    """The paper's piecewise damping law (kPa), q in ml/s."""
    return np.where(q > 0.1, 1.66 * q + 13.10, np.where(q > 0, 13.1, 3.00 * q - 16.82))


def synthetic_runs(flows=(0.5, 1.0, 2.0, 3.0, 4.0, 5.0)):
    runs = []
    for q in flows:
        for sign in (1, -1):
            v = 2.5 + np.linspace(0, 2.0, 100) if sign > 0 else 4.5 - np.linspace(0, 2.0, 100)
            flow = np.full(100, sign * q)
            p = 44.0 * v + 5.0 + paper_damping(flow)
            p[:30] += 20.0  # a start transient, inside the discarded half
            runs.append({"flow_ml_s": flow, "volume_ml": v, "pressure_kpa": p})
    return runs


def test_fit_damping_recovers_the_paper_law():
    fit = cal.fit_damping(synthetic_runs(), [[44.0]], [5.0])
    assert fit.offset_in_kpa[0] == pytest.approx(13.10)
    assert fit.slope_in[0] == pytest.approx(1.66)
    assert fit.offset_out_kpa[0] == pytest.approx(16.82)
    assert fit.slope_out[0] == pytest.approx(3.00)
    assert fit.piecewise_rms_kpa < 1e-9 and fit.runs == 12
    q = fit.flow_ml_s[:, 0]
    assert fit.d_v[0, 0] == pytest.approx(q @ paper_damping(q) / (q @ q))
    np.testing.assert_allclose(
        fit.piecewise_kpa([2.0, 0.05, -0.05, -2.0])[:, 0], [16.42, 13.10, -16.82, -22.82]
    )


def test_fit_damping_reads_the_stop_when_given_the_rest_pressure():
    """A stiffness under way above K_V (unrelaxed stress) and a hysteresis offset: the rest
    pressure after the run takes both out."""
    runs = []
    for run in synthetic_runs():
        v, q = run["volume_ml"], run["flow_ml_s"]
        v_stop = v[-1]
        static = 44.0 * v + 5.0 + 3.0 * np.sign(q) + 2.0 * (v - v_stop)  # 2 kPa/ml unrelaxed
        p = static + paper_damping(q)
        rest = 44.0 * v_stop + 5.0 + 3.0 * np.sign(q[0])
        runs.append(cal.FlowRun(q, v, p, np.array([rest]), np.array([v_stop])))
    fit = cal.fit_damping(runs, [[44.0]], [5.0])
    assert fit.offset_in_kpa[0] == pytest.approx(13.10)
    assert fit.offset_out_kpa[0] == pytest.approx(16.82)
    naive = cal.fit_damping(
        [{k: getattr(r, k) for k in ("flow_ml_s", "volume_ml", "pressure_kpa")} for r in runs],
        [[44.0]],
        [5.0],
    )
    assert naive.offset_in_kpa[0] > 14.0, "without the rest data hysteresis adds to the offset"


def test_fit_damping_refuses_too_few_runs_or_flows():
    runs = synthetic_runs()
    with pytest.raises(sf.ConfigError) as e:
        cal.fit_damping(runs[:2], [[44.0]], [5.0])
    assert e.value.field == "runs" and "too few runs" in e.value.rule
    with pytest.raises(sf.ConfigError) as e:
        cal.fit_damping(synthetic_runs(flows=(2.0, 2.0, 2.0)), [[44.0]], [5.0])
    assert e.value.field == "runs" and "distinct flow" in e.value.rule
    short = [
        dict(
            r,
            flow_ml_s=r["flow_ml_s"][:2],
            volume_ml=r["volume_ml"][:2],
            pressure_kpa=r["pressure_kpa"][:2],
        )
        for r in runs
    ]
    with pytest.raises(sf.ConfigError) as e:
        cal.fit_damping(short, [[44.0]], [5.0])
    assert e.value.field == "runs[0]"


def transmission(v):
    """Nonlinear below 2.5 ml like the paper's SFA, 1/48.5 N/kPa above."""
    return (1 / 48.5) * (1.0 - 0.4 * np.clip(2.5 - v, 0.0, None))


def test_fit_transmission_finds_a_and_the_linear_range():
    v = np.repeat(np.arange(1.0, 5.01, 0.5), 3)
    f = np.tile([2.0, 4.0, 6.0], len(v) // 3)
    fit = cal.fit_transmission(f / transmission(v), f, v)
    assert fit.a == pytest.approx(1 / 48.5)
    assert fit.kpa_per_n == pytest.approx(48.5)
    lo, hi = fit.volume_range_ml
    assert lo == 2.5 and hi == 5.0  # 2.0 ml is 20 % off
    assert fit.samples == int(((v >= lo) & (v <= hi)).sum())


def test_fit_transmission_refuses_data_without_loads():
    v = np.linspace(2.5, 4.0, 10)
    with pytest.raises(sf.ConfigError) as e:
        cal.fit_transmission(np.zeros(10), np.ones(10), v)
    assert e.value.field == "p_ext_kpa"
    with pytest.raises(sf.ConfigError) as e:
        cal.fit_transmission(np.ones(2), np.ones(2), v[:2])
    assert e.value.field == "p_ext_kpa" and "too few" in e.value.rule
    with pytest.raises(sf.ConfigError) as e:
        cal.fit_transmission(np.ones(10), np.ones(9), v)
    assert e.value.field == "force_ref_n"


def test_fit_mapping_recovers_h_and_refuses_loads_in_one_direction():
    h = cal.h_from_geometry([0, 120, 240], 30)
    rng = np.random.default_rng(1)
    f_act = rng.uniform(-2, 4, size=(20, 3))
    fit = cal.fit_mapping(f_act, f_act @ h.T)
    np.testing.assert_allclose(fit.h, h, atol=1e-12)
    z_only = np.outer(rng.uniform(1, 6, 20), [1.0, 1.0, 1.0])
    with pytest.raises(sf.ConfigError) as e:
        cal.fit_mapping(z_only, z_only @ h.T)
    assert e.value.field == "force_act_n" and "rank-deficient" in e.value.rule


def test_h_from_geometry_matches_the_paper_config():
    np.testing.assert_allclose(
        cal.h_from_geometry([0, 120, 240], 30), sf.ControllerConfig.see_paper().h, atol=1e-12
    )
    np.testing.assert_allclose(cal.h_from_geometry([0], [0], axes="z"), [[1.0]])
    with pytest.raises(sf.ConfigError) as e:
        cal.h_from_geometry([0, 120, 240], 95)
    assert e.value.field == "incline_deg"


# ------------------------------------------------------------------ the command line


@pytest.mark.slow
def test_cli_calibrate_writes_a_file_demo_uses(tmp_path, capsys):
    out = tmp_path / "sfa.toml"
    assert main(["calibrate", "--plant", "sim-sfa", "--out", str(out), "--quiet"]) == 0
    c = cal.Calibration.from_toml(out)
    assert c.n == 1 and c.metadata["plant"].startswith("SimPlant.sfa(seed=1")
    assert main(["demo", "--plant", "sim-sfa", "--calibration", str(out), "--hold-s", "3"]) == 0
    text = capsys.readouterr().out
    assert f"calibration {out} applied" in text and "Table II" in text
    # A calibration for another robot is refused with a clear message.
    assert main(["demo", "--plant", "sim-see", "--calibration", str(out)]) == 2
    assert "n = 1 actuators" in capsys.readouterr().err


def test_cli_calibrate_on_a_missing_port_says_so(tmp_path, capsys):
    assert main(["calibrate", "--plant", "/dev/ttyUSB7", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "/dev/ttyUSB7" in err and "softforce calibrate" in err
    assert not (tmp_path / "x").exists()


def test_calibration_is_reachable_as_the_readme_says():
    """The README calls softforce.calibration.calibrate(ctl) after `import softforce`."""
    import softforce

    assert callable(softforce.calibration.calibrate)
    assert softforce.calibration.Calibration is not None


def test_a_free_pv_table_that_dips_becomes_the_nearest_that_rises():
    """``fits.rising_residual``: a table whose free P(V) = K_V V + residual falls between two
    knots is moved least (pool adjacent violators) to one that rises by at least the minimum
    rise per knot; a rising table is unchanged."""
    from softforce.calibration.fits import MIN_KNOT_RISE_KPA, rising_residual

    k_v, step = 12.0, 0.5  # a soft actuator: 6 kPa per knot interval from K_V
    dipping = np.array([0.0, -7.19, -8.0, -6.0, -1.0])  # total: 0, -1.19, 4, 12, 23
    fixed = rising_residual(dipping, k_v, step)
    total = k_v * step * np.arange(5) + fixed
    assert np.all(np.diff(total) >= MIN_KNOT_RISE_KPA - 1e-12)
    assert np.array_equal(fixed[2:], dipping[2:]), "only the knots that broke the rule move"
    rising = np.array([0.0, -5.0, -9.0, -12.0, -14.0])  # total 0, 1, 3, 6, 10
    assert np.array_equal(rising_residual(rising, k_v, step), rising)
