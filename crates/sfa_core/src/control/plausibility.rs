//! Checks that what the sensors say makes sense, before the flow command goes out (DESIGN
//! section 8: raw pressure limits, a stuck transducer, an implausible estimate). Small pure
//! functions and one fixed-size, allocation-free detector; `ControlStep` latches the faults.

// The rules and why they are sized as they are: on `limit_streak` (raw pressure limits),
// `over_force` and `StuckDetector` (`sensor_stuck`).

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

/// Whether an estimated force is implausible: not finite, or beyond the over-force bound.
///
/// **`over_force`**: the estimated Cartesian force on any axis beyond
/// `OVER_FORCE_FACTOR` = 1.5 x `force_max_n` in magnitude on 2 new samples in a row (the
/// same debounce: through the paper's 100 Hz filter a one-sample glitch of the pressure
/// reaches the estimate almost whole), or not finite at once, in every mode. No demand may
/// exceed `force_max_n`, so a force 50 % beyond it is either something pushing the tip (a
/// person moving into the probe) or an estimate gone wrong; both stop the pumps.
pub fn over_force(force_n: f64, force_max_n: f64) -> bool {
    !force_n.is_finite() || force_n.abs() > OVER_FORCE_FACTOR * force_max_n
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
    fn over_force_is_beyond_one_and_a_half_times_the_limit_or_not_finite() {
        assert!(!over_force(29.9, 20.0));
        assert!(!over_force(-30.0, 20.0));
        assert!(over_force(-30.1, 20.0));
        assert!(over_force(f64::NAN, 20.0));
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
