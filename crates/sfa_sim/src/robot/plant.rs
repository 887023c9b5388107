//! `SimPlant`: the model stepped in time, with pumps and sensors, behind the `Plant` trait.

use super::model::{quantise, Model};
use super::params::{SimParams, P};
use super::solver::{equilibrium, solve, store, update_axes, Env, EnvLin, State};
use super::{Arr, Mat, N};
use crate::rng::Rng;
use nalgebra::Vector3;
use sfa_core::environment::{SimCommand, SimRobot, TransducerFault};
use sfa_core::error::ConfigError;
use sfa_core::plant::{device_flags, Plant, Sample, MAX_AXES, MAX_CHANNELS};

/// Stiffness of the load's cable while it sticks on its pulley (N/mm): the cable's own stretch.
/// Soft enough that the solver's first-order corrections after a load step (the air law is
/// linearised about the previous pressure) do not read as the plate reversing.
const CABLE_STICK_N_MM: f64 = 1.0;

/// The true internal state, for tests and analysis (the loop never sees it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truth {
    /// Liquid in each chamber (ml).
    pub volume_ml: [f64; MAX_CHANNELS],
    /// Volume delivered by each pump, in whole steps (ml): what the sample reports.
    pub pump_volume_ml: [f64; MAX_CHANNELS],
    /// Actual pump flow (ml/s), after clipping and the lag.
    pub flow_ml_s: [f64; MAX_CHANNELS],
    /// Chamber pressure (kPa), without line damping, noise or quantisation.
    pub pressure_kpa: [f64; MAX_CHANNELS],
    /// Line damping pressure at the current flow (kPa): transducer minus chamber, before noise.
    pub damping_kpa: [f64; MAX_CHANNELS],
    /// Extension of each actuator along its axis (mm).
    pub extension_mm: [f64; MAX_CHANNELS],
    /// Force of each hysteresis element (N).
    pub hysteresis_force_n: [f64; MAX_CHANNELS],
    /// Force of each stress relaxation element (N).
    pub relaxation_force_n: [f64; MAX_CHANNELS],
    /// Air entrapped in each line (ml at atmospheric pressure).
    pub air_volume_ml: [f64; MAX_CHANNELS],
    /// Zero offset the transducer of each line has drifted to (kPa).
    pub transducer_drift_kpa: [f64; MAX_CHANNELS],
    /// Tip plate position (mm).
    pub tip_mm: [f64; 3],
    /// True contact force the tip exerts on the environment, Cartesian (N).
    pub force_n: [f64; 3],
}

/// The simulated robot: a mechanistic model, not the estimator run backwards.
///
/// # Why it is built this way
///
/// A linear lumped plant would make the paper's estimator (P_ext = P - K_V V - D_V q - P_0,
/// f = H a P_ext) exact after calibration. This one is mechanistic instead: its *linearisation*
/// at 60 % inflation gives the paper's numbers (K_V ~ 44 kPa/ml, a ~ 1/48.5 N/kPa), and the
/// estimator's errors come from named effects, each with a parameter and a paper-sized default:
/// hysteresis, stress relaxation, entrapped air, the nonlinear transmission below 2.5 ml and its
/// swelling above, strain-stiffening, the mount's preload, axes that are not where the paper's H
/// assumes and tilt with inflation, the discontinuous line damping, pump lag and quantisation,
/// and sensor noise and drift. With the paper's configuration and procedures the defaults land
/// within 0.67x..1.5x of the paper's headline errors (`softforce.experiments.fidelity`).
///
/// # The model (lumped, quasi-static, n actuators on a rigid, massless 3D tip plate)
///
/// * **Geometry.** Actuator i has a unit axis `u_i` (azimuth `azimuth_deg`, inclined
///   `inclination_deg` from z when deflated, changing by `tilt_deg_per_ml` per ml in its
///   chamber: the SEE's actuators stand up as they fill, evaluated at the previous substep's
///   volume). Its extension is `x_i = u_i . p`, with `p` the plate position
///   (mm, p = 0 deflated). `U` is the 3 x n matrix of the axes. The SFA (n = 1) stands on a
///   linear guide (`backbone_stiffness_n_mm` = 1000, 1000, 0: stiff laterally, free in z) and
///   reports one force axis (z). The SEE (n = 3) is built a few degrees off the geometry the
///   paper's H assumes (0/120/240 deg, 30 deg): azimuths 4/122/235 deg, 43.5/47/44.5 deg
///   deflated, standing up 2 deg/ml (37.5..41 deg at 3 ml, 35.5..39 at 4 ml: its errors shrink
///   with inflation, as the paper's do), and reports x, y, z; its backbone (the elastic core and skin joining the three
///   actuators, 0.0035 N/mm in z only) is one of the two sources of coupling between actuators.
/// * **Pumps** (per channel). The command is clipped to +/- `flow_limit_ml_s` (5); the actual
///   flow follows it through a first-order lag `pump_lag_s` (0.015 s, integrated exactly); the
///   pump position integrates the flow and is held in [0, `volume_max_ml` = 5]: at a limit the
///   pump stops in that direction and, while commanded into it, `VOLUME_LIMIT` is set. The
///   delivered volume is the position rounded to whole steps of `pump_step_ml` (1e-4 ml: 0.004
///   kPa free, 0.14 kPa against a clamp).
/// * **Entrapped air** (per line, ideal gas, isothermal). `air_volume_ml` (0.02 ml at
///   `atmospheric_kpa` = 101.325) compresses to `V_air0 Patm / (Patm + P)`, so the liquid
///   reaching the chamber is `V_act = V_pump - (V_air0 - V_air(P))`. It softens the line, most
///   visibly against a clamp: the default lowers K_V by ~0.2 % and the clamped force per ml by
///   ~3 %; 0.2 ml lowers them by ~2 % and ~25 %. `SimCommand::AirVolume` changes it during a
///   run. Linearised about the previous substep's pressure, so the solve is implicit to first
///   order and stays stable with much air against a clamp (where an explicit law oscillates).
///   At 10 % of atmospheric (absolute) the line cavitates: a vapour cavity takes up whatever the
///   pumps withdraw, so a hard pull holds the chamber there instead of below vacuum.
/// * **Chamber.** Effective area
///   `A_i(V) = area_mm2 (1 - area_beta exp(-V_act / area_volume_scale_ml)) (1 + area_growth_per_ml V_act)`
///   (16.7 mm2, 0.6, 0.75 ml, 0.05/ml): the folds make the transmission strongly nonlinear below
///   2.5 ml (1/a = 64 kPa/N at 1 ml, 41 % off its value at 5 ml) and the swelling walls keep it
///   changing above (52 kPa/N at 2.5 ml to 45.5 at 5 ml: the paper's 48.5 +/- 3.25). `A * 1e-3` is both
///   N/kPa (force per pressure) and ml/mm (volume per extension). Radial compliance `C`
///   (ml/kPa): `compliance_ml_kpa` (~7e-4) on the diagonal and `compliance_coupling_ml_kpa`
///   (-1.0e-4) off it: the actuators share silicone, so inflating one squeezes the others
///   (with the backbone this gives K_V's off-diagonals of ~1.4 kPa/ml). Fluid balance:
///   `V_act = A x + C P`. Clamped, a pumped ml gives ~A/c = 28 N; free, an actuator extends
///   ~48 mm per ml (145 mm at 3 ml: lumped, not a drawing of the real SFA).
/// * **Body.** Elastic force `F_e = preload_n + k (x + stiffening_per_mm x^2 / 2)` for x > 0
///   (linear below), `k = stiffness_n_mm` (~0.009 N/mm): the silicone strain-stiffens
///   (0.01/mm), and the SFA is mounted pre-stretched (-0.41 N), which puts its pressure ~24 kPa
///   below the paper's K_V V, which has no intercept; linearised about the previous substep's
///   extension, like the air. Stress relaxation
///   as a Maxwell element in parallel, `k_r = relaxation_fraction k` (0.08) whose rest length
///   `x_r` relaxes to `x` with `relaxation_tau_s` (20 s): after a fast inflation to 3 ml and a
///   clamp, the contact force creeps up by ~0.1 N (~5 kPa of estimate) while the pressure
///   stays put, the drift the paper saw under force control; hysteresis as a Prandtl
///   elastic-perfectly-plastic element `F_h`: `dF_h = hysteresis_stiffness_n_mm dx` (0.06 N/mm,
///   i.e. it yields after ~1 mm, ~0.02 ml), clipped to +/- `hysteresis_force_n` (0.065 N, about
///   +/- 3 kPa: the paper's sigma(P) of 0.88..4.02 kPa). The axial force an actuator puts on the
///   plate is `g_i = A_i P_i - (k_i + k_r_i) x_i + k_r_i x_r_i - F_h_i`.
/// * **Plate equilibrium** (massless): `U g - K_s p + f_env(p) = 0`, with the environment's
///   force `f_env = -k_env p + b_env`: free 0; `Load{F}` -F (a constant load; for the SFA only
///   z) plus the friction of the pulley its cable runs over, an elastic-perfectly-plastic
///   element along F (sticking with the cable's stretch, 1 N/mm, sliding at
///   `pulley_friction_fraction` |F|, reset when the environment changes): the actuator feels up
///   to 1.25 % less than the weight, on the side the last motion left it; `Clamp` -k_fix (p - anchor), anchor = p at the moment of clamping,
///   k_fix = `fixture_stiffness_n_mm` (20 N/mm); `Displace{d}` the same fixture with anchor =
///   (clamp anchor if the fixture already holds the tip, else the current p) + d (for the SFA
///   only d_z). `Free` and `Load` release the fixture.
/// * **Solve.** Each substep (at most `max_substep_s`, 1 ms) eliminates p from the plate
///   equation, `p = S^-1 (U A P + U b + b_env)` with `S = U K U^T + K_s + k_env I` (3 x 3), and
///   solves the n x n SPD system `(C + C_air + A U^T S^-1 U A) P = V_pump - V_air terms - A U^T S^-1 (U b + b_env)`
///   by Cholesky. Implicit in every linear term (including the hysteresis element's tangent while
///   it is elastic and the linearised air), explicit in the relaxation state, the yield of the
///   hysteresis element and `A(V)` (evaluated at the previous substep's chamber volume). The
///   pulley's friction is a return mapping within the substep: solved sticking; if that takes
///   more than the limit, solved again sliding at the limit. (Deciding stick or slide from the
///   previous substep, as the hysteresis element does, let the plate, which only the liquid
///   holds along the cable, overshoot the cable's narrow stick range and the friction flip
///   sign every substep; on some drawn SEEs the pressures a tick samples then showed up to
///   0.45 N the weight never had. The hysteresis element's stick range, ~2 mm, is wide enough.)
/// * **True contact force** (the F/T sensor, `Sample::force_true_n`): the force the tip exerts
///   on the environment, `-f_env(p)`; positive z pushes against a clamp or bears a compressive
///   load. SFA reports `[f_z]`, SEE `[f_x, f_y, f_z]`. Exact: it is the reference.
/// * **Line** between pump and chamber: it swells with its pressure (`line_compliance_ml_kpa`,
///   2e-4 ml/kPa, taken out of the fitted chamber compliance so the statics are unchanged), so
///   the liquid past it is `V_in = V_pump - c_L P_line` and the chamber's flow `q` lags the
///   pump's by `c_L dP_d/dq` (~12 ms near zero flow, under 1 ms at 2 ml/s): the damping has
///   dynamics, and the loop a finite oscillation gain (below). Solved implicitly per substep.
/// * **Line damping**: the transducer, at the pump's end, reads
///   `P_sensor = P_line = P + P_d(q)` with q the flow out of the line (the pump's own flow
///   when `line_compliance_ml_kpa` is 0) and the paper's piecewise law smoothed at zero flow (a true step is unphysical for a fluid and makes a loop chatter):
///   `q >= 0: 13.10 tanh(q/w) + 1.66 q`, `q < 0: -16.82 tanh(-q/w) + 3.00 q`, `w = 0.3 ml/s`
///   (`damping_offset_in_kpa`, `damping_slope_in`, `damping_offset_out_kpa`,
///   `damping_slope_out`, `damping_smoothing_ml_s`): 16.4 kPa at +2 ml/s, -22.8 kPa at
///   -2 ml/s. The chamber itself does not see P_d.
/// * **Sensors.** Gaussian pressure noise `pressure_noise_kpa` (0.3 kPa), a zero that drifts
///   (an Ornstein-Uhlenbeck process of std `pressure_drift_kpa` 1.5 kPa and correlation time
///   `pressure_drift_tau_s` 300 s: what makes repeated steps differ) and quantisation
///   `pressure_resolution_kpa` (0.05 kPa) on the transducer; volume from the pump's step count;
///   `VOLUME_LIMIT` in the device flags. A new sample is taken at the end of every `write`.
///
/// # Closed loop
///
/// With the paper's SFA gains (G_P 1.97 ml/(s N), G_D 0.2) a clamped 4 N step at 60 % settles
/// to within 0.2 N in 0.54 s (to 5 % of 4 N in 0.55 s) and rests with 0.014 N peak-to-peak.
/// The loop starts to oscillate at about 4-5x the paper's G_P (8-10 ml/(s N)): the
/// flow command swings to the pump's limit at ~40 Hz and the contact force rings (0.09 N
/// peak-to-peak at 5x, 0.23 N at 10x, 0.30 N at 20x). The line's compliance is what sets it:
/// with a rigid line the pump lag filters the command's tick-to-tick chatter and the force
/// stays still at any gain (`tests/test_closed_loop.py`). The plate is massless: a probe mass
/// would add a resonance against the fixture near 100 Hz, above the loop's bandwidth.
#[derive(Debug, Clone)]
pub struct SimPlant {
    pub(super) params: SimParams,
    pub(super) model: Model,
    pub(super) st: State,
    pub(super) env: Env,
    /// Where the fixture first grabbed the tip (the clamp anchor); None while not held.
    pub(super) fixture_base: Option<Vector3<f64>>,
    /// Last flow command per channel (ml/s), finite.
    pub(super) cmd: Arr,
    pub(super) t: f64,
    pub(super) rng: Rng,
    pub(super) sample: Sample,
    pub(super) sample_read: bool,
    /// Substep the decay factors below were computed for (they are exp(-h/tau)).
    pub(super) cached_h: f64,
    pub(super) cached_period: f64,
    pub(super) lag_decay: Arr,
    pub(super) relax_decay: Arr,
    pub(super) drift_decay: Arr,
    pub(super) scratch: Mat,
    /// An injected fault of each line's transducer (`SimCommand::Transducer`): what it
    /// reports, never what the line's pressure is.
    pub(super) transducer: [InjectedFault; MAX_CHANNELS],
}

/// A transducer fault in force, with the plant time it was injected at (s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct InjectedFault {
    fault: TransducerFault,
    since_s: f64,
}

impl InjectedFault {
    const HEALTHY: Self = Self {
        fault: TransducerFault::Healthy,
        since_s: 0.0,
    };

    /// What the transducer reports at plant time `t_s` for a `healthy` reading (kPa). An
    /// offset covers the samples taken in (since, since + duration]: the sample already
    /// taken when the command arrived is not changed, so a duration of k periods spikes k
    /// samples.
    fn report(&self, healthy_kpa: f64, t_s: f64) -> f64 {
        match self.fault {
            TransducerFault::Healthy => healthy_kpa,
            TransducerFault::StuckAt { kpa } => kpa,
            TransducerFault::Offset { kpa, duration_s } => {
                // 1 ns of slack: plant times are sums of periods.
                if t_s - self.since_s <= duration_s + 1e-9 {
                    healthy_kpa + kpa
                } else {
                    healthy_kpa
                }
            }
        }
    }
}

impl SimPlant {
    /// The paper's single SFA with default parameters.
    pub fn sfa(seed: u64) -> Self {
        Self::new(SimParams::sfa(), seed).expect("SFA defaults are valid")
    }

    /// The paper's three-SFA SEE with default parameters.
    pub fn see(seed: u64) -> Self {
        Self::new(SimParams::see(), seed).expect("SEE defaults are valid")
    }

    /// A plant from validated parameters, at rest at `initial_volume_ml`.
    pub fn new(params: SimParams, seed: u64) -> Result<Self, ConfigError> {
        params.validate()?;
        let model = Model::new(&params);
        let mut air = [0.0; N];
        let mut v0 = [0.0; N];
        for i in 0..model.n {
            air[i] = params.at(P::AirVolumeMl, i);
            v0[i] = quantise(params.at(P::InitialVolumeMl, i), model.pump_step);
        }
        let mut st = equilibrium(&model, &v0, &air, EnvLin::FREE);
        for i in 0..model.n {
            // A virgin hysteresis element starts elastic.
            st.kh_tan[i] = if model.act[i].f_h_max > 0.0 {
                model.act[i].k_h
            } else {
                0.0
            };
        }
        let mut plant = Self {
            params,
            model,
            st,
            env: Env::Free,
            fixture_base: None,
            cmd: [0.0; N],
            t: 0.0,
            rng: Rng::new(seed),
            sample: Sample::default(),
            sample_read: false,
            cached_h: f64::NAN,
            cached_period: f64::NAN,
            lag_decay: [0.0; N],
            relax_decay: [0.0; N],
            drift_decay: [0.0; N],
            scratch: [[0.0; N]; N],
            transducer: [InjectedFault::HEALTHY; MAX_CHANNELS],
        };
        plant.measure(0);
        Ok(plant)
    }

    /// The parameters it was built from (`SimCommand::AirVolume` changes the state, not these).
    pub fn params(&self) -> &SimParams {
        &self.params
    }

    /// Simulated time (s): the sum of the periods passed to `write`.
    pub fn time_s(&self) -> f64 {
        self.t
    }

    /// The true internal state.
    pub fn truth(&self) -> Truth {
        let n = self.model.n;
        let mut t = Truth {
            volume_ml: [0.0; N],
            pump_volume_ml: [0.0; N],
            flow_ml_s: [0.0; N],
            pressure_kpa: [0.0; N],
            damping_kpa: [0.0; N],
            extension_mm: [0.0; N],
            hysteresis_force_n: [0.0; N],
            relaxation_force_n: [0.0; N],
            air_volume_ml: [0.0; N],
            transducer_drift_kpa: [0.0; N],
            tip_mm: [self.st.tip.x, self.st.tip.y, self.st.tip.z],
            force_n: [0.0; 3],
        };
        let f = self.env_lin().contact_force(&self.st.tip);
        t.force_n = [f.x, f.y, f.z];
        for i in 0..n {
            let a = &self.model.act[i];
            t.volume_ml[i] = self.st.v_act[i];
            t.pump_volume_ml[i] = self.st.v_pump[i];
            t.flow_ml_s[i] = self.st.flow[i];
            t.pressure_kpa[i] = self.st.pressure[i];
            t.damping_kpa[i] = a.damping(self.line_flow(i));
            t.extension_mm[i] = self.st.x[i];
            t.hysteresis_force_n[i] = self.st.f_h[i];
            t.relaxation_force_n[i] = a.k_r * (self.st.x[i] - self.st.x_r[i]);
            t.air_volume_ml[i] = self.st.air[i];
            t.transducer_drift_kpa[i] = self.st.drift[i];
        }
        t
    }

    pub(super) fn env_lin(&self) -> EnvLin {
        EnvLin::of(self.env, self.model.k_fix)
    }

    /// exp(-h/tau) of the pump lags and the relaxation elements, and exp(-period/tau) of the
    /// drift, recomputed only when the substep or the period changes (they normally never do).
    pub(super) fn prepare_decays(&mut self, h: f64, period_s: f64) {
        if h == self.cached_h && period_s == self.cached_period {
            return;
        }
        for i in 0..self.model.n {
            let a = &self.model.act[i];
            self.lag_decay[i] = (-h / a.lag_s).exp();
            self.relax_decay[i] = (-h / a.tau_r).exp();
            self.drift_decay[i] = (-period_s / a.drift_tau_s).exp();
        }
        self.cached_h = h;
        self.cached_period = period_s;
    }

    /// Advance the pumps by h. Returns true if a pump was commanded into a volume limit.
    pub(super) fn step_pumps(&mut self, h: f64) -> bool {
        let m = &self.model;
        let mut blocked = false;
        for i in 0..m.n {
            let q_cmd = self.cmd[i].clamp(-m.flow_limit, m.flow_limit);
            let e = self.lag_decay[i];
            let q0 = self.st.flow[i];
            // Exact first-order lag over the substep, and its exact integral.
            let mut q1 = q_cmd + (q0 - q_cmd) * e;
            let mut pos =
                self.st.pump_pos[i] + q_cmd * h + (q0 - q_cmd) * m.act[i].lag_s * (1.0 - e);
            if pos >= m.volume_max {
                pos = m.volume_max;
                q1 = q1.min(0.0);
                blocked |= q_cmd > 0.0;
            } else if pos <= 0.0 {
                pos = 0.0;
                q1 = q1.max(0.0);
                blocked |= q_cmd < 0.0;
            }
            self.st.flow[i] = q1;
            self.st.pump_pos[i] = pos;
            self.st.v_pump[i] = quantise(pos, m.pump_step).clamp(0.0, m.volume_max);
        }
        blocked
    }

    /// One physics substep of length h.
    pub(super) fn substep(&mut self, h: f64) -> bool {
        let blocked = self.step_pumps(h);
        self.cable_sticks();
        let env = self.env_lin();
        let mut sol = solve(&self.model, &self.st, false, env, &mut self.scratch, h);
        if self.cable_slides(&sol.tip) {
            sol = solve(&self.model, &self.st, false, env, &mut self.scratch, h);
        }
        let x_prev = self.st.x;
        store(&self.model, &mut self.st, &sol);
        for i in 0..self.model.n {
            let a = &self.model.act[i];
            let x = self.st.x[i];
            // Prandtl element: elastic trial, returned to the yield force if it exceeds it.
            let trial = self.st.f_h[i] + a.k_h * (x - x_prev[i]);
            if trial.abs() < a.f_h_max {
                self.st.f_h[i] = trial;
                self.st.kh_tan[i] = a.k_h;
            } else {
                self.st.f_h[i] = a.f_h_max.copysign(trial);
                self.st.kh_tan[i] = 0.0;
            }
            // Maxwell element: rest length relaxes towards the extension.
            self.st.x_r[i] = x + (self.st.x_r[i] - x) * self.relax_decay[i];
        }
        blocked
    }

    /// Advance each transducer's zero drift by the period just run: an Ornstein-Uhlenbeck process
    /// (stationary std `pressure_drift_kpa`, correlation time `pressure_drift_tau_s`), stepped
    /// exactly. No draw is taken for a line without drift, so disabling it leaves the noise
    /// stream as it was.
    pub(super) fn step_drift(&mut self) {
        for i in 0..self.model.n {
            let a = &self.model.act[i];
            if a.drift > 0.0 {
                let e = self.drift_decay[i];
                self.st.drift[i] =
                    self.st.drift[i] * e + a.drift * (1.0 - e * e).sqrt() * self.rng.normal();
            }
        }
    }

    /// The pulley friction of a substep, by return mapping: the substep is solved with the
    /// cable sticking (`cable_friction_tan` = the stick stiffness, anchored at the plate's
    /// position before it); if the force that takes stays within +/- pulley_friction |load|
    /// the cable sticks and carries it, else it slides at the limit, pulled the way the trial
    /// pushed, and the substep must be solved again (true) with that force and no stiffness.
    /// Each substep starts sticking again. Why not decide from the previous substep: along the
    /// cable the plate is held only by the liquid (~0.1 N/mm, against the cable's 1 N/mm), so
    /// released at the limit it overshoots the stick range and the friction flips sign every
    /// substep, a chatter a real pulley at rest does not have (it biased the pressures a
    /// 4-substep tick samples by up to 0.5 N's worth).
    fn cable_slides(&mut self, tip_solved: &Vector3<f64>) -> bool {
        let Env::Load(load) = self.env else {
            return false;
        };
        if self.st.cable_dir == Vector3::zeros() {
            return false;
        }
        let limit = self.model.pulley_friction * load.norm();
        let d = self.st.cable_dir;
        let trial =
            self.st.cable_friction_n - CABLE_STICK_N_MM * d.dot(&(tip_solved - self.st.tip));
        if trial.abs() < limit {
            self.st.cable_friction_n = trial;
            return false;
        }
        self.st.cable_friction_n = limit.copysign(trial);
        self.st.cable_friction_tan = 0.0;
        true
    }

    /// Before a substep: a load cable starts it sticking (see `cable_slides`).
    fn cable_sticks(&mut self) {
        if self.st.cable_dir != Vector3::zeros() {
            self.st.cable_friction_tan = CABLE_STICK_N_MM;
        }
    }

    /// A new environment: the load cable (if any) starts sticking, carrying no friction yet.
    pub(super) fn set_env(&mut self, env: Env) {
        self.env = env;
        self.st.cable_friction_n = 0.0;
        match env {
            Env::Load(load) if load.norm() > 0.0 && self.model.pulley_friction > 0.0 => {
                self.st.cable_dir = load / load.norm();
                self.st.cable_friction_tan = CABLE_STICK_N_MM;
            }
            _ => {
                self.st.cable_dir = Vector3::zeros();
                self.st.cable_friction_tan = 0.0;
            }
        }
    }

    /// The flow the line damping is taken at: out of the line into the chamber where the line
    /// has compliance, else the pump's own.
    pub(super) fn line_flow(&self, i: usize) -> f64 {
        if self.model.act[i].line_c > 0.0 {
            self.st.q_line[i]
        } else {
            self.st.flow[i]
        }
    }

    /// Take a new sample from the current state (noise drawn here, once per channel).
    pub(super) fn measure(&mut self, flags: u32) {
        let m = &self.model;
        let mut s = Sample::default();
        for i in 0..m.n {
            let a = &m.act[i];
            let raw = self.st.pressure[i]
                + a.damping(self.line_flow(i))
                + self.st.drift[i]
                + a.noise * self.rng.normal();
            // The noise is drawn whatever the transducer reports, so an injected fault does
            // not shift the noise stream of the other lines or of later samples.
            let reported = self.transducer[i].report(raw, self.t);
            s.pressure_kpa[i] = quantise(reported, m.resolution);
            s.volume_ml[i] = self.st.v_pump[i];
            s.extension_true_mm[i] = self.st.x[i];
        }
        let f = EnvLin::of(self.env, m.k_fix).contact_force(&self.st.tip);
        if m.axes == 1 {
            s.force_true_n[0] = f.z;
        } else {
            s.force_true_n[..3].copy_from_slice(&[f.x, f.y, f.z]);
        }
        debug_assert!(m.axes <= MAX_AXES);
        s.device_flags = flags;
        s.fresh = true;
        s.time_s = self.t;
        self.sample = s;
        self.sample_read = false;
    }
}

impl Plant for SimPlant {
    fn channels(&self) -> usize {
        self.model.n
    }

    fn axes(&self) -> usize {
        self.model.axes
    }

    fn read(&mut self, out: &mut Sample) {
        *out = self.sample;
        out.fresh = !self.sample_read;
        self.sample_read = true;
    }

    /// Missing or non-finite commands count as zero flow; a period that is not finite and
    /// positive advances nothing (a sample is still taken).
    fn write(&mut self, flow_cmd_ml_s: &[f64], period_s: f64) {
        for i in 0..self.model.n {
            let q = flow_cmd_ml_s.get(i).copied().unwrap_or(0.0);
            self.cmd[i] = if q.is_finite() { q } else { 0.0 };
        }
        let mut flags = 0;
        if period_s.is_finite() && period_s > 0.0 {
            // The tiny shrink keeps 0.004 / 0.001 at 4 substeps despite rounding.
            let steps = (period_s / self.model.max_substep * (1.0 - 1e-12))
                .ceil()
                .max(1.0);
            let h = period_s / steps;
            self.prepare_decays(h, period_s);
            update_axes(&self.model, &mut self.st);
            for _ in 0..steps as u64 {
                if self.substep(h) {
                    flags |= device_flags::VOLUME_LIMIT;
                }
            }
            self.t += period_s;
            self.step_drift();
        }
        self.measure(flags);
    }

    /// The physics of skipped real-time slots, with the command in force (the pumps kept
    /// running); the next `read` sees where it got to.
    fn elapse(&mut self, extra_s: f64) {
        let cmd = self.cmd;
        self.write(&cmd[..self.model.n], extra_s);
    }

    /// Zeroes the flow commands and halts the pumps (the actual flow too: a stop is not a
    /// ramp). The next sample shows the result; volumes stay where they are.
    fn safe_stop(&mut self) {
        self.cmd = [0.0; N];
        self.st.flow = [0.0; N];
    }
}

impl SimRobot for SimPlant {
    /// Returns false, changing nothing, for a command with non-finite values, a negative air
    /// volume or a transducer fault on a channel the robot does not have.
    fn sim_command(&mut self, cmd: &SimCommand) -> bool {
        let finite = |v: &[f64; 3]| v.iter().all(|x| x.is_finite());
        let mask = self.model.mask;
        match *cmd {
            SimCommand::Free => {
                self.set_env(Env::Free);
                self.fixture_base = None;
            }
            SimCommand::Load { force_n } => {
                if !finite(&force_n) {
                    return false;
                }
                self.set_env(Env::Load(Vector3::from(force_n).component_mul(&mask)));
                self.fixture_base = None;
            }
            SimCommand::Clamp => {
                self.fixture_base = Some(self.st.tip);
                self.set_env(Env::Fixture(self.st.tip));
            }
            SimCommand::Displace { offset_mm } => {
                if !finite(&offset_mm) {
                    return false;
                }
                let base = self.fixture_base.unwrap_or(self.st.tip);
                self.fixture_base = Some(base);
                self.set_env(Env::Fixture(
                    base + Vector3::from(offset_mm).component_mul(&mask),
                ));
            }
            SimCommand::AirVolume { ml } => {
                if !(ml.is_finite() && ml >= 0.0) {
                    return false;
                }
                for i in 0..self.model.n {
                    self.st.air[i] = ml;
                }
            }
            SimCommand::Transducer { channel, fault } => {
                if channel >= self.model.n {
                    return false;
                }
                self.transducer[channel] = InjectedFault {
                    fault,
                    since_s: self.t,
                };
            }
        }
        true
    }
}
