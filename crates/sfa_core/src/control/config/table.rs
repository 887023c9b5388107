//! The one table of configuration fields: each line declares a field's section, name, Rust
//! type, default, kind, unit and summary; the sections' structs, `ControllerConfig`,
//! `FIELDS`, `get`, `set` and the defaults are all generated from it.

use nalgebra::{DMatrix, DVector};

use super::{DampingLaw, Estimator, FieldSpec, FieldType, FieldValue, OnlineUpdate};
use crate::error::ConfigError;

/// Declares the configuration from one line per field.
///
/// Input: sections, each
///
/// ```text
/// /// What the section holds (one sentence).
/// section: SectionType {
///     /// The field's documentation (on the struct field).
///     name: RustType = default, kind, "unit", "description", "note";
/// }
/// ```
///
/// `kind` is a `ValueKind` with `ValueKind`'s and `Dim`'s variants in scope (`Scalar`,
/// `Matrix(N, N)`, `Choice(&Estimator::NAMES)`, ...); `description` and `note` make the
/// one-line summary (`FieldSpec::summary`) that Python and the TOML comments show. `default`
/// is the SFA paper's value (`ControllerConfig::sfa_paper`).
///
/// Output:
/// - per section, `pub struct SectionType { pub name: RustType, ... }` and its defaults;
/// - `pub struct ControllerConfig { pub section: SectionType, ... }`;
/// - `ControllerConfig::FIELDS`, one `FieldSpec` per line, in the table's order (the order of
///   Python's dict and of the TOML file);
/// - `ControllerConfig::get` / `set`, matching each name to `self.section.name` and converting
///   through `FieldType` (`config/mod.rs`);
/// - `ControllerConfig::sfa_paper`, every default.
///
/// To add a parameter: add its line to its section below (with its `///` doc). If it has a
/// rule, check it in its section's function in `config/validate.rs` and test the refusal in
/// `config/tests.rs`. Nothing else names every field: the round-trip test, the Python
/// binding, `softforce`'s `ControllerConfig` and the TOML files all follow `FIELDS`.
macro_rules! config_table {
    ($(
        $(#[$section_doc:meta])*
        $section:ident: $Section:ident {
            $(
                $(#[$doc:meta])*
                $name:ident: $ty:ty = $default:expr,
                    $kind:expr, $unit:literal, $description:literal, $note:literal;
            )*
        }
    )*) => {
        $(
            $(#[$section_doc])*
            #[derive(Debug, Clone, PartialEq)]
            pub struct $Section {
                $( $(#[$doc])* pub $name: $ty, )*
            }

            impl $Section {
                /// Every field at its default (the SFA paper's).
                pub fn sfa_paper() -> Self {
                    Self { $( $name: $default, )* }
                }
            }
        )*

        /// Everything the loop needs, in sections. n = actuators (rows of `law.k_v`),
        /// m = Cartesian axes (rows of `law.h`). Python and TOML name the fields flat
        /// (`k_v`, `pressure_max_kpa`): see `FIELDS`.
        #[derive(Debug, Clone, PartialEq)]
        pub struct ControllerConfig {
            $( $(#[$section_doc])* pub $section: $Section, )*
        }

        impl ControllerConfig {
            /// Every field, in the table's order: the one list (`get`/`set`, the Python
            /// binding's dict conversions and `softforce.ControllerConfig.FIELDS` all follow it).
            pub const FIELDS: &'static [FieldSpec] = {
                #[allow(unused_imports)]
                use super::Dim::*;
                #[allow(unused_imports)]
                use super::ValueKind::*;
                &[$($(
                    FieldSpec {
                        name: stringify!($name),
                        kind: $kind,
                        unit: $unit,
                        description: $description,
                        note: $note,
                    },
                )*)*]
            };

            /// The value of the field called `name` (None for a name not in `FIELDS`).
            pub fn get(&self, name: &str) -> Option<FieldValue> {
                match name {
                    $($( stringify!($name) => Some(self.$section.$name.to_value()), )*)*
                    _ => None,
                }
            }

            /// Set the field called `name`. The value must be of the field's kind (any shape:
            /// `validate` checks shapes); an unknown name, another kind or a whole number too
            /// large for the field is an error naming the field.
            pub fn set(&mut self, name: &str, value: FieldValue) -> Result<(), ConfigError> {
                match name {
                    $($( stringify!($name) => self.$section.$name = FieldType::from_value(name, value)?, )*)*
                    _ => return Err(ConfigError::new(name, "unknown configuration field")),
                }
                Ok(())
            }

            /// The paper's SFA: one actuator, PD control (G_P 1.97, G_D 0.2), every field at
            /// the table's default. K_V = 44.0 kPa/ml is *assumed* (the paper reports K_V only
            /// for the SEE; its mean diagonal is 45.4); D_V = 4.46 and a = 1/48.5 are the paper's.
            pub fn sfa_paper() -> Self {
                Self { $( $section: $Section::sfa_paper(), )* }
            }
        }
    };
}

config_table! {
    /// The paper's law: loop rate, pressure filter and tare, the linear estimator's
    /// calibration (K_V, P_0, D_V, a, H) and the PID and volume-hold gains.
    law: LawConfig {
        /// Loop rate (Hz). Paper: 250.
        rate_hz: f64 = 250.0,
            Scalar, "Hz", "loop rate", "";
        /// EMA pressure filter cutoff (Hz). Paper: 100. At least `EMA_CUTOFF_MIN_HZ` (1 Hz): the
        /// estimate, and with it the force loop and the `over_force` check, follows the filtered
        /// pressure, and a slower filter delays them by more than its 0.16 s time constant.
        ema_cutoff_hz: f64 = 100.0,
            Scalar, "Hz", "EMA pressure filter cutoff", ">= 1";
        /// Stiffness K_V (n x n, kPa/ml): positive definite (its symmetric part's eigenvalues > 0;
        /// the paper's is not symmetric), every entry within +/- `K_V_MAX_KPA_ML`.
        k_v: DMatrix<f64> = DMatrix::from_element(1, 1, 44.0),
            Matrix(N, N), "kPa/ml", "stiffness K_V", "";
        /// Sensor/rest pressure offset P_0 (n, kPa), each within +/- `P0_MAX_KPA`.
        p0: DVector<f64> = DVector::zeros(1),
            Vector(N), "kPa", "pressure offset P_0", "";
        /// Linearised damping D_V (n x n, kPa/(ml/s)): diagonal >= 0, entries within
        /// +/- `D_V_MAX_KPA_PER_ML_S`.
        d_v: DMatrix<f64> = DMatrix::from_element(1, 1, 4.46),
            Matrix(N, N), "kPa/(ml/s)", "linearised damping D_V", "";
        /// Force transmission a (N/kPa), one for every actuator (`a_scale` per actuator). Paper
        /// SFA: 1/48.5. Within `A_RANGE_N_PER_KPA`.
        a: f64 = 1.0 / 48.5,
            Scalar, "N/kPa", "force transmission a", "";
        /// Actuator-to-Cartesian force map H (m x n): full rank, condition number at most
        /// `H_CONDITION_MAX`, and every actuator pushing the tip up (see `validate`).
        h: DMatrix<f64> = DMatrix::from_element(1, 1, 1.0),
            Matrix(M, N), "", "actuator-to-Cartesian force map H", "";
        /// Proportional gains G_P (n, ml/(s N)), diagonal.
        g_p: DVector<f64> = DVector::from_element(1, 1.97),
            Vector(N), "ml/(s N)", "proportional gains G_P", "";
        /// Integral gains G_I (n, ml/(s^2 N)), diagonal.
        g_i: DVector<f64> = DVector::zeros(1),
            Vector(N), "ml/(s^2 N)", "integral gains G_I", "";
        /// Derivative gains G_D (n, ml/N), diagonal.
        g_d: DVector<f64> = DVector::from_element(1, 0.2),
            Vector(N), "ml/N", "derivative gains G_D", "";
        /// Low-pass cutoff of the PID's derivative (Hz). *Assumed* 2 Hz: the paper does not say,
        /// and an unfiltered derivative at 250 Hz oscillates on the line damping (see `pid`).
        derivative_cutoff_hz: f64 = 2.0,
            Scalar, "Hz", "low-pass cutoff of the PID derivative", "";
        /// Proportional gain of volume hold (1/s): flow = gain * (target - volume).
        volume_gain_per_s: f64 = 5.0,
            Scalar, "1/s", "volume-hold gain", "";
        /// The transducers' zero offsets (kPa; n values or 1 for all), measured by the bring-up
        /// tare (`docs/bringup.md`) and subtracted from each raw pressure before the EMA. The
        /// default, 0: the transducers are taken as reading gauge pressure.
        pressure_offset_kpa: DVector<f64> = DVector::zeros(1),
            Vector(NOrOne), "kPa", "transducer zero offset (the bring-up tare), subtracted from the raw pressure", "";
    }

    /// The safety limits: what the controller never commands, and what latches a fault.
    limits: LimitsConfig {
        /// Largest flow the controller commands per pump (ml/s).
        flow_limit_ml_s: f64 = 5.0,
            Scalar, "ml/s", "largest commanded flow per pump", "";
        /// The controller never drives a pump below this volume (ml).
        volume_min_ml: f64 = 0.0,
            Scalar, "ml", "lowest volume the controller drives a pump to", "";
        /// The controller never drives a pump above this volume (ml).
        volume_max_ml: f64 = 5.0,
            Scalar, "ml", "highest volume the controller drives a pump to", "";
        /// A raw (tared) pressure above this on 2 new samples in a row latches the fault
        /// `over_pressure` (kPa; see `control::plausibility`). Not the filtered pressure: a slow
        /// filter would latch it seconds late.
        pressure_max_kpa: f64 = 800.0,
            Scalar, "kPa", "raw (tared) pressure above this latches over_pressure", "2 samples in a row";
        /// A raw (tared) pressure below this on 2 new samples in a row latches the fault
        /// `under_pressure` (kPa gauge): a liquid line near vacuum cavitates or draws air in, and
        /// the estimator no longer holds.
        pressure_min_kpa: f64 = -80.0,
            Scalar, "kPa", "raw (tared) pressure below this latches under_pressure", "2 samples in a row";
        /// The pressure guard (not a fault), in force control only: a pump's inflow is refused
        /// once its pressure, predicted `pressure_guard_horizon_s` ahead from its rate, is within
        /// this of `pressure_max_kpa`, and tapered linearly from the flow limit over the band of
        /// the same width below that (kPa; 0: no guard). A force demand the robot can only meet
        /// above it is met as far as the guard allows (flag PRESSURE_GUARD) instead of faulting:
        /// with the tip clamped one tick at the 5 ml/s flow limit adds ~30 kPa, and a pump still
        /// moving after its flow is zeroed carried force steps 50-100 kPa past their settled
        /// pressure (see `control::plausibility::pressure_guard_upper`). A volume or flow
        /// command is the caller's, and one the line cannot take still latches `over_pressure`.
        pressure_guard_kpa: f64 = 50.0,
            Scalar, "kPa", "force control: inflow refused this far below pressure_max_kpa (predicted), tapered over as much below", "0: off";
        /// How far ahead the pressure guard predicts the pressure from its rate (s): about the
        /// pumps' response time, the volume a pump still delivers after its flow is zeroed
        /// (the simulated pumps lag 15 ms).
        pressure_guard_horizon_s: f64 = 0.02,
            Scalar, "s", "look-ahead of the pressure guard", "about the pumps' response time";
        /// Largest force demand per Cartesian axis (N): a setpoint or a trajectory knot beyond
        /// +/- this is refused before it reaches the loop, and an estimated force beyond 1.5 times
        /// it on any axis, in any mode, latches `over_force`. 20 N by default: the paper's largest
        /// demands are 15 N (SEE, z) and 6 N (SFA), and 30 N is within what the default SEE can
        /// press at `pressure_max_kpa` (~49 N along z), so the fault can fire before the pressure
        /// limit does.
        force_max_n: f64 = 20.0,
            Scalar, "N", "largest force demand per Cartesian axis", "setpoints and trajectories; 1.5 x latches over_force";
        /// The stuck-transducer check (`sensor_stuck`, see `control::plausibility`): a raw
        /// pressure that stays within `stuck_band_kpa` of where it was while its channel's pumped
        /// volume moves more than `stuck_volume_ml` is a dead reading. 0.1 kPa is 2 quanta of the
        /// simulated transducer (set it to ~2 quanta of a real one's ADC: a live reading's noise
        /// leaves it at once).
        stuck_band_kpa: f64 = 0.1,
            Scalar, "kPa", "a raw pressure within this of where it was has not moved", "sensor_stuck; ~2 transducer quanta";
        /// See `stuck_band_kpa`. 0.2 ml moves a healthy line by several kPa (K_V ~ 44 kPa/ml)
        /// and takes 40 ms at the 5 ml/s flow limit.
        stuck_volume_ml: f64 = 0.2,
            Scalar, "ml", "pumped volume with the pressure not moved that latches sensor_stuck", "";
        /// This many stale samples in a row latch `stale_samples` (simulated and in-process plants;
        /// a separate device is judged by sample age instead: the loop latches `link_lost` when the
        /// newest sample is older than the serial plant's `link_timeout_periods`).
        stale_limit_ticks: u32 = 5,
            Int, "", "stale samples in a row that latch stale_samples", "not serial";
        /// This many overruns in a row latch the fault `overrun` (real-time clock only); 0 = never.
        overrun_fault_streak: u32 = 0,
            Int, "", "overruns in a row that latch the fault overrun", "0: never";
    }

    /// How the loop runs on the host: the telemetry buffer and the wait before each deadline.
    runtime: RuntimeConfig {
        /// Most telemetry records held for Python. Real-time clock: the ring and the drained buffer
        /// together never hold more; past it the oldest are dropped and counted. Virtual clock: the
        /// ring's size; the loop waits for room and nothing is dropped.
        telemetry_capacity: usize = 1 << 16,
            Int, "", "telemetry ring capacity", "records";
        /// Busy-wait this long before each deadline instead of sleeping (us); 0 = sleep only.
        spin_us: u32 = 0,
            Int, "us", "busy-wait before each deadline", "0 = sleep only";
    }

    /// The compensated estimator (see `control::estimator`): whether the loop runs it, and its
    /// tables, hysteresis, stress relaxation and damping. The defaults (identity tables, no
    /// hysteresis, the linear damping) make it the paper's.
    compensated: CompensatedConfig {
        /// Which estimator the loop runs: the paper's linear law, or the compensated one.
        estimator: Estimator = Estimator::Paper,
            Choice(&Estimator::NAMES), "", "force estimator the loop runs", "paper: the paper's linear law";
        /// The compensated estimator's tables are over volume knots
        /// `comp_knot0_ml + k comp_knot_step_ml`, one row per actuator (or one for all), linear
        /// between knots and held beyond the ends. This is the first knot (ml).
        comp_knot0_ml: f64 = 0.5,
            Scalar, "ml", "first volume knot of the compensation tables", "compensated";
        /// The spacing of the tables' knots (ml).
        comp_knot_step_ml: f64 = 0.5,
            Scalar, "ml", "spacing of the compensation tables' volume knots", "compensated";
        /// What P(V) has beyond K_V V + P_0 at each knot (kPa).
        pv_residual_kpa: DMatrix<f64> = DMatrix::zeros(1, 2),
            Matrix(NOrOne, Knots), "kPa", "P(V) beyond K_V V + P_0 at each knot, per actuator", "compensated";
        /// The transmission relative to `a` at each knot.
        a_scale: DMatrix<f64> = DMatrix::from_element(1, 2, 1.0),
            Matrix(NOrOne, Knots), "", "transmission relative to a at each knot, per actuator", "compensated";
        /// Where it has rows (m n of them, row `i m + r` = Cartesian axis r of actuator i), each
        /// actuator's force per kPa of P_ext as a vector over the same knots (N/kPa): H a with the
        /// axes and the transmission both following the actuator's volume. It then replaces
        /// `a a_scale` and H in the compensated estimate. 0 rows: not used.
        ha_table: DMatrix<f64> = DMatrix::zeros(0, 2),
            Matrix(AxisActuator, Knots), "N/kPa", "each actuator's Cartesian force per kPa at each knot", "compensated; 0 rows: a a_scale and H";
        /// The hysteresis: a play operator per actuator of half-width `hysteresis_width_ml`
        /// whose output, +/- `hysteresis_kpa`, follows the direction the volume last moved
        /// (measured from the sweep's approaches from below and above).
        hysteresis_kpa: DVector<f64> = DVector::zeros(1),
            Vector(NOrOne), "kPa", "hysteresis of P(V): half the gap between inflating and deflating", "compensated";
        /// See `hysteresis_kpa` (ml).
        hysteresis_width_ml: f64 = 0.02,
            Scalar, "ml", "volume over which the hysteresis turns round", "compensated";
        /// What the play operator follows: `V - c P` per actuator, with c this compliance (ml/kPa,
        /// measured against a clamp: the volume the line and chamber take up without the tip
        /// moving). It is the actuator's extension in volume units, so the hysteresis, which lives
        /// in the body's strain, stays put while a clamp holds the tip and only the pressure grows.
        /// 0 (the default): the volume itself.
        hysteresis_compliance_ml_kpa: DVector<f64> = DVector::zeros(1),
            Vector(NOrOne), "ml/kPa", "clamped compliance c_i (one per actuator, or one for all): the play operator follows V_i - c_i P_i", "compensated; 0: V";
        /// The off-diagonal of that compliance (ml/kPa, one for every pair; negative where the
        /// actuators share silicone and one's pressure squeezes the others): the play follows
        /// `w_i = V_i - c_i P_i - c_o sum_{j != i} P_j`. Measured from pushes of one actuator alone
        /// against the clamp. 0 (the default): each actuator's own pressure only.
        hysteresis_coupling_ml_kpa: f64 = 0.0,
            Scalar, "ml/kPa", "off-diagonal of the clamped compliance (every pair): w_i = V_i - c_i P_i - c_o sum_(j != i) P_j", "compensated; 0: none";
        /// The stress-relaxation observer: per actuator, the pressure (kPa per ml of extension)
        /// the body's unrelaxed stress adds, `rho (w - w_r)`, where `w = V - c P` is the
        /// extension the play operator follows and `w_r` follows `w` with time constant
        /// `relaxation_tau_s` (a Maxwell element). Identified from free holds after volume
        /// changes and pushes against a clamp. 0 (the default): off.
        relaxation_kpa_per_ml: DVector<f64> = DVector::zeros(1),
            Vector(NOrOne), "kPa/ml", "unrelaxed stress per ml of extension not yet relaxed", "compensated; 0: off";
        /// See `relaxation_kpa_per_ml` (s).
        relaxation_tau_s: f64 = 20.0,
            Scalar, "s", "time constant of the stress relaxation", "compensated";
        /// The compensated estimator's damping: the piecewise law below, or the linear D_V q.
        damping_law: DampingLaw = DampingLaw::Linear,
            Choice(&DampingLaw::NAMES), "", "damping the compensated estimator subtracts", "compensated; linear: D_V q";
        /// The piecewise line damping (paper, eq. for D_V): offset and slope per direction beyond
        /// a deadband, in which it ramps linearly through zero. The defaults are the paper's own
        /// piecewise law, which it then linearised.
        damping_offset_in_kpa: DVector<f64> = DVector::from_element(1, 13.10),
            Vector(NOrOne), "kPa", "piecewise damping offset while inflating", "compensated";
        /// See `damping_offset_in_kpa`.
        damping_slope_in: DVector<f64> = DVector::from_element(1, 1.66),
            Vector(NOrOne), "kPa/(ml/s)", "piecewise damping slope while inflating", "compensated";
        /// See `damping_offset_in_kpa`.
        damping_offset_out_kpa: DVector<f64> = DVector::from_element(1, 16.82),
            Vector(NOrOne), "kPa", "piecewise damping offset while deflating", "compensated";
        /// See `damping_offset_in_kpa`.
        damping_slope_out: DVector<f64> = DVector::from_element(1, 3.00),
            Vector(NOrOne), "kPa/(ml/s)", "piecewise damping slope while deflating", "compensated";
        /// See `damping_offset_in_kpa`.
        damping_deadband_ml_s: f64 = 0.1,
            Scalar, "ml/s", "flow below which the piecewise damping ramps through zero", "compensated";
    }

    /// The online update: re-calibration of K_V's diagonal and P_0 while out of contact.
    online: OnlineConfig {
        /// "off", or "rls": a recursive least-squares update of each actuator's K_V diagonal
        /// entry and P_0, with `online_forgetting` per settled sample, only while
        /// |q| < `online_flow_max_ml_s`, and never further than the trust region from the
        /// calibration the loop started with.
        online_update: OnlineUpdate = OnlineUpdate::Off,
            Choice(&OnlineUpdate::NAMES), "", "re-calibration of K_V and P_0 while out of contact", "off: never";
        /// Forgetting factor per settled sample. The default, 0.9996: 2500 settled samples of
        /// memory, 10 s at 250 Hz.
        online_forgetting: f64 = 0.9996,
            Scalar, "", "forgetting factor per settled sample", "in (0, 1]";
        /// Trust region: the largest change of a K_V diagonal entry, relative.
        online_trust_k_fraction: f64 = 0.2,
            Scalar, "", "largest change of a K_V diagonal entry, relative", "";
        /// Trust region: the largest change of P_0 (kPa).
        online_trust_p0_kpa: f64 = 30.0,
            Scalar, "kPa", "largest change of P_0", "";
        /// The update runs only while every flow is below this (ml/s).
        online_flow_max_ml_s: f64 = 0.05,
            Scalar, "ml/s", "update only while every flow is below this", "";
    }
}
