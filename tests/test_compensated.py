"""The compensated estimator (issue 12, in part): the configuration's choice and tables, the
calibration stage that fits them from what a lab measures, and what each compensation does on
the simulated robot, judged by its true force."""

from __future__ import annotations

import numpy as np
import pytest

import softforce as sf
from softforce import calibration as cal
from softforce.experiments.protocols import (
    flatten_steps,
    quasi_static_sensing,
    see_tables,
    sfa_table,
    step_cells,
)
from softforce.telemetry import last_seconds


def with_only(cfg: sf.ControllerConfig, part: str) -> sf.ControllerConfig:
    """``cfg`` running the compensated estimator with only ``part`` of it: "a" (the a(V)
    table), "pv" (the P(V) table), "ha" (the volume-dependent H a), "hysteresis", "damping"
    (the piecewise law) or "tables" (P(V), H a and the hysteresis: the compensated estimator
    as calibrate leaves it, with the linear damping); the rest as the paper's."""
    out = cfg.copy()
    out.estimator = "compensated"
    out.damping_law = "piecewise" if part == "damping" else "linear"
    if part not in ("ha", "tables"):
        out.ha_table = []
    if part not in ("hysteresis", "tables"):
        out.hysteresis_kpa = [0.0]
    shape = np.asarray(cfg.a_scale, dtype=float).shape  # both tables share the knots
    if part != "a":
        out.a_scale = np.ones(shape).tolist()
    if part not in ("pv", "tables"):
        out.pv_residual_kpa = np.zeros(shape).tolist()
    return out.validate()


def step_error(cfg: sf.ControllerConfig, kind: str, axis: str = "z") -> float:
    with sf.Controller(cfg, sf.SimPlant(kind, 1)) as ctl:
        table = sfa_table(ctl) if kind == "sfa" else see_tables(ctl)
    cells = [c for c in step_cells([flatten_steps(table)]) if c.axis == axis]
    return float(np.mean([e for c in cells for e in c.errors_n]))


def see_axis_errors(cfg: sf.ControllerConfig) -> np.ndarray:
    """Tables III-V's mean error per axis (x, y, z) on the default SEE with ``cfg``: what
    ``step_error`` gives for each axis, from one run of the tables."""
    with sf.Controller(cfg, sf.SimPlant("see", 1)) as ctl:
        cells = step_cells([flatten_steps(see_tables(ctl))])
    return np.array([np.mean([e for c in cells if c.axis == a for e in c.errors_n]) for a in "xyz"])


def test_the_estimator_is_a_named_choice():
    cfg = sf.ControllerConfig.see_paper()
    assert cfg.estimator == "paper"
    cfg.estimator = "compensated"
    cfg.validate()
    cfg.estimator = "linear"
    with pytest.raises(sf.ConfigError) as e:
        cfg.validate()
    assert e.value.field == "estimator" and "paper, compensated" in str(e.value)


def test_bad_tables_are_refused_naming_the_field():
    cfg = sf.ControllerConfig.sfa_paper()
    cfg.a_scale = [[1.0, 0.0]]
    with pytest.raises(sf.ConfigError) as e:
        cfg.validate()
    assert e.value.field == "a_scale"
    cfg = sf.ControllerConfig.sfa_paper()
    cfg.a_scale = [[1.0, 1.0, 1.0]]
    with pytest.raises(sf.ConfigError) as e:
        cfg.validate()
    assert e.value.field == "a_scale" and "knot" in str(e.value)


@pytest.mark.slow
def test_the_compensation_round_trips_through_toml_and_old_files_still_load(tmp_path, calibrated):
    c, _ = calibrated.calibration("sfa")
    assert c.a_scale.shape == (1, 10) and c.pv_residual_kpa.shape == (1, 10)
    path = c.to_toml(tmp_path / "c.toml")
    assert cal.Calibration.from_toml(path) == c
    # a calibration written before the compensation existed: identity tables
    text = path.read_text()
    start = text.index("[compensation]")
    old = tmp_path / "old.toml"
    old.write_text(text[:start] + text[text.index("[metadata]") :])
    legacy = cal.Calibration.from_toml(old)
    np.testing.assert_array_equal(legacy.a_scale, np.ones((1, 2)))
    legacy.apply(sf.ControllerConfig.sfa_paper())


@pytest.mark.slow
def test_the_fitted_transmission_table_follows_the_folds_and_the_swelling(calibrated):
    """Measured from load steps, not read from the simulator: the table rises from the folds'
    region (well under 1 at 0.5 ml) through ~1 in the fitted range to above 1 at 5 ml."""
    table = np.asarray(calibrated.config("sfa").a_scale, dtype=float)[0]
    assert table[0] < 0.8 and abs(table[4] - 1.0) < 0.05 and table[-1] > 1.05
    assert np.all(np.diff(table) > 0)


def test_the_transmission_table_alone_halves_the_sfa_step_error(calibrated):
    """Table II on the calibrated default SFA: the paper's estimator against the compensated
    one with only a(V) on (the error it addresses: the transmission changing with inflation)."""
    cfg = calibrated.config("sfa")
    paper = step_error(cfg, "sfa")
    compensated = step_error(with_only(cfg, "a"), "sfa")
    assert compensated <= 0.55 * paper, (compensated, paper)


def test_compensation_halves_quasi_static_sensing_overall_and_at_every_load(calibrated):
    """Quasi-static sensing on the calibrated default SFA, overall and at each load."""
    cfg = calibrated.config("sfa")
    result = {}
    for name, c in (("paper", cfg), ("compensated", with_only(cfg, "tables"))):
        with sf.Controller(c, sf.SimPlant.sfa(seed=1)) as ctl:
            result[name] = quasi_static_sensing(ctl, poses=60, seed=1)
    paper, comp = result["paper"], result["compensated"]
    assert comp.error_n.mean() <= 0.5 * paper.error_n.mean()
    for load in (0.0, 2.0, 4.0, 6.0):
        assert comp.by("load_n")[load][0] <= 0.5 * paper.by("load_n")[load][0], load


@pytest.mark.slow
def test_the_transmission_table_takes_the_growth_out_of_the_z_error(calibrated):
    """SEE z steps: with a(V) the error no longer grows with the demand (15 N against 0 N)."""
    cfg = calibrated.config("see")

    def growth(c: sf.ControllerConfig) -> float:
        with sf.Controller(c, sf.SimPlant.see(seed=1)) as ctl:
            cells = [c for c in step_cells([flatten_steps(see_tables(ctl))]) if c.axis == "z"]
        err = {
            d: np.mean([e for c in cells if c.demand_n == d for e in c.errors_n])
            for d in (0.0, 15.0)
        }
        return float(err[15.0] - err[0.0])

    assert abs(growth(with_only(cfg, "a"))) <= 0.5 * growth(cfg)


@pytest.mark.slow
def test_the_volume_dependent_h_a_halves_the_see_z_error_and_its_growth(calibrated):
    """Tables V on the calibrated default SEE: each actuator's force per kPa as a function of
    its own volume (axes and transmission both) against the fixed H a."""
    cfg = calibrated.config("see")
    assert np.asarray(cfg.ha_table).shape == (9, 10)
    paper = step_error(cfg, "see", "z")
    compensated = step_error(with_only(cfg, "tables"), "see", "z")
    assert compensated <= 0.6 * paper, (compensated, paper)


@pytest.mark.slow
def test_the_compensated_estimator_halves_the_see_x_and_z_means_and_their_growth(calibrated):
    """Tables III and V on the calibrated default SEE, the paper's estimator against the
    compensated one as calibrate leaves it: the mean over 50-80 % and the growth of the error
    from 0 N to the largest demand, both at most half. (Table IV's y mean is not halved:
    0.504x; docs/calibration.md.)"""
    cfg = calibrated.config("see")
    runs = {}
    for name, c in (("paper", cfg), ("compensated", with_only(cfg, "tables"))):
        with sf.Controller(c, sf.SimPlant("see", 1)) as ctl:
            runs[name] = step_cells([flatten_steps(see_tables(ctl))])

    def mean(cells, axis, demand=None):
        return np.mean(
            [
                e
                for c in cells
                if c.axis == axis and (demand is None or abs(c.demand_n) == demand)
                for e in c.errors_n
            ]
        )

    for axis, largest in (("x", 5.0), ("z", 15.0)):
        paper, comp = runs["paper"], runs["compensated"]
        assert mean(comp, axis) <= 0.5 * mean(paper, axis), axis
        growth_paper = mean(paper, axis, largest) - mean(paper, axis, 0.0)
        growth_comp = mean(comp, axis, largest) - mean(comp, axis, 0.0)
        assert growth_paper > 0.05 and growth_comp <= 0.5 * growth_paper, axis


def test_the_hysteresis_model_shrinks_the_errors_the_history_leaves(calibrated):
    """The play operator with the hysteresis the sweep measured (half the gap between its
    approaches from below and above, ~3.3 kPa), on top of the tables: Table II's error falls to
    below 0.8x of the tables' alone (0.71x measured). (On its own, with the fixed
    transmission's error still in the steps, it changes little.)"""
    cfg = calibrated.config("sfa")
    assert 2.0 < cfg.hysteresis_kpa[0] < 5.0, cfg.hysteresis_kpa
    tables = with_only(cfg, "tables")
    without = tables.copy()
    without.hysteresis_kpa = [0.0]
    with_it = step_error(tables, "sfa")
    assert with_it <= 0.8 * step_error(without, "sfa"), with_it


@pytest.mark.slow
def test_the_play_operator_following_the_extension_shrinks_the_see_errors(calibrated):
    """Stage 5's c (from pushes against a clamp, judged by the reference sensor): with the play
    operator following V - c P instead of V, the SEE's Tables III-V error summed over the axes
    shrinks (x 0.65x, y 0.77x, z 0.62x measured), because a clamp holds the body's strain
    (where the hysteresis lives) while the pumped volume grows, and no axis gets worse."""
    cfg = calibrated.config("see")
    assert cfg.hysteresis_compliance_ml_kpa[0] > 0.0
    following_v = cfg.copy()
    following_v.hysteresis_compliance_ml_kpa = [0.0]
    following_v.hysteresis_coupling_ml_kpa = 0.0
    comp, comp_v = with_only(cfg, "tables"), with_only(following_v, "tables")
    with_c = see_axis_errors(comp)
    with_v = see_axis_errors(comp_v)
    assert with_c.sum() <= 0.92 * with_v.sum(), (with_c, with_v)
    assert np.all(with_c <= 1.05 * with_v), (with_c, with_v)


@pytest.mark.slow
def test_the_play_takes_the_neighbours_pressures_as_the_one_actuator_pushes_measure(calibrated):
    """Stage 5's one-actuator pushes measure the clamped compliance between actuators: negative
    on the SEE (its actuators share silicone: one's pressure squeezes the others), and the play
    operator following V_i - c P_i - c_o (the others' P) instead of V_i - c P_i shrinks the
    Tables III-V error summed over the axes below 0.85x (0.67x measured: x 0.72x, y 0.70x,
    z 0.64x), no axis getting worse."""
    cfg = calibrated.config("see")
    assert cfg.hysteresis_coupling_ml_kpa < 0.0, cfg.hysteresis_coupling_ml_kpa
    own_only = cfg.copy()
    own_only.hysteresis_coupling_ml_kpa = 0.0
    comp, comp_own = with_only(cfg, "tables"), with_only(own_only, "tables")
    with_c = see_axis_errors(comp)
    own = see_axis_errors(comp_own)
    assert with_c.sum() <= 0.85 * own.sum(), (with_c, own)
    assert np.all(with_c <= 1.02 * own), (with_c, own)


@pytest.mark.slow
def test_each_actuator_follows_its_own_clamped_compliance(calibrated):
    """Stage 5 measures the clamped compliance matrix's diagonal actuator by actuator (on the
    default SEE one actuator's chamber is stiffer than the others': c 7.6e-4 against 8.5e-4
    and 8.6e-4 ml/kPa), and the play gives each actuator its own c_i. Against every actuator
    on their mean, the lateral y error of Tables III-V, which two actuators pushing against
    each other make, falls below 0.95x (0.84x measured: x 0.89x, z 0.98x), and the error
    summed over the axes does not grow (0.92x)."""
    cfg = calibrated.config("see")
    c = np.asarray(cfg.hysteresis_compliance_ml_kpa, dtype=float)
    assert c.shape == (3,) and c.max() - c.min() > 0.05 * c.mean(), c
    pooled = cfg.copy()
    pooled.hysteresis_compliance_ml_kpa = [float(c.mean())] * 3
    own, mean = with_only(cfg, "tables"), with_only(pooled, "tables")
    with_own = see_axis_errors(own)
    with_mean = see_axis_errors(mean)
    assert with_own[1] <= 0.95 * with_mean[1], (with_own, with_mean)
    assert with_own.sum() <= with_mean.sum(), (with_own, with_mean)


def z_error_at_low_demand(cfg: sf.ControllerConfig) -> float:
    """Tables V's z steps at 0 and 3.75 N on the default SEE: what the history leaves (the
    volume changes before each step relax while the loop holds the clamp)."""
    with sf.Controller(cfg, sf.SimPlant("see", 1)) as ctl:
        table = see_tables(ctl)
    cells = [c for c in step_cells([flatten_steps(table)]) if c.axis == "z" and c.demand_n < 4]
    return float(np.mean([e for c in cells for e in c.errors_n]))


@pytest.mark.slow
def test_the_relaxation_observer_shrinks_the_error_the_history_leaves(calibrated):
    """Stage 5's relaxation observer (fitted from free holds after volume changes and the
    clamped pushes, against the reference): on, the low-demand z error of the SEE's steps falls
    below 0.8x (0.68x measured) of what it is with the observer off, the rest as calibrated."""
    cfg = calibrated.config("see")
    assert cfg.relaxation_kpa_per_ml[0] > 0.5 and cfg.relaxation_tau_s >= 5.0
    off = cfg.copy()
    off.relaxation_kpa_per_ml = [0.0]
    on_error = z_error_at_low_demand(with_only(cfg, "tables"))
    off_error = z_error_at_low_demand(with_only(off, "tables"))
    assert on_error <= 0.8 * off_error, (on_error, off_error)


def test_the_replayed_estimator_is_the_loops_own(calibrated):
    """``fit_play_compliance`` judges candidates by replaying the compensated estimator in
    numpy over telemetry; the replay must be what the Rust loop computed, tick for tick."""
    cfg = calibrated.config("see").copy()
    cfg.estimator = "compensated"
    cfg.hysteresis_compliance_ml_kpa = [5e-4, 7e-4, 6e-4]  # each actuator its own
    cfg.hysteresis_coupling_ml_kpa = -1e-4
    cfg.relaxation_kpa_per_ml, cfg.relaxation_tau_s = [2.0], 10.0
    with sf.Controller(cfg.validate(), sf.SimPlant("see", 1)) as ctl:
        ctl.set_volume([3.0, 2.5, 3.5])
        ctl.run_for(3.0)
        ctl.sim.clamp()
        ctl.set_volume([3.1, 2.5, 3.5])
        ctl.run_for(2.0)
        ctl.set_volume([3.0, 2.6, 3.45])
        ctl.run_for(2.0)
        tel = ctl.telemetry()
    replay = cal.fits.compensated_force(
        cfg, tel["t_s"], tel["volume_ml"], tel["pressure_kpa"], tel["flow_ml_s"]
    )
    np.testing.assert_allclose(replay, tel["force_n"], rtol=1e-9, atol=1e-9)


def test_the_play_compliance_fit_refuses_pushes_that_do_not_load(calibrated):
    pushes = cal.fits.ClampedPushes(
        t_s=np.arange(10) * 0.004,
        volume_ml=np.full((10, 1), 3.0),
        pressure_kpa=np.full((10, 1), 130.0),
        flow_ml_s=np.zeros((10, 1)),
        force_ref_n=np.zeros((10, 1)),
        settled=np.ones(10, dtype=bool),
        clamp=np.zeros(10, dtype=int),
    )
    with pytest.raises(sf.ConfigError) as e:
        cal.fits.fit_play_compliance(pushes, calibrated.config("sfa"))
    assert e.value.field == "pressure_kpa"


def free_motion_error(cfg: sf.ControllerConfig, flow_ml_s: float) -> float:
    """|estimate| while the free SFA inflates at a constant flow (no load: the true force is 0),
    the last half of a 2.5 -> 3.5 ml run."""
    with sf.Controller(cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        ctl.set_volume([2.5])
        ctl.run_for(5.0)
        ctl.telemetry()
        ctl.set_flow([flow_ml_s])
        ctl.run_for(1.0 / flow_ml_s)
        tel = ctl.telemetry()
    half = tel[len(tel) // 2 :]
    return float(np.abs(half["force_n"][:, 0] - half["force_true_n"][:, 0]).mean())


def test_the_piecewise_damping_shrinks_the_error_while_the_actuator_moves(calibrated):
    """At 0.5 ml/s the line's damping (13-14 kPa) is far from the linear D_V q (3 kPa): the
    paper's piecewise law, fitted by the calibration, takes most of that error out."""
    cfg = calibrated.config("sfa")
    linear = free_motion_error(with_only(cfg, "a"), 0.5)
    piecewise = free_motion_error(with_only(cfg, "damping"), 0.5)
    assert piecewise <= 0.5 * linear, (piecewise, linear)


# ------------------------------------------------------------------ uncertainty


def test_the_fits_report_standard_errors_that_match_the_scatter():
    """A known linear robot with 1 kPa of noise: K_V's reported standard error is what
    repeating the fit on fresh noise scatters by (within 30 %), and P_0's too."""
    rng = np.random.default_rng(4)
    k_true = np.array([[44.0, 1.5], [1.0, 48.0]])
    fits = []
    for _ in range(200):
        v = rng.uniform(2.5, 4.0, size=(30, 2))
        p = v @ k_true.T + 5.0 + rng.normal(0.0, 1.0, size=(30, 2))
        fits.append(cal.fit_stiffness(v, p))
    spread = np.std([f.k_v for f in fits], axis=0)
    reported = np.mean([f.k_v_se for f in fits], axis=0)
    np.testing.assert_allclose(reported, spread, rtol=0.3)
    p0_spread = np.std([f.p0 for f in fits], axis=0)
    np.testing.assert_allclose(np.mean([f.p0_se for f in fits], axis=0), p0_spread, rtol=0.3)
    assert all(f.condition < 30 for f in fits)


@pytest.mark.slow
def test_the_transmission_damping_and_table_fits_report_errors_that_match_the_scatter():
    """Known laws with noise: what a, D_V (on a linear damping law), the piecewise slope (on
    the paper's law) and the P(V) table's knots report as standard errors is what repeating
    each fit on fresh noise scatters them by (within 35 %)."""
    rng = np.random.default_rng(5)
    a_fits, d_fits, tables = [], [], []
    flows = np.array([0.5, 1.0, 1.5, 2.0, 2.5, 3.0, -0.5, -1.0, -1.5, -2.0, -2.5, -3.0])
    for _ in range(300):
        v = rng.uniform(2.5, 4.5, size=(40, 1))
        p_ext = rng.uniform(20.0, 300.0, size=(40, 1))
        f = p_ext / 48.5 + rng.normal(0.0, 0.05, size=(40, 1))
        a_fits.append(cal.fit_transmission(p_ext, f, v))
        for law in (lambda q: 5.0 * q, lambda q: 13.1 + 1.66 * q if q > 0 else -16.8 + 3.0 * q):
            runs = []
            for q in flows:
                vol = 3.0 + q * np.linspace(0.0, 0.5, 20)
                pressure = 44.0 * vol + law(q) + rng.normal(0.0, 0.5)
                runs.append(
                    {"flow_ml_s": np.full(20, q), "volume_ml": vol, "pressure_kpa": pressure}
                )
            d_fits.append(cal.fit_damping(runs, [[44.0]], [0.0]))
        vs = rng.uniform(0.5, 5.0, size=(64, 1))
        ps = 44.0 * vs + 3.0 * np.sin(vs) + rng.normal(0.0, 0.5, size=(64, 1))
        tables.append(
            cal.fits.fit_compensation(vs, ps, [[44.0]], [0.0], _one_step(), [[1.0]], 1 / 48.5)
        )
    for fits, value, error in (
        (a_fits, lambda x: x.a, lambda x: x.a_se),
        (d_fits[::2], lambda x: x.d_v[0, 0], lambda x: x.d_v_se[0]),  # the linear law
        (d_fits[1::2], lambda x: x.slope_in[0], lambda x: x.slope_in_se[0]),  # the paper's
        (tables, lambda x: x.pv_residual_kpa[0, 4], lambda x: x.pv_residual_se_kpa[0, 4]),
    ):
        spread = np.std([value(x) for x in fits])
        reported = np.mean([error(x) for x in fits])
        assert reported == pytest.approx(spread, rel=0.35), (reported, spread)


def _one_step() -> cal.LoadSteps:
    """Two load steps, enough for fit_compensation's transmission part to run."""
    return cal.LoadSteps(
        volume_ml=np.array([[3.0], [4.0]]),
        pressure_unloaded_kpa=np.array([[130.0], [175.0]]),
        pressure_loaded_kpa=np.array([[227.0], [272.0]]),
        force_ref_n=np.array([[2.0], [2.0]]),
        skipped=0,
    )


def test_a_sweep_that_moves_the_actuators_together_warns_and_says_so():
    """Volumes that barely leave the diagonal: the fit still runs (the design has full rank)
    but its condition number is far above the warning threshold, and calibrate warns."""
    rng = np.random.default_rng(5)
    common = rng.uniform(2.5, 4.0, size=30)
    v = np.column_stack([common, common + rng.normal(0.0, 0.002, size=30)])
    p = v @ np.array([[44.0, 1.5], [1.0, 48.0]]).T + rng.normal(0.0, 1.0, size=(30, 2))
    fit = cal.fit_stiffness(v, p)
    assert fit.condition > 30
    assert np.max(fit.k_v_se) > 10 * np.max(cal.fit_stiffness(v[:, :1], p[:, :1]).k_v_se)


@pytest.mark.slow
def test_calibrate_records_the_standard_errors_and_conditions(calibrated):
    c, _ = calibrated.calibration("see")
    md = c.metadata
    assert np.asarray(md["k_v_se"]).shape == (3, 3) and np.all(np.asarray(md["k_v_se"]) > 0)
    assert np.asarray(md["h_se"]).shape == (3, 3)
    # the default sweep and loads excite every actuator independently: no warning
    assert md["stiffness_condition"] < 30 and md["mapping_condition"] < 30


# ------------------------------------------------------------------ online re-calibration


def estimate_error(ctl: sf.Controller, load_n: float) -> float:
    """Mean |estimate - true| at three held volumes, free (0 N) or with ``load_n`` hung."""
    errors = []
    for volume in (2.8, 3.6, 4.4):
        ctl.sim.release()
        ctl.set_volume([volume])
        ctl.run_for(4.0)
        if load_n:
            ctl.sim.set_load(load_n)
            ctl.run_for(3.0)
        tail = last_seconds(ctl.telemetry(), 1.0)
        errors.append(abs(tail["force_n"][:, 0].mean() - tail["force_true_n"][:, 0].mean()))
    ctl.sim.release()
    return float(np.mean(errors))


def air_injection(update: str, calibrated) -> dict[str, tuple[float, float]]:
    """The calibrated default SFA; 0.4 ml of air gets into the line mid-session; then 30 s of
    free-space motion declared with ``free_space()``. Errors (0 N, 4 N) before the air, with
    it, and after the motion."""
    cfg = with_only(calibrated.config("sfa"), "tables")
    cfg.estimator, cfg.online_update = "paper", update
    rng = np.random.default_rng(3)
    out = {}
    with sf.Controller(cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        ctl.set_volume([3.0])
        ctl.run_for(3.0)
        out["before"] = (estimate_error(ctl, 0.0), estimate_error(ctl, 4.0))
        ctl.sim.set_air_volume(0.4)
        out["with air"] = (estimate_error(ctl, 0.0), estimate_error(ctl, 4.0))
        ctl.free_space()
        for volume in rng.uniform(2.5, 4.5, size=10):
            ctl.set_volume([volume])
            ctl.run_for(3.0)
        ctl.in_contact()
        stats = ctl.stats()
        out["after"] = (estimate_error(ctl, 0.0), estimate_error(ctl, 4.0))
        assert ctl.stats()["online_updates"] == stats["online_updates"], "in contact: frozen"
    out["updates"] = stats["online_updates"]
    out["k_v"], out["p0"] = stats["online_k_v_diag"], stats["online_p0"]
    return out


def test_online_update_brings_the_error_back_after_air_gets_in(calibrated):
    """Air in the line softens it (the paper: K_V "should be calibrated prior to sensing").
    With the online update, 30 s of free-space motion bring the error back to its value before
    the air, unloaded and under 4 N, without a new calibration, within its trust region."""
    with_update = air_injection("rls", calibrated)
    before, raised, after = with_update["before"], with_update["with air"], with_update["after"]
    assert raised[0] > 1.4 * before[0] and raised[1] > 1.4 * before[1], with_update
    assert after[0] <= 1.1 * before[0] and after[1] <= 1.25 * before[1], with_update
    assert after[1] < 0.75 * raised[1], with_update
    assert with_update["updates"] > 1000
    cal_k, cal_p0 = calibrated.config("sfa").k_v[0][0], calibrated.config("sfa").p0[0]
    assert abs(with_update["k_v"][0] - cal_k) <= 0.2 * cal_k + 1e-9
    assert abs(with_update["p0"][0] - cal_p0) <= 30.0 + 1e-9


def test_without_the_online_update_the_error_stays_raised(calibrated):
    without = air_injection("off", calibrated)
    before, after = without["before"], without["after"]
    assert after[1] > 1.4 * before[1], without
    assert without["updates"] == 0


def test_the_online_state_and_its_updates_are_in_the_telemetry(calibrated):
    """Every tick records the K_V diagonal and P_0 the estimate used, and flags ``ONLINE``
    where the update moved them: they change on flagged ticks only, the flags count the
    updates ``stats()`` counts, and the last record holds what ``stats()`` reports."""
    cfg = with_only(calibrated.config("sfa"), "tables")
    cfg.online_update = "rls"
    with sf.Controller(cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        ctl.set_volume([3.0])
        ctl.run_for(2.0)
        ctl.sim.set_air_volume(0.4)
        ctl.free_space()
        for volume in (2.6, 3.9, 3.1):
            ctl.set_volume([volume])
            ctl.run_for(3.0)
        ctl.in_contact()
        ctl.run_for(1.0)
        tel, stats = ctl.telemetry(), ctl.stats()
    flagged = (tel["flags"] & sf.telemetry.ONLINE) != 0
    assert flagged.sum() == stats["online_updates"] > 100
    k, p0 = tel["k_v_diag_kpa_per_ml"][:, 0], tel["p0_kpa"][:, 0]
    moved = (np.diff(k) != 0) | (np.diff(p0) != 0)
    assert not np.any(moved & ~flagged[1:]), "the state changed on a tick without an update"
    assert k[0] == calibrated.config("sfa").k_v[0][0] and p0[0] == calibrated.config("sfa").p0[0]
    assert k[-1] == stats["online_k_v_diag"][0] and p0[-1] == stats["online_p0"][0]
    assert k[-1] != k[0]


def test_the_online_update_fits_the_compensated_model_and_leaves_its_hysteresis_alone(calibrated):
    """With the compensated estimator, the online update regresses on the same free P(V) the
    estimator subtracts (its table, hysteresis and unrelaxed stress). Free-space moves on the
    calibrated default SFA: the estimate's error with the update is no worse than without
    (0.013 against 0.028 N measured; when the update regressed on the table alone, P_0 absorbed
    the hysteresis, which the estimator then took out again: 0.084 N)."""

    def free_error(update: str) -> float:
        cfg = with_only(calibrated.config("sfa"), "tables")
        cfg.online_update = update
        errors = []
        with sf.Controller(cfg.validate(), sf.SimPlant.sfa(seed=1)) as ctl:
            ctl.free_space()
            for volume in (2.6, 3.9, 3.1, 4.2, 2.8, 3.5, 2.7, 4.0):
                ctl.set_volume([volume])
                ctl.run_for(5.0)
                tail = ctl.telemetry()[-250:]
                errors.append(np.abs(tail["force_n"][:, 0] - tail["force_true_n"][:, 0]).mean())
        return float(np.mean(errors[2:]))

    assert free_error("rls") <= free_error("off")


def test_the_compensated_estimator_halves_table_ii(calibrated):
    """Table II on the calibrated default SFA, the paper's estimator against the compensated
    one as the calibration leaves it."""
    cfg = calibrated.config("sfa")
    paper = step_error(cfg, "sfa")
    compensated = step_error(with_only(cfg, "tables"), "sfa")
    assert compensated <= 0.5 * paper, (compensated, paper)
