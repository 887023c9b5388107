//! One control step: sample in, flow command and telemetry record out.

use nalgebra::{DMatrix, DVector};

use crate::control::config::{pseudo_inverse, LawConfig, StepConfig};
use crate::control::config::{Estimator, OnlineUpdate};
use crate::control::estimator::{
    actuator_force, actuator_force_compensated, cartesian_force, cartesian_force_from_table,
    external_pressure, external_pressure_compensated, play, play_input_ml, relax,
};
use crate::control::filter::{ema_alpha, ema_update, subtract_offset};
use crate::control::online::OnlineCalibration;
use crate::control::pid::{Gains, Pid};
use crate::control::plausibility::{self, StuckBounds, StuckDetector, LIMIT_DEBOUNCE_SAMPLES};
use crate::control::{Fault, Mode};
use crate::sample::{device_flags, Sample, MAX_CHANNELS};
use crate::telemetry::{self, flags, Layout};

/// The controller's state between ticks, and the buffers of one tick.
///
/// `ControlStep` owns every buffer it needs, allocated in `new`; `step` allocates nothing,
/// takes no lock and makes no syscall. It knows nothing of clocks or threads (see `runtime`).
pub struct ControlStep {
    cfg: StepConfig,
    h_pinv: DMatrix<f64>,
    alpha: f64,
    layout: Layout,

    mode: Mode,
    fault: Option<Fault>,
    stale_streak: u32,
    /// New samples in a row with some raw pressure above `pressure_max_kpa` / below
    /// `pressure_min_kpa` (see `plausibility`).
    over_pressure_streak: u32,
    under_pressure_streak: u32,
    /// New samples in a row whose force estimate is beyond 1.5 x `force_max_n`.
    over_force_streak: u32,
    stuck: StuckDetector,
    primed: bool,
    /// `Sample::time_s` of the last sample differenced, and the time step to it (s; 0 on a
    /// tick without a new sample, so nothing is integrated or differentiated twice).
    last_sample_s: f64,
    sample_dt_s: f64,

    pressure_raw: DVector<f64>,
    pressure: DVector<f64>,
    /// The filtered pressure's rate over the last new sample (kPa/s), for the pressure guard.
    pressure_rate: DVector<f64>,
    volume: DVector<f64>,
    prev_volume: DVector<f64>,
    flow_raw: DVector<f64>,
    flow: DVector<f64>,
    p_ext: DVector<f64>,
    /// Each actuator's play-operator memory (ml), for the compensated hysteresis.
    play_ml: DVector<f64>,
    /// Each actuator's relaxation-observer memory (ml of extension relaxed to).
    relaxed_ml: DVector<f64>,
    force_act: DVector<f64>,
    force: DVector<f64>,
    target_act: DVector<f64>,
    setpoint: DVector<f64>,
    flow_cmd: DVector<f64>,
    lower: [f64; MAX_CHANNELS],
    upper: [f64; MAX_CHANNELS],
    pid: Pid,
    /// Whether the tip may be touching something (the default: no online update).
    in_contact: bool,
    online: OnlineCalibration,
}

impl ControlStep {
    /// `cfg` (every section but `runtime`: `ControllerConfig::split`) must have passed
    /// `validate()`.
    pub fn new(cfg: StepConfig) -> Self {
        let (n, m) = (cfg.n(), cfg.m());
        Self {
            h_pinv: pseudo_inverse(&cfg.law.h),
            alpha: ema_alpha(cfg.law.ema_cutoff_hz, cfg.law.rate_hz),
            layout: Layout::new(n, m),
            mode: Mode::Idle,
            fault: None,
            stale_streak: 0,
            over_pressure_streak: 0,
            under_pressure_streak: 0,
            over_force_streak: 0,
            stuck: StuckDetector::default(),
            primed: false,
            last_sample_s: 0.0,
            sample_dt_s: 0.0,
            pressure_raw: DVector::zeros(n),
            pressure: DVector::zeros(n),
            pressure_rate: DVector::zeros(n),
            volume: DVector::zeros(n),
            prev_volume: DVector::zeros(n),
            flow_raw: DVector::zeros(n),
            flow: DVector::zeros(n),
            p_ext: DVector::zeros(n),
            play_ml: DVector::zeros(n),
            relaxed_ml: DVector::zeros(n),
            force_act: DVector::zeros(n),
            force: DVector::zeros(m),
            target_act: DVector::zeros(n),
            setpoint: DVector::from_element(m, f64::NAN),
            flow_cmd: DVector::zeros(n),
            lower: [0.0; MAX_CHANNELS],
            upper: [0.0; MAX_CHANNELS],
            pid: Pid::new(n, ema_alpha(cfg.law.derivative_cutoff_hz, cfg.law.rate_hz)),
            in_contact: true,
            online: OnlineCalibration::new(&cfg.law),
            cfg,
        }
    }

    pub fn config(&self) -> &StepConfig {
        &self.cfg
    }
    pub fn layout(&self) -> Layout {
        self.layout
    }
    pub fn mode(&self) -> Mode {
        self.mode
    }
    pub fn fault(&self) -> Option<Fault> {
        self.fault
    }
    pub fn flow_cmd(&self) -> &[f64] {
        self.flow_cmd.as_slice()
    }

    /// Switch mode at a tick boundary. Entering force control is bumpless (see `pid`).
    /// Ignored while a fault is latched: only `clear_fault` leaves a fault.
    pub fn set_mode(&mut self, mode: Mode) {
        if self.fault.is_some() {
            return;
        }
        if let Mode::Force { force_n } = mode {
            if !matches!(self.mode, Mode::Force { .. }) {
                let gains = gains_of(&self.cfg.law);
                self.pid.enter(&self.force_act, &self.flow_cmd, gains);
            }
            let m = self.cfg.m();
            self.setpoint.copy_from_slice(&force_n[..m]);
            self.target_act.gemv(1.0, &self.h_pinv, &self.setpoint, 0.0);
        } else {
            self.setpoint.fill(f64::NAN);
        }
        self.mode = mode;
    }

    /// Volume hold at the volumes of the last sample.
    /// Declare whether the tip may be in contact. Out of contact, with `online_update = rls`,
    /// each settled sample re-calibrates K_V's diagonal and P_0 (see `control::online`).
    pub fn set_in_contact(&mut self, in_contact: bool) {
        self.in_contact = in_contact;
    }

    pub fn in_contact(&self) -> bool {
        self.in_contact
    }

    /// The online re-calibration's count of settled samples used so far.
    pub fn online_updates(&self) -> u64 {
        self.online.updates()
    }

    pub fn hold_current(&mut self) {
        let mut volume_ml = [0.0; MAX_CHANNELS];
        volume_ml[..self.cfg.n()].copy_from_slice(self.volume.as_slice());
        self.set_mode(Mode::VolumeHold { volume_ml });
    }

    /// Replace the PID gains (n each, validated by the caller), bumplessly: the integral is
    /// rescaled so the integral term G_I I continues (see `pid`).
    pub fn set_gains(&mut self, g_p: &[f64], g_i: &[f64], g_d: &[f64]) {
        self.pid.retune(self.cfg.law.g_i.as_slice(), g_i);
        self.cfg.law.g_p.copy_from_slice(g_p);
        self.cfg.law.g_i.copy_from_slice(g_i);
        self.cfg.law.g_d.copy_from_slice(g_d);
    }

    /// Latch a fault detected outside the step (e.g. an overrun streak): zero flow, idle.
    pub fn latch(&mut self, fault: Fault) {
        if self.fault.is_none() {
            self.fault = Some(fault);
        }
        self.mode = Mode::Idle;
        self.setpoint.fill(f64::NAN);
        self.flow_cmd.fill(0.0);
    }

    /// Leave a latched fault, resuming in idle. The filters start again from the next sample:
    /// after a reconnect the device clock restarts, and what was filtered before the fault is
    /// stale anyway.
    pub fn clear_fault(&mut self) {
        self.fault = None;
        self.stale_streak = 0;
        self.over_pressure_streak = 0;
        self.under_pressure_streak = 0;
        self.over_force_streak = 0;
        self.stuck.reset();
        self.mode = Mode::Idle;
        self.primed = false;
    }

    /// One tick. Writes the flow command (read it with `flow_cmd`) and the telemetry record
    /// (`record.len() == layout().width()`); `t_s`, `tick`, `lateness_ns` and `compute_ns` are
    /// the caller's to fill.
    pub fn step(&mut self, sample: &Sample, record: &mut [f64]) {
        let n = self.cfg.n();
        let mut tick_flags = 0u32;

        self.pressure_raw.copy_from_slice(&sample.pressure_kpa[..n]);
        subtract_offset(&mut self.pressure_raw, &self.cfg.law.pressure_offset_kpa); // the tare
        self.volume.copy_from_slice(&sample.volume_ml[..n]);
        let valid = self
            .pressure_raw
            .iter()
            .chain(self.volume.iter())
            .all(|x| x.is_finite());

        // A new sample is one that is fresh and newer on the plant's clock (a repeat of the
        // same measurement carries no new information).
        let new_sample = sample.fresh && (!self.primed || sample.time_s > self.last_sample_s);
        self.sample_dt_s = 0.0;
        if !valid {
            self.latch(Fault::SensorInvalid);
        } else if !new_sample {
            tick_flags |= flags::STALE;
            self.stale_streak += 1;
            // A separate device's link is judged by sample age on the loop thread (see
            // runtime): there, two free-running clocks make single stale ticks normal.
            let in_process = sample.host_time_ns.is_none();
            if in_process && self.stale_streak >= self.cfg.limits.stale_limit_ticks {
                self.latch(Fault::StaleSamples);
            }
        } else {
            self.stale_streak = 0;
            self.filter_and_differentiate(sample);
            self.check_new_sample();
            if self.update_online() {
                tick_flags |= flags::ONLINE;
            }
        }
        if sample.device_flags != 0 {
            tick_flags |= flags::DEVICE;
            if sample.device_flags & device_flags::FAULT_MASK != 0 {
                self.latch(Fault::DeviceFault);
            }
        }

        match self.cfg.compensated.estimator {
            Estimator::Paper => {
                external_pressure(
                    &self.pressure,
                    &self.volume,
                    &self.flow,
                    &self.cfg.law.k_v,
                    &self.cfg.law.d_v,
                    &self.cfg.law.p0,
                    &mut self.p_ext,
                );
                actuator_force(&self.p_ext, self.cfg.law.a, &mut self.force_act);
                cartesian_force(&self.cfg.law.h, &self.force_act, &mut self.force);
            }
            Estimator::Compensated => {
                external_pressure_compensated(
                    &self.cfg.law,
                    &self.cfg.compensated,
                    &self.pressure,
                    &self.volume,
                    &self.flow,
                    &self.play_ml,
                    &self.relaxed_ml,
                    &mut self.p_ext,
                );
                if self.cfg.compensated.ha_table.nrows() == 0 {
                    actuator_force_compensated(
                        self.cfg.law.a,
                        &self.cfg.compensated,
                        &self.p_ext,
                        &self.volume,
                        &mut self.force_act,
                    );
                    cartesian_force(&self.cfg.law.h, &self.force_act, &mut self.force);
                } else {
                    // The table gives the Cartesian force; the PID works in actuator space,
                    // so the actuator forces are what H+ makes of it (exact for a square H).
                    cartesian_force_from_table(
                        &self.cfg.compensated,
                        &self.p_ext,
                        &self.volume,
                        &mut self.force,
                    );
                    self.force_act.gemv(1.0, &self.h_pinv, &self.force, 0.0);
                }
            }
        }

        // The loop's own output (`plausibility`): an estimate that is no force latches at
        // once, before the PID could integrate it; the command is checked before it goes out.
        if plausibility::estimate_invalid(self.force.as_slice()) {
            self.latch(Fault::EstimateInvalid);
        } else if valid && new_sample {
            self.check_force();
        }

        tick_flags |= self.command();
        if plausibility::command_invalid(self.flow_cmd.as_slice()) {
            self.latch(Fault::EstimateInvalid); // zeroes the command this tick
        }
        if self.fault.is_some() {
            tick_flags |= flags::FAULT;
        }
        self.write_record(sample, tick_flags, record);
    }

    /// The checks of a new, finite sample's raw readings (see `plausibility`): the pressure
    /// limits on the raw, tared pressure (debounced over new samples), and a stuck transducer.
    fn check_new_sample(&mut self) {
        let (max_kpa, min_kpa) = (
            self.cfg.limits.pressure_max_kpa,
            self.cfg.limits.pressure_min_kpa,
        );
        let above = self.pressure_raw.iter().any(|&p| p > max_kpa);
        let below = self.pressure_raw.iter().any(|&p| p < min_kpa);
        self.over_pressure_streak = plausibility::limit_streak(self.over_pressure_streak, above);
        self.under_pressure_streak = plausibility::limit_streak(self.under_pressure_streak, below);
        if self.over_pressure_streak >= LIMIT_DEBOUNCE_SAMPLES {
            self.latch(Fault::OverPressure);
        }
        if self.under_pressure_streak >= LIMIT_DEBOUNCE_SAMPLES {
            self.latch(Fault::UnderPressure);
        }
        let bounds = StuckBounds {
            band_kpa: self.cfg.limits.stuck_band_kpa,
            volume_ml: self.cfg.limits.stuck_volume_ml,
            step_max_ml: plausibility::counter_step_max_ml(
                self.cfg.limits.flow_limit_ml_s,
                self.sample_dt_s,
            ),
        };
        if self.fault.is_none()
            && self
                .stuck
                .update(self.pressure_raw.as_slice(), self.volume.as_slice(), bounds)
                .is_some()
        {
            self.latch(Fault::SensorStuck);
        }
    }

    /// The estimate's check on a new sample, in every mode (a force estimate means the same
    /// whatever the pumps are told to do): beyond 1.5 x `force_max_n` on two new samples in a
    /// row, as the pressure limits (a one-sample glitch through a fast filter is not a force).
    /// An estimate that is no force at all is `estimate_invalid`, checked before this.
    fn check_force(&mut self) {
        let force_max_n = self.cfg.limits.force_max_n;
        let beyond = self
            .force
            .iter()
            .any(|&f| plausibility::over_force(f, force_max_n));
        self.over_force_streak = plausibility::limit_streak(self.over_force_streak, beyond);
        if self.over_force_streak >= LIMIT_DEBOUNCE_SAMPLES {
            self.latch(Fault::OverForce);
        }
    }

    /// The online re-calibration's step on a new sample: only when it is on, the tip is
    /// declared free, no fault is latched and every flow is settled (no damping to explain).
    /// True when it updated.
    fn update_online(&mut self) -> bool {
        if self.cfg.online.online_update != OnlineUpdate::Rls
            || self.in_contact
            || self.fault.is_some()
        {
            return false;
        }
        let limit = self.cfg.online.online_flow_max_ml_s;
        let settled = self.flow.iter().all(|q| q.abs() < limit);
        if settled {
            self.online.update(
                &mut self.cfg,
                &self.pressure,
                &self.volume,
                &self.flow,
                &self.play_ml,
                &self.relaxed_ml,
            );
        }
        settled
    }

    /// What actuator i's play operator follows, from the filtered pressure.
    fn play_input_ml(&self, i: usize) -> f64 {
        play_input_ml(&self.cfg.compensated, i, self.volume[i], &self.pressure)
    }

    /// EMA on pressure; flow through the same EMA, from the pump's measured flow where the
    /// plant reports it, else from the volume difference over the actual time between the two
    /// samples (a skipped slot or a lost sample is not a spike).
    fn filter_and_differentiate(&mut self, sample: &Sample) {
        if !self.primed {
            // Start the filter at the first reading, not at zero: no start-up transient.
            self.pressure.copy_from(&self.pressure_raw);
            self.prev_volume.copy_from(&self.volume);
            // The body starts relaxed and its hysteresis centred where the loop finds it.
            for i in 0..self.volume.len() {
                self.play_ml[i] = self.play_input_ml(i);
                self.relaxed_ml[i] = self.play_input_ml(i);
            }
            self.last_sample_s = sample.time_s;
            self.primed = true;
        }
        let dt_s = sample.time_s - self.last_sample_s;
        self.pressure_rate.copy_from(&self.pressure);
        ema_update(&mut self.pressure, &self.pressure_raw, self.alpha);
        for (rate, &now) in self.pressure_rate.iter_mut().zip(self.pressure.iter()) {
            *rate = volume_rate(*rate, now, dt_s, 0.0); // the same difference quotient
        }
        for i in 0..self.volume.len() {
            let input = self.play_input_ml(i);
            self.play_ml[i] = play(
                self.play_ml[i],
                input,
                self.cfg.compensated.hysteresis_width_ml,
            );
            self.relaxed_ml[i] = relax(
                self.relaxed_ml[i],
                input,
                dt_s,
                self.cfg.compensated.relaxation_tau_s,
            );
        }
        for i in 0..self.volume.len() {
            let measured = sample.flow_ml_s[i];
            self.flow_raw[i] = if measured.is_finite() {
                measured
            } else {
                volume_rate(self.prev_volume[i], self.volume[i], dt_s, self.flow_raw[i])
            };
        }
        ema_update(&mut self.flow, &self.flow_raw, self.alpha);
        self.prev_volume.copy_from(&self.volume);
        self.last_sample_s = sample.time_s;
        self.sample_dt_s = dt_s;
    }

    /// The flow command for the current mode; returns the flags it raised.
    fn command(&mut self) -> u32 {
        let mut raised = self.volume_bounds();
        match (self.fault, self.mode) {
            (Some(_), _) | (None, Mode::Idle) => self.flow_cmd.fill(0.0),
            (None, Mode::VolumeHold { volume_ml }) => {
                let mut saturated = false;
                let gain = self.cfg.law.volume_gain_per_s;
                for (i, q) in self.flow_cmd.iter_mut().enumerate() {
                    let want = gain * (volume_ml[i] - self.volume[i]);
                    *q = want.clamp(self.lower[i], self.upper[i]);
                    saturated |= *q != want;
                }
                if saturated {
                    raised |= flags::SATURATED;
                }
            }
            (None, Mode::Flow { flow_ml_s }) => {
                for (i, q) in self.flow_cmd.iter_mut().enumerate() {
                    *q = flow_ml_s[i].clamp(self.lower[i], self.upper[i]);
                }
            }
            (None, Mode::Force { .. }) => {
                let n = self.cfg.n();
                let gains = gains_of(&self.cfg.law);
                let saturated = self.pid.update(
                    &self.target_act,
                    &self.force_act,
                    gains,
                    self.sample_dt_s,
                    &self.lower[..n],
                    &self.upper[..n],
                    &mut self.flow_cmd,
                );
                if saturated {
                    raised |= flags::SATURATED;
                }
            }
        }
        if self.pressure_guard_held() {
            raised |= flags::PRESSURE_GUARD;
        }
        raised
    }

    /// Whether the pressure guard held some pump's inflow this tick: in force control, its
    /// bound narrowed below the flow limit by the guard (not by the volume limit), and the
    /// command clipped to it.
    fn pressure_guard_held(&self) -> bool {
        if self.fault.is_some() || !matches!(self.mode, Mode::Force { .. }) {
            return false;
        }
        let lim = &self.cfg.limits;
        (0..self.cfg.n()).any(|i| {
            self.upper[i] < lim.flow_limit_ml_s
                && self.volume[i] < lim.volume_max_ml
                && self.flow_cmd[i] >= self.upper[i]
        })
    }

    /// Flow bounds per channel: the flow limit, with flow further out refused at a volume limit
    /// and, in force control, inflow narrowed near the pressure limit
    /// (`plausibility::pressure_guard_upper`). Only there: in force control the pressure is the
    /// controller's choice, and it must not choose one that faults; a volume or a flow is the
    /// caller's command, and one the line cannot take latches `over_pressure`, as it says.
    fn volume_bounds(&mut self) -> u32 {
        let force_control = matches!(self.mode, Mode::Force { .. });
        let lim = &self.cfg.limits;
        let limit = lim.flow_limit_ml_s;
        let mut raised = 0;
        for i in 0..self.cfg.n() {
            self.lower[i] = -limit;
            self.upper[i] = if force_control {
                plausibility::pressure_guard_upper(
                    self.pressure[i],
                    self.pressure_rate[i],
                    limit,
                    lim.pressure_max_kpa,
                    lim.pressure_guard_kpa,
                    lim.pressure_guard_horizon_s,
                )
            } else {
                limit
            };
            if self.volume[i] >= lim.volume_max_ml {
                self.upper[i] = 0.0;
                raised |= flags::VOLUME_GUARD;
            }
            if self.volume[i] <= lim.volume_min_ml {
                self.lower[i] = 0.0;
                raised |= flags::VOLUME_GUARD;
            }
        }
        raised
    }

    fn write_record(&self, sample: &Sample, tick_flags: u32, record: &mut [f64]) {
        let l = self.layout;
        let (n, m) = (l.n, l.m);
        record[telemetry::MODE] = telemetry::int_slot(i64::from(self.mode.code()));
        record[telemetry::FLAGS] = telemetry::int_slot(i64::from(tick_flags));
        let fault = self.fault.map_or(0, |f| f as u8);
        record[telemetry::FAULT] = telemetry::int_slot(i64::from(fault));
        let put = |record: &mut [f64], at: usize, xs: &[f64]| {
            record[at..at + xs.len()].copy_from_slice(xs);
        };
        put(record, l.pressure_raw_kpa(), self.pressure_raw.as_slice());
        put(record, l.pressure_kpa(), self.pressure.as_slice());
        put(record, l.volume_ml(), self.volume.as_slice());
        put(record, l.flow_ml_s(), self.flow.as_slice());
        put(record, l.force_act_n(), self.force_act.as_slice());
        put(record, l.flow_cmd_ml_s(), self.flow_cmd.as_slice());
        put(record, l.force_n(), self.force.as_slice());
        put(record, l.force_setpoint_n(), self.setpoint.as_slice());
        let truth = &mut record[l.force_true_n()..l.force_true_n() + m];
        truth.copy_from_slice(&sample.force_true_n[..m]);
        put(
            record,
            l.extension_true_mm(),
            &sample.extension_true_mm[..n],
        );
        put(record, l.torque_true_nm(), &sample.torque_true_nm);
        let k_v_diag = &mut record[l.k_v_diag_kpa_per_ml()..l.k_v_diag_kpa_per_ml() + n];
        for (i, slot) in k_v_diag.iter_mut().enumerate() {
            *slot = self.cfg.law.k_v[(i, i)];
        }
        put(record, l.p0_kpa(), self.cfg.law.p0.as_slice());
        debug_assert_eq!(record.len(), l.width(), "record width for n={n} m={m}");
    }
}

/// Flow (ml/s) from two volumes `dt_s` apart; `previous` where no time passed (the first sample).
fn volume_rate(from_ml: f64, to_ml: f64, dt_s: f64, previous: f64) -> f64 {
    if dt_s > 0.0 {
        (to_ml - from_ml) / dt_s
    } else {
        previous
    }
}

fn gains_of(law: &LawConfig) -> Gains<'_> {
    Gains {
        g_p: &law.g_p,
        g_i: &law.g_i,
        g_d: &law.g_d,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::ControllerConfig;

    fn sample(pressure_kpa: f64, volume_ml: f64, fresh: bool) -> Sample {
        let mut s = Sample::default();
        s.pressure_kpa[0] = pressure_kpa;
        s.volume_ml[0] = volume_ml;
        s.fresh = fresh;
        s
    }

    /// A sample of a separate device (judged by age, not by a stale streak).
    fn device_sample(pressure_kpa: f64, volume_ml: f64, fresh: bool) -> Sample {
        Sample {
            host_time_ns: Some(0),
            ..sample(pressure_kpa, volume_ml, fresh)
        }
    }

    fn holding() -> (ControlStep, Vec<f64>) {
        let cfg = ControllerConfig::sfa_paper();
        let mut step = ControlStep::new(cfg.clone().into());
        let record = vec![0.0; step.layout().width()];
        step.set_mode(Mode::volume_hold(&[3.0], &cfg).unwrap());
        (step, record)
    }

    /// The tare comes off the raw reading before the EMA: a transducer reading 7.5 kPa high
    /// with that offset configured gives the same filtered pressure and force as a true one.
    #[test]
    fn the_pressure_offset_is_subtracted_before_the_filter() {
        let run = |reading_kpa: f64, offset_kpa: f64| {
            let mut cfg = ControllerConfig::sfa_paper();
            cfg.law.pressure_offset_kpa = nalgebra::DVector::from_element(1, offset_kpa);
            let mut step = ControlStep::new(cfg.into());
            let mut record = vec![0.0; step.layout().width()];
            for _ in 0..50 {
                step.step(&sample(reading_kpa, 2.0, true), &mut record);
            }
            let l = step.layout();
            (
                record[l.pressure_raw_kpa()],
                record[l.pressure_kpa()],
                record[l.force_n()],
            )
        };
        let (raw, filtered, force) = run(107.5, 7.5);
        let (raw0, filtered0, force0) = run(100.0, 0.0);
        assert_eq!(raw, raw0);
        assert!((filtered - filtered0).abs() < 1e-9 && (force - force0).abs() < 1e-9);
        assert!((filtered - 100.0).abs() < 1e-6, "{filtered}");
    }

    #[test]
    fn a_stale_streak_latches_stale_samples_with_zero_flow() {
        let (mut step, mut record) = holding();
        step.step(&sample(100.0, 2.0, true), &mut record);
        assert!(step.flow_cmd()[0] > 0.0);
        let limit = step.config().limits.stale_limit_ticks;
        for _ in 1..limit {
            step.step(&sample(100.0, 2.0, false), &mut record);
            assert_eq!(step.fault(), None);
        }
        step.step(&sample(100.0, 2.0, false), &mut record);
        assert_eq!(step.fault(), Some(Fault::StaleSamples));
        assert_eq!(step.flow_cmd()[0], 0.0);
        assert_eq!(
            telemetry::slot_int(record[telemetry::FAULT]),
            i64::from(Fault::StaleSamples as u8)
        );
    }

    #[test]
    fn a_separate_device_leaves_link_loss_to_the_age_check() {
        let (mut step, mut record) = holding();
        for _ in 0..100 {
            step.step(&device_sample(100.0, 2.0, false), &mut record);
        }
        assert_eq!(step.fault(), None);
        assert_eq!(
            telemetry::slot_int(record[telemetry::FLAGS]) as u32 & flags::STALE,
            flags::STALE
        );
    }

    /// Samples of a volume ramp at 1 ml/s taken at `times_s`, with pressure following K_V V.
    fn ramp_flows(times_s: &[f64], measured_flow_ml_s: f64) -> Vec<f64> {
        let cfg = ControllerConfig::sfa_paper();
        let mut step = ControlStep::new(cfg.into());
        let mut record = vec![0.0; step.layout().width()];
        let mut flows = Vec::new();
        for &t in times_s {
            let mut s = sample(44.0 * (2.0 + t), 2.0 + t, true);
            s.time_s = t;
            s.flow_ml_s[0] = measured_flow_ml_s;
            step.step(&s, &mut record);
            flows.push(step.flow_raw[0]);
        }
        flows
    }

    #[test]
    fn flow_uses_the_time_between_samples_not_the_nominal_period() {
        // 4 ms apart, then 12 ms (two slots skipped), then a repeat of the same sample (a doubled
        // read), then 8 ms (one sample lost): the rate is 1 ml/s throughout, never a spike.
        let flows = ramp_flows(&[0.0, 0.004, 0.008, 0.020, 0.020, 0.028], f64::NAN);
        for (i, q) in flows.iter().enumerate().skip(1) {
            assert!((q - 1.0).abs() < 1e-9, "sample {i}: {q} ml/s in {flows:?}");
        }
    }

    #[test]
    fn a_measured_flow_is_used_instead_of_the_volume_difference() {
        let flows = ramp_flows(&[0.0, 0.004, 0.008], 0.25);
        assert!(flows.iter().all(|q| *q == 0.25), "{flows:?}");
    }

    #[test]
    fn a_repeated_sample_is_stale_and_holds_the_pid() {
        let cfg = ControllerConfig::sfa_paper();
        let mut step = ControlStep::new(cfg.clone().into());
        let mut record = vec![0.0; step.layout().width()];
        step.set_mode(Mode::force(&[2.0], &cfg).unwrap());
        let mut s = sample(100.0, 2.0, true);
        s.time_s = 0.004;
        step.step(&s, &mut record);
        step.step(&s, &mut record);
        let integral = step.pid.integral()[0];
        let command = step.flow_cmd()[0];
        step.step(&s, &mut record); // the same measurement again: nothing new to act on
        assert_eq!(
            telemetry::slot_int(record[telemetry::FLAGS]) as u32 & flags::STALE,
            flags::STALE
        );
        assert_eq!(step.pid.integral()[0], integral);
        assert_eq!(step.flow_cmd()[0], command);
    }

    #[test]
    fn a_nan_reading_latches_sensor_invalid_and_clear_fault_resumes_idle() {
        let (mut step, mut record) = holding();
        step.step(&sample(f64::NAN, 2.0, true), &mut record);
        assert_eq!(step.fault(), Some(Fault::SensorInvalid));
        assert_eq!(step.flow_cmd()[0], 0.0);
        step.clear_fault();
        step.step(&sample(100.0, 2.0, true), &mut record);
        assert_eq!(step.fault(), None);
        assert_eq!(step.mode(), Mode::Idle);
        assert_eq!(step.flow_cmd()[0], 0.0);
    }

    /// A sample of the SFA at `t_s`, pressure and volume as given.
    fn at(t_s: f64, pressure_kpa: f64, volume_ml: f64) -> Sample {
        Sample {
            time_s: t_s,
            ..sample(pressure_kpa, volume_ml, true)
        }
    }

    /// Under a 1 Hz filter a spike to 900 kPa moves the filtered pressure by ~2.5 % per
    /// sample: the old check on it never latched during a 3-sample spike. On the raw pressure
    /// it latches on the spike's second sample; a lone sample beyond is not enough.
    #[test]
    fn a_raw_pressure_spike_latches_over_pressure_on_its_second_sample_under_a_slow_filter() {
        let mut cfg = ControllerConfig::sfa_paper();
        cfg.law.ema_cutoff_hz = 1.0;
        let mut step = ControlStep::new(cfg.into());
        let mut record = vec![0.0; step.layout().width()];
        let mut t = 0.0;
        let mut tick = |step: &mut ControlStep, p: f64| {
            t += 0.004;
            step.step(&at(t, p, 3.0), &mut record);
            step.fault()
        };
        for _ in 0..100 {
            assert_eq!(tick(&mut step, 110.0), None);
        }
        assert_eq!(tick(&mut step, 900.0), None, "one sample beyond: debounced");
        assert_eq!(tick(&mut step, 110.0), None);
        assert_eq!(tick(&mut step, 900.0), None);
        assert_eq!(tick(&mut step, 900.0), Some(Fault::OverPressure));
        assert_eq!(step.flow_cmd()[0], 0.0);
        // A stale tick neither counts nor resets: below the limit works the same way.
        let mut step = ControlStep::new(step.config().clone());
        let mut t = 0.0;
        for p in [0.0, -90.0] {
            t += 0.004;
            step.step(&at(t, p, 3.0), &mut record);
        }
        step.step(
            &Sample {
                fresh: false,
                ..at(t, -90.0, 3.0)
            },
            &mut record,
        );
        assert_eq!(step.fault(), None);
        step.step(&at(t + 0.004, -90.0, 3.0), &mut record);
        assert_eq!(step.fault(), Some(Fault::UnderPressure));
    }

    /// A transducer stuck at 0 kPa in force control: the estimate reads a pull, the PID
    /// inflates at the flow limit. The old step let the volume run on; now the pumps stop once
    /// 0.2 ml has gone in without the pressure moving.
    #[test]
    fn a_stuck_transducer_in_force_control_latches_sensor_stuck_within_0_2_ml() {
        let cfg = ControllerConfig::sfa_paper();
        let mut step = ControlStep::new(cfg.clone().into());
        let mut record = vec![0.0; step.layout().width()];
        step.set_mode(Mode::force(&[2.0], &cfg).unwrap());
        let mut volume_ml = 2.0;
        let mut t = 0.0;
        for _ in 0..250 {
            t += 0.004;
            step.step(&at(t, 0.0, volume_ml), &mut record);
            if step.fault().is_some() {
                break;
            }
            volume_ml += step.flow_cmd()[0] * 0.004;
        }
        assert_eq!(step.fault(), Some(Fault::SensorStuck));
        assert_eq!(step.flow_cmd()[0], 0.0);
        assert!(volume_ml < 2.0 + 0.2 + 0.03, "{volume_ml} ml");
    }

    /// A pressure that follows the volume at the paper's stiffness never looks stuck.
    #[test]
    fn a_transducer_that_follows_the_volume_is_not_stuck() {
        let cfg = ControllerConfig::sfa_paper();
        let mut step = ControlStep::new(cfg.clone().into());
        let mut record = vec![0.0; step.layout().width()];
        step.set_mode(Mode::flow(&[1.0], &cfg).unwrap());
        for k in 0..1000 {
            let v = 0.5 + 0.004 * f64::from(k);
            step.step(
                &at(0.004 * f64::from(k + 1), 44.0 * v - 24.0, v),
                &mut record,
            );
        }
        assert_eq!(step.fault(), None);
    }

    /// An estimate beyond 1.5 x `force_max_n` latches `over_force` in any mode (here volume
    /// hold); at 1.4 x it does not.
    #[test]
    fn an_estimate_beyond_one_and_a_half_times_the_force_limit_latches_over_force() {
        let run = |force_n: f64| {
            // A pressure limit above what these forces need, so that it does not latch first.
            let mut cfg = ControllerConfig::sfa_paper();
            cfg.limits.pressure_max_kpa = 3000.0;
            let mut step = ControlStep::new(cfg.clone().into());
            let mut record = vec![0.0; step.layout().width()];
            step.set_mode(Mode::volume_hold(&[3.0], &cfg).unwrap());
            // The pressure that explains force_n at 3 ml: P = K_V V + f / a.
            let p = cfg.law.k_v[(0, 0)] * 3.0 + force_n / cfg.law.a;
            for k in 0..5 {
                step.step(&at(0.004 * f64::from(k + 1), p, 3.0), &mut record);
            }
            (step.fault(), step.flow_cmd()[0])
        };
        let limit = ControllerConfig::sfa_paper().limits.force_max_n;
        assert_eq!(run(1.4 * limit).0, None);
        assert_eq!(run(1.6 * limit), (Some(Fault::OverForce), 0.0));
    }

    /// A finite reading that the estimate cannot hold (a volume of 1e307 ml: K_V V overflows)
    /// latches `estimate_invalid` on that very tick, with zero flow in its record, and no
    /// other fault first: the raw readings are finite and a lone sample is debounced.
    #[test]
    fn a_sample_that_makes_the_estimate_non_finite_latches_estimate_invalid_with_zero_flow() {
        let cfg = ControllerConfig::sfa_paper();
        let mut step = ControlStep::new(cfg.clone().into());
        let mut record = vec![0.0; step.layout().width()];
        step.set_mode(Mode::force(&[3.0], &cfg).unwrap());
        step.step(&at(0.004, 120.0, 3.0), &mut record);
        assert_eq!(step.fault(), None);
        assert!(step.flow_cmd()[0] != 0.0);
        step.step(&at(0.008, 120.0, 1e307), &mut record);
        let l = step.layout();
        assert!(!record[l.force_n()].is_finite(), "{}", record[l.force_n()]);
        assert_eq!(step.fault(), Some(Fault::EstimateInvalid));
        assert_eq!(step.flow_cmd()[0], 0.0);
        assert_eq!(record[l.flow_cmd_ml_s()], 0.0);
        assert_eq!(
            telemetry::slot_int(record[telemetry::FAULT]),
            i64::from(Fault::EstimateInvalid as u8)
        );
    }

    /// An estimate beyond any physical force (10^5 N) latches at once too, not two samples
    /// later as `over_force` would.
    #[test]
    fn an_estimate_beyond_any_physical_force_latches_estimate_invalid_at_once() {
        let mut cfg = ControllerConfig::sfa_paper();
        cfg.limits.pressure_max_kpa = 3000.0;
        let p = cfg.law.k_v[(0, 0)] * 3.0 + 2.0 * plausibility::ESTIMATE_FORCE_MAX_N / cfg.law.a;
        let mut step = ControlStep::new(cfg.clone().into());
        let mut record = vec![0.0; step.layout().width()];
        step.set_mode(Mode::volume_hold(&[3.0], &cfg).unwrap());
        step.step(&at(0.004, 132.0, 3.0), &mut record);
        step.step(&at(0.008, p, 3.0), &mut record);
        assert_eq!(step.fault(), Some(Fault::EstimateInvalid));
        assert_eq!(step.flow_cmd()[0], 0.0);
    }

    /// Like the pressure limits, the force bound needs two new samples in a row: a one-sample
    /// glitch through the paper's 100 Hz filter does not stop the pumps; two do.
    #[test]
    fn over_force_is_debounced_over_two_new_samples() {
        let mut cfg = ControllerConfig::sfa_paper();
        cfg.limits.pressure_max_kpa = 3000.0;
        let p_glitch = cfg.law.k_v[(0, 0)] * 3.0 + 2.0 * cfg.limits.force_max_n / cfg.law.a;
        let mut step = ControlStep::new(cfg.into());
        let mut record = vec![0.0; step.layout().width()];
        let mut t = 0.0;
        let mut tick = |step: &mut ControlStep, p: f64| {
            t += 0.004;
            step.step(&at(t, p, 3.0), &mut record);
            step.fault()
        };
        assert_eq!(tick(&mut step, 132.0), None);
        assert_eq!(tick(&mut step, p_glitch), None);
        assert_eq!(tick(&mut step, 132.0), None);
        assert_eq!(tick(&mut step, 132.0), None);
        assert_eq!(tick(&mut step, p_glitch), None);
        assert_eq!(tick(&mut step, p_glitch), Some(Fault::OverForce));
    }

    /// The SFA paper's PD held in force control with a steady error, then given an integral
    /// gain: the old step had integrated the error all along, so the flow stepped by G_I I.
    #[test]
    fn giving_the_pd_law_an_integral_gain_later_does_not_step_the_flow() {
        let cfg = ControllerConfig::sfa_paper();
        let mut step = ControlStep::new(cfg.clone().into());
        let mut record = vec![0.0; step.layout().width()];
        // Pressure for 1 N at 3 ml; the setpoint is 3 N: a 2 N error, never closed.
        let p = cfg.law.k_v[(0, 0)] * 3.0 + 1.0 / cfg.law.a;
        let mut t = 0.0;
        let mut tick = |step: &mut ControlStep| {
            t += 0.004;
            step.step(&at(t, p, 3.0), &mut record);
            step.flow_cmd()[0]
        };
        step.set_mode(Mode::force(&[3.0], &cfg).unwrap());
        for _ in 0..2500 {
            tick(&mut step);
        }
        let before = tick(&mut step);
        step.set_gains(&[1.97], &[0.02], &[0.2]);
        let after = tick(&mut step);
        // One tick of integration of the 2 N error: 0.02 * 2 * 0.004 ml/s.
        assert!(
            (after - before - 0.02 * 2.0 * 0.004).abs() < 1e-9,
            "{before} -> {after}"
        );
    }

    /// The SEE's PI with an integral built up, G_I raised tenfold: the flow continues.
    #[test]
    fn raising_the_integral_gain_keeps_the_flow_continuous() {
        let cfg = ControllerConfig::sfa_paper();
        let mut step = ControlStep::new(cfg.clone().into());
        step.set_gains(&[1.97], &[0.02], &[0.0]);
        let mut record = vec![0.0; step.layout().width()];
        let p = cfg.law.k_v[(0, 0)] * 3.0 + 1.0 / cfg.law.a;
        let mut t = 0.0;
        let mut tick = |step: &mut ControlStep, pressure: f64| {
            t += 0.004;
            step.step(&at(t, pressure, 3.0), &mut record);
            step.flow_cmd()[0]
        };
        step.set_mode(Mode::force(&[3.0], &cfg).unwrap());
        for _ in 0..2500 {
            tick(&mut step, p);
        }
        // Now at the setpoint: the flow is the integral term alone, 0.02 * (2 N x 10 s).
        let p_at_setpoint = cfg.law.k_v[(0, 0)] * 3.0 + 3.0 / cfg.law.a;
        for _ in 0..10 {
            tick(&mut step, p_at_setpoint);
        }
        let before = tick(&mut step, p_at_setpoint);
        assert!((before - 0.4).abs() < 0.01, "{before}");
        step.set_gains(&[1.97], &[0.2], &[0.0]);
        let after = tick(&mut step, p_at_setpoint);
        assert!((after - before).abs() < 1e-9, "{before} -> {after}");
    }

    /// A clamped line (1500 kPa/ml) under a force demand it can only meet at ~880 kPa: the
    /// flow command alone, applied through a 15 ms pump lag as the simulator's, carried the
    /// pressure past 800 kPa (`over_pressure`); the guard stops the inflow in time, the
    /// pressure settles inside the guard and no fault latches.
    #[test]
    fn the_pressure_guard_keeps_a_stiff_line_below_the_limit_through_a_pump_lag() {
        let run = |guard_kpa: f64| {
            let mut cfg = ControllerConfig::sfa_paper();
            cfg.limits.pressure_guard_kpa = guard_kpa;
            let mut step = ControlStep::new(cfg.clone().into());
            let mut record = vec![0.0; step.layout().width()];
            let (mut volume_ml, mut flow_ml_s, mut t) = (3.0, 0.0, 0.0);
            let pressure = |v: f64| 130.0 + 1500.0 * (v - 3.0);
            step.step(&at(t, pressure(volume_ml), volume_ml), &mut record);
            // P_ext = P - 44 V: 15 N (x 48.5 kPa/N = 728 kPa) needs 0.5 ml in, ~880 kPa
            step.set_mode(Mode::force(&[15.0], &cfg).unwrap());
            let (mut peak, mut guarded) = (0.0_f64, false);
            for _ in 0..500 {
                let dt = 0.004;
                for _ in 0..40 {
                    flow_ml_s += (step.flow_cmd()[0] - flow_ml_s) * (dt / 40.0) / 0.015;
                    volume_ml += flow_ml_s * dt / 40.0;
                    peak = peak.max(pressure(volume_ml));
                }
                t += dt;
                step.step(&at(t, pressure(volume_ml), volume_ml), &mut record);
                let tick = telemetry::slot_int(record[telemetry::FLAGS]) as u32;
                guarded |= tick & flags::PRESSURE_GUARD != 0;
                if step.fault().is_some() {
                    break;
                }
            }
            (step.fault(), peak, guarded)
        };
        let (fault, peak, _) = run(0.0);
        assert_eq!(
            fault,
            Some(Fault::OverPressure),
            "without the guard: peak {peak}"
        );
        let (fault, peak, guarded) = run(50.0);
        assert_eq!(fault, None, "peak {peak} kPa");
        assert!(guarded && peak < 760.0, "peak {peak} kPa");
    }

    #[test]
    fn every_mode_code_has_its_name() {
        let cfg = ControllerConfig::sfa_paper();
        let modes = [
            Mode::Idle,
            Mode::volume_hold(&[3.0], &cfg).unwrap(),
            Mode::force(&[1.0], &cfg).unwrap(),
            Mode::flow(&[0.5], &cfg).unwrap(),
        ];
        assert_eq!(modes.len(), Mode::NAMES.len());
        for mode in modes {
            assert_eq!(Mode::name_of(mode.code()), Some(mode.name()));
        }
        assert_eq!(Mode::Idle.name(), "idle");
        assert_eq!(Mode::name_of(4), None);
    }
}
