//! Checks that what the sensors say makes sense, before the flow command goes out (DESIGN
//! section 8: raw pressure limits, a stuck transducer, an implausible estimate). Small pure
//! functions and one fixed-size, allocation-free detector; `ControlStep` latches the faults.

// The rules and why they are sized as they are: on `limit_streak` (raw pressure limits),
// `over_force`, `StuckDetector` (`sensor_stuck`) and `ESTIMATE_FORCE_MAX_N`
// (`estimate_invalid`, and the configuration's bound at load, `estimate_bound`).

use crate::control::config::{
    each, CompensatedConfig, DampingLaw, LawConfig, LimitsConfig, OnlineConfig, OnlineUpdate,
};
use crate::sample::MAX_CHANNELS;

/// New samples in a row beyond a pressure limit that latch its fault.
pub const LIMIT_DEBOUNCE_SAMPLES: u32 = 2;
/// An estimated force beyond this many times `force_max_n` latches `over_force`.
pub const OVER_FORCE_FACTOR: f64 = 1.5;

/// The streak of new samples beyond a limit after one more new sample.
///
/// **Raw pressure limits** (`over_pressure`, `under_pressure`) act on the raw, tared pressure,
/// not the EMA's output: with a slow filter (`ema_cutoff_hz` = 1 Hz gives a time constant of
/// 0.16 s) the filtered pressure lags a real excursion by seconds. A limit latches on
/// `LIMIT_DEBOUNCE_SAMPLES` = 2 consecutive *new* samples beyond it (any channel): one sample
/// beyond is an electrical glitch as often as a pressure, while a real excursion of a liquid
/// line lasts many periods (the pump lag alone is 15 ms), so it latches 4 ms later than an
/// undebounced check would, at 250 Hz. A stale tick (no new sample) neither counts nor resets.
pub fn limit_streak(streak: u32, beyond: bool) -> u32 {
    if beyond {
        streak.saturating_add(1)
    } else {
        0
    }
}

/// Whether an estimated force is beyond the over-force bound.
///
/// **`over_force`**: the estimated Cartesian force on any axis beyond
/// `OVER_FORCE_FACTOR` = 1.5 x `force_max_n` in magnitude on 2 new samples in a row (the
/// same debounce: through the paper's 100 Hz filter a one-sample glitch of the pressure
/// reaches the estimate almost whole), in every mode. No demand may exceed `force_max_n`, so
/// a force 50 % beyond it is either something pushing the tip (a person moving into the
/// probe) or an estimate gone wrong; both stop the pumps. An estimate that is not finite is
/// `estimate_invalid` instead (checked first, at once).
pub fn over_force(force_n: f64, force_max_n: f64) -> bool {
    force_n.abs() > OVER_FORCE_FACTOR * force_max_n
}

/// The largest force (N, per Cartesian axis) an estimate may have and still be a force: 10^5
/// N, ten tonnes. The largest chamber `A_RANGE_N_PER_KPA` admits (11 cm across, a = 10
/// N/kPa) at 10 bar presses 10^4 N; the paper's robots press tens of N. The one rule for the
/// estimate, applied twice: every tick to the estimate itself (`estimate_invalid`), and at load
/// to the most the configuration can estimate within its limits (`estimate_bound`), so that
/// a configuration that passes validation never latches it on readings within its limits.
pub const ESTIMATE_FORCE_MAX_N: f64 = 1e5;

/// Whether one force estimate (N) is a force: finite and within `ESTIMATE_FORCE_MAX_N`.
pub fn force_is_physical(force_n: f64) -> bool {
    force_n.is_finite() && force_n.abs() <= ESTIMATE_FORCE_MAX_N
}

/// **`estimate_invalid`**, of the estimate: some axis's force is not a force
/// (`force_is_physical`). Not debounced: a NaN or an overflow is not noise, and the PID must
/// never integrate it. Checked every tick, before the command.
pub fn estimate_invalid(force_n: &[f64]) -> bool {
    !force_n.iter().all(|&f| force_is_physical(f))
}

/// **`estimate_invalid`**, of the command: some pump's flow command is not finite (NaN passes
/// the flow limit's clamp unchanged). Checked every tick, after the command is computed and
/// before it goes out.
pub fn command_invalid(flow_cmd_ml_s: &[f64]) -> bool {
    !flow_cmd_ml_s.iter().all(|q| q.is_finite())
}

/// The most a configuration's force estimate can be within its limits (`estimate_bound`):
/// the force (N, NaN or infinite when the arithmetic overflows), the axis, and the field whose
/// part of it is the largest, with that part (N).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimateBound {
    pub force_n: f64,
    pub axis: usize,
    pub field: &'static str,
    pub part_n: f64,
}

/// The most the force estimate can be on any axis, for either estimator, for readings within
/// the limits: |P| up to the larger of `pressure_max_kpa` and `pressure_min_kpa` (a raw reading
/// beyond them latches its fault), V within `volume_min_ml`..`volume_max_ml`, |q| up to
/// `flow_limit_ml_s`, and K_V's diagonal and P_0 as far as the online update's trust region
/// lets them move. Interval arithmetic on the estimator's own terms (`control::estimator`):
/// |P_ext,i| <= |P| + sum_j |K_ij| |V| + |P_0,i| + damping + the compensated terms, and
/// |f_r| <= sum_i |G_ri| |P_ext,i| with G = a H (or a S_i H, or the `ha_table`). Each term is
/// finite when this is, so a configuration it bounds cannot overflow the estimate.
pub fn estimate_bound(
    law: &LawConfig,
    limits: &LimitsConfig,
    comp: &CompensatedConfig,
    online: &OnlineConfig,
) -> EstimateBound {
    let paper = bound_over_axes(
        law,
        |i| paper_terms(law, limits, online, i),
        |r, i| law.a * law.h[(r, i)].abs(),
    );
    let compensated = bound_over_axes(
        law,
        |i| compensated_terms(law, limits, comp, online, i),
        |r, i| compensated_gain(law, comp, r, i),
    );
    if ordered(compensated.force_n) > ordered(paper.force_n) {
        compensated
    } else {
        paper
    }
}

/// At most this many terms of |P_ext,i| (kPa), each with the field it comes from.
const TERMS: usize = 8;
type Terms = [(&'static str, f64); TERMS];

/// The reading's range (kPa, ml, ml/s) and the online update's growth of K_V,ii and P_0.
fn reading_range(limits: &LimitsConfig, online: &OnlineConfig) -> (f64, f64, f64, f64, f64) {
    let p = limits
        .pressure_max_kpa
        .abs()
        .max(limits.pressure_min_kpa.abs());
    let v = limits.volume_max_ml.abs().max(limits.volume_min_ml.abs());
    let q = limits.flow_limit_ml_s.abs();
    let (k_grow, p0_grow) = match online.online_update {
        OnlineUpdate::Rls => (
            1.0 + online.online_trust_k_fraction,
            online.online_trust_p0_kpa,
        ),
        OnlineUpdate::Off => (1.0, 0.0),
    };
    (p, v, q, k_grow, p0_grow)
}

/// The terms both estimators share: the pressure, K_V V and P_0 (kPa, actuator i).
fn linear_terms(law: &LawConfig, limits: &LimitsConfig, online: &OnlineConfig, i: usize) -> Terms {
    let (p, v, _, k_grow, p0_grow) = reading_range(limits, online);
    let k_row: f64 = (0..law.n())
        .map(|j| law.k_v[(i, j)].abs() * if i == j { k_grow } else { 1.0 })
        .sum();
    let mut t = [("", 0.0); TERMS];
    t[0] = ("pressure_max_kpa", p);
    t[1] = ("k_v", k_row * v);
    t[2] = ("p0", law.p0[i].abs() + p0_grow);
    t
}

fn linear_damping_kpa(law: &LawConfig, q: f64, i: usize) -> f64 {
    (0..law.n()).map(|j| law.d_v[(i, j)].abs()).sum::<f64>() * q
}

fn paper_terms(law: &LawConfig, limits: &LimitsConfig, online: &OnlineConfig, i: usize) -> Terms {
    let (_, _, q, _, _) = reading_range(limits, online);
    let mut t = linear_terms(law, limits, online, i);
    t[3] = ("d_v", linear_damping_kpa(law, q, i));
    t
}

/// The larger of two named values (by magnitude), with its name.
fn larger(a: (&'static str, f64), b: (&'static str, f64)) -> (&'static str, f64) {
    if ordered(b.1.abs()) > ordered(a.1.abs()) {
        (b.0, b.1.abs())
    } else {
        (a.0, a.1.abs())
    }
}

fn compensated_terms(
    law: &LawConfig,
    limits: &LimitsConfig,
    comp: &CompensatedConfig,
    online: &OnlineConfig,
    i: usize,
) -> Terms {
    let (p, v, q, _, _) = reading_range(limits, online);
    let mut t = linear_terms(law, limits, online, i);
    match comp.damping_law {
        DampingLaw::Linear => t[3] = ("d_v", linear_damping_kpa(law, q, i)),
        DampingLaw::Piecewise => {
            // max(|off_in| + |s_in| q, |off_out| + |s_out| q) <= the larger offset + the
            // larger slope times q.
            t[3] = larger(
                (
                    "damping_offset_in_kpa",
                    each(&comp.damping_offset_in_kpa, i),
                ),
                (
                    "damping_offset_out_kpa",
                    each(&comp.damping_offset_out_kpa, i),
                ),
            );
            let slope = larger(
                ("damping_slope_in", each(&comp.damping_slope_in, i)),
                ("damping_slope_out", each(&comp.damping_slope_out, i)),
            );
            t[4] = (slope.0, slope.1 * q);
        }
    }
    let row = if comp.pv_residual_kpa.nrows() == 1 {
        0
    } else {
        i
    };
    let residual = comp
        .pv_residual_kpa
        .row(row)
        .iter()
        .fold(0.0, |a: f64, x| a.max(x.abs()));
    t[5] = ("pv_residual_kpa", residual);
    // The play's turn, (w - memory) / width, is within [-1, 1].
    t[6] = ("hysteresis_kpa", each(&comp.hysteresis_kpa, i).abs());
    // rho (w - w_r), w = V - c_i P_i - c_o sum_j!=i P_j, and w_r follows w: |w - w_r| <= 2 |w|.
    let rho = each(&comp.relaxation_kpa_per_ml, i).abs();
    let others = law.n().saturating_sub(1) as f64;
    let w = v
        + each(&comp.hysteresis_compliance_ml_kpa, i).abs() * p
        + comp.hysteresis_coupling_ml_kpa.abs() * others * p;
    t[7] = (
        "relaxation_kpa_per_ml",
        if rho == 0.0 { 0.0 } else { rho * 2.0 * w },
    );
    t
}

/// |G_ri| of the compensated estimate: actuator i's force per kPa on axis r (N/kPa).
fn compensated_gain(law: &LawConfig, comp: &CompensatedConfig, r: usize, i: usize) -> f64 {
    let peak = |table: &nalgebra::DMatrix<f64>, row: usize| {
        table.row(row).iter().fold(0.0, |a: f64, x| a.max(x.abs()))
    };
    if comp.ha_table.nrows() == law.n() * law.m() {
        peak(&comp.ha_table, i * law.m() + r)
    } else {
        let row = if comp.a_scale.nrows() == 1 { 0 } else { i };
        law.a * peak(&comp.a_scale, row) * law.h[(r, i)].abs()
    }
}

/// The bound over every axis from per-actuator terms and gains, with its largest part.
fn bound_over_axes(
    law: &LawConfig,
    terms: impl Fn(usize) -> Terms,
    gain: impl Fn(usize, usize) -> f64,
) -> EstimateBound {
    let all: Vec<Terms> = (0..law.n()).map(&terms).collect();
    let mut worst = EstimateBound {
        force_n: 0.0,
        axis: 0,
        field: "k_v",
        part_n: 0.0,
    };
    for r in 0..law.m() {
        let mut parts = [0.0; TERMS];
        // Each part's field: the piecewise damping's name the larger side, per actuator.
        let mut names = all[0].map(|(name, _)| (name, 0.0));
        for (i, t) in all.iter().enumerate() {
            let g = gain(r, i);
            for (k, &(name, kpa)) in t.iter().enumerate() {
                // A term that is 0 adds nothing, whatever the gain (0 x inf is no force).
                if kpa != 0.0 {
                    parts[k] += g * kpa;
                    names[k] = larger(names[k], (name, g * kpa));
                }
            }
        }
        let force_n: f64 = parts.iter().sum();
        if ordered(force_n) > ordered(worst.force_n) || r == 0 {
            let k = (0..TERMS)
                .max_by(|&a, &b| ordered(parts[a]).total_cmp(&ordered(parts[b])))
                .unwrap_or(0);
            worst = EstimateBound {
                force_n,
                axis: r,
                field: names[k].0,
                part_n: parts[k],
            };
        }
    }
    worst
}

/// NaN (an overflow's inf - inf, 0 x inf) counts as the largest value.
fn ordered(x: f64) -> f64 {
    if x.is_nan() {
        f64::INFINITY
    } else {
        x
    }
}

/// The largest inflow (ml/s) the pressure guard allows a pump: `flow_limit_ml_s` while its
/// pressure, predicted `horizon_s` ahead from its rate (a falling pressure is not counted on),
/// is at least `2 guard_kpa` below `pressure_max_kpa`, tapering linearly to 0 at `guard_kpa`
/// below it. A pure function; `guard_kpa` = 0 returns the flow limit (no guard).
///
/// **Why a guard, and why it looks ahead.** The over-pressure fault is the last line: it stops
/// a step the robot can only meet above `pressure_max_kpa`, or one whose transient overshoots
/// it. With the tip clamped the line is stiff (~1500 kPa/ml on the simulated SEE), so the
/// 5 ml/s flow limit raises the pressure ~30 kPa a tick, and a pump still delivers ~ q tau
/// after its flow is zeroed (tau = 15 ms for the simulated pumps: ~100 kPa at the flow
/// limit). A guard on the pressure alone would stop the command too late by that much; on the
/// pressure predicted one response time ahead it stops it in time, whatever the stiffness.
pub fn pressure_guard_upper(
    pressure_kpa: f64,
    rate_kpa_s: f64,
    flow_limit_ml_s: f64,
    pressure_max_kpa: f64,
    guard_kpa: f64,
    horizon_s: f64,
) -> f64 {
    if guard_kpa <= 0.0 {
        return flow_limit_ml_s;
    }
    let predicted = pressure_kpa + rate_kpa_s.max(0.0) * horizon_s;
    let room = (pressure_max_kpa - guard_kpa - predicted) / guard_kpa;
    flow_limit_ml_s * room.clamp(0.0, 1.0)
}

/// What one transducer's new reading says against its anchor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transducer {
    /// The pressure left the band: re-anchor here.
    Moved,
    /// Within the band, and the volume has not moved enough to tell.
    Still,
    /// Within the band although the volume moved beyond the stated volume.
    Stuck,
}

/// The bounds of the stuck-transducer check (`ControllerConfig::stuck_band_kpa`,
/// `stuck_volume_ml`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StuckBounds {
    /// A raw pressure within this of its anchor has not moved (kPa).
    pub band_kpa: f64,
    /// Pumped volume that must move a live reading out of the band (ml).
    pub volume_ml: f64,
    /// The most the pumps can move a counter between this sample and the last (ml): more is a
    /// jump of the counter itself (a ZERO, a device that restarted at 0), not pumping, and
    /// re-anchors the channel (`counter_step_max_ml`).
    pub step_max_ml: f64,
}

/// How far a volume counter can move in `dt_s` at `flow_limit_ml_s`: twice that, plus 0.01 ml
/// (a few counter steps and the sample times' jitter). A pure function.
pub fn counter_step_max_ml(flow_limit_ml_s: f64, dt_s: f64) -> f64 {
    2.0 * flow_limit_ml_s.abs() * dt_s.max(0.0) + 0.01
}

/// The verdict on a reading (`pressure_kpa`, `volume_ml`) against the anchor.
pub fn transducer_verdict(
    (anchor_kpa, anchor_ml): (f64, f64),
    pressure_kpa: f64,
    volume_ml: f64,
    bounds: StuckBounds,
) -> Transducer {
    if (pressure_kpa - anchor_kpa).abs() > bounds.band_kpa {
        Transducer::Moved
    } else if (volume_ml - anchor_ml).abs() > bounds.volume_ml {
        Transducer::Stuck
    } else {
        Transducer::Still
    }
}

/// Per-channel anchors of the stuck-transducer check (fixed arrays: no allocation).
///
/// **`sensor_stuck`**: per channel, the raw pressure is anchored with the volume at that
/// moment; whenever the pressure leaves the band `stuck_band_kpa` (0.1 kPa by default)
/// around the anchor, the anchor moves to the new sample. If instead the pumped volume moves
/// more than `stuck_volume_ml` (0.2 ml) from the anchor's while the pressure stays inside the
/// band, the transducer is dead (frozen, or at a rail). Two things move a live reading.
/// Physics: a line is least stiff with the tip free, K_V ~ 44 kPa/ml; air in the line is in
/// series (0.2 ml of air at atmospheric pressure adds 0.2/101 ml per kPa: ~40 kPa/ml; even 2
/// ml leaves ~23 kPa/ml), and a clamp only stiffens it, so 0.2 ml alone would move it by
/// several kPa. But not always alone: on the SEE drawn with 20 % variation, one actuator
/// deflating at ~1 ml while another inflates held its pressure within +/-0.8 kPa over 0.24
/// ml (the line damping rising as the flow slowed, the stress relaxation and the plate's
/// coupling cancelling the elastic fall), so no band of several kPa is safe. The noise is
/// what never cancels: the simulated transducer's 0.3 kPa (the paper's sigma(P) is 0.9..4
/// kPa) leaves a band of 2 quanta (2 x 0.05 kPa) within a sample or two, while a frozen
/// reading never does. On hardware, set the band to about 2 quanta of the transducer's ADC.
/// What this does not catch: a dead sensor whose electronics still add noise. A healthy
/// line cannot cavitate without notice either (the pressure holds near vacuum while the
/// pumps withdraw): that is `under_pressure` first (-80 kPa).
#[derive(Debug, Clone)]
pub struct StuckDetector {
    anchor_kpa: [f64; MAX_CHANNELS],
    anchor_ml: [f64; MAX_CHANNELS],
    /// Each channel's volume at the last sample (to tell a counter jump from pumping).
    last_ml: [f64; MAX_CHANNELS],
    primed: bool,
}

impl Default for StuckDetector {
    fn default() -> Self {
        Self {
            anchor_kpa: [0.0; MAX_CHANNELS],
            anchor_ml: [0.0; MAX_CHANNELS],
            last_ml: [0.0; MAX_CHANNELS],
            primed: false,
        }
    }
}

impl StuckDetector {
    /// Forget the anchors: the next sample anchors every channel (after `clear_fault`, when
    /// the volume counters may have restarted).
    pub fn reset(&mut self) {
        self.primed = false;
    }

    /// One new, finite sample (raw tared pressures and volumes, n each). Returns the first
    /// channel whose transducer is stuck, if any.
    pub fn update(
        &mut self,
        pressure_kpa: &[f64],
        volume_ml: &[f64],
        bounds: StuckBounds,
    ) -> Option<usize> {
        let n = pressure_kpa.len();
        if !self.primed {
            self.anchor_kpa[..n].copy_from_slice(pressure_kpa);
            self.anchor_ml[..n].copy_from_slice(volume_ml);
            self.last_ml[..n].copy_from_slice(volume_ml);
            self.primed = true;
            return None;
        }
        let mut stuck = None;
        for i in 0..n {
            let jumped = (volume_ml[i] - self.last_ml[i]).abs() > bounds.step_max_ml;
            self.last_ml[i] = volume_ml[i];
            if jumped {
                // The counter was re-zeroed (or restarted): the volume it reads now is not
                // liquid pumped since the anchor. Anchor anew here.
                self.anchor_kpa[i] = pressure_kpa[i];
                self.anchor_ml[i] = volume_ml[i];
                continue;
            }
            let anchor = (self.anchor_kpa[i], self.anchor_ml[i]);
            match transducer_verdict(anchor, pressure_kpa[i], volume_ml[i], bounds) {
                Transducer::Moved => {
                    self.anchor_kpa[i] = pressure_kpa[i];
                    self.anchor_ml[i] = volume_ml[i];
                }
                Transducer::Still => {}
                Transducer::Stuck => {
                    stuck = stuck.or(Some(i));
                }
            }
        }
        stuck
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Full flow below the band, a linear taper over it, none at the guard; the rate counts
    /// ahead only when the pressure rises; a guard of 0 is no guard.
    #[test]
    fn the_pressure_guard_tapers_inflow_to_zero_at_its_margin_looking_ahead() {
        let upper = |p: f64, rate: f64| pressure_guard_upper(p, rate, 5.0, 800.0, 50.0, 0.02);
        assert_eq!(upper(600.0, 0.0), 5.0);
        assert_eq!(upper(700.0, 0.0), 5.0);
        assert!((upper(725.0, 0.0) - 2.5).abs() < 1e-12);
        assert_eq!(upper(750.0, 0.0), 0.0);
        assert_eq!(upper(790.0, 0.0), 0.0);
        // 1250 kPa/s (a clamped line filling at ~1 ml/s) is 25 kPa in the 20 ms ahead
        assert!((upper(700.0, 1250.0) - 2.5).abs() < 1e-12);
        assert_eq!(upper(725.0, -5000.0), upper(725.0, 0.0));
        assert_eq!(pressure_guard_upper(790.0, 1e4, 5.0, 800.0, 0.0, 0.02), 5.0);
    }

    #[test]
    fn a_limit_latches_on_the_second_new_sample_beyond_it() {
        let mut streak = 0;
        streak = limit_streak(streak, true);
        assert!(streak < LIMIT_DEBOUNCE_SAMPLES);
        streak = limit_streak(streak, false);
        assert_eq!(
            streak, 0,
            "a sample back within the limit resets the streak"
        );
        streak = limit_streak(limit_streak(streak, true), true);
        assert!(streak >= LIMIT_DEBOUNCE_SAMPLES);
    }

    #[test]
    fn over_force_is_beyond_one_and_a_half_times_the_limit() {
        assert!(!over_force(29.9, 20.0));
        assert!(!over_force(-30.0, 20.0));
        assert!(over_force(-30.1, 20.0));
    }

    #[test]
    fn an_estimate_not_finite_or_beyond_any_force_and_a_command_not_finite_are_invalid() {
        assert!(!estimate_invalid(&[0.0, -30.0, ESTIMATE_FORCE_MAX_N]));
        for bad in [
            f64::NAN,
            f64::INFINITY,
            -f64::INFINITY,
            -1.01 * ESTIMATE_FORCE_MAX_N,
        ] {
            assert!(estimate_invalid(&[1.0, bad, 2.0]), "{bad}");
            assert_eq!(command_invalid(&[0.5, bad]), !bad.is_finite(), "{bad}");
        }
        assert!(!command_invalid(&[5.0, -5.0]));
    }

    #[test]
    fn the_presets_estimate_at_most_tens_of_newtons_within_their_limits() {
        use crate::control::ControllerConfig;
        for cfg in [ControllerConfig::sfa_paper(), ControllerConfig::see_paper()] {
            let b = estimate_bound(&cfg.law, &cfg.limits, &cfg.compensated, &cfg.online);
            assert!(b.force_n > 10.0 && b.force_n < 200.0, "{b:?}");
        }
    }

    const BOUNDS: StuckBounds = StuckBounds {
        band_kpa: 0.1,
        volume_ml: 0.2,
        // 5 ml/s for 4 ms, twice, plus slack: the tests' 0.02 ml steps are pumping
        step_max_ml: 0.05,
    };

    /// A ZERO (or a device restarting its counter at 0) moves the counter 3 ml in one sample
    /// with the pressure where it was: no liquid moved, so the transducer is not stuck; pumped
    /// volume counts again from there.
    #[test]
    fn a_counter_that_jumps_is_re_anchored_not_stuck() {
        let mut d = StuckDetector::default();
        assert_eq!(d.update(&[100.0], &[3.0], BOUNDS), None);
        assert_eq!(d.update(&[100.0], &[0.0], BOUNDS), None, "the ZERO");
        let mut first = None;
        for step in 1..=15 {
            let v = 0.02 * f64::from(step);
            if d.update(&[100.0], &[v], BOUNDS).is_some() {
                first = first.or(Some(step));
            }
        }
        assert_eq!(first, Some(11), "stuck once 0.2 ml went in after the jump");
        assert!((counter_step_max_ml(5.0, 0.004) - 0.05).abs() < 1e-12);
    }

    #[test]
    fn a_pressure_that_follows_the_volume_is_never_stuck() {
        // 44 kPa/ml, the paper's K_V, and a line with 2 ml of air (~23 kPa/ml): 0..5 ml in
        // steps of 0.02 ml (5 ml/s at 250 Hz).
        for k_kpa_ml in [44.0, 23.0] {
            let mut d = StuckDetector::default();
            for step in 0..=250 {
                let v = 0.02 * f64::from(step);
                assert_eq!(
                    d.update(&[k_kpa_ml * v], &[v], BOUNDS),
                    None,
                    "{k_kpa_ml} at {v} ml"
                );
            }
        }
    }

    #[test]
    fn a_reading_that_does_not_move_while_the_volume_does_is_stuck() {
        let mut d = StuckDetector::default();
        let mut first = None;
        for step in 0..=20 {
            let v = 1.0 + 0.02 * f64::from(step);
            if let Some(ch) = d.update(&[44.0, 0.0], &[1.0, v], BOUNDS) {
                first = first.or(Some((ch, step)));
            }
        }
        // Channel 0's volume never moved: not stuck. Channel 1 is, once 0.2 ml has gone in.
        assert_eq!(first, Some((1, 11)));
    }

    #[test]
    fn a_still_volume_is_never_stuck_and_a_flicker_beyond_the_band_re_anchors() {
        let mut d = StuckDetector::default();
        for step in 0..1000 {
            let p = 100.0 + 0.09 * f64::from(step % 3);
            assert_eq!(d.update(&[p], &[3.0], BOUNDS), None);
        }
        // The mean pressure flat while 0.5 ml goes in, but the reading flickers by 3 quanta
        // (0.15 kPa): live, not stuck.
        let mut d = StuckDetector::default();
        for step in 0..100 {
            let p = 30.0 + 0.15 * f64::from(step % 2);
            let v = 1.0 + 0.005 * f64::from(step);
            assert_eq!(d.update(&[p], &[v], BOUNDS), None);
        }
    }
}
