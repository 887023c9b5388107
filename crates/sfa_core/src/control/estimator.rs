//! Intrinsic force estimation (paper, Section II): from line pressure and pump volume to force.
//! Each step is a pure, allocation-free function writing into a caller's buffer.

use nalgebra::{DMatrix, DVector};

use crate::control::config::{each, CompensatedConfig, DampingLaw, LawConfig};

/// Row `row` of a knot table (or its only row) at volume `v_ml`: linear between the knots
/// `knot0_ml + k step_ml`, held at the end values beyond them.
pub fn table_at(table: &DMatrix<f64>, row: usize, knot0_ml: f64, step_ml: f64, v_ml: f64) -> f64 {
    let row = if table.nrows() == 1 { 0 } else { row };
    let last = table.ncols() - 1;
    let x = ((v_ml - knot0_ml) / step_ml).clamp(0.0, last as f64);
    let k = (x.floor() as usize).min(last - 1);
    let w = x - k as f64;
    table[(row, k)] * (1.0 - w) + table[(row, k + 1)] * w
}

/// P_ext = P - K_V V - D_V q - P_0, written into `out`.
///
///   P_ext  = P - K_V V - D_V dV/dt - P_0      (external pressure, kPa, actuator space)
pub fn external_pressure(
    pressure_kpa: &DVector<f64>,
    volume_ml: &DVector<f64>,
    flow_ml_s: &DVector<f64>,
    k_v: &DMatrix<f64>,
    d_v: &DMatrix<f64>,
    p0: &DVector<f64>,
    out: &mut DVector<f64>,
) {
    pressure_beyond_linear_law(pressure_kpa, volume_ml, k_v, p0, out);
    out.gemv(-1.0, d_v, flow_ml_s, 1.0);
}

/// P - K_V V - P_0 (the pressure the linear P-V law does not explain), written into `out`:
/// the part both estimators share before they take the damping out.
fn pressure_beyond_linear_law(
    pressure_kpa: &DVector<f64>,
    volume_ml: &DVector<f64>,
    k_v: &DMatrix<f64>,
    p0: &DVector<f64>,
    out: &mut DVector<f64>,
) {
    out.copy_from(pressure_kpa);
    out.gemv(-1.0, k_v, volume_ml, 1.0);
    out.axpy(-1.0, p0, 1.0);
}

/// f_act = a P_ext, written into `out`.
///
///   f_act  = a P_ext                           (actuator-space force, N)
pub fn actuator_force(p_ext_kpa: &DVector<f64>, a_n_per_kpa: f64, out: &mut DVector<f64>) {
    out.copy_from(p_ext_kpa);
    *out *= a_n_per_kpa;
}

/// f_cart = H f_act, written into `out`.
///
///   f_cart = H f_act                           (Cartesian force, N)
pub fn cartesian_force(h: &DMatrix<f64>, force_act_n: &DVector<f64>, out: &mut DVector<f64>) {
    out.gemv(1.0, h, force_act_n, 0.0);
}

/// The paper's piecewise line damping at flow q (kPa): `offset_in + slope_in q` while
/// inflating beyond the deadband, `-offset_out + slope_out q` while deflating beyond it, and a
/// straight ramp between the two ends inside it (the paper's law steps at zero flow, which
/// would make a loop chatter on noise).
pub fn piecewise_damping(
    q_ml_s: f64,
    offset_in_kpa: f64,
    slope_in: f64,
    offset_out_kpa: f64,
    slope_out: f64,
    deadband_ml_s: f64,
) -> f64 {
    if q_ml_s >= deadband_ml_s {
        offset_in_kpa + slope_in * q_ml_s
    } else if q_ml_s <= -deadband_ml_s {
        -offset_out_kpa + slope_out * q_ml_s
    } else if q_ml_s >= 0.0 {
        q_ml_s / deadband_ml_s * (offset_in_kpa + slope_in * deadband_ml_s)
    } else {
        -q_ml_s / deadband_ml_s * (-offset_out_kpa - slope_out * deadband_ml_s)
    }
}

/// A play operator's memory after volume `v_ml`: it follows the volume only once it is
/// `width_ml` away, so `(v - memory) / width` in [-1, 1] says which way the volume last moved.
pub fn play(memory_ml: f64, v_ml: f64, width_ml: f64) -> f64 {
    memory_ml.clamp(v_ml - width_ml, v_ml + width_ml)
}

/// What the hysteresis's play operator follows for actuator i: `V_i - c_i P_i - c_o sum_{j != i}
/// P_j` (ml), its extension in volume units (c the clamped compliance,
/// `hysteresis_compliance_ml_kpa`, and c_o its off-diagonal, `hysteresis_coupling_ml_kpa`).
/// Free, it moves with the volume; against a clamp, where the pumped volume only swells the
/// line and the chamber (and, through the shared silicone, the neighbours' pressures squeeze
/// it), it stays put, as the body's strain does.
pub fn play_input_ml(
    comp: &CompensatedConfig,
    i: usize,
    volume_ml: f64,
    pressure_kpa: &DVector<f64>,
) -> f64 {
    let others_kpa = pressure_kpa.sum() - pressure_kpa[i];
    volume_ml
        - each(&comp.hysteresis_compliance_ml_kpa, i) * pressure_kpa[i]
        - comp.hysteresis_coupling_ml_kpa * others_kpa
}

/// The stress-relaxation observer's state after a sample `dt_s` later: `memory` (the extension
/// the body has relaxed to, ml) follows `input_ml` (`play_input_ml`) with time constant
/// `tau_s`, exactly for an input held over the step.
pub fn relax(memory_ml: f64, input_ml: f64, dt_s: f64, tau_s: f64) -> f64 {
    memory_ml + (input_ml - memory_ml) * (1.0 - (-dt_s / tau_s).exp())
}

/// The compensated P_ext (see below), written into `out`. `play_ml` is each
/// actuator's play-operator memory (`play` of `play_input_ml`), for the hysteresis, and
/// `relaxed_ml` the relaxation observer's (`relax`).
///
/// The compensated estimator (`Estimator::Compensated`) keeps that structure (`external_pressure`,
/// `actuator_force`, `cartesian_force`) and adds what the paper's linear model leaves out, each
/// as a term calibration fits from what a lab measures:
///
///   P_ext_i = P_i - (K_V V)_i - P_0,i - R_i(V_i) - P_d,i(q_i)
///   f_act_i = a S_i(V_i) P_ext_i
///
/// with R (`pv_residual_kpa`) what the free P(V) has beyond the linear law and S (`a_scale`)
/// the transmission relative to `a`, both tables over volume knots (linear between them, held
/// beyond the ends), and P_d either D_V q (`damping_law = linear`) or the paper's piecewise
/// law (offset + slope per direction, ramping through zero inside a deadband). Where
/// `ha_table` has rows, `H a S_i(V_i)` is replaced by each actuator's force per kPa as a
/// function of its own volume: `f = sum_i G_i(V_i) P_ext_i` (the axes follow the volume too).
#[allow(clippy::too_many_arguments)] // the two sections, the sample, the memories, out
pub fn external_pressure_compensated(
    law: &LawConfig,
    comp: &CompensatedConfig,
    pressure_kpa: &DVector<f64>,
    volume_ml: &DVector<f64>,
    flow_ml_s: &DVector<f64>,
    play_ml: &DVector<f64>,
    relaxed_ml: &DVector<f64>,
    out: &mut DVector<f64>,
) {
    pressure_beyond_linear_law(pressure_kpa, volume_ml, &law.k_v, &law.p0, out);
    if comp.damping_law == DampingLaw::Linear {
        out.gemv(-1.0, &law.d_v, flow_ml_s, 1.0);
    }
    for i in 0..out.len() {
        let free =
            compensated_free_terms_kpa(comp, i, pressure_kpa, volume_ml, play_ml, relaxed_ml);
        let damping = match comp.damping_law {
            DampingLaw::Linear => 0.0, // D_V q, above
            DampingLaw::Piecewise => piecewise_damping(
                flow_ml_s[i],
                each(&comp.damping_offset_in_kpa, i),
                each(&comp.damping_slope_in, i),
                each(&comp.damping_offset_out_kpa, i),
                each(&comp.damping_slope_out, i),
                comp.damping_deadband_ml_s,
            ),
        };
        out[i] -= free + damping;
    }
}

/// What the compensated model's free P(V) of actuator i has beyond the linear law
/// K_V V + P_0, damping aside (kPa): the P(V) table, the hysteresis and the unrelaxed stress.
/// The estimator takes it out of P_ext; the online update takes it out of what it regresses
/// on, so the two fit one model.
pub fn compensated_free_terms_kpa(
    comp: &CompensatedConfig,
    i: usize,
    pressure_kpa: &DVector<f64>,
    volume_ml: &DVector<f64>,
    play_ml: &DVector<f64>,
    relaxed_ml: &DVector<f64>,
) -> f64 {
    let nonlinear = table_at(
        &comp.pv_residual_kpa,
        i,
        comp.comp_knot0_ml,
        comp.comp_knot_step_ml,
        volume_ml[i],
    );
    let input = play_input_ml(comp, i, volume_ml[i], pressure_kpa);
    let turn = (input - play_ml[i]) / comp.hysteresis_width_ml;
    let hysteresis = each(&comp.hysteresis_kpa, i) * turn;
    let unrelaxed = each(&comp.relaxation_kpa_per_ml, i) * (input - relaxed_ml[i]);
    nonlinear + hysteresis + unrelaxed
}

/// The compensated f_act = a(V) P_ext per actuator (see `external_pressure_compensated`),
/// written into `out`.
pub fn actuator_force_compensated(
    a_n_per_kpa: f64,
    comp: &CompensatedConfig,
    p_ext_kpa: &DVector<f64>,
    volume_ml: &DVector<f64>,
    out: &mut DVector<f64>,
) {
    for i in 0..out.len() {
        let scale = table_at(
            &comp.a_scale,
            i,
            comp.comp_knot0_ml,
            comp.comp_knot_step_ml,
            volume_ml[i],
        );
        out[i] = a_n_per_kpa * scale * p_ext_kpa[i];
    }
}

/// The compensated Cartesian force from `ha_table` (which must have rows): actuator i's
/// force per kPa at its own volume, times its P_ext, summed over the actuators.
pub fn cartesian_force_from_table(
    comp: &CompensatedConfig,
    p_ext_kpa: &DVector<f64>,
    volume_ml: &DVector<f64>,
    out: &mut DVector<f64>,
) {
    let m = out.len();
    out.fill(0.0);
    for i in 0..p_ext_kpa.len() {
        for r in 0..m {
            let g = table_at(
                &comp.ha_table,
                i * m + r,
                comp.comp_knot0_ml,
                comp.comp_knot_step_ml,
                volume_ml[i],
            );
            out[r] += g * p_ext_kpa[i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::ControllerConfig;

    #[test]
    fn piecewise_damping_is_the_paper_law_beyond_the_deadband_and_continuous_inside() {
        let law = |q| piecewise_damping(q, 13.1, 1.66, 16.82, 3.0, 0.1);
        assert!((law(2.0) - (13.1 + 3.32)).abs() < 1e-12);
        assert!((law(-2.0) - (-16.82 - 6.0)).abs() < 1e-12);
        assert_eq!(law(0.0), 0.0);
        // continuous at the deadband's ends
        assert!((law(0.1 - 1e-12) - law(0.1)).abs() < 1e-9);
        assert!((law(-0.1 + 1e-12) - law(-0.1)).abs() < 1e-9);
        assert!(law(0.05) > 0.0 && law(-0.05) < 0.0);
    }

    #[test]
    fn compensated_with_no_terms_and_linear_damping_zeroed_is_the_paper_law_less_p_d() {
        let mut cfg = ControllerConfig::see_paper();
        cfg.compensated.damping_law = DampingLaw::Piecewise;
        cfg.compensated.damping_offset_in_kpa = DVector::zeros(1);
        cfg.compensated.damping_slope_in = DVector::from_element(1, 4.46);
        cfg.compensated.damping_offset_out_kpa = DVector::zeros(1);
        cfg.compensated.damping_slope_out = DVector::from_element(1, 4.46);
        let p = DVector::from_vec(vec![200.0, 150.0, 180.0]);
        let v = DVector::from_vec(vec![3.1, 2.9, 3.4]);
        let q = DVector::from_vec(vec![1.0, -0.5, 0.3]);
        let (mut paper, mut comp) = (DVector::zeros(3), DVector::zeros(3));
        external_pressure(
            &p,
            &v,
            &q,
            &cfg.law.k_v,
            &cfg.law.d_v,
            &cfg.law.p0,
            &mut paper,
        );
        external_pressure_compensated(&cfg.law, &cfg.compensated, &p, &v, &q, &v, &v, &mut comp);
        assert!((paper - &comp).norm() < 1e-12, "{comp}");
        let (mut fa, mut fc) = (DVector::zeros(3), DVector::zeros(3));
        actuator_force(&comp, cfg.law.a, &mut fa);
        actuator_force_compensated(cfg.law.a, &cfg.compensated, &comp, &v, &mut fc);
        assert!((fa - fc).norm() < 1e-12);
    }

    #[test]
    fn tables_interpolate_between_knots_and_hold_beyond() {
        let t = DMatrix::from_row_slice(2, 3, &[0.0, 10.0, 4.0, 1.0, 2.0, 3.0]);
        assert_eq!(table_at(&t, 0, 1.0, 2.0, 2.0), 5.0);
        assert_eq!(table_at(&t, 0, 1.0, 2.0, 4.0), 7.0);
        assert_eq!(table_at(&t, 0, 1.0, 2.0, -3.0), 0.0);
        assert_eq!(table_at(&t, 0, 1.0, 2.0, 99.0), 4.0);
        assert_eq!(table_at(&t, 1, 1.0, 2.0, 5.0), 3.0);
        let one = DMatrix::from_row_slice(1, 2, &[1.0, 3.0]);
        assert_eq!(
            table_at(&one, 2, 0.0, 1.0, 0.5),
            2.0,
            "one row serves every actuator"
        );
    }

    #[test]
    fn the_force_table_is_h_a_at_each_actuators_volume() {
        let mut cfg = ControllerConfig::see_paper();
        let ha = &cfg.law.h * cfg.law.a;
        // a table that is H a at every knot gives H a P_ext
        cfg.compensated.ha_table = DMatrix::from_fn(9, 2, |row, _| ha[(row % 3, row / 3)]);
        let p = DVector::from_vec(vec![50.0, -20.0, 10.0]);
        let v = DVector::from_vec(vec![2.0, 3.0, 4.0]);
        let mut f = DVector::zeros(3);
        cartesian_force_from_table(&cfg.compensated, &p, &v, &mut f);
        assert!((f - &ha * &p).norm() < 1e-12);
    }

    #[test]
    fn linear_damping_law_is_the_papers_d_v() {
        let cfg = ControllerConfig::sfa_paper();
        assert_eq!(cfg.compensated.damping_law, DampingLaw::Linear);
        let (p, v, q) = (
            DVector::from_element(1, 150.0),
            DVector::from_element(1, 3.0),
            DVector::from_element(1, 0.7),
        );
        let (mut paper, mut comp) = (DVector::zeros(1), DVector::zeros(1));
        external_pressure(
            &p,
            &v,
            &q,
            &cfg.law.k_v,
            &cfg.law.d_v,
            &cfg.law.p0,
            &mut paper,
        );
        external_pressure_compensated(&cfg.law, &cfg.compensated, &p, &v, &q, &v, &v, &mut comp);
        assert!((paper - comp).norm() < 1e-12);
    }

    #[test]
    fn hysteresis_follows_the_direction_the_volume_last_moved() {
        let mut cfg = ControllerConfig::sfa_paper();
        cfg.compensated.hysteresis_kpa = DVector::from_element(1, 3.0);
        cfg.compensated.hysteresis_width_ml = 0.02;
        let (p, q) = (DVector::from_element(1, 130.0), DVector::zeros(1));
        let mut memory = 2.0;
        let ext = |v: f64, memory: &mut f64| {
            *memory = play(*memory, v, cfg.compensated.hysteresis_width_ml);
            let mut out = DVector::zeros(1);
            let (vv, mm) = (
                DVector::from_element(1, v),
                DVector::from_element(1, *memory),
            );
            external_pressure_compensated(
                &cfg.law,
                &cfg.compensated,
                &p,
                &vv,
                &q,
                &mm,
                &vv,
                &mut out,
            );
            out[0] - (130.0 - 44.0 * v)
        };
        // inflating: +3 kPa of the pressure is hysteresis; a small reversal turns it part way
        assert!((ext(3.0, &mut memory) + 3.0).abs() < 1e-12);
        assert!((ext(2.99, &mut memory) + 1.5).abs() < 1e-9);
        assert!(
            (ext(2.9, &mut memory) - 3.0).abs() < 1e-12,
            "deflated: -3 kPa"
        );
    }

    #[test]
    fn the_relaxation_observer_is_a_first_order_lag_and_its_term_the_unrelaxed_part() {
        // a step of the input held: after one time constant 1 - 1/e of the way
        let mut memory = 0.0;
        for _ in 0..100 {
            memory = relax(memory, 1.0, 0.1, 10.0);
        }
        assert!((memory - (1.0 - (-1.0f64).exp())).abs() < 1e-12, "{memory}");
        let mut cfg = ControllerConfig::sfa_paper();
        cfg.compensated.relaxation_kpa_per_ml = DVector::from_element(1, 2.0);
        cfg.compensated.hysteresis_compliance_ml_kpa = DVector::from_element(1, 1e-3);
        let (p, q) = (DVector::from_element(1, 100.0), DVector::zeros(1));
        let v = DVector::from_element(1, 3.0);
        let (play, relaxed) = (DVector::from_element(1, 2.9), DVector::from_element(1, 2.5));
        let mut out = DVector::zeros(1);
        external_pressure_compensated(
            &cfg.law,
            &cfg.compensated,
            &p,
            &v,
            &q,
            &play,
            &relaxed,
            &mut out,
        );
        // w = 3.0 - 1e-3 * 100 = 2.9: 2 kPa/ml of the 0.4 ml not yet relaxed
        assert!(
            (out[0] - (100.0 - 44.0 * 3.0 - 2.0 * 0.4)).abs() < 1e-9,
            "{out}"
        );
    }

    #[test]
    fn the_play_input_takes_the_neighbours_pressures_through_the_coupling() {
        let mut cfg = ControllerConfig::see_paper();
        cfg.compensated.hysteresis_compliance_ml_kpa = DVector::from_element(1, 8e-4);
        cfg.compensated.hysteresis_coupling_ml_kpa = -1e-4;
        let p = DVector::from_vec(vec![100.0, 50.0, 20.0]);
        // w_0 = 3.0 - 8e-4 * 100 + 1e-4 * (50 + 20) = 2.927
        let w = play_input_ml(&cfg.compensated, 0, 3.0, &p);
        assert!((w - 2.927).abs() < 1e-12, "{w}");
        // with the tip held the pumped volume goes into C P, C = [[c, c_o, ..], ..]: w stays
        let dp = DVector::from_vec(vec![10.0, -5.0, 2.0]);
        let dv0 = 8e-4 * dp[0] - 1e-4 * (dp[1] + dp[2]);
        let held = play_input_ml(&cfg.compensated, 0, 3.0 + dv0, &(&p + &dp));
        assert!((held - w).abs() < 1e-12, "{held} {w}");
    }

    #[test]
    fn compensated_terms_by_hand() {
        let mut cfg = ControllerConfig::sfa_paper();
        cfg.compensated.comp_knot0_ml = 3.0;
        cfg.compensated.comp_knot_step_ml = 2.0;
        cfg.compensated.pv_residual_kpa = DMatrix::from_row_slice(1, 2, &[-2.0, 2.0]);
        cfg.compensated.a_scale = DMatrix::from_row_slice(1, 2, &[1.0, 0.9]);
        let p = DVector::from_element(1, 200.0);
        let v = DVector::from_element(1, 4.0);
        let q = DVector::from_element(1, 0.0);
        let mut out = DVector::zeros(1);
        external_pressure_compensated(&cfg.law, &cfg.compensated, &p, &v, &q, &v, &v, &mut out);
        // 200 - 44 * 4 - 0 - 0 (halfway between the knots) - 0
        assert!((out[0] - 24.0).abs() < 1e-12, "{out}");
        let mut f = DVector::zeros(1);
        actuator_force_compensated(cfg.law.a, &cfg.compensated, &out, &v, &mut f);
        assert!((f[0] - 24.0 / 48.5 * 0.95).abs() < 1e-12);
    }

    #[test]
    fn external_pressure_by_hand() {
        // P = [200, 150], V = [3, 2], q = [1, -0.5],
        // K_V = [[40, 2], [1, 45]], D_V = diag(4, 5), P0 = [1, -1]
        // K_V V = [124, 93]; D_V q = [4, -2.5]
        // P_ext = [200-124-4-1, 150-93+2.5+1] = [71, 60.5]
        let p = DVector::from_vec(vec![200.0, 150.0]);
        let v = DVector::from_vec(vec![3.0, 2.0]);
        let q = DVector::from_vec(vec![1.0, -0.5]);
        let k_v = DMatrix::from_row_slice(2, 2, &[40.0, 2.0, 1.0, 45.0]);
        let d_v = DMatrix::from_row_slice(2, 2, &[4.0, 0.0, 0.0, 5.0]);
        let p0 = DVector::from_vec(vec![1.0, -1.0]);
        let mut out = DVector::zeros(2);
        external_pressure(&p, &v, &q, &k_v, &d_v, &p0, &mut out);
        assert_eq!(out.as_slice(), &[71.0, 60.5]);
    }

    #[test]
    fn paper_transmission_maps_48_5_kpa_to_1_n() {
        let p_ext = DVector::from_element(1, 48.5 * 4.0);
        let mut f = DVector::zeros(1);
        actuator_force(&p_ext, 1.0 / 48.5, &mut f);
        assert!((f[0] - 4.0).abs() < 1e-12);
    }

    #[test]
    fn cartesian_by_hand() {
        let h = DMatrix::from_row_slice(2, 2, &[1.0, -1.0, 0.5, 0.5]);
        let f_act = DVector::from_vec(vec![2.0, 4.0]);
        let mut out = DVector::zeros(2);
        cartesian_force(&h, &f_act, &mut out);
        assert_eq!(out.as_slice(), &[-2.0, 3.0]);
    }
}
