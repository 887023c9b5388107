//! The controller configuration, with the paper's symbols as field names, and its validation.
//!
//! Validation happens once, before the loop starts; a config that passes gives a loop that cannot
//! divide by zero, index out of range or multiply mismatched shapes.

use nalgebra::{DMatrix, DVector};

use crate::control::geometry::see_h;
use crate::error::ConfigError;
use crate::sample::{MAX_AXES, MAX_CHANNELS};

/// Everything the loop needs. n = actuators (rows of `k_v`), m = Cartesian axes (rows of `h`).
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerConfig {
    /// Loop rate (Hz). Paper: 250.
    pub rate_hz: f64,
    /// EMA pressure filter cutoff (Hz). Paper: 100. At least `EMA_CUTOFF_MIN_HZ` (1 Hz): the
    /// estimate, and with it the force loop and the `over_force` check, follows the filtered
    /// pressure, and a slower filter delays them by more than its 0.16 s time constant.
    pub ema_cutoff_hz: f64,
    /// Stiffness K_V (n x n, kPa/ml): positive definite (its symmetric part's eigenvalues > 0;
    /// the paper's is not symmetric), every entry within +/- `K_V_MAX_KPA_ML`.
    pub k_v: DMatrix<f64>,
    /// Sensor/rest pressure offset P_0 (n, kPa), each within +/- `P0_MAX_KPA`.
    pub p0: DVector<f64>,
    /// Linearised damping D_V (n x n, kPa/(ml/s)): diagonal >= 0, entries within
    /// +/- `D_V_MAX_KPA_PER_ML_S`.
    pub d_v: DMatrix<f64>,
    /// Force transmission a (N/kPa), one for every actuator (`a_scale` per actuator). Paper
    /// SFA: 1/48.5. Within `A_RANGE_N_PER_KPA`.
    pub a: f64,
    /// Actuator-to-Cartesian force map H (m x n): full rank, condition number at most
    /// `H_CONDITION_MAX`, and every actuator pushing the tip up (see `validate_calibration`).
    pub h: DMatrix<f64>,
    /// Diagonal PID gains (n each): G_P ml/(s N), G_I ml/(s^2 N), G_D ml/N.
    pub g_p: DVector<f64>,
    pub g_i: DVector<f64>,
    pub g_d: DVector<f64>,
    /// Low-pass cutoff of the PID's derivative (Hz). *Assumed* 2 Hz: the paper does not say,
    /// and an unfiltered derivative at 250 Hz oscillates on the line damping (see `pid`).
    pub derivative_cutoff_hz: f64,
    /// Largest flow the controller commands per pump (ml/s).
    pub flow_limit_ml_s: f64,
    /// The controller never drives a pump below / above these volumes (ml).
    pub volume_min_ml: f64,
    pub volume_max_ml: f64,
    /// A raw (tared) pressure above this on 2 new samples in a row latches the fault
    /// `over_pressure` (kPa; see `control::plausibility`). Not the filtered pressure: a slow
    /// filter would latch it seconds late.
    pub pressure_max_kpa: f64,
    /// A raw (tared) pressure below this on 2 new samples in a row latches the fault
    /// `under_pressure` (kPa gauge): a liquid line near vacuum cavitates or draws air in, and
    /// the estimator no longer holds.
    pub pressure_min_kpa: f64,
    /// Proportional gain of volume hold (1/s): flow = gain * (target - volume).
    pub volume_gain_per_s: f64,
    /// Largest force demand per Cartesian axis (N): a setpoint or a trajectory knot beyond
    /// +/- this is refused before it reaches the loop, and an estimated force beyond 1.5 times
    /// it on any axis, in any mode, latches `over_force`. 20 N by default: the paper's largest
    /// demands are 15 N (SEE, z) and 6 N (SFA), and 30 N is within what the default SEE can
    /// press at `pressure_max_kpa` (~49 N along z), so the fault can fire before the pressure
    /// limit does.
    pub force_max_n: f64,
    /// The stuck-transducer check (`sensor_stuck`, see `control::plausibility`): a raw
    /// pressure that stays within `stuck_band_kpa` of where it was while its channel's pumped
    /// volume moves more than `stuck_volume_ml` is a dead reading. 0.1 kPa is 2 quanta of the
    /// simulated transducer (set it to ~2 quanta of a real one's ADC: a live reading's noise
    /// leaves it at once); 0.2 ml moves a healthy line by several kPa (K_V ~ 44 kPa/ml) and
    /// takes 40 ms at the 5 ml/s flow limit.
    pub stuck_band_kpa: f64,
    pub stuck_volume_ml: f64,
    /// This many stale samples in a row latch `stale_samples` (simulated and in-process plants;
    /// a separate device is judged by sample age instead: the loop latches `link_lost` when the
    /// newest sample is older than the serial plant's `link_timeout_periods`).
    pub stale_limit_ticks: u32,
    /// This many overruns in a row latch the fault `overrun` (real-time clock only); 0 = never.
    pub overrun_fault_streak: u32,
    /// Most telemetry records held for Python. Real-time clock: the ring and the drained buffer
    /// together never hold more; past it the oldest are dropped and counted. Virtual clock: the
    /// ring's size; the loop waits for room and nothing is dropped.
    pub telemetry_capacity: usize,
    /// Busy-wait this long before each deadline instead of sleeping (us); 0 = sleep only.
    pub spin_us: u32,
    /// Which estimator the loop runs: the paper's linear law, or the compensated one below.
    pub estimator: Estimator,
    /// The compensated estimator's tables (see `control::estimator`), over volume knots
    /// `comp_knot0_ml + k comp_knot_step_ml`, one row per actuator (or one for all), linear
    /// between knots and held beyond the ends: what P(V) has beyond K_V V + P_0, and the
    /// transmission relative to `a`. Its damping vectors hold one value per actuator or one.
    pub comp_knot0_ml: f64,
    pub comp_knot_step_ml: f64,
    pub pv_residual_kpa: DMatrix<f64>,
    pub a_scale: DMatrix<f64>,
    /// Where it has rows (m n of them, row `i m + r` = Cartesian axis r of actuator i), each
    /// actuator's force per kPa of P_ext as a vector over the same knots (N/kPa): H a with the
    /// axes and the transmission both following the actuator's volume. It then replaces
    /// `a a_scale` and H in the compensated estimate. 0 rows: not used.
    pub ha_table: DMatrix<f64>,
    /// The compensated estimator's hysteresis: a play operator per actuator of half-width
    /// `hysteresis_width_ml` whose output, +/- `hysteresis_kpa`, follows the direction the
    /// volume last moved (measured from the sweep's approaches from below and above).
    pub hysteresis_kpa: DVector<f64>,
    pub hysteresis_width_ml: f64,
    /// What the play operator follows: `V - c P` per actuator, with c this compliance (ml/kPa,
    /// measured against a clamp: the volume the line and chamber take up without the tip
    /// moving). It is the actuator's extension in volume units, so the hysteresis, which lives
    /// in the body's strain, stays put while a clamp holds the tip and only the pressure grows.
    /// 0 (the default): the volume itself.
    pub hysteresis_compliance_ml_kpa: DVector<f64>,
    /// The off-diagonal of that compliance (ml/kPa, one for every pair; negative where the
    /// actuators share silicone and one's pressure squeezes the others): the play follows
    /// `w_i = V_i - c_i P_i - c_o sum_{j != i} P_j`. Measured from pushes of one actuator alone
    /// against the clamp. 0 (the default): each actuator's own pressure only.
    pub hysteresis_coupling_ml_kpa: f64,
    /// The compensated estimator's stress-relaxation observer: per actuator, the pressure
    /// (kPa per ml of extension) the body's unrelaxed stress adds, `rho (w - w_r)`, where
    /// `w = V - c P` is the extension the play operator follows and `w_r` follows `w` with
    /// time constant `relaxation_tau_s` (a Maxwell element). Identified from free holds
    /// after volume changes and pushes against a clamp. 0 (the default): off.
    pub relaxation_kpa_per_ml: DVector<f64>,
    pub relaxation_tau_s: f64,
    /// The compensated estimator's damping: the piecewise law below, or the linear D_V q.
    pub damping_law: DampingLaw,
    /// The piecewise line damping (paper, eq. for D_V): offset and slope per direction beyond
    /// a deadband, in which it ramps linearly through zero.
    pub damping_offset_in_kpa: DVector<f64>,
    pub damping_slope_in: DVector<f64>,
    pub damping_offset_out_kpa: DVector<f64>,
    pub damping_slope_out: DVector<f64>,
    pub damping_deadband_ml_s: f64,
    /// Online re-calibration while the robot is declared out of contact: "off", or "rls" (a
    /// recursive least-squares update of each actuator's K_V diagonal entry and P_0, with
    /// `online_forgetting` per settled sample, only while |q| < `online_flow_max_ml_s`, and never
    /// further than the trust region from the calibration the loop started with).
    pub online_update: OnlineUpdate,
    pub online_forgetting: f64,
    pub online_trust_k_fraction: f64,
    pub online_trust_p0_kpa: f64,
    pub online_flow_max_ml_s: f64,
    /// The transducers' zero offsets (kPa; n values or 1 for all), measured by the bring-up
    /// tare (`docs/bringup.md`) and subtracted from each raw pressure before the EMA.
    pub pressure_offset_kpa: DVector<f64>,
}

/// Whether the loop re-calibrates itself while out of contact.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OnlineUpdate {
    Off,
    Rls,
}

impl OnlineUpdate {
    pub const NAMES: [&'static str; 2] = ["off", "rls"];

    pub fn name(self) -> &'static str {
        Self::NAMES[self as usize]
    }

    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "off" => Some(Self::Off),
            "rls" => Some(Self::Rls),
            _ => None,
        }
    }
}

/// The force estimator the loop runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Estimator {
    /// The paper's: P_ext = P - K_V V - D_V q - P_0, f_act = a P_ext.
    Paper,
    /// The paper's plus what its linear model leaves out: a nonlinear P(V), a transmission
    /// a(V) that changes with inflation, and the piecewise line damping.
    Compensated,
}

/// The damping the compensated estimator subtracts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DampingLaw {
    /// D_V q, as the paper's estimator: at the small flows a PI loop holds at steady state it
    /// subtracts less than the piecewise law, which steps to its offset within the deadband.
    Linear,
    /// The paper's piecewise law with the fitted offsets and slopes.
    Piecewise,
}

impl DampingLaw {
    pub const NAMES: [&'static str; 2] = ["linear", "piecewise"];

    pub fn name(self) -> &'static str {
        Self::NAMES[self as usize]
    }

    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "linear" => Some(Self::Linear),
            "piecewise" => Some(Self::Piecewise),
            _ => None,
        }
    }
}

impl Estimator {
    /// The names, in the order of the variants.
    pub const NAMES: [&'static str; 2] = ["paper", "compensated"];

    pub fn name(self) -> &'static str {
        Self::NAMES[self as usize]
    }

    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "paper" => Some(Self::Paper),
            "compensated" => Some(Self::Compensated),
            _ => None,
        }
    }
}

/// An array dimension: n (actuators) or m (Cartesian axes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dim {
    N,
    M,
    /// n, or 1 for every actuator.
    NOrOne,
    /// Knots of a compensation table (2 or more).
    Knots,
    /// m n (one row per actuator and Cartesian axis), or none.
    AxisActuator,
}

impl Dim {
    pub fn name(&self) -> &'static str {
        match self {
            Dim::N => "n",
            Dim::M => "m",
            Dim::NOrOne => "n or 1",
            Dim::Knots => "knots",
            Dim::AxisActuator => "m n or 0",
        }
    }
}

/// What a configuration field holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ValueKind {
    /// A real number (f64).
    Scalar,
    /// A whole number >= 0.
    Int,
    /// A vector of that length.
    Vector(Dim),
    /// A matrix of (rows, columns).
    Matrix(Dim, Dim),
    /// One of these names.
    Choice(&'static [&'static str]),
}

impl ValueKind {
    /// As Python names it: "scalar" | "int" | "vector" | "matrix" | "choice".
    pub fn name(&self) -> &'static str {
        match self {
            ValueKind::Scalar => "scalar",
            ValueKind::Int => "int",
            ValueKind::Vector(_) => "vector",
            ValueKind::Matrix(..) => "matrix",
            ValueKind::Choice(_) => "choice",
        }
    }

    /// "n", "m x n", ..., the names of a choice ("paper|compensated"); "" for a number.
    pub fn shape(&self) -> String {
        match self {
            ValueKind::Scalar | ValueKind::Int => String::new(),
            ValueKind::Vector(len) => len.name().to_string(),
            ValueKind::Matrix(rows, cols) => format!("{} x {}", rows.name(), cols.name()),
            ValueKind::Choice(names) => names.join("|"),
        }
    }
}

/// One field of `ControllerConfig`: its name, kind, unit ("" for counts and dimensionless
/// values), what it is, and a note on its use ("" for none).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FieldSpec {
    pub name: &'static str,
    pub kind: ValueKind,
    pub unit: &'static str,
    pub description: &'static str,
    pub note: &'static str,
}

impl FieldSpec {
    /// One line for people: description, shape, then unit and note in parentheses, e.g.
    /// "stiffness K_V, n x n (kPa/ml)" or "busy-wait before each deadline (us; 0 = sleep only)".
    pub fn summary(&self) -> String {
        let mut line = self.description.to_string();
        let shape = self.kind.shape();
        if !shape.is_empty() {
            line += &format!(", {shape}");
        }
        let aside: Vec<&str> = [self.unit, self.note]
            .into_iter()
            .filter(|s| !s.is_empty())
            .collect();
        if !aside.is_empty() {
            line += &format!(" ({})", aside.join("; "));
        }
        line
    }
}

/// The value of one field, for code that reads or writes fields by name (`get`, `set`).
#[derive(Debug, Clone, PartialEq)]
pub enum FieldValue {
    Scalar(f64),
    Int(u64),
    Vector(DVector<f64>),
    Matrix(DMatrix<f64>),
    /// A name of a `ValueKind::Choice`.
    Name(String),
}

const fn field(
    name: &'static str,
    kind: ValueKind,
    unit: &'static str,
    description: &'static str,
    note: &'static str,
) -> FieldSpec {
    FieldSpec {
        name,
        kind,
        unit,
        description,
        note,
    }
}

impl ControllerConfig {
    /// Every field, in declaration order: the one list (`get`/`set`, the Python binding's dict
    /// conversions and `softforce.ControllerConfig.FIELDS` all follow it).
    pub const FIELDS: &'static [FieldSpec] = {
        use Dim::{AxisActuator, Knots, NOrOne, M, N};
        use ValueKind::{Int, Matrix, Scalar, Vector};
        &[
            field("rate_hz", Scalar, "Hz", "loop rate", ""),
            field(
                "ema_cutoff_hz",
                Scalar,
                "Hz",
                "EMA pressure filter cutoff",
                ">= 1",
            ),
            field("k_v", Matrix(N, N), "kPa/ml", "stiffness K_V", ""),
            field("p0", Vector(N), "kPa", "pressure offset P_0", ""),
            field(
                "d_v",
                Matrix(N, N),
                "kPa/(ml/s)",
                "linearised damping D_V",
                "",
            ),
            field("a", Scalar, "N/kPa", "force transmission a", ""),
            field(
                "h",
                Matrix(M, N),
                "",
                "actuator-to-Cartesian force map H",
                "",
            ),
            field("g_p", Vector(N), "ml/(s N)", "proportional gains G_P", ""),
            field("g_i", Vector(N), "ml/(s^2 N)", "integral gains G_I", ""),
            field("g_d", Vector(N), "ml/N", "derivative gains G_D", ""),
            field(
                "derivative_cutoff_hz",
                Scalar,
                "Hz",
                "low-pass cutoff of the PID derivative",
                "",
            ),
            field(
                "flow_limit_ml_s",
                Scalar,
                "ml/s",
                "largest commanded flow per pump",
                "",
            ),
            field(
                "volume_min_ml",
                Scalar,
                "ml",
                "lowest volume the controller drives a pump to",
                "",
            ),
            field(
                "volume_max_ml",
                Scalar,
                "ml",
                "highest volume the controller drives a pump to",
                "",
            ),
            field(
                "pressure_max_kpa",
                Scalar,
                "kPa",
                "raw (tared) pressure above this latches over_pressure",
                "2 samples in a row",
            ),
            field(
                "pressure_min_kpa",
                Scalar,
                "kPa",
                "raw (tared) pressure below this latches under_pressure",
                "2 samples in a row",
            ),
            field("volume_gain_per_s", Scalar, "1/s", "volume-hold gain", ""),
            field(
                "force_max_n",
                Scalar,
                "N",
                "largest force demand per Cartesian axis",
                "setpoints and trajectories; 1.5 x latches over_force",
            ),
            field(
                "stuck_band_kpa",
                Scalar,
                "kPa",
                "a raw pressure within this of where it was has not moved",
                "sensor_stuck; ~2 transducer quanta",
            ),
            field(
                "stuck_volume_ml",
                Scalar,
                "ml",
                "pumped volume with the pressure not moved that latches sensor_stuck",
                "",
            ),
            field(
                "stale_limit_ticks",
                Int,
                "",
                "stale samples in a row that latch stale_samples",
                "not serial",
            ),
            field(
                "overrun_fault_streak",
                Int,
                "",
                "overruns in a row that latch the fault overrun",
                "0: never",
            ),
            field(
                "telemetry_capacity",
                Int,
                "",
                "telemetry ring capacity",
                "records",
            ),
            field(
                "spin_us",
                Int,
                "us",
                "busy-wait before each deadline",
                "0 = sleep only",
            ),
            field(
                "estimator",
                ValueKind::Choice(&Estimator::NAMES),
                "",
                "force estimator the loop runs",
                "paper: the paper's linear law",
            ),
            field(
                "comp_knot0_ml",
                Scalar,
                "ml",
                "first volume knot of the compensation tables",
                "compensated",
            ),
            field(
                "comp_knot_step_ml",
                Scalar,
                "ml",
                "spacing of the compensation tables' volume knots",
                "compensated",
            ),
            field(
                "pv_residual_kpa",
                Matrix(NOrOne, Knots),
                "kPa",
                "P(V) beyond K_V V + P_0 at each knot, per actuator",
                "compensated",
            ),
            field(
                "a_scale",
                Matrix(NOrOne, Knots),
                "",
                "transmission relative to a at each knot, per actuator",
                "compensated",
            ),
            field(
                "ha_table",
                Matrix(AxisActuator, Knots),
                "N/kPa",
                "each actuator's Cartesian force per kPa at each knot",
                "compensated; 0 rows: a a_scale and H",
            ),
            field(
                "hysteresis_kpa",
                Vector(NOrOne),
                "kPa",
                "hysteresis of P(V): half the gap between inflating and deflating",
                "compensated",
            ),
            field(
                "hysteresis_width_ml",
                Scalar,
                "ml",
                "volume over which the hysteresis turns round",
                "compensated",
            ),
            field(
                "hysteresis_compliance_ml_kpa",
                Vector(NOrOne),
                "ml/kPa",
                "clamped compliance c_i (one per actuator, or one for all): the play operator follows V_i - c_i P_i",
                "compensated; 0: V",
            ),
            field(
                "hysteresis_coupling_ml_kpa",
                Scalar,
                "ml/kPa",
                "off-diagonal of the clamped compliance (every pair): w_i = V_i - c_i P_i - c_o sum_(j != i) P_j",
                "compensated; 0: none",
            ),
            field(
                "relaxation_kpa_per_ml",
                Vector(NOrOne),
                "kPa/ml",
                "unrelaxed stress per ml of extension not yet relaxed",
                "compensated; 0: off",
            ),
            field(
                "relaxation_tau_s",
                Scalar,
                "s",
                "time constant of the stress relaxation",
                "compensated",
            ),
            field(
                "damping_law",
                ValueKind::Choice(&DampingLaw::NAMES),
                "",
                "damping the compensated estimator subtracts",
                "compensated; linear: D_V q",
            ),
            field(
                "damping_offset_in_kpa",
                Vector(NOrOne),
                "kPa",
                "piecewise damping offset while inflating",
                "compensated",
            ),
            field(
                "damping_slope_in",
                Vector(NOrOne),
                "kPa/(ml/s)",
                "piecewise damping slope while inflating",
                "compensated",
            ),
            field(
                "damping_offset_out_kpa",
                Vector(NOrOne),
                "kPa",
                "piecewise damping offset while deflating",
                "compensated",
            ),
            field(
                "damping_slope_out",
                Vector(NOrOne),
                "kPa/(ml/s)",
                "piecewise damping slope while deflating",
                "compensated",
            ),
            field(
                "damping_deadband_ml_s",
                Scalar,
                "ml/s",
                "flow below which the piecewise damping ramps through zero",
                "compensated",
            ),
            field(
                "online_update",
                ValueKind::Choice(&OnlineUpdate::NAMES),
                "",
                "re-calibration of K_V and P_0 while out of contact",
                "off: never",
            ),
            field(
                "online_forgetting",
                Scalar,
                "",
                "forgetting factor per settled sample",
                "in (0, 1]",
            ),
            field(
                "online_trust_k_fraction",
                Scalar,
                "",
                "largest change of a K_V diagonal entry, relative",
                "",
            ),
            field(
                "online_trust_p0_kpa",
                Scalar,
                "kPa",
                "largest change of P_0",
                "",
            ),
            field(
                "online_flow_max_ml_s",
                Scalar,
                "ml/s",
                "update only while every flow is below this",
                "",
            ),
            field(
                "pressure_offset_kpa",
                Vector(NOrOne),
                "kPa",
                "transducer zero offset (the bring-up tare), subtracted from the raw pressure",
                "",
            ),
        ]
    };

    /// The spec of the field called `name`.
    pub fn field(name: &str) -> Option<&'static FieldSpec> {
        Self::FIELDS.iter().find(|f| f.name == name)
    }

    /// The value of the field called `name` (None for a name not in `FIELDS`).
    pub fn get(&self, name: &str) -> Option<FieldValue> {
        use FieldValue::{Int, Matrix, Scalar, Vector};
        Some(match name {
            "rate_hz" => Scalar(self.rate_hz),
            "ema_cutoff_hz" => Scalar(self.ema_cutoff_hz),
            "k_v" => Matrix(self.k_v.clone()),
            "p0" => Vector(self.p0.clone()),
            "d_v" => Matrix(self.d_v.clone()),
            "a" => Scalar(self.a),
            "h" => Matrix(self.h.clone()),
            "g_p" => Vector(self.g_p.clone()),
            "g_i" => Vector(self.g_i.clone()),
            "g_d" => Vector(self.g_d.clone()),
            "derivative_cutoff_hz" => Scalar(self.derivative_cutoff_hz),
            "flow_limit_ml_s" => Scalar(self.flow_limit_ml_s),
            "volume_min_ml" => Scalar(self.volume_min_ml),
            "volume_max_ml" => Scalar(self.volume_max_ml),
            "pressure_max_kpa" => Scalar(self.pressure_max_kpa),
            "pressure_min_kpa" => Scalar(self.pressure_min_kpa),
            "volume_gain_per_s" => Scalar(self.volume_gain_per_s),
            "force_max_n" => Scalar(self.force_max_n),
            "stuck_band_kpa" => Scalar(self.stuck_band_kpa),
            "stuck_volume_ml" => Scalar(self.stuck_volume_ml),
            "stale_limit_ticks" => Int(u64::from(self.stale_limit_ticks)),
            "overrun_fault_streak" => Int(u64::from(self.overrun_fault_streak)),
            "telemetry_capacity" => Int(self.telemetry_capacity as u64),
            "spin_us" => Int(u64::from(self.spin_us)),
            "estimator" => FieldValue::Name(self.estimator.name().to_string()),
            "comp_knot0_ml" => Scalar(self.comp_knot0_ml),
            "comp_knot_step_ml" => Scalar(self.comp_knot_step_ml),
            "pv_residual_kpa" => Matrix(self.pv_residual_kpa.clone()),
            "a_scale" => Matrix(self.a_scale.clone()),
            "ha_table" => Matrix(self.ha_table.clone()),
            "hysteresis_kpa" => Vector(self.hysteresis_kpa.clone()),
            "hysteresis_width_ml" => Scalar(self.hysteresis_width_ml),
            "hysteresis_compliance_ml_kpa" => Vector(self.hysteresis_compliance_ml_kpa.clone()),
            "hysteresis_coupling_ml_kpa" => Scalar(self.hysteresis_coupling_ml_kpa),
            "relaxation_kpa_per_ml" => Vector(self.relaxation_kpa_per_ml.clone()),
            "relaxation_tau_s" => Scalar(self.relaxation_tau_s),
            "damping_law" => FieldValue::Name(self.damping_law.name().to_string()),
            "damping_offset_in_kpa" => Vector(self.damping_offset_in_kpa.clone()),
            "damping_slope_in" => Vector(self.damping_slope_in.clone()),
            "damping_offset_out_kpa" => Vector(self.damping_offset_out_kpa.clone()),
            "damping_slope_out" => Vector(self.damping_slope_out.clone()),
            "damping_deadband_ml_s" => Scalar(self.damping_deadband_ml_s),
            "online_update" => FieldValue::Name(self.online_update.name().to_string()),
            "online_forgetting" => Scalar(self.online_forgetting),
            "online_trust_k_fraction" => Scalar(self.online_trust_k_fraction),
            "online_trust_p0_kpa" => Scalar(self.online_trust_p0_kpa),
            "online_flow_max_ml_s" => Scalar(self.online_flow_max_ml_s),
            "pressure_offset_kpa" => Vector(self.pressure_offset_kpa.clone()),
            _ => return None,
        })
    }

    /// Set the field called `name`. The value must be of the field's kind (any shape: `validate`
    /// checks shapes); an unknown name, another kind or a whole number too large for the field
    /// is an error naming the field.
    pub fn set(&mut self, name: &str, value: FieldValue) -> Result<(), ConfigError> {
        use FieldValue::{Int, Matrix, Scalar, Vector};
        match (name, value) {
            ("rate_hz", Scalar(x)) => self.rate_hz = x,
            ("ema_cutoff_hz", Scalar(x)) => self.ema_cutoff_hz = x,
            ("k_v", Matrix(x)) => self.k_v = x,
            ("p0", Vector(x)) => self.p0 = x,
            ("d_v", Matrix(x)) => self.d_v = x,
            ("a", Scalar(x)) => self.a = x,
            ("h", Matrix(x)) => self.h = x,
            ("g_p", Vector(x)) => self.g_p = x,
            ("g_i", Vector(x)) => self.g_i = x,
            ("g_d", Vector(x)) => self.g_d = x,
            ("derivative_cutoff_hz", Scalar(x)) => self.derivative_cutoff_hz = x,
            ("flow_limit_ml_s", Scalar(x)) => self.flow_limit_ml_s = x,
            ("volume_min_ml", Scalar(x)) => self.volume_min_ml = x,
            ("volume_max_ml", Scalar(x)) => self.volume_max_ml = x,
            ("pressure_max_kpa", Scalar(x)) => self.pressure_max_kpa = x,
            ("pressure_min_kpa", Scalar(x)) => self.pressure_min_kpa = x,
            ("volume_gain_per_s", Scalar(x)) => self.volume_gain_per_s = x,
            ("force_max_n", Scalar(x)) => self.force_max_n = x,
            ("stuck_band_kpa", Scalar(x)) => self.stuck_band_kpa = x,
            ("stuck_volume_ml", Scalar(x)) => self.stuck_volume_ml = x,
            ("stale_limit_ticks", Int(x)) => self.stale_limit_ticks = whole(name, x)?,
            ("overrun_fault_streak", Int(x)) => self.overrun_fault_streak = whole(name, x)?,
            ("telemetry_capacity", Int(x)) => self.telemetry_capacity = whole(name, x)?,
            ("spin_us", Int(x)) => self.spin_us = whole(name, x)?,
            ("estimator", FieldValue::Name(x)) => {
                self.estimator = Estimator::from_name(&x).ok_or_else(|| {
                    ConfigError::new(
                        name,
                        format!("must be one of {}; got {x:?}", Estimator::NAMES.join(", ")),
                    )
                })?
            }
            ("comp_knot0_ml", Scalar(x)) => self.comp_knot0_ml = x,
            ("comp_knot_step_ml", Scalar(x)) => self.comp_knot_step_ml = x,
            ("pv_residual_kpa", Matrix(x)) => self.pv_residual_kpa = x,
            ("a_scale", Matrix(x)) => self.a_scale = x,
            ("ha_table", Matrix(x)) => self.ha_table = x,
            ("hysteresis_kpa", Vector(x)) => self.hysteresis_kpa = x,
            ("hysteresis_width_ml", Scalar(x)) => self.hysteresis_width_ml = x,
            ("hysteresis_compliance_ml_kpa", Vector(x)) => self.hysteresis_compliance_ml_kpa = x,
            ("hysteresis_coupling_ml_kpa", Scalar(x)) => self.hysteresis_coupling_ml_kpa = x,
            ("relaxation_kpa_per_ml", Vector(x)) => self.relaxation_kpa_per_ml = x,
            ("relaxation_tau_s", Scalar(x)) => self.relaxation_tau_s = x,
            ("damping_law", FieldValue::Name(x)) => {
                self.damping_law = DampingLaw::from_name(&x).ok_or_else(|| {
                    ConfigError::new(
                        name,
                        format!("must be one of {}; got {x:?}", DampingLaw::NAMES.join(", ")),
                    )
                })?
            }
            ("damping_offset_in_kpa", Vector(x)) => self.damping_offset_in_kpa = x,
            ("damping_slope_in", Vector(x)) => self.damping_slope_in = x,
            ("damping_offset_out_kpa", Vector(x)) => self.damping_offset_out_kpa = x,
            ("damping_slope_out", Vector(x)) => self.damping_slope_out = x,
            ("damping_deadband_ml_s", Scalar(x)) => self.damping_deadband_ml_s = x,
            ("online_update", FieldValue::Name(x)) => {
                self.online_update = OnlineUpdate::from_name(&x).ok_or_else(|| {
                    ConfigError::new(
                        name,
                        format!(
                            "must be one of {}; got {x:?}",
                            OnlineUpdate::NAMES.join(", ")
                        ),
                    )
                })?
            }
            ("online_forgetting", Scalar(x)) => self.online_forgetting = x,
            ("online_trust_k_fraction", Scalar(x)) => self.online_trust_k_fraction = x,
            ("online_trust_p0_kpa", Scalar(x)) => self.online_trust_p0_kpa = x,
            ("online_flow_max_ml_s", Scalar(x)) => self.online_flow_max_ml_s = x,
            ("pressure_offset_kpa", Vector(x)) => self.pressure_offset_kpa = x,
            (name, _) => {
                return Err(match Self::field(name) {
                    Some(spec) => ConfigError::new(name, format!("must be a {}", spec.kind.name())),
                    None => ConfigError::new(name, "unknown configuration field"),
                })
            }
        }
        Ok(())
    }

    /// The paper's configuration by robot name: "sfa" or "see".
    pub fn paper(robot: &str) -> Result<Self, ConfigError> {
        match robot {
            "sfa" => Ok(Self::sfa_paper()),
            "see" => Ok(Self::see_paper()),
            other => Err(ConfigError::new(
                "robot",
                format!("must be 'sfa' or 'see'; got {other:?}"),
            )),
        }
    }
}

/// `x` as the integer type of field `name`.
fn whole<T: TryFrom<u64>>(name: &str, x: u64) -> Result<T, ConfigError> {
    T::try_from(x).map_err(|_| ConfigError::new(name, format!("is too large; got {x}")))
}

impl ControllerConfig {
    pub fn n(&self) -> usize {
        self.k_v.nrows()
    }

    pub fn m(&self) -> usize {
        self.h.nrows()
    }

    pub fn period_s(&self) -> f64 {
        1.0 / self.rate_hz
    }

    /// The paper's SFA: one actuator, PD control (G_P 1.97, G_D 0.2).
    /// K_V = 44.0 kPa/ml is *assumed* (the paper reports K_V only for the SEE; its mean diagonal
    /// is 45.4); D_V = 4.46 and a = 1/48.5 are the paper's.
    pub fn sfa_paper() -> Self {
        Self {
            k_v: DMatrix::from_element(1, 1, 44.0),
            p0: DVector::zeros(1),
            d_v: DMatrix::from_element(1, 1, 4.46),
            h: DMatrix::from_element(1, 1, 1.0),
            g_p: DVector::from_element(1, 1.97),
            g_i: DVector::zeros(1),
            g_d: DVector::from_element(1, 0.2),
            ..Self::common()
        }
    }

    /// The paper's SEE: three SFAs, the paper's K_V estimate, PI control (G_P 1.97, G_I 0.02).
    /// H is the *assumed* geometry: actuators 120 degrees apart, inclined 30 degrees to z.
    pub fn see_paper() -> Self {
        #[rustfmt::skip]
        let k_v = DMatrix::from_row_slice(3, 3, &[
            43.31, 1.94, 1.48,
            0.94, 48.64, 1.39,
            0.36, 1.18, 44.18,
        ]);
        Self {
            k_v,
            p0: DVector::zeros(3),
            d_v: DMatrix::from_diagonal_element(3, 3, 4.46),
            h: see_h(30.0),
            g_p: DVector::from_element(3, 1.97),
            g_i: DVector::from_element(3, 0.02),
            g_d: DVector::zeros(3),
            ..Self::common()
        }
    }

    fn common() -> Self {
        Self {
            rate_hz: 250.0,
            ema_cutoff_hz: 100.0,
            k_v: DMatrix::zeros(0, 0),
            p0: DVector::zeros(0),
            d_v: DMatrix::zeros(0, 0),
            a: 1.0 / 48.5,
            h: DMatrix::zeros(0, 0),
            g_p: DVector::zeros(0),
            g_i: DVector::zeros(0),
            g_d: DVector::zeros(0),
            derivative_cutoff_hz: 2.0,
            flow_limit_ml_s: 5.0,
            volume_min_ml: 0.0,
            volume_max_ml: 5.0,
            pressure_max_kpa: 800.0,
            pressure_min_kpa: -80.0,
            volume_gain_per_s: 5.0,
            force_max_n: 20.0,
            stuck_band_kpa: 0.1,
            stuck_volume_ml: 0.2,
            stale_limit_ticks: 5,
            overrun_fault_streak: 0,
            telemetry_capacity: 1 << 16,
            spin_us: 0,
            estimator: Estimator::Paper,
            // Identity tables, no hysteresis, the linear damping: the compensated estimator
            // without a calibration of its own is the paper's.
            comp_knot0_ml: 0.5,
            comp_knot_step_ml: 0.5,
            pv_residual_kpa: DMatrix::zeros(1, 2),
            a_scale: DMatrix::from_element(1, 2, 1.0),
            ha_table: DMatrix::zeros(0, 2),
            hysteresis_kpa: DVector::zeros(1),
            hysteresis_width_ml: 0.02,
            hysteresis_compliance_ml_kpa: DVector::zeros(1),
            hysteresis_coupling_ml_kpa: 0.0,
            relaxation_kpa_per_ml: DVector::zeros(1),
            relaxation_tau_s: 20.0,
            damping_law: DampingLaw::Linear,
            // The paper's own piecewise law (its eq. for D_V), which it then linearised.
            damping_offset_in_kpa: DVector::from_element(1, 13.10),
            damping_slope_in: DVector::from_element(1, 1.66),
            damping_offset_out_kpa: DVector::from_element(1, 16.82),
            damping_slope_out: DVector::from_element(1, 3.00),
            damping_deadband_ml_s: 0.1,
            online_update: OnlineUpdate::Off,
            // 2500 settled samples of memory: 10 s at 250 Hz.
            online_forgetting: 0.9996,
            online_trust_k_fraction: 0.2,
            online_trust_p0_kpa: 30.0,
            online_flow_max_ml_s: 0.05,
            // no tare: the transducers are taken as reading gauge pressure
            pressure_offset_kpa: DVector::zeros(1),
        }
    }

    /// Check every rule; the first broken one is returned, naming the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let n = self.n();
        let m = self.m();
        positive("rate_hz", self.rate_hz)?;
        if self.rate_hz > 20_000.0 {
            return Err(ConfigError::new("rate_hz", "must be <= 20000 Hz"));
        }
        positive("ema_cutoff_hz", self.ema_cutoff_hz)?;
        if self.ema_cutoff_hz < EMA_CUTOFF_MIN_HZ {
            return Err(ConfigError::new(
                "ema_cutoff_hz",
                format!(
                    "must be >= {EMA_CUTOFF_MIN_HZ} Hz (a slower filter delays the force estimate \
                     by more than 0.16 s); got {}",
                    self.ema_cutoff_hz
                ),
            ));
        }
        if n == 0 || n > MAX_CHANNELS {
            return Err(ConfigError::new(
                "k_v",
                format!("must be n x n with 1 <= n <= {MAX_CHANNELS}; got {n} rows"),
            ));
        }
        shape("k_v", &self.k_v, n, n)?;
        finite_all("k_v", self.k_v.iter())?;
        length("p0", &self.p0, n)?;
        finite_all("p0", self.p0.iter())?;
        shape("d_v", &self.d_v, n, n)?;
        finite_all("d_v", self.d_v.iter())?;
        positive("a", self.a)?;
        if m == 0 || m > MAX_AXES {
            return Err(ConfigError::new(
                "h",
                format!("must be m x n with 1 <= m <= {MAX_AXES}; got {m} rows"),
            ));
        }
        shape("h", &self.h, m, n)?;
        finite_all("h", self.h.iter())?;
        full_rank("h", &self.h)?;
        self.validate_calibration()?;
        for (name, g) in [("g_p", &self.g_p), ("g_i", &self.g_i), ("g_d", &self.g_d)] {
            length(name, g, n)?;
            finite_all(name, g.iter())?;
            if g.iter().any(|&x| x < 0.0) {
                return Err(ConfigError::new(name, "gains must be >= 0"));
            }
        }
        positive("derivative_cutoff_hz", self.derivative_cutoff_hz)?;
        positive("flow_limit_ml_s", self.flow_limit_ml_s)?;
        non_negative("volume_min_ml", self.volume_min_ml)?;
        positive("volume_max_ml", self.volume_max_ml)?;
        if self.volume_max_ml <= self.volume_min_ml {
            return Err(ConfigError::new(
                "volume_max_ml",
                "must be greater than volume_min_ml",
            ));
        }
        positive("pressure_max_kpa", self.pressure_max_kpa)?;
        if !(self.pressure_min_kpa.is_finite()
            && self.pressure_min_kpa < self.pressure_max_kpa
            && self.pressure_min_kpa > -101.325)
        {
            return Err(ConfigError::new(
                "pressure_min_kpa",
                format!(
                    "must be finite, above vacuum (-101.325 kPa gauge) and below \
                     pressure_max_kpa; got {}",
                    self.pressure_min_kpa
                ),
            ));
        }
        positive("volume_gain_per_s", self.volume_gain_per_s)?;
        positive("force_max_n", self.force_max_n)?;
        positive("stuck_band_kpa", self.stuck_band_kpa)?;
        if self.stuck_band_kpa > STUCK_BAND_MAX_KPA {
            return Err(ConfigError::new(
                "stuck_band_kpa",
                format!(
                    "must be <= {STUCK_BAND_MAX_KPA} kPa (a band that wide hides a dead reading \
                     behind a live one's change); got {}",
                    self.stuck_band_kpa
                ),
            ));
        }
        positive("stuck_volume_ml", self.stuck_volume_ml)?;
        let range_ml = self.volume_max_ml - self.volume_min_ml;
        if self.stuck_volume_ml > 0.5 * range_ml {
            return Err(ConfigError::new(
                "stuck_volume_ml",
                format!(
                    "must be <= half the pumps' range (volume_max_ml - volume_min_ml = \
                     {range_ml} ml): a dead transducer must stop the pumps before the range \
                     runs out; got {}",
                    self.stuck_volume_ml
                ),
            ));
        }
        if self.stale_limit_ticks == 0 {
            return Err(ConfigError::new("stale_limit_ticks", "must be >= 1"));
        }
        if self.telemetry_capacity < 16 {
            return Err(ConfigError::new(
                "telemetry_capacity",
                "must be >= 16 records",
            ));
        }
        self.validate_compensation(n)?;
        self.validate_tables()?;
        let period_us = 1e6 / self.rate_hz;
        if f64::from(self.spin_us) >= period_us {
            return Err(ConfigError::new(
                "spin_us",
                format!("must be shorter than the period ({period_us:.0} us)"),
            ));
        }
        Ok(())
    }
}

impl ControllerConfig {
    /// The calibration's physical ranges (shapes and finiteness are checked before): a
    /// calibration that passes cannot overflow the estimate or turn the force loop's feedback
    /// positive through a sign. Each refusal names the field and the rule.
    /// Every value here is finite (checked before), so `<= 0.0` is the negation of `> 0.0`.
    fn validate_calibration(&self) -> Result<(), ConfigError> {
        let bounded = |name: &str, x: &DMatrix<f64>, max: f64, unit: &str| match x
            .iter()
            .find(|v| v.abs() > max)
        {
            Some(v) => Err(ConfigError::new(
                name,
                format!("every entry must lie within +/- {max:e} {unit}; found {v:e}"),
            )),
            None => Ok(()),
        };
        bounded("k_v", &self.k_v, K_V_MAX_KPA_ML, "kPa/ml")?;
        // A stiffness that is not positive definite lets some volume change lower the
        // pressure it explains: the estimate then rises as the pumps withdraw and the force
        // loop's feedback turns positive along that direction.
        let eig = symmetric_part_eigenvalues(&self.k_v);
        if eig.iter().any(|&l| l <= 0.0) {
            return Err(ConfigError::new(
                "k_v",
                format!(
                    "must be positive definite (its symmetric part's eigenvalues > 0); \
                     eigenvalues {:?} kPa/ml",
                    eig.as_slice()
                ),
            ));
        }
        bounded("d_v", &self.d_v, D_V_MAX_KPA_PER_ML_S, "kPa/(ml/s)")?;
        if let Some(d) = self.d_v.diagonal().iter().find(|d| **d < 0.0) {
            return Err(ConfigError::new(
                "d_v",
                format!("its diagonal must be >= 0 (a line's damping dissipates); found {d}"),
            ));
        }
        if let Some(p) = self.p0.iter().find(|p| p.abs() > P0_MAX_KPA) {
            return Err(ConfigError::new(
                "p0",
                format!("every entry must lie within +/- {P0_MAX_KPA} kPa; found {p}"),
            ));
        }
        let (a_min, a_max) = A_RANGE_N_PER_KPA;
        if !(a_min..=a_max).contains(&self.a) {
            return Err(ConfigError::new(
                "a",
                format!(
                    "must lie in [{a_min:e}, {a_max}] N/kPa (an effective area of 0.1 to \
                     10^4 mm2); got {:e}",
                    self.a
                ),
            ));
        }
        bounded("h", &self.h, H_ENTRY_MAX, "")?;
        let cond = condition_number(&self.h);
        if cond > H_CONDITION_MAX {
            return Err(ConfigError::new(
                "h",
                format!("must have a condition number <= {H_CONDITION_MAX:e}; got {cond:.3e}"),
            ));
        }
        // Every actuator this project knows extends along an axis inclined less than 90
        // degrees from z (`geometry`: the SFA along z, the SEE's three at ~30-45 degrees), so
        // each pushes the tip up: a column whose z entry is not > 0 is a flipped sign.
        if let Some(z) = z_row(self.m()) {
            if let Some(j) = (0..self.n()).find(|&j| self.h[(z, j)] <= 0.0) {
                return Err(ConfigError::new(
                    "h",
                    format!(
                        "column {j} (actuator {j}) must have a z component > 0 (row {z}): every \
                         actuator extends along +z; got {} (a flipped sign?)",
                        self.h[(z, j)]
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The compensated tables' physics, beyond their shapes: each actuator's free P(V),
    /// K_V,ii V + P_0,i + R_i(V), rises with its volume across every knot interval (a free
    /// chamber whose pressure fell as it filled would snap through, and the estimate would
    /// rise as the pumps withdraw); and each actuator's force per kPa in `ha_table` pushes
    /// the tip up (z > 0) at every knot, as H's columns must.
    fn validate_tables(&self) -> Result<(), ConfigError> {
        let n = self.n();
        let r = &self.pv_residual_kpa;
        let step = self.comp_knot_step_ml;
        for i in 0..n {
            let row = if r.nrows() == 1 { 0 } else { i };
            for k in 0..r.ncols().saturating_sub(1) {
                let rise_kpa = self.k_v[(i, i)] * step + r[(row, k + 1)] - r[(row, k)];
                if rise_kpa <= 0.0 {
                    return Err(ConfigError::new(
                        "pv_residual_kpa",
                        format!(
                            "actuator {i}'s free P(V) = K_V V + P_0 + residual must rise with \
                             V; between knots {k} and {} it changes by {rise_kpa:.3} kPa",
                            k + 1
                        ),
                    ));
                }
            }
        }
        let m = self.m();
        if let (Some(z), true) = (z_row(m), self.ha_table.nrows() == m * n) {
            for i in 0..n {
                let row = i * m + z;
                if let Some(k) =
                    (0..self.ha_table.ncols()).find(|&k| self.ha_table[(row, k)] <= 0.0)
                {
                    return Err(ConfigError::new(
                        "ha_table",
                        format!(
                            "actuator {i}'s z force per kPa (row {row}) must be > 0 at every \
                             knot: every actuator extends along +z; knot {k} has {}",
                            self.ha_table[(row, k)]
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The compensated estimator's rules (checked whichever estimator runs, so a configuration
    /// can be switched to it later without surprises).
    fn validate_compensation(&self, n: usize) -> Result<(), ConfigError> {
        finite_all("comp_knot0_ml", [self.comp_knot0_ml].iter())?;
        positive("comp_knot_step_ml", self.comp_knot_step_ml)?;
        let knots = self.pv_residual_kpa.ncols();
        for (name, t) in [
            ("pv_residual_kpa", &self.pv_residual_kpa),
            ("a_scale", &self.a_scale),
        ] {
            if t.nrows() != n && t.nrows() != 1 {
                return Err(ConfigError::new(
                    name,
                    format!("must have n = {n} rows or 1 for all; got {}", t.nrows()),
                ));
            }
            if t.ncols() < 2 || t.ncols() != knots {
                return Err(ConfigError::new(
                    name,
                    format!(
                        "must have 2 or more knot columns, as many as pv_residual_kpa ({knots}); \
                         got {}",
                        t.ncols()
                    ),
                ));
            }
            finite_all(name, t.iter())?;
        }
        let m = self.m();
        let rows = self.ha_table.nrows();
        if rows != 0 && (rows != m * n || self.ha_table.ncols() != knots) {
            return Err(ConfigError::new(
                "ha_table",
                format!(
                    "must have m n = {} rows (or none) and as many knot columns as \
                     pv_residual_kpa ({knots}); got {rows} x {}",
                    m * n,
                    self.ha_table.ncols()
                ),
            ));
        }
        finite_all("ha_table", self.ha_table.iter())?;
        if self.a_scale.iter().any(|&x| x <= 0.0) {
            return Err(ConfigError::new(
                "a_scale",
                "every entry must be > 0 (a transmission that vanishes or flips is not a force)",
            ));
        }
        n_or_one("hysteresis_kpa", &self.hysteresis_kpa, n)?;
        finite_all("hysteresis_kpa", self.hysteresis_kpa.iter())?;
        positive("hysteresis_width_ml", self.hysteresis_width_ml)?;
        finite_all(
            "hysteresis_coupling_ml_kpa",
            std::iter::once(&self.hysteresis_coupling_ml_kpa),
        )?;
        for (name, v) in [
            (
                "hysteresis_compliance_ml_kpa",
                &self.hysteresis_compliance_ml_kpa,
            ),
            ("relaxation_kpa_per_ml", &self.relaxation_kpa_per_ml),
            ("damping_offset_in_kpa", &self.damping_offset_in_kpa),
            ("damping_slope_in", &self.damping_slope_in),
            ("damping_offset_out_kpa", &self.damping_offset_out_kpa),
            ("damping_slope_out", &self.damping_slope_out),
        ] {
            n_or_one(name, v, n)?;
            for &x in v.iter() {
                non_negative(name, x)?;
            }
        }
        positive("relaxation_tau_s", self.relaxation_tau_s)?;
        positive("damping_deadband_ml_s", self.damping_deadband_ml_s)?;
        if !(self.online_forgetting > 0.0 && self.online_forgetting <= 1.0) {
            return Err(ConfigError::new(
                "online_forgetting",
                format!("must be in (0, 1]; got {}", self.online_forgetting),
            ));
        }
        non_negative("online_trust_k_fraction", self.online_trust_k_fraction)?;
        if self.online_trust_k_fraction >= 1.0 {
            return Err(ConfigError::new(
                "online_trust_k_fraction",
                "must be < 1 (K_V must stay positive)",
            ));
        }
        non_negative("online_trust_p0_kpa", self.online_trust_p0_kpa)?;
        positive("online_flow_max_ml_s", self.online_flow_max_ml_s)?;
        let offsets = &self.pressure_offset_kpa;
        if offsets.len() != n && offsets.len() != 1 {
            return Err(ConfigError::new(
                "pressure_offset_kpa",
                format!(
                    "must hold n = {n} values or 1 for all; got {}",
                    offsets.len()
                ),
            ));
        }
        finite_all("pressure_offset_kpa", offsets.iter())?;
        if offsets.iter().any(|x| x.abs() > 100.0) {
            return Err(ConfigError::new(
                "pressure_offset_kpa",
                "must be within +-100 kPa (a larger zero error is a broken transducer)",
            ));
        }
        Ok(())
    }
}

/// The widest band of the stuck-transducer check (kPa): 0.2 ml moves a free line by ~9 kPa.
pub const STUCK_BAND_MAX_KPA: f64 = 5.0;
/// The slowest pressure filter the loop accepts (Hz): time constant 1 / (2 pi f_c) = 0.16 s.
pub const EMA_CUTOFF_MIN_HZ: f64 = 1.0;
/// Bound on every entry of K_V (kPa/ml). The paper's diagonal is 43..49 and its off-diagonal
/// under 2; 10 MPa per ml is a rigid cylinder, not a soft actuator, and keeps K_V V finite by
/// a wide margin for any volume a syringe holds.
pub const K_V_MAX_KPA_ML: f64 = 1e4;
/// Bound on every entry of D_V (kPa/(ml/s)). The paper's is 4.46, the simulated line's 6.8;
/// 1000 would make a 1 ml/s flow read as 10 bar.
pub const D_V_MAX_KPA_PER_ML_S: f64 = 1e3;
/// Bound on |P_0| (kPa): 10 bar, beyond any transducer range this project meets (the
/// pressure limit is 800 kPa by default; the simulated SFA's preload gives -24).
pub const P0_MAX_KPA: f64 = 1e3;
/// The range of the transmission a (N/kPa). a is the effective area (1 kPa on 1 mm2 is 1e-3
/// N): 0.1 mm2 .. 10^4 mm2 (a chamber 11 cm across). The paper's SFA: 1/48.5 = 0.0206.
pub const A_RANGE_N_PER_KPA: (f64, f64) = (1e-4, 10.0);
/// Largest condition number of H (largest over smallest singular value). The default SEE's
/// (3 axes at 30 degrees) is 2.45 and the simulated SEE's (~40 degrees) under 2; at 1e3 a
/// 0.1 % error in one actuator's force is a 100 % error in some Cartesian direction, and
/// H^+ f_d demands forces no actuator can give.
pub const H_CONDITION_MAX: f64 = 1e3;
/// Bound on every entry of H: its columns are the actuators' unit axes (a calibration that
/// fits them may fold a transmission error in, a few tens of per cent).
pub const H_ENTRY_MAX: f64 = 10.0;

/// The row of H (and of each actuator's block of `ha_table`) that is the z axis, where the
/// axes are known: m = 1 is the SFA's z alone, m >= 3 is x, y, z (then torques), the order
/// `geometry::h_from_geometry` and the force sensor use. None for m = 2 (which two is not
/// written down anywhere).
pub fn z_row(m: usize) -> Option<usize> {
    match m {
        1 => Some(0),
        2 => None,
        _ => Some(2),
    }
}

/// The eigenvalues of the symmetric part (K + K^T) / 2 of a square matrix: K is positive
/// definite (x^T K x > 0 for every x != 0) exactly when they all are > 0.
pub fn symmetric_part_eigenvalues(k: &DMatrix<f64>) -> DVector<f64> {
    let sym = (k + k.transpose()) * 0.5;
    sym.symmetric_eigenvalues()
}

/// Largest over smallest singular value (infinite for a singular matrix).
pub fn condition_number(x: &DMatrix<f64>) -> f64 {
    let sv = x.clone().svd(false, false).singular_values;
    let min = sv.min();
    if min > 0.0 {
        sv.max() / min
    } else {
        f64::INFINITY
    }
}

/// Element i of a per-actuator vector that may hold one value for all.
pub fn each(v: &DVector<f64>, i: usize) -> f64 {
    if v.len() == 1 {
        v[0]
    } else {
        v[i]
    }
}

fn positive(field: &str, x: f64) -> Result<(), ConfigError> {
    if x.is_finite() && x > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            format!("must be finite and > 0; got {x}"),
        ))
    }
}

fn non_negative(field: &str, x: f64) -> Result<(), ConfigError> {
    if x.is_finite() && x >= 0.0 {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            format!("must be finite and >= 0; got {x}"),
        ))
    }
}

/// A per-actuator vector: n values, or 1 for all.
fn n_or_one(field: &str, v: &DVector<f64>, n: usize) -> Result<(), ConfigError> {
    if v.len() == n || v.len() == 1 {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            format!("must hold n = {n} values or 1 for all; got {}", v.len()),
        ))
    }
}

fn finite_all<'a>(field: &str, xs: impl Iterator<Item = &'a f64>) -> Result<(), ConfigError> {
    for x in xs {
        if !x.is_finite() {
            return Err(ConfigError::new(
                field,
                format!("every element must be finite; found {x}"),
            ));
        }
    }
    Ok(())
}

fn shape(field: &str, x: &DMatrix<f64>, rows: usize, cols: usize) -> Result<(), ConfigError> {
    if x.shape() == (rows, cols) {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            format!("must have shape ({rows}, {cols}); got {:?}", x.shape()),
        ))
    }
}

fn length(field: &str, x: &DVector<f64>, len: usize) -> Result<(), ConfigError> {
    if x.len() == len {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            format!("must have length n = {len}; got {}", x.len()),
        ))
    }
}

/// H must have full rank, min(m, n). With n <= m (the SFA, the SEE) that is full column rank:
/// actuator forces map to Cartesian ones one-to-one, so H^+ f_d is the actuator force that
/// produces f_d. With n > m (redundant actuation, e.g. 12 pumps on a 6-axis wrench) it is full
/// row rank: every Cartesian demand is reachable, and H^+ f_d is the least-norm actuator force
/// that produces it (the loop drives the null-space part of f_act to zero).
fn full_rank(field: &str, h: &DMatrix<f64>) -> Result<(), ConfigError> {
    let sv = h.clone().svd(false, false).singular_values;
    let max = sv.max();
    let min = sv.min();
    if max <= 0.0 || min / max < 1e-9 {
        return Err(ConfigError::new(
            field,
            format!(
                "must have full rank min(m, n) = {} (not singular); singular values {:?}",
                h.nrows().min(h.ncols()),
                sv.as_slice()
            ),
        ));
    }
    Ok(())
}

/// Moore-Penrose pseudo-inverse H^+ (n x m) of a validated H.
pub fn pseudo_inverse(h: &DMatrix<f64>) -> DMatrix<f64> {
    h.clone()
        .pseudo_inverse(1e-12)
        .expect("validated H has a pseudo-inverse")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_configs_validate() {
        ControllerConfig::sfa_paper().validate().unwrap();
        ControllerConfig::see_paper().validate().unwrap();
    }

    #[test]
    fn see_h_columns_are_unit_and_inclined() {
        let h = see_h(30.0);
        for col in h.column_iter() {
            assert!((col.norm() - 1.0).abs() < 1e-12);
            assert!((col[2] - 30f64.to_radians().cos()).abs() < 1e-12);
        }
    }

    #[test]
    fn bad_values_name_their_field() {
        let mut c = ControllerConfig::see_paper();
        c.rate_hz = 0.0;
        assert_eq!(c.validate().unwrap_err().field, "rate_hz");

        let mut c = ControllerConfig::see_paper();
        c.k_v[(1, 2)] = f64::NAN;
        assert_eq!(c.validate().unwrap_err().field, "k_v");

        let mut c = ControllerConfig::see_paper();
        c.h = DMatrix::from_row_slice(3, 3, &[1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let e = c.validate().unwrap_err();
        assert_eq!(e.field, "h");
        assert!(e.rule.contains("rank"));

        let mut c = ControllerConfig::see_paper();
        c.g_i = DVector::from_element(2, 0.1);
        assert_eq!(c.validate().unwrap_err().field, "g_i");

        let mut c = ControllerConfig::sfa_paper();
        c.flow_limit_ml_s = -1.0;
        assert_eq!(c.validate().unwrap_err().field, "flow_limit_ml_s");
    }

    /// The calibration's physical ranges, each refusal naming its field and rule.
    #[test]
    fn calibrations_out_of_their_physical_ranges_are_refused() {
        let refused = |edit: &dyn Fn(&mut ControllerConfig)| {
            let mut c = ControllerConfig::see_paper();
            edit(&mut c);
            let e = c.validate().unwrap_err();
            (e.field, e.rule)
        };
        let (field, rule) = refused(&|c| c.h.column_mut(1).neg_mut());
        assert_eq!(field, "h");
        assert!(
            rule.contains("column 1") && rule.contains("z component > 0"),
            "{rule}"
        );
        // Off-diagonals the size of the diagonal: the symmetric part has a negative eigenvalue.
        let (field, rule) = refused(&|c| {
            c.k_v[(0, 1)] = 100.0;
            c.k_v[(1, 0)] = 100.0;
        });
        assert_eq!(field, "k_v");
        assert!(rule.contains("positive definite"), "{rule}");
        assert_eq!(refused(&|c| c.k_v[(2, 2)] = 1e308).0, "k_v");
        assert_eq!(refused(&|c| c.d_v[(1, 1)] = -1.0).0, "d_v");
        assert_eq!(refused(&|c| c.p0[0] = 5e3).0, "p0");
        assert_eq!(refused(&|c| c.a = 48.5).0, "a");
        let (field, rule) = refused(&|c| c.ema_cutoff_hz = 0.99);
        assert_eq!(field, "ema_cutoff_hz");
        assert!(rule.contains(">= 1 Hz"), "{rule}");
        // The paper's K_V is not symmetric, and positive definite; its H comfortably conditioned.
        let see = ControllerConfig::see_paper();
        assert!(symmetric_part_eigenvalues(&see.k_v).min() > 40.0);
        assert!(condition_number(&see.h) < 3.0);
    }

    #[test]
    fn redundant_actuation_is_allowed_but_a_rank_deficient_wide_h_is_not() {
        let mut c = ControllerConfig::see_paper();
        let n = 12;
        c.k_v = DMatrix::from_diagonal_element(n, n, 44.0);
        c.p0 = DVector::zeros(n);
        c.d_v = DMatrix::from_diagonal_element(n, n, 4.46);
        c.g_p = DVector::from_element(n, 1.97);
        c.g_i = DVector::from_element(n, 0.02);
        c.g_d = DVector::zeros(n);
        c.h = DMatrix::from_fn(6, n, |i, j| if i == j % 6 { 1.0 } else { 0.1 });
        c.validate().unwrap();
        let hp = pseudo_inverse(&c.h);
        assert!((&c.h * &hp - DMatrix::<f64>::identity(6, 6)).norm() < 1e-9);
        let row4 = c.h.row(4).clone_owned();
        c.h.row_mut(5).copy_from(&row4);
        assert!(c.validate().unwrap_err().rule.contains("rank"));
    }

    #[test]
    fn pseudo_inverse_of_square_h_is_its_inverse() {
        let h = see_h(30.0);
        let hp = pseudo_inverse(&h);
        assert!((&h * &hp - DMatrix::<f64>::identity(3, 3)).norm() < 1e-12);
    }

    /// A config whose every field differs from the SFA paper's. The struct literal has no `..`:
    /// a new field does not compile here until it is given a value, and then the round trip
    /// below fails until `FIELDS`, `get` and `set` know it.
    fn unlike_the_sfa_paper() -> ControllerConfig {
        ControllerConfig {
            rate_hz: 125.0,
            ema_cutoff_hz: 30.0,
            k_v: DMatrix::from_element(2, 2, 7.0),
            p0: DVector::from_element(2, 1.5),
            d_v: DMatrix::from_element(2, 2, 2.0),
            a: 0.5,
            h: DMatrix::from_element(1, 2, 0.25),
            g_p: DVector::from_element(2, 0.3),
            g_i: DVector::from_element(2, 0.4),
            g_d: DVector::from_element(2, 0.6),
            derivative_cutoff_hz: 9.0,
            flow_limit_ml_s: 1.25,
            volume_min_ml: 0.5,
            volume_max_ml: 4.5,
            pressure_max_kpa: 300.0,
            pressure_min_kpa: -20.0,
            volume_gain_per_s: 2.5,
            force_max_n: 12.0,
            stuck_band_kpa: 0.3,
            stuck_volume_ml: 0.4,
            stale_limit_ticks: 9,
            overrun_fault_streak: 4,
            telemetry_capacity: 77,
            spin_us: 33,
            estimator: Estimator::Compensated,
            comp_knot0_ml: 1.0,
            comp_knot_step_ml: 0.25,
            pv_residual_kpa: DMatrix::from_element(2, 3, -1.5),
            a_scale: DMatrix::from_element(2, 3, 1.1),
            ha_table: DMatrix::from_element(2, 3, 0.02),
            hysteresis_kpa: DVector::from_element(2, 2.5),
            hysteresis_width_ml: 0.05,
            hysteresis_compliance_ml_kpa: DVector::from_element(2, 4e-4),
            hysteresis_coupling_ml_kpa: -5e-5,
            relaxation_kpa_per_ml: DVector::from_element(2, 1.5),
            relaxation_tau_s: 15.0,
            damping_law: DampingLaw::Piecewise,
            damping_offset_in_kpa: DVector::from_element(2, 1.0),
            damping_slope_in: DVector::from_element(2, 2.0),
            damping_offset_out_kpa: DVector::from_element(2, 3.0),
            damping_slope_out: DVector::from_element(2, 4.0),
            damping_deadband_ml_s: 0.2,
            online_update: OnlineUpdate::Rls,
            online_forgetting: 0.99,
            online_trust_k_fraction: 0.1,
            online_trust_p0_kpa: 5.0,
            online_flow_max_ml_s: 0.2,
            pressure_offset_kpa: DVector::from_element(1, 0.5),
        }
    }

    #[test]
    fn the_field_table_names_every_field_once() {
        let source = unlike_the_sfa_paper();
        let mut copy = ControllerConfig::sfa_paper();
        for (i, spec) in ControllerConfig::FIELDS.iter().enumerate() {
            let names = ControllerConfig::FIELDS.iter().map(|f| f.name);
            assert_eq!(
                names.filter(|n| *n == spec.name).count(),
                1,
                "{}",
                spec.name
            );
            let value = source.get(spec.name).expect(spec.name);
            let kind_matches = matches!(
                (&value, spec.kind),
                (FieldValue::Scalar(_), ValueKind::Scalar)
                    | (FieldValue::Int(_), ValueKind::Int)
                    | (FieldValue::Vector(_), ValueKind::Vector(_))
                    | (FieldValue::Matrix(_), ValueKind::Matrix(..))
                    | (FieldValue::Name(_), ValueKind::Choice(_))
            );
            assert!(kind_matches, "{} is not a {}", spec.name, spec.kind.name());
            assert_ne!(copy.get(spec.name), Some(value.clone()), "{}", spec.name);
            copy.set(spec.name, value).unwrap();
            assert_eq!(ControllerConfig::field(spec.name), Some(spec), "{i}");
        }
        assert_eq!(copy, source);
    }

    #[test]
    fn set_refuses_unknown_names_other_kinds_and_overflow() {
        let mut c = ControllerConfig::sfa_paper();
        let e = c.set("rate", FieldValue::Scalar(1.0)).unwrap_err();
        assert_eq!(
            (e.field.as_str(), e.rule.as_str()),
            ("rate", "unknown configuration field")
        );
        let e = c.set("k_v", FieldValue::Scalar(1.0)).unwrap_err();
        assert_eq!(
            (e.field.as_str(), e.rule.as_str()),
            ("k_v", "must be a matrix")
        );
        let e = c.set("spin_us", FieldValue::Int(u64::MAX)).unwrap_err();
        assert_eq!(e.field, "spin_us");
        assert_eq!(c, ControllerConfig::sfa_paper());
        assert_eq!(c.get("rate"), None);
    }

    #[test]
    fn summaries_show_shape_unit_and_note() {
        let line = |name| ControllerConfig::field(name).unwrap().summary();
        assert_eq!(line("rate_hz"), "loop rate (Hz)");
        assert_eq!(line("k_v"), "stiffness K_V, n x n (kPa/ml)");
        assert_eq!(line("h"), "actuator-to-Cartesian force map H, m x n");
        assert_eq!(
            line("spin_us"),
            "busy-wait before each deadline (us; 0 = sleep only)"
        );
        assert_eq!(
            line("overrun_fault_streak"),
            "overruns in a row that latch the fault overrun (0: never)"
        );
    }

    #[test]
    fn paper_configs_by_name() {
        assert_eq!(
            ControllerConfig::paper("see").unwrap(),
            ControllerConfig::see_paper()
        );
        assert_eq!(
            ControllerConfig::paper("sfa").unwrap(),
            ControllerConfig::sfa_paper()
        );
        let e = ControllerConfig::paper("sea").unwrap_err();
        assert_eq!(e.field, "robot");
        assert_eq!(e.rule, "must be 'sfa' or 'see'; got \"sea\"");
    }
}
