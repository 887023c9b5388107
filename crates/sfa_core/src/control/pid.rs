//! The force law (paper, Section II-C), per actuator with diagonal gains (`Pid`).

use nalgebra::DVector;

/// Diagonal gains, n each.
#[derive(Debug, Clone, Copy)]
pub struct Gains<'a> {
    pub g_p: &'a DVector<f64>,
    pub g_i: &'a DVector<f64>,
    pub g_d: &'a DVector<f64>,
}

/// PID state for n actuators. Allocates only in `new`.
///
/// The law, per actuator with diagonal gains:
///
///   q_d = G_P f_e + G_I integral(f_e) + G_D d/dt f_e,   f_e = f_target - f_act
///
/// Three choices the paper leaves open, made here:
/// - the derivative acts on the measurement (d/dt f_e = -d/dt f_act), so a setpoint step gives
///   no derivative kick, and its rate passes a first-order low-pass (`derivative_alpha`, from
///   `derivative_cutoff_hz`): the measured pressure includes the line's damping pressure, which
///   follows the pump flow within a tick, so an unfiltered derivative at 250 Hz turns it into a
///   +/- flow-limit oscillation (seen on the simulated SFA with the paper's G_D = 0.2);
/// - anti-windup by conditional integration: while the output is saturated and the error pushes
///   further into the saturation, the integral holds;
/// - bumpless entry: `enter` primes the derivative with the current measurement and sets the
///   integral so the output continues the flow commanded just before;
/// - no integration while G_I = 0 (the paper's SFA runs PD): an integral nobody uses would
///   grow with every steady-state error and step the flow by G_I I the moment a later
///   `set_gains` gives G_I a value;
/// - bumpless gain changes: `retune` rescales the integral so the integral term G_I I is the
///   same just after a change of G_I as just before (the proportional and derivative terms
///   change with their gains: that is what a new gain means). Setting G_I to 0 drops the term
///   (a PD law has no integral to carry; holding the old term would leave a flow offset no
///   gain controls any more).
#[derive(Debug, Clone)]
pub struct Pid {
    integral: DVector<f64>,
    prev_measurement: DVector<f64>,
    rate: DVector<f64>,
    /// EMA coefficient of the derivative's low-pass (1 = unfiltered).
    derivative_alpha: f64,
}

impl Pid {
    pub fn new(n: usize, derivative_alpha: f64) -> Self {
        Self {
            integral: DVector::zeros(n),
            prev_measurement: DVector::zeros(n),
            rate: DVector::zeros(n),
            derivative_alpha,
        }
    }

    pub fn integral(&self) -> &DVector<f64> {
        &self.integral
    }

    /// Enter force control bumplessly from another mode that was commanding `flow_now`.
    pub fn enter(&mut self, measurement: &DVector<f64>, flow_now: &DVector<f64>, gains: Gains) {
        self.prev_measurement.copy_from(measurement);
        self.rate.fill(0.0);
        for i in 0..self.integral.len() {
            let g_i = gains.g_i[i];
            self.integral[i] = if g_i > 0.0 { flow_now[i] / g_i } else { 0.0 };
        }
    }

    /// New integral gains `g_i_new` replace `g_i_old` (n each): the integral term g_i I is
    /// continuous across the change (see `Pid`; a new gain of 0 drops it).
    pub fn retune(&mut self, g_i_old: &[f64], g_i_new: &[f64]) {
        for i in 0..self.integral.len() {
            self.integral[i] = retuned_integral(self.integral[i], g_i_old[i], g_i_new[i]);
        }
    }

    /// One step. `dt_s` is the time since the measurement the last step used (0 when no new
    /// measurement arrived: the integral and the derivative then hold, nothing counts twice).
    /// `lower`/`upper` bound the output per channel (ml/s; the flow limit, narrowed by the
    /// volume limits). Writes the flow command into `out` and returns true when any channel
    /// saturated.
    #[allow(clippy::too_many_arguments)]
    pub fn update(
        &mut self,
        target: &DVector<f64>,
        measurement: &DVector<f64>,
        gains: Gains,
        dt_s: f64,
        lower: &[f64],
        upper: &[f64],
        out: &mut DVector<f64>,
    ) -> bool {
        let mut any_saturated = false;
        for i in 0..out.len() {
            if dt_s > 0.0 {
                let raw_rate = (measurement[i] - self.prev_measurement[i]) / dt_s;
                self.rate[i] += self.derivative_alpha * (raw_rate - self.rate[i]);
            }
            let (q, saturated) = pid_channel(
                target[i] - measurement[i],
                self.rate[i],
                &mut self.integral[i],
                (gains.g_p[i], gains.g_i[i], gains.g_d[i]),
                dt_s,
                (lower[i], upper[i]),
            );
            self.prev_measurement[i] = measurement[i];
            out[i] = q;
            any_saturated |= saturated;
        }
        any_saturated
    }
}

/// The integral that keeps `g_i_old * integral` as the term under `g_i_new` (0 where the
/// new gain is 0: there is no term to keep).
fn retuned_integral(integral: f64, g_i_old: f64, g_i_new: f64) -> f64 {
    if g_i_new > 0.0 {
        integral * g_i_old / g_i_new
    } else {
        0.0
    }
}

/// One channel of the law: returns (clipped output, saturated). `error_rate` is the rate of
/// change of the measurement; the derivative term is -g_d * error_rate.
fn pid_channel(
    error: f64,
    measurement_rate: f64,
    integral: &mut f64,
    (g_p, g_i, g_d): (f64, f64, f64),
    dt_s: f64,
    (lower, upper): (f64, f64),
) -> (f64, bool) {
    let unclipped = g_p * error + g_i * *integral - g_d * measurement_rate;
    let pushing_up = unclipped > upper && error > 0.0;
    let pushing_down = unclipped < lower && error < 0.0;
    // No gain, no integral: it would only wind up for a later gain change to release.
    if g_i > 0.0 && !(pushing_up || pushing_down) {
        *integral += error * dt_s;
    }
    let output = g_p * error + g_i * *integral - g_d * measurement_rate;
    let clipped = output.clamp(lower, upper);
    (clipped, clipped != output)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(x: &[f64]) -> DVector<f64> {
        DVector::from_vec(x.to_vec())
    }

    #[test]
    fn by_hand() {
        // g_p 2, g_i 0.5, g_d 0.1; dt 0.01; target 4, measurement 1 after 0.9
        // error 3; rate (1-0.9)/0.01 = 10; integral 0 + 3*0.01 = 0.03
        // q = 2*3 + 0.5*0.03 - 0.1*10 = 6 + 0.015 - 1 = 5.015
        let (g_p, g_i, g_d) = (v(&[2.0]), v(&[0.5]), v(&[0.1]));
        let gains = Gains {
            g_p: &g_p,
            g_i: &g_i,
            g_d: &g_d,
        };
        let mut pid = Pid::new(1, 1.0);
        pid.enter(&v(&[0.9]), &v(&[0.0]), gains);
        let mut out = v(&[0.0]);
        let sat = pid.update(
            &v(&[4.0]),
            &v(&[1.0]),
            gains,
            0.01,
            &[-10.0],
            &[10.0],
            &mut out,
        );
        assert!(!sat);
        assert!((out[0] - 5.015).abs() < 1e-12, "{}", out[0]);
        assert!((pid.integral()[0] - 0.03).abs() < 1e-15);
    }

    #[test]
    fn setpoint_step_gives_no_derivative_kick() {
        // With only a derivative gain, a step in the target while the measurement is constant
        // must command nothing.
        let (g_p, g_i, g_d) = (v(&[0.0]), v(&[0.0]), v(&[5.0]));
        let gains = Gains {
            g_p: &g_p,
            g_i: &g_i,
            g_d: &g_d,
        };
        let mut pid = Pid::new(1, 1.0);
        pid.enter(&v(&[2.0]), &v(&[0.0]), gains);
        let mut out = v(&[0.0]);
        pid.update(
            &v(&[0.0]),
            &v(&[2.0]),
            gains,
            0.004,
            &[-5.0],
            &[5.0],
            &mut out,
        );
        pid.update(
            &v(&[10.0]),
            &v(&[2.0]),
            gains,
            0.004,
            &[-5.0],
            &[5.0],
            &mut out,
        );
        assert_eq!(out[0], 0.0);
    }

    #[test]
    fn the_derivative_is_low_passed() {
        // A measurement step of 1 with alpha 0.25: the rate seen is 0.25 * (1 / dt), not 1 / dt.
        let (g_p, g_i, g_d) = (v(&[0.0]), v(&[0.0]), v(&[1.0]));
        let gains = Gains {
            g_p: &g_p,
            g_i: &g_i,
            g_d: &g_d,
        };
        let mut pid = Pid::new(1, 0.25);
        pid.enter(&v(&[0.0]), &v(&[0.0]), gains);
        let mut out = v(&[0.0]);
        pid.update(
            &v(&[0.0]),
            &v(&[1.0]),
            gains,
            0.01,
            &[-1e3],
            &[1e3],
            &mut out,
        );
        assert!((out[0] + 25.0).abs() < 1e-12, "{}", out[0]);
        // Next tick, no change in the measurement: the filtered rate decays by (1 - alpha).
        pid.update(
            &v(&[0.0]),
            &v(&[1.0]),
            gains,
            0.01,
            &[-1e3],
            &[1e3],
            &mut out,
        );
        assert!((out[0] + 18.75).abs() < 1e-12, "{}", out[0]);
    }

    #[test]
    fn anti_windup_holds_the_integral_while_saturated() {
        let (g_p, g_i, g_d) = (v(&[1.97]), v(&[0.5]), v(&[0.0]));
        let gains = Gains {
            g_p: &g_p,
            g_i: &g_i,
            g_d: &g_d,
        };
        let mut pid = Pid::new(1, 1.0);
        pid.enter(&v(&[0.0]), &v(&[0.0]), gains);
        let mut out = v(&[0.0]);
        // error 10 N: 19.7 ml/s wanted, limit 5: saturated from the first step on.
        let sat = pid.update(
            &v(&[10.0]),
            &v(&[0.0]),
            gains,
            0.004,
            &[-5.0],
            &[5.0],
            &mut out,
        );
        assert!(sat);
        let held = pid.integral()[0];
        for _ in 0..1000 {
            pid.update(
                &v(&[10.0]),
                &v(&[0.0]),
                gains,
                0.004,
                &[-5.0],
                &[5.0],
                &mut out,
            );
        }
        assert_eq!(out[0], 5.0);
        assert_eq!(pid.integral()[0], held, "integral grew while saturated");
        // Once the error reverses, integration resumes at once.
        pid.update(
            &v(&[-1.0]),
            &v(&[0.0]),
            gains,
            0.004,
            &[-5.0],
            &[5.0],
            &mut out,
        );
        assert!(pid.integral()[0] < held);
    }

    /// The SFA paper's PD (G_I = 0) held at a steady error for 10 s, then given G_I 0.02
    /// by `retune`: the flow must not step. The old law integrated all along (I = 10 N s), so
    /// the first tick after the change jumped by 0.02 * 10 = 0.2 ml/s.
    #[test]
    fn no_integration_while_g_i_is_zero_so_a_later_g_i_does_not_step_the_flow() {
        let (g_p, g_i, g_d) = (v(&[1.97]), v(&[0.0]), v(&[0.2]));
        let pd = Gains {
            g_p: &g_p,
            g_i: &g_i,
            g_d: &g_d,
        };
        let mut pid = Pid::new(1, 1.0);
        pid.enter(&v(&[2.0]), &v(&[0.0]), pd);
        let mut out = v(&[0.0]);
        for _ in 0..2500 {
            pid.update(&v(&[3.0]), &v(&[2.0]), pd, 0.004, &[-5.0], &[5.0], &mut out);
        }
        assert_eq!(pid.integral()[0], 0.0, "the integral grew with G_I = 0");
        let before = out[0];
        let g_i_new = v(&[0.02]);
        pid.retune(g_i.as_slice(), g_i_new.as_slice());
        let pi = Gains {
            g_i: &g_i_new,
            ..pd
        };
        pid.update(&v(&[3.0]), &v(&[2.0]), pi, 0.004, &[-5.0], &[5.0], &mut out);
        // One tick of integration of the 1 N error is all that may change: 0.02 * 0.004.
        assert!(
            (out[0] - before - 0.02 * 1.0 * 0.004).abs() < 1e-12,
            "{before} -> {}",
            out[0]
        );
    }

    /// A PI loop with an integral term of 0.4 ml/s, G_I raised tenfold: the integral term, and
    /// with zero error the flow, continue. The old `set_gains` kept I, so the term jumped to 4.
    #[test]
    fn a_gain_change_keeps_the_integral_term_continuous() {
        let (g_p, g_i, g_d) = (v(&[1.97]), v(&[0.02]), v(&[0.0]));
        let gains = Gains {
            g_p: &g_p,
            g_i: &g_i,
            g_d: &g_d,
        };
        let mut pid = Pid::new(1, 1.0);
        pid.enter(&v(&[3.0]), &v(&[0.4]), gains);
        let g_i_new = v(&[0.2]);
        pid.retune(g_i.as_slice(), g_i_new.as_slice());
        let tuned = Gains {
            g_i: &g_i_new,
            ..gains
        };
        let mut out = v(&[0.0]);
        pid.update(
            &v(&[3.0]),
            &v(&[3.0]),
            tuned,
            0.004,
            &[-5.0],
            &[5.0],
            &mut out,
        );
        assert!((out[0] - 0.4).abs() < 1e-12, "{}", out[0]);
        assert!((pid.integral()[0] - 2.0).abs() < 1e-12);
        // To G_I = 0 the term is dropped, and nothing integrates after.
        let zero = v(&[0.0]);
        pid.retune(g_i_new.as_slice(), zero.as_slice());
        assert_eq!(pid.integral()[0], 0.0);
    }

    #[test]
    fn bumpless_entry_continues_the_previous_flow() {
        let (g_p, g_i, g_d) = (v(&[1.97]), v(&[0.02]), v(&[0.0]));
        let gains = Gains {
            g_p: &g_p,
            g_i: &g_i,
            g_d: &g_d,
        };
        let mut pid = Pid::new(1, 1.0);
        pid.enter(&v(&[3.0]), &v(&[0.4]), gains);
        let mut out = v(&[0.0]);
        // zero error: output is the previous flow (up to one step of integration of zero)
        pid.update(
            &v(&[3.0]),
            &v(&[3.0]),
            gains,
            0.004,
            &[-5.0],
            &[5.0],
            &mut out,
        );
        assert!((out[0] - 0.4).abs() < 1e-12);
    }
}
