//! `Trajectory`: a force demand profile the loop plays at tick resolution, and `Playback`, the
//! loop's cursor on it.

use crate::control::config::ControllerConfig;
use crate::error::ConfigError;
use crate::sample::MAX_AXES;

/// A validated force demand profile.
///
/// A trajectory is a list of knots (time since the start of play, a Cartesian force), each
/// followed by a segment that either ramps linearly to the next knot or holds the knot's value
/// until it (a step). After the last knot its value is held. Steps, ramps, sines (sampled at the
/// loop rate) and arrays sampled at the loop rate are all such lists.
///
/// Invariants:
/// - validated whole before it reaches the loop (`Trajectory::new`): finite values, times
///   at or after 0 and increasing by at least one period, every force within +/-
///   `force_max_n`; the error names the knot;
/// - knots are placed on the loop's slot grid when built: knot k is reached at the first slot
///   whose time since the start is >= its time (`knot_slots`), so on the virtual clock a knot
///   lands exactly on its tick, and on the real-time clock on the slot of its wall time (a
///   skipped slot delays the knot's flag to the next tick, never the profile);
/// - the loop thread only reads a trajectory; it never allocates or frees one (a finished one
///   goes back to the handle to be freed, `runtime::play`).
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    times_s: Vec<f64>,
    forces_n: Vec<[f64; MAX_AXES]>,
    /// Segment k (knot k to knot k+1) holds knot k's value instead of ramping.
    hold: Vec<bool>,
    /// The slot (since the start of play) at which each knot is reached.
    knot_slots: Vec<u64>,
    rate_hz: f64,
    m: usize,
}

impl Trajectory {
    /// Knots at `times_s` (s since the start of play) with forces `forces_n` (knots x m, row
    /// by row, N), `hold[k]` saying whether the segment after knot k holds (a step) or ramps;
    /// checked against `cfg` (m, rate, force_max_n). Errors name the field `trajectory` and the
    /// knot.
    pub fn new(
        times_s: &[f64],
        forces_n: &[f64],
        hold: &[bool],
        cfg: &ControllerConfig,
    ) -> Result<Self, ConfigError> {
        let m = cfg.m();
        let knots = times_s.len();
        let err = |rule: String| ConfigError::new("trajectory", rule);
        if knots == 0 {
            return Err(err("needs at least one knot".into()));
        }
        if forces_n.len() != knots * m {
            return Err(err(format!(
                "needs m = {m} forces per knot ({knots} knots: {} values); got {}",
                knots * m,
                forces_n.len()
            )));
        }
        if hold.len() != knots {
            return Err(err(format!(
                "needs one hold flag per knot ({knots}); got {}",
                hold.len()
            )));
        }
        let rate_hz = cfg.law.rate_hz;
        let period_s = 1.0 / rate_hz;
        let limit = cfg.limits.force_max_n;
        let mut out = Vec::with_capacity(knots);
        let mut knot_slots = Vec::with_capacity(knots);
        for (k, &t) in times_s.iter().enumerate() {
            if !(t.is_finite() && t >= 0.0) {
                return Err(err(format!(
                    "knot {k}: time must be finite and >= 0; got {t}"
                )));
            }
            if k > 0 && t - times_s[k - 1] < period_s * (1.0 - 1e-9) {
                return Err(err(format!(
                    "knot {k} (t = {t:?} s): times must increase by at least one period \
                     ({period_s} s at {rate_hz} Hz) after knot {} (t = {:?} s)",
                    k - 1,
                    times_s[k - 1]
                )));
            }
            let mut f = [0.0; MAX_AXES];
            for (i, &x) in forces_n[k * m..(k + 1) * m].iter().enumerate() {
                if !x.is_finite() {
                    return Err(err(format!(
                        "knot {k} (t = {t:?} s): force_n[{i}] must be finite; got {x}"
                    )));
                }
                if x.abs() > limit {
                    return Err(err(format!(
                        "knot {k} (t = {t:?} s): force_n[{i}] = {x:?} N must lie within +/- \
                         force_max_n = {limit} N"
                    )));
                }
                f[i] = x;
            }
            out.push(f);
            // The first slot whose time is >= t (a tolerance for times given as i / rate).
            knot_slots.push((t * rate_hz - 1e-6).ceil().max(0.0) as u64);
        }
        Ok(Self {
            times_s: times_s.to_vec(),
            forces_n: out,
            hold: hold.to_vec(),
            knot_slots,
            rate_hz,
            m,
        })
    }

    pub fn knots(&self) -> usize {
        self.times_s.len()
    }

    /// The time of the last knot (s since the start of play).
    pub fn duration_s(&self) -> f64 {
        *self.times_s.last().expect("at least one knot")
    }

    /// The slot (since the start of play) at which knot `k` is reached.
    pub fn knot_slot(&self, k: usize) -> u64 {
        self.knot_slots[k]
    }

    /// The demand at `slot` slots since the start of play, into `out` (m values used), for a
    /// segment that starts at knot `k` (the last knot reached).
    fn demand(&self, k: usize, slot: u64, out: &mut [f64; MAX_AXES]) {
        let here = &self.forces_n[k];
        if self.hold[k] || k + 1 >= self.knots() {
            *out = *here;
            return;
        }
        let (t0, t1) = (self.times_s[k], self.times_s[k + 1]);
        let next = &self.forces_n[k + 1];
        let u = ((slot as f64 / self.rate_hz - t0) / (t1 - t0)).clamp(0.0, 1.0);
        for i in 0..self.m {
            out[i] = here[i] + u * (next[i] - here[i]);
        }
    }
}

/// The loop's cursor on a trajectory being played. No allocation in `advance`.
#[derive(Debug)]
pub struct Playback {
    pub trajectory: Box<Trajectory>,
    /// The slot at which play started.
    start_slot: u64,
    /// Knots reached so far.
    reached: usize,
}

/// What one tick of a playback gives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlayTick {
    pub force_n: [f64; MAX_AXES],
    /// A knot was reached at this tick (the telemetry's KNOT flag).
    pub knot: bool,
    /// The last knot has been reached: the rest is holding its value.
    pub finished: bool,
}

impl Playback {
    pub fn new(trajectory: Box<Trajectory>, start_slot: u64) -> Self {
        Self {
            trajectory,
            start_slot,
            reached: 0,
        }
    }

    /// The demand at grid slot `slot` (>= the start slot).
    pub fn advance(&mut self, slot: u64) -> PlayTick {
        let t = &self.trajectory;
        let since = slot.saturating_sub(self.start_slot);
        let before = self.reached;
        while self.reached < t.knots() && t.knot_slots[self.reached] <= since {
            self.reached += 1;
        }
        let mut force_n = [0.0; MAX_AXES];
        // Before the first knot its value holds.
        t.demand(self.reached.saturating_sub(1), since, &mut force_n);
        PlayTick {
            force_n,
            knot: self.reached > before,
            finished: self.reached == t.knots(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> ControllerConfig {
        ControllerConfig::sfa_paper() // m = 1, 250 Hz
    }

    #[test]
    fn ramps_and_holds_land_on_their_ticks() {
        // 0 N at 0 s, ramp to 4 N at 1 s, hold 4 N until 2 s, step to 1 N
        let t = Trajectory::new(
            &[0.0, 1.0, 2.0],
            &[0.0, 4.0, 1.0],
            &[false, true, true],
            &cfg(),
        )
        .unwrap();
        let mut p = Playback::new(Box::new(t), 100);
        let at = |p: &mut Playback, slot: u64| p.advance(100 + slot);
        let first = at(&mut p, 0);
        assert!(first.knot && first.force_n[0] == 0.0);
        assert_eq!(at(&mut p, 125).force_n[0], 2.0);
        assert!(!at(&mut p, 249).knot);
        let k1 = at(&mut p, 250);
        assert!(k1.knot && k1.force_n[0] == 4.0 && !k1.finished);
        assert_eq!(at(&mut p, 499).force_n[0], 4.0);
        let k2 = at(&mut p, 500);
        assert!(k2.knot && k2.finished && k2.force_n[0] == 1.0);
    }

    #[test]
    fn bad_knots_are_named() {
        let c = cfg();
        let e = Trajectory::new(&[0.0, 1.0, 0.5], &[0.0; 3], &[false; 3], &c).unwrap_err();
        assert_eq!(e.field, "trajectory");
        assert!(e.rule.starts_with("knot 2 (t = 0.5 s)"), "{}", e.rule);
        let e = Trajectory::new(&[0.0, 1.0], &[0.0, 99.0], &[false; 2], &c).unwrap_err();
        assert!(
            e.rule.contains("knot 1") && e.rule.contains("force_max_n"),
            "{}",
            e.rule
        );
        let e = Trajectory::new(&[0.0, 1.0], &[0.0, f64::NAN], &[false; 2], &c).unwrap_err();
        assert!(
            e.rule.contains("knot 1") && e.rule.contains("finite"),
            "{}",
            e.rule
        );
        let e = Trajectory::new(&[0.0, 0.001], &[0.0, 1.0], &[false; 2], &c).unwrap_err();
        assert!(e.rule.contains("one period"), "{}", e.rule);
        let e = Trajectory::new(&[], &[], &[], &c).unwrap_err();
        assert!(e.rule.contains("at least one knot"), "{}", e.rule);
    }
}
