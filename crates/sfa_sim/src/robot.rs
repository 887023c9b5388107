//! The simulated plant: pumps, fluid lines, soft fluidic actuators (SFAs), the tip plate, the
//! environment, and a force/torque sensor that reports the true contact force.
//!
//! # Why it is built this way
//!
//! A linear lumped plant would make the paper's estimator (P_ext = P - K_V V - D_V q - P_0,
//! f = H a P_ext) exact after calibration. This one is mechanistic instead: its *linearisation*
//! at 60 % inflation gives the paper's numbers (K_V ~ 44 kPa/ml, a ~ 1/48.5 N/kPa), and the
//! estimator's errors come from named effects, each with a parameter and a paper-sized default:
//! hysteresis, stress relaxation, entrapped air, the nonlinear transmission below 2.5 ml, the
//! discontinuous line damping, pump lag and quantisation, and sensor noise.
//!
//! Units throughout: pressure kPa (gauge), volume ml, length mm, force N, time s.
//!
//! # The model (lumped, quasi-static, n actuators on a rigid, massless 3D tip plate)
//!
//! * **Geometry.** Actuator i has a unit axis `u_i` (azimuth `azimuth_deg`, inclined
//!   `inclination_deg` from z). Its extension is `x_i = u_i . p`, with `p` the plate position
//!   (mm, p = 0 deflated). `U` is the 3 x n matrix of the axes. The SFA (n = 1) stands on a
//!   linear guide (`backbone_stiffness_n_mm` = 1000, 1000, 0: stiff laterally, free in z) and
//!   reports one force axis (z). The SEE (n = 3) has its actuators 0/120/240 deg apart, inclined
//!   30 deg, and reports x, y, z; its backbone (the elastic core and skin joining the three
//!   actuators, 0.0035 N/mm in z only) is one of the two sources of coupling between actuators.
//! * **Pumps** (per channel). The command is clipped to +/- `flow_limit_ml_s` (5); the actual
//!   flow follows it through a first-order lag `pump_lag_s` (0.015 s, integrated exactly); the
//!   pump position integrates the flow and is held in [0, `volume_max_ml` = 5]: at a limit the
//!   pump stops in that direction and, while commanded into it, `VOLUME_LIMIT` is set. The
//!   delivered volume is the position rounded to whole steps of `pump_step_ml` (1e-4 ml: 0.004
//!   kPa free, 0.14 kPa against a clamp).
//! * **Entrapped air** (per line, ideal gas, isothermal). `air_volume_ml` (0.02 ml at
//!   `atmospheric_kpa` = 101.325) compresses to `V_air0 Patm / (Patm + P)`, so the liquid
//!   reaching the chamber is `V_act = V_pump - (V_air0 - V_air(P))`. It softens the line, most
//!   visibly against a clamp: the default lowers K_V by ~0.2 % and the clamped force per ml by
//!   ~3 %; 0.2 ml lowers them by ~2 % and ~25 %. `SimCommand::AirVolume` changes it during a
//!   run. Linearised about the previous substep's pressure, so the solve is implicit to first
//!   order and stays stable with much air against a clamp (where an explicit law oscillates).
//!   At 10 % of atmospheric (absolute) the line cavitates: a vapour cavity takes up whatever the
//!   pumps withdraw, so a hard pull holds the chamber there instead of below vacuum.
//! * **Chamber.** Effective area `A_i(V) = area_mm2 (1 - area_beta exp(-V_act / area_volume_scale_ml))`
//!   (20 mm2, 0.6, 0.6 ml): the transmission is strongly nonlinear below 2.5 ml (1/a = 54.0 kPa/N
//!   at 1 ml against 48.5 at 3 ml) and within 0.5 % of its plateau above. `A * 1e-3` is both
//!   N/kPa (force per pressure) and ml/mm (volume per extension). Radial compliance `C`
//!   (ml/kPa): `compliance_ml_kpa` (~7e-4) on the diagonal and `compliance_coupling_ml_kpa`
//!   (-1.0e-4) off it: the actuators share silicone, so inflating one squeezes the others
//!   (with the backbone this gives K_V's off-diagonals of ~1.4 kPa/ml). Fluid balance:
//!   `V_act = A x + C P`. Clamped, a pumped ml gives ~A/c = 28 N; free, an actuator extends
//!   ~48 mm per ml (145 mm at 3 ml: lumped, not a drawing of the real SFA).
//! * **Body.** Elastic stiffness `stiffness_n_mm` (~0.019 N/mm) per actuator; stress relaxation
//!   as a Maxwell element in parallel, `k_r = relaxation_fraction k` (0.04) whose rest length
//!   `x_r` relaxes to `x` with `relaxation_tau_s` (20 s): after a fast inflation to 3 ml and a
//!   clamp, the contact force creeps up by ~0.1 N (~5 kPa of estimate) while the pressure
//!   stays put, the drift the paper saw under force control; hysteresis as a Prandtl
//!   elastic-perfectly-plastic element `F_h`: `dF_h = hysteresis_stiffness_n_mm dx` (0.06 N/mm,
//!   i.e. it yields after ~1 mm, ~0.02 ml), clipped to +/- `hysteresis_force_n` (0.06 N, about
//!   +/- 3 kPa: the paper's sigma(P) of 0.88..4.02 kPa). The axial force an actuator puts on the
//!   plate is `g_i = A_i P_i - (k_i + k_r_i) x_i + k_r_i x_r_i - F_h_i`.
//! * **Plate equilibrium** (massless): `U g - K_s p + f_env(p) = 0`, with the environment's
//!   force `f_env = -k_env p + b_env`: free 0; `Load{F}` -F (a constant load; for the SFA only
//!   z); `Clamp` -k_fix (p - anchor), anchor = p at the moment of clamping,
//!   k_fix = `fixture_stiffness_n_mm` (20 N/mm); `Displace{d}` the same fixture with anchor =
//!   (clamp anchor if the fixture already holds the tip, else the current p) + d (for the SFA
//!   only d_z). `Free` and `Load` release the fixture.
//! * **Solve.** Each substep (at most `max_substep_s`, 1 ms) eliminates p from the plate
//!   equation, `p = S^-1 (U A P + U b + b_env)` with `S = U K U^T + K_s + k_env I` (3 x 3), and
//!   solves the n x n SPD system `(C + C_air + A U^T S^-1 U A) P = V_pump - V_air terms - A U^T S^-1 (U b + b_env)`
//!   by Cholesky. Implicit in every linear term (including the hysteresis element's tangent while
//!   it is elastic and the linearised air), explicit in the relaxation state, the yield of the
//!   hysteresis element and `A(V)` (evaluated at the previous substep's chamber volume).
//! * **True contact force** (the F/T sensor, `Sample::force_true_n`): the force the tip exerts
//!   on the environment, `-f_env(p)`; positive z pushes against a clamp or bears a compressive
//!   load. SFA reports `[f_z]`, SEE `[f_x, f_y, f_z]`. Exact: it is the reference.
//! * **Line damping** between pump and transducer: the transducer reads
//!   `P_sensor = P + P_d(q)` with q the actual pump flow and the paper's piecewise law smoothed
//!   at zero flow (a true step is unphysical for a fluid and makes a loop chatter):
//!   `q >= 0: 13.10 tanh(q/w) + 1.66 q`, `q < 0: -16.82 tanh(-q/w) + 3.00 q`, `w = 0.3 ml/s`
//!   (`damping_offset_in_kpa`, `damping_slope_in`, `damping_offset_out_kpa`,
//!   `damping_slope_out`, `damping_smoothing_ml_s`): 16.4 kPa at +2 ml/s, -22.8 kPa at
//!   -2 ml/s. The chamber itself does not see P_d.
//! * **Sensors.** Gaussian pressure noise `pressure_noise_kpa` (0.3 kPa) and quantisation
//!   `pressure_resolution_kpa` (0.05 kPa) on the transducer; volume from the pump's step count;
//!   `VOLUME_LIMIT` in the device flags. A new sample is taken at the end of every `write`.
//!
//! # Parameters (`SimParams`, by name; "per actuator" accepts n values or 1 to broadcast)
//!
//! | name | default SFA / SEE | stands for |
//! |---|---|---|
//! | `n`, `axes` | 1, 1 / 3, 3 | actuators and reported force axes (read-only: pick the preset) |
//! | `azimuth_deg` | 0 / 0, 120, 240 | direction of each actuator's axis about z |
//! | `inclination_deg` | 0 / 30 | tilt of each actuator's axis from z |
//! | `area_mm2` | 20 | plateau effective area of each chamber |
//! | `area_beta` | 0.6 | fraction of the area missing when deflated |
//! | `area_volume_scale_ml` | 0.6 | volume over which the area approaches its plateau |
//! | `compliance_ml_kpa` | 7.076e-4 / 7.267e-4, 6.477e-4, 7.125e-4 | radial compliance of each chamber (fitted) |
//! | `compliance_coupling_ml_kpa` | -1.0e-4 | off-diagonal of C (shared silicone; SEE only) |
//! | `stiffness_n_mm` | 0.01882 / 0.01803, 0.02031, 0.01840 | elastic stiffness of each actuator (fitted) |
//! | `backbone_stiffness_n_mm` | 1000, 1000, 0 / 0, 0, 0.0035 | plate restraint (x, y, z) |
//! | `relaxation_fraction` | 0.04 | Maxwell stiffness as a fraction of the elastic one |
//! | `relaxation_tau_s` | 20 | stress relaxation time constant |
//! | `hysteresis_force_n` | 0.06 | yield force of the hysteresis element |
//! | `hysteresis_stiffness_n_mm` | 0.06 | stiffness of the hysteresis element before it yields |
//! | `air_volume_ml` | 0.02 | air entrapped in each line (at atmospheric pressure) |
//! | `atmospheric_kpa` | 101.325 | absolute pressure of the atmosphere (not varied) |
//! | `flow_limit_ml_s` | 5 | pump flow limit (not varied) |
//! | `pump_lag_s` | 0.015 | pump first-order lag |
//! | `pump_step_ml` | 1e-4 | syringe step: delivered and reported volume quantum (not varied) |
//! | `volume_max_ml` | 5 | syringe capacity (not varied) |
//! | `initial_volume_ml` | 0 | volume at construction, at rest (relaxed, hysteresis virgin) (not varied) |
//! | `damping_offset_in_kpa`, `damping_slope_in` | 13.10, 1.66 | damping law while inflating |
//! | `damping_offset_out_kpa`, `damping_slope_out` | 16.82, 3.00 | damping law while deflating |
//! | `damping_smoothing_ml_s` | 0.3 | flow over which the damping offset builds up |
//! | `pressure_noise_kpa` | 0.3 | transducer noise (standard deviation) |
//! | `pressure_resolution_kpa` | 0.05 | transducer quantum (not varied) |
//! | `fixture_stiffness_n_mm` | 20 | stiffness of the clamp / displacement fixture (not varied) |
//! | `max_substep_s` | 0.001 | longest physics substep inside one `write` (not varied) |
//!
//! `SimParams::vary` multiplies every parameter not marked "not varied" (and not `n`, `axes`,
//! `azimuth_deg`) by its own uniform factor in [1 - fraction, 1 + fraction]; the inclination is
//! varied too (30 deg +/- 3 deg at 10 %: a plausible build error), the azimuth is not (a factor on
//! an angle of 0 or 240 deg makes no sense).
//!
//! # The linear model it implies (`SimPlant::linearised`)
//!
//! Computed numerically from the plant's own equilibrium solver by central differences at an
//! operating volume (3.0 ml = 60 % by default), in the free environment, hysteresis and noise
//! off, stress relaxation *fully relaxed* (the Maxwell element carries no force: the long-time
//! stiffness a patient experimenter measures; a sweep faster than `relaxation_tau_s` sees up to
//! `relaxation_fraction` more), with the line's current air. `k_v = dP/dV`, `p0 = P - k_v V`,
//! `a_i = dF/dP_i` under a small load along actuator i's axis, `h` the axes restricted to the
//! reported ones, `d_v` the least-squares slope through the origin of `P_d(q)` over q uniform on
//! [-flow_limit, flow_limit]. Defaults give, at 3.0 ml: SFA k_v = 44.00, p0 = 5.2 kPa (the
//! curvature of A(V)), a = 1/48.50; SEE k_v diagonal 43.31, 48.64, 44.17 with off-diagonals
//! 1.41..1.43 kPa/ml, a = 1/48.50 per actuator; d_v = 6.80 kPa/(ml/s) (the paper's 4.46 is
//! its own fit over 0..5 ml/s).
//!
//! # Real-time invariants
//!
//! `read`, `write` and `sim_command` never allocate: all state is in fixed arrays sized
//! `MAX_CHANNELS` and nalgebra fixed-size 3-vectors/matrices; matrices that do not change are
//! precomputed at construction. Every random number comes from the plant's own `Rng` (one normal
//! draw per channel per `write`), so a seed gives the same samples bit for bit.

// Numeric code indexes several parallel per-actuator arrays with the same index; iterator
// chains over five zipped arrays would be harder to read than the loop.
#![allow(clippy::needless_range_loop)]

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

use crate::rng::Rng;
use sfa_core::control::geometry::actuator_axis;
use sfa_core::error::ConfigError;
use sfa_core::plant::{device_flags, Plant, Sample, SimCommand, MAX_AXES, MAX_CHANNELS};

const N: usize = MAX_CHANNELS;
/// One value per channel; only the first n are meaningful.
type Arr = [f64; N];
/// An n x n matrix in the leading block of a fixed array.
type Mat = [[f64; N]; N];

/// Operating volume of `SimPlant::linearised` (ml per actuator, 60 % of 5 ml).
pub const DEFAULT_OPERATING_VOLUME_ML: f64 = 3.0;
/// Volume step of the finite differences for k_v (ml).
const FD_VOLUME_ML: f64 = 1e-3;
/// Load step of the finite differences for a (N).
const FD_FORCE_N: f64 = 1e-2;
/// The air law is evaluated no lower than this fraction of vacuum (keeps Patm + P > 0).
const MIN_ABSOLUTE_FRACTION: f64 = 0.1;
/// At that floor the line cavitates: a vapour cavity opens and takes up whatever liquid the
/// pumps withdraw (ml per kPa below the floor: so large that the pressure stays at the floor),
/// and closes again as liquid returns. Without it the linearised air law let a hard pull drive
/// the chamber below vacuum, which no liquid line reaches.
const CAVITY_COMPLIANCE_ML_PER_KPA: f64 = 10.0;

// =============================================================================================
// Parameters
// =============================================================================================

/// How many values a parameter holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Shape {
    /// One per actuator (a 1-element slice broadcasts to all).
    PerActuator,
    /// One for the whole plant.
    Scalar,
    /// One per Cartesian axis x, y, z (a 1-element slice broadcasts).
    Axis3,
}

/// The rule every value of a parameter must satisfy on its own (cross-field rules are in
/// `SimParams::validate`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Rule {
    Positive,
    NonNegative,
    Finite,
    Fraction,
    Inclination,
    Substep,
}

impl Rule {
    fn holds(self, v: f64) -> bool {
        v.is_finite()
            && match self {
                Rule::Positive => v > 0.0,
                Rule::NonNegative => v >= 0.0,
                Rule::Finite => true,
                Rule::Fraction => (0.0..1.0).contains(&v),
                Rule::Inclination => (0.0..90.0).contains(&v),
                Rule::Substep => v > 0.0 && v <= 0.01,
            }
    }

    fn text(self) -> &'static str {
        match self {
            Rule::Positive => "must be > 0 and finite",
            Rule::NonNegative => "must be >= 0 and finite",
            Rule::Finite => "must be finite",
            Rule::Fraction => "must be >= 0 and < 1",
            Rule::Inclination => "must be >= 0 and < 90 (degrees)",
            Rule::Substep => "must be > 0 and <= 0.01 (s)",
        }
    }
}

/// Parameter ids; `SPECS[id as usize].id == id` (checked by a test).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum P {
    AzimuthDeg,
    InclinationDeg,
    AreaMm2,
    AreaBeta,
    AreaVolumeScaleMl,
    ComplianceMlKpa,
    ComplianceCouplingMlKpa,
    StiffnessNMm,
    BackboneStiffnessNMm,
    RelaxationFraction,
    RelaxationTauS,
    HysteresisForceN,
    HysteresisStiffnessNMm,
    AirVolumeMl,
    AtmosphericKpa,
    FlowLimitMlS,
    PumpLagS,
    PumpStepMl,
    VolumeMaxMl,
    InitialVolumeMl,
    DampingOffsetInKpa,
    DampingSlopeIn,
    DampingOffsetOutKpa,
    DampingSlopeOut,
    DampingSmoothingMlS,
    PressureNoiseKpa,
    PressureResolutionKpa,
    FixtureStiffnessNMm,
    MaxSubstepS,
}

const COUNT: usize = 29;

struct Spec {
    id: P,
    name: &'static str,
    shape: Shape,
    rule: Rule,
    /// Whether `SimParams::vary` perturbs it (physical properties of the robot, not specs of
    /// the pump, the sensor or the lab).
    varied: bool,
}

const fn spec(id: P, name: &'static str, shape: Shape, rule: Rule, varied: bool) -> Spec {
    Spec {
        id,
        name,
        shape,
        rule,
        varied,
    }
}

use Rule::{Finite, Fraction, Inclination, NonNegative, Positive, Substep};
use Shape::{Axis3, PerActuator, Scalar};

/// What `vary` does to a parameter.
const VARIED: bool = true;
const FIXED: bool = false;

#[rustfmt::skip]
const SPECS: [Spec; COUNT] = [
    spec(P::AzimuthDeg,              "azimuth_deg",                PerActuator, Finite,      FIXED),
    spec(P::InclinationDeg,          "inclination_deg",            PerActuator, Inclination, VARIED),
    spec(P::AreaMm2,                 "area_mm2",                   PerActuator, Positive,    VARIED),
    spec(P::AreaBeta,                "area_beta",                  PerActuator, Fraction,    VARIED),
    spec(P::AreaVolumeScaleMl,       "area_volume_scale_ml",       PerActuator, Positive,    VARIED),
    spec(P::ComplianceMlKpa,         "compliance_ml_kpa",          PerActuator, Positive,    VARIED),
    spec(P::ComplianceCouplingMlKpa, "compliance_coupling_ml_kpa", Scalar,      Finite,      VARIED),
    spec(P::StiffnessNMm,            "stiffness_n_mm",             PerActuator, Positive,    VARIED),
    spec(P::BackboneStiffnessNMm,    "backbone_stiffness_n_mm",    Axis3,       NonNegative, VARIED),
    spec(P::RelaxationFraction,      "relaxation_fraction",        PerActuator, NonNegative, VARIED),
    spec(P::RelaxationTauS,          "relaxation_tau_s",           PerActuator, Positive,    VARIED),
    spec(P::HysteresisForceN,        "hysteresis_force_n",         PerActuator, NonNegative, VARIED),
    spec(P::HysteresisStiffnessNMm,  "hysteresis_stiffness_n_mm",  PerActuator, NonNegative, VARIED),
    spec(P::AirVolumeMl,             "air_volume_ml",              PerActuator, NonNegative, VARIED),
    spec(P::AtmosphericKpa,          "atmospheric_kpa",            Scalar,      Positive,    FIXED),
    spec(P::FlowLimitMlS,            "flow_limit_ml_s",            Scalar,      Positive,    FIXED),
    spec(P::PumpLagS,                "pump_lag_s",                 PerActuator, Positive,    VARIED),
    spec(P::PumpStepMl,              "pump_step_ml",               Scalar,      NonNegative, FIXED),
    spec(P::VolumeMaxMl,             "volume_max_ml",              Scalar,      Positive,    FIXED),
    spec(P::InitialVolumeMl,         "initial_volume_ml",          PerActuator, NonNegative, FIXED),
    spec(P::DampingOffsetInKpa,      "damping_offset_in_kpa",      PerActuator, NonNegative, VARIED),
    spec(P::DampingSlopeIn,          "damping_slope_in",           PerActuator, NonNegative, VARIED),
    spec(P::DampingOffsetOutKpa,     "damping_offset_out_kpa",     PerActuator, NonNegative, VARIED),
    spec(P::DampingSlopeOut,         "damping_slope_out",          PerActuator, NonNegative, VARIED),
    spec(P::DampingSmoothingMlS,     "damping_smoothing_ml_s",     PerActuator, Positive,    VARIED),
    spec(P::PressureNoiseKpa,        "pressure_noise_kpa",         PerActuator, NonNegative, VARIED),
    spec(P::PressureResolutionKpa,   "pressure_resolution_kpa",    Scalar,      NonNegative, FIXED),
    spec(P::FixtureStiffnessNMm,     "fixture_stiffness_n_mm",     Scalar,      Positive,    FIXED),
    spec(P::MaxSubstepS,             "max_substep_s",              Scalar,      Substep,     FIXED),
];

/// Read-only structural names, listed first by `SimParams::names`.
const READ_ONLY: [&str; 2] = ["n", "axes"];

static NAMES: [&str; COUNT + 2] = {
    let mut out = [""; COUNT + 2];
    out[0] = READ_ONLY[0];
    out[1] = READ_ONLY[1];
    let mut i = 0;
    while i < COUNT {
        out[i + 2] = SPECS[i].name;
        i += 1;
    }
    out
};

/// Every parameter of the simulated robot, by name (see the module doc for the table).
///
/// `set` checks each value's own rule and the slice length; `validate` (run by `SimPlant::new`)
/// adds the rules that involve several fields, so fields may be set in any order.
#[derive(Debug, Clone, PartialEq)]
pub struct SimParams {
    n: usize,
    axes: usize,
    /// `values[id][..len]`: n values for per-actuator parameters, 1 for scalars, 3 for axes.
    values: [Arr; COUNT],
}

impl SimParams {
    /// The paper's single SFA on a linear guide (n = 1, force axis z).
    pub fn sfa() -> Self {
        let mut p = Self::common(1, 1);
        p.put(P::AzimuthDeg, &[0.0]);
        p.put(P::InclinationDeg, &[0.0]);
        // Fitted so that linearised() at 3.0 ml gives k_v = 44.0 kPa/ml, a = 1/48.5 N/kPa.
        p.put(P::ComplianceMlKpa, &[7.076e-4]);
        p.put(P::StiffnessNMm, &[0.01882]);
        // The linear guide: stiff laterally, free along z.
        p.put(P::BackboneStiffnessNMm, &[1000.0, 1000.0, 0.0]);
        p
    }

    /// The paper's SEE: three SFAs 120 deg apart, inclined 30 deg, on one tip plate (n = 3,
    /// force axes x, y, z).
    pub fn see() -> Self {
        let mut p = Self::common(3, 3);
        p.put(P::AzimuthDeg, &[0.0, 120.0, 240.0]);
        p.put(P::InclinationDeg, &[30.0]);
        // Fitted so that linearised() at 3.0 ml gives the paper's K_V diagonal
        // (43.31, 48.64, 44.18) and a = 1/48.5 N/kPa for every actuator.
        p.put(P::ComplianceMlKpa, &[7.267e-4, 6.477e-4, 7.125e-4]);
        p.put(P::StiffnessNMm, &[0.01803, 0.02031, 0.01840]);
        // The elastic core joining the actuators resists axial motion of the plate only.
        p.put(P::BackboneStiffnessNMm, &[0.0, 0.0, 0.0035]);
        p
    }

    /// Defaults shared by both presets.
    fn common(n: usize, axes: usize) -> Self {
        let mut p = Self {
            n,
            axes,
            values: [[0.0; N]; COUNT],
        };
        p.put(P::AreaMm2, &[20.0]);
        p.put(P::AreaBeta, &[0.6]);
        p.put(P::AreaVolumeScaleMl, &[0.6]);
        p.put(P::ComplianceCouplingMlKpa, &[-1.0e-4]);
        p.put(P::RelaxationFraction, &[0.04]);
        p.put(P::RelaxationTauS, &[20.0]);
        p.put(P::HysteresisForceN, &[0.06]);
        p.put(P::HysteresisStiffnessNMm, &[0.06]);
        p.put(P::AirVolumeMl, &[0.02]);
        p.put(P::AtmosphericKpa, &[101.325]);
        p.put(P::FlowLimitMlS, &[5.0]);
        p.put(P::PumpLagS, &[0.015]);
        p.put(P::PumpStepMl, &[1e-4]);
        p.put(P::VolumeMaxMl, &[5.0]);
        p.put(P::InitialVolumeMl, &[0.0]);
        p.put(P::DampingOffsetInKpa, &[13.10]);
        p.put(P::DampingSlopeIn, &[1.66]);
        p.put(P::DampingOffsetOutKpa, &[16.82]);
        p.put(P::DampingSlopeOut, &[3.00]);
        p.put(P::DampingSmoothingMlS, &[0.3]);
        p.put(P::PressureNoiseKpa, &[0.3]);
        p.put(P::PressureResolutionKpa, &[0.05]);
        p.put(P::FixtureStiffnessNMm, &[20.0]);
        p.put(P::MaxSubstepS, &[1e-3]);
        p
    }

    /// Number of actuators (pump channels).
    pub fn n(&self) -> usize {
        self.n
    }

    /// Number of reported force axes (1: z; 3: x, y, z).
    pub fn axes(&self) -> usize {
        self.axes
    }

    /// All parameter names `get` knows, `n` and `axes` (read-only) first.
    pub fn names() -> &'static [&'static str] {
        &NAMES
    }

    /// The values of a parameter (n for per-actuator ones, 3 for `backbone_stiffness_n_mm`,
    /// 1 otherwise), or None for an unknown name.
    pub fn get(&self, name: &str) -> Option<Vec<f64>> {
        match name {
            "n" => Some(vec![self.n as f64]),
            "axes" => Some(vec![self.axes as f64]),
            _ => {
                let s = find_spec(name)?;
                Some(self.values[s.id as usize][..self.len_of(s.shape)].to_vec())
            }
        }
    }

    /// Set a parameter. A 1-element slice broadcasts to every actuator (or axis). On error
    /// nothing changes and the error names the field and the rule it broke.
    pub fn set(&mut self, name: &str, values: &[f64]) -> Result<(), ConfigError> {
        if READ_ONLY.contains(&name) {
            return Err(ConfigError::new(
                name,
                "read-only: fixed by the preset (SimParams::sfa() has n = 1, SimParams::see() n = 3)",
            ));
        }
        let s = find_spec(name).ok_or_else(|| {
            ConfigError::new(
                name,
                format!("unknown parameter; known: {}", NAMES.join(", ")),
            )
        })?;
        let want = self.len_of(s.shape);
        if values.len() != want && values.len() != 1 {
            let what = match s.shape {
                PerActuator => "one per actuator",
                Scalar => "a single value",
                Axis3 => "x, y, z",
            };
            return Err(ConfigError::new(
                name,
                format!(
                    "expects {want} value(s) ({what}) or 1 to broadcast, got {}",
                    values.len()
                ),
            ));
        }
        if let Some(bad) = values.iter().find(|v| !s.rule.holds(**v)) {
            return Err(ConfigError::new(
                name,
                format!("{} (got {bad})", s.rule.text()),
            ));
        }
        self.put(s.id, values);
        Ok(())
    }

    /// Check every rule, including those across fields. `SimPlant::new` calls it.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.n == 0 || self.n > N {
            return Err(ConfigError::new("n", format!("must be in 1..={N}")));
        }
        if self.axes != 1 && self.axes != 3 {
            return Err(ConfigError::new("axes", "must be 1 (z) or 3 (x, y, z)"));
        }
        for s in &SPECS {
            let vals = &self.values[s.id as usize][..self.len_of(s.shape)];
            if let Some(bad) = vals.iter().find(|v| !s.rule.holds(**v)) {
                return Err(ConfigError::new(
                    s.name,
                    format!("{} (got {bad})", s.rule.text()),
                ));
            }
        }
        let v_max = self.v(P::VolumeMaxMl);
        if (0..self.n).any(|i| self.at(P::InitialVolumeMl, i) > v_max) {
            return Err(ConfigError::new(
                "initial_volume_ml",
                "must be <= volume_max_ml",
            ));
        }
        let mut c = self.compliance_matrix();
        if !cholesky_solve(self.n, &mut c, &mut [0.0; N]) {
            return Err(ConfigError::new(
                "compliance_coupling_ml_kpa",
                "the compliance matrix C (compliance_ml_kpa on the diagonal, the coupling off it) \
                 must be positive definite: the coupling is too large",
            ));
        }
        let mut s = Matrix3::from_diagonal(&self.axis3(P::BackboneStiffnessNMm));
        for i in 0..self.n {
            let u = self.axis(i);
            s += u * u.transpose() * self.at(P::StiffnessNMm, i);
        }
        if s.cholesky().is_none() {
            return Err(ConfigError::new(
                "backbone_stiffness_n_mm",
                "with the actuators' stiffness it must restrain the plate in x, y and z \
                 (e.g. a linear guide for a single actuator)",
            ));
        }
        Ok(())
    }

    /// Make this a robot nobody has measured yet: multiply every physical parameter (see the
    /// module doc for which) by its own factor uniform in [1 - fraction, 1 + fraction].
    /// `fraction` is clamped to [0, 0.5]. Draws that would break a cross-field rule (e.g. a
    /// compliance matrix no longer positive definite) are redrawn, so valid parameters stay
    /// valid for any fraction a real build error could have.
    pub fn vary(&mut self, rng: &mut Rng, fraction: f64) {
        let f = if fraction.is_finite() {
            fraction.clamp(0.0, 0.5)
        } else {
            0.0
        };
        let was_valid = self.validate().is_ok();
        let original = self.values;
        for _attempt in 0..100 {
            self.values = original;
            for s in SPECS.iter().filter(|s| s.varied) {
                let len = self.len_of(s.shape);
                for v in &mut self.values[s.id as usize][..len] {
                    *v *= rng.uniform_in(1.0 - f, 1.0 + f);
                }
            }
            if !was_valid || self.validate().is_ok() {
                return;
            }
        }
    }

    fn len_of(&self, shape: Shape) -> usize {
        match shape {
            PerActuator => self.n,
            Scalar => 1,
            Axis3 => 3,
        }
    }

    /// Store values (broadcasting a single one) without checks: presets and `set` only.
    fn put(&mut self, id: P, values: &[f64]) {
        let len = self.len_of(SPECS[id as usize].shape);
        let slot = &mut self.values[id as usize];
        for (i, v) in slot[..len].iter_mut().enumerate() {
            *v = if values.len() == 1 {
                values[0]
            } else {
                values[i]
            };
        }
    }

    /// A scalar parameter.
    fn v(&self, id: P) -> f64 {
        self.values[id as usize][0]
    }

    /// Actuator i's value of a per-actuator parameter.
    fn at(&self, id: P, i: usize) -> f64 {
        self.values[id as usize][i]
    }

    fn axis3(&self, id: P) -> Vector3<f64> {
        let v = &self.values[id as usize];
        Vector3::new(v[0], v[1], v[2])
    }

    /// Unit axis of actuator i.
    fn axis(&self, i: usize) -> Vector3<f64> {
        let [x, y, z] = actuator_axis(self.at(P::AzimuthDeg, i), self.at(P::InclinationDeg, i));
        Vector3::new(x, y, z)
    }

    /// C (ml/kPa): per-actuator compliance on the diagonal, the coupling off it.
    fn compliance_matrix(&self) -> Mat {
        let mut c = [[0.0; N]; N];
        for i in 0..self.n {
            for j in 0..self.n {
                c[i][j] = if i == j {
                    self.at(P::ComplianceMlKpa, i)
                } else {
                    self.v(P::ComplianceCouplingMlKpa)
                };
            }
        }
        c
    }
}

fn find_spec(name: &str) -> Option<&'static Spec> {
    SPECS.iter().find(|s| s.name == name)
}

// =============================================================================================
// The model: everything that does not change after construction
// =============================================================================================

/// Per-actuator constants, in the units the physics uses.
#[derive(Debug, Clone, Copy, Default)]
struct Actuator {
    /// Plateau area * 1e-3: N/kPa and ml/mm.
    area: f64,
    beta: f64,
    area_scale_ml: f64,
    k: f64,
    k_r: f64,
    tau_r: f64,
    f_h_max: f64,
    k_h: f64,
    lag_s: f64,
    d_in: f64,
    s_in: f64,
    d_out: f64,
    s_out: f64,
    d_w: f64,
    noise: f64,
}

impl Actuator {
    /// Effective area at chamber volume `v_act` (N/kPa = ml/mm): nonlinear below ~2.5 ml.
    fn transmission(&self, v_act: f64) -> f64 {
        self.area * (1.0 - self.beta * (-v_act.max(0.0) / self.area_scale_ml).exp())
    }

    /// Line damping pressure at actual pump flow q (kPa): the paper's law, smoothed at q = 0.
    fn damping(&self, q: f64) -> f64 {
        if q >= 0.0 {
            self.d_in * (q / self.d_w).tanh() + self.s_in * q
        } else {
            -self.d_out * (-q / self.d_w).tanh() + self.s_out * q
        }
    }
}

#[derive(Debug, Clone)]
struct Model {
    n: usize,
    axes: usize,
    /// 1 on the reported axes: loads and displacements act only there (the SFA's guide
    /// carries the rest).
    mask: Vector3<f64>,
    u: [Vector3<f64>; N],
    act: [Actuator; N],
    c: Mat,
    k_s: Matrix3<f64>,
    atm: f64,
    flow_limit: f64,
    pump_step: f64,
    volume_max: f64,
    resolution: f64,
    k_fix: f64,
    max_substep: f64,
}

impl Model {
    fn new(p: &SimParams) -> Self {
        let mut u = [Vector3::zeros(); N];
        let mut act = [Actuator::default(); N];
        for i in 0..p.n {
            u[i] = p.axis(i);
            let k = p.at(P::StiffnessNMm, i);
            act[i] = Actuator {
                area: p.at(P::AreaMm2, i) * 1e-3,
                beta: p.at(P::AreaBeta, i),
                area_scale_ml: p.at(P::AreaVolumeScaleMl, i),
                k,
                k_r: p.at(P::RelaxationFraction, i) * k,
                tau_r: p.at(P::RelaxationTauS, i),
                f_h_max: p.at(P::HysteresisForceN, i),
                k_h: p.at(P::HysteresisStiffnessNMm, i),
                lag_s: p.at(P::PumpLagS, i),
                d_in: p.at(P::DampingOffsetInKpa, i),
                s_in: p.at(P::DampingSlopeIn, i),
                d_out: p.at(P::DampingOffsetOutKpa, i),
                s_out: p.at(P::DampingSlopeOut, i),
                d_w: p.at(P::DampingSmoothingMlS, i),
                noise: p.at(P::PressureNoiseKpa, i),
            };
        }
        let mask = if p.axes == 1 {
            Vector3::new(0.0, 0.0, 1.0)
        } else {
            Vector3::new(1.0, 1.0, 1.0)
        };
        Self {
            n: p.n,
            axes: p.axes,
            mask,
            u,
            act,
            c: p.compliance_matrix(),
            k_s: Matrix3::from_diagonal(&p.axis3(P::BackboneStiffnessNMm)),
            atm: p.v(P::AtmosphericKpa),
            flow_limit: p.v(P::FlowLimitMlS),
            pump_step: p.v(P::PumpStepMl),
            volume_max: p.v(P::VolumeMaxMl),
            resolution: p.v(P::PressureResolutionKpa),
            k_fix: p.v(P::FixtureStiffnessNMm),
            max_substep: p.v(P::MaxSubstepS),
        }
    }

    /// Air volume in a line at gauge pressure `pressure`, its slope dV_air/dP (<= 0), and the
    /// pressure they were evaluated at (held above near-vacuum so the law stays finite).
    fn air(&self, air0: f64, pressure: f64) -> (f64, f64, f64) {
        let floor = -(1.0 - MIN_ABSOLUTE_FRACTION) * self.atm;
        let p = pressure.max(floor);
        let abs = self.atm + p;
        let mut slope = -air0 * self.atm / (abs * abs);
        if pressure <= floor {
            slope -= CAVITY_COMPLIANCE_ML_PER_KPA;
        }
        (air0 * self.atm / abs, slope, p)
    }
}

/// Round to whole quanta (no rounding for a zero quantum).
fn quantise(v: f64, quantum: f64) -> f64 {
    if quantum > 0.0 {
        (v / quantum).round() * quantum
    } else {
        v
    }
}

/// Solve `m x = b` for symmetric positive definite `m` (its leading n x n block), in place: the
/// lower triangle of `m` becomes its Cholesky factor, `b` the solution. Returns false (and
/// leaves `b` unspecified) if `m` is not positive definite.
fn cholesky_solve(n: usize, m: &mut Mat, b: &mut Arr) -> bool {
    for j in 0..n {
        let mut d = m[j][j];
        for k in 0..j {
            d -= m[j][k] * m[j][k];
        }
        if d.is_nan() || d <= 0.0 {
            return false;
        }
        let d = d.sqrt();
        m[j][j] = d;
        for i in j + 1..n {
            let mut s = m[i][j];
            for k in 0..j {
                s -= m[i][k] * m[j][k];
            }
            m[i][j] = s / d;
        }
    }
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= m[i][k] * b[k];
        }
        b[i] = s / m[i][i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= m[k][i] * b[k];
        }
        b[i] = s / m[i][i];
    }
    true
}

// =============================================================================================
// State, environment and the equilibrium solve
// =============================================================================================

/// Where the environment holds the tip.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Env {
    Free,
    /// A constant force (N) the plate bears, opposing extension for positive z.
    Load(Vector3<f64>),
    /// The stiff fixture pulls the plate towards this anchor (mm).
    Fixture(Vector3<f64>),
}

/// The environment's force on the plate, linear in the plate position: `f_env = -k p + b`.
#[derive(Debug, Clone, Copy)]
struct EnvLin {
    k: f64,
    b: Vector3<f64>,
}

impl EnvLin {
    const FREE: EnvLin = EnvLin {
        k: 0.0,
        b: Vector3::new(0.0, 0.0, 0.0),
    };

    fn of(env: Env, k_fix: f64) -> Self {
        match env {
            Env::Free => Self::FREE,
            Env::Load(f) => Self { k: 0.0, b: -f },
            Env::Fixture(anchor) => Self {
                k: k_fix,
                b: anchor * k_fix,
            },
        }
    }

    /// The force the tip exerts on the environment (the F/T sensor): `-f_env(p)`.
    fn contact_force(&self, p: &Vector3<f64>) -> Vector3<f64> {
        p * self.k - self.b
    }
}

/// The physical state. Invariant after every substep: `pressure`, `tip`, `x` and `v_act`
/// satisfy the fluid balance and the plate equilibrium for the states they were solved with.
#[derive(Debug, Clone)]
struct State {
    /// Continuous pump displacement (ml), in [0, volume_max].
    pump_pos: Arr,
    /// Delivered volume: `pump_pos` in whole pump steps (ml).
    v_pump: Arr,
    /// Actual pump flow (ml/s).
    flow: Arr,
    /// Liquid in each chamber (ml).
    v_act: Arr,
    /// Chamber pressure (kPa).
    pressure: Arr,
    /// Extension of each actuator (mm).
    x: Arr,
    /// Rest length of each Maxwell (stress relaxation) element (mm).
    x_r: Arr,
    /// Force of each hysteresis element (N), |f_h| <= f_h_max.
    f_h: Arr,
    /// Tangent stiffness of each hysteresis element for the next solve: k_h while elastic,
    /// 0 after it yielded.
    kh_tan: Arr,
    /// Air in each line at atmospheric pressure (ml).
    air: Arr,
    /// Plate position (mm).
    tip: Vector3<f64>,
}

impl State {
    fn deflated(air: &Arr) -> Self {
        Self {
            pump_pos: [0.0; N],
            v_pump: [0.0; N],
            flow: [0.0; N],
            v_act: [0.0; N],
            pressure: [0.0; N],
            x: [0.0; N],
            x_r: [0.0; N],
            f_h: [0.0; N],
            kh_tan: [0.0; N],
            air: *air,
            tip: Vector3::zeros(),
        }
    }
}

/// Result of one linear solve.
struct Solution {
    pressure: Arr,
    tip: Vector3<f64>,
    /// The effective areas the solve used (N/kPa = ml/mm).
    area: Arr,
}

/// One implicit solve of the fluid balance and the plate equilibrium for the pump volumes in
/// `st`, linearising air about `st.pressure` and taking `A(V)` at `st.v_act`. `relaxed` drops
/// the Maxwell elements (they carry no force when fully relaxed). `m` is scratch.
///
/// Plate: `S p = U A P + U b + b_env`, `S = U K U^T + K_s + k_env I`, so `p = p_b + W A P`
/// with `W = S^-1 U`. Fluid: `A U^T p + (C + C_air) P = r0`. Together: the SPD system
/// `(C + C_air + A U^T W A) P = r0 - A U^T p_b`.
fn solve(model: &Model, st: &State, relaxed: bool, env: EnvLin, m: &mut Mat) -> Solution {
    let n = model.n;
    let mut area = [0.0; N];
    let mut s = model.k_s + Matrix3::identity() * env.k;
    let mut load = env.b;
    for i in 0..n {
        let a = &model.act[i];
        area[i] = a.transmission(st.v_act[i]);
        let (k_r, f_r) = if relaxed {
            (0.0, 0.0)
        } else {
            (a.k_r, a.k_r * st.x_r[i])
        };
        // Hysteresis element while elastic: f_h + kh_tan (x - x_prev), implicit in x.
        let k_axial = a.k + k_r + st.kh_tan[i];
        let f_known = f_r - st.f_h[i] + st.kh_tan[i] * st.x[i];
        s += model.u[i] * model.u[i].transpose() * k_axial;
        load += model.u[i] * f_known;
    }
    // S is positive definite: validate() checked it without the fluid and the fixture, which
    // only add to it. The fallback keeps the plate still rather than panic on the loop thread.
    let s_inv = s.try_inverse().unwrap_or_else(Matrix3::zeros);
    let p_b = s_inv * load;
    let mut w = [Vector3::zeros(); N];
    for j in 0..n {
        w[j] = s_inv * model.u[j];
    }
    let mut r = [0.0; N];
    for i in 0..n {
        let (v_air, dv_air, p_lin) = model.air(st.air[i], st.pressure[i]);
        // V_act = V_pump - air0 + V_air(P_lin) + dV_air/dP (P - P_lin)
        r[i] = st.v_pump[i] - st.air[i] + v_air - dv_air * p_lin - area[i] * model.u[i].dot(&p_b);
        for j in 0..n {
            m[i][j] = model.c[i][j] + area[i] * model.u[i].dot(&w[j]) * area[j];
        }
        m[i][i] -= dv_air;
    }
    if !cholesky_solve(n, m, &mut r) {
        // Unreachable for validated parameters (the matrix is C plus PSD terms).
        r = st.pressure;
    }
    let mut tip = p_b;
    for j in 0..n {
        tip += w[j] * (area[j] * r[j]);
    }
    Solution {
        pressure: r,
        tip,
        area,
    }
}

/// Store a solution: pressure, plate, extensions and chamber volumes (`V_act = A x + C P`).
fn store(model: &Model, st: &mut State, sol: &Solution) {
    st.tip = sol.tip;
    for i in 0..model.n {
        st.x[i] = model.u[i].dot(&sol.tip);
        let mut v = sol.area[i] * st.x[i];
        for j in 0..model.n {
            v += model.c[i][j] * sol.pressure[j];
        }
        st.v_act[i] = v;
    }
    st.pressure = sol.pressure;
}

/// Static equilibrium at pump volumes `v_pump` with the Maxwell elements fully relaxed and no
/// hysteresis force: iterate the linear solve until air and `A(V)` are self-consistent.
fn equilibrium(model: &Model, v_pump: &Arr, air: &Arr, env: EnvLin) -> State {
    let mut st = State::deflated(air);
    st.v_pump = *v_pump;
    st.pump_pos = *v_pump;
    st.v_act = *v_pump;
    let mut m = [[0.0; N]; N];
    for _ in 0..200 {
        let sol = solve(model, &st, true, env, &mut m);
        let old_p = st.pressure;
        let old_v = st.v_act;
        store(model, &mut st, &sol);
        let mut change: f64 = 0.0;
        for i in 0..model.n {
            change = change
                .max((st.pressure[i] - old_p[i]).abs() * 1e-3)
                .max((st.v_act[i] - old_v[i]).abs());
        }
        if change < 1e-14 {
            break;
        }
    }
    st.x_r = st.x;
    st
}

// =============================================================================================
// The plant
// =============================================================================================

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
    /// Tip plate position (mm).
    pub tip_mm: [f64; 3],
    /// True contact force the tip exerts on the environment, Cartesian (N).
    pub force_n: [f64; 3],
}

/// The linear model the plant implies (see the module doc for how it is measured).
#[derive(Debug, Clone, PartialEq)]
pub struct Linearised {
    /// dP_i/dV_j (kPa/ml), n x n.
    pub k_v: DMatrix<f64>,
    /// P - k_v V at the operating point (kPa), n.
    pub p0: DVector<f64>,
    /// Mean force transmission over the actuators (N/kPa).
    pub a: f64,
    /// Force transmission of each actuator (N/kPa), n.
    pub a_per_actuator: DVector<f64>,
    /// Actuator unit axes as columns, restricted to the reported axes, m x n.
    pub h: DMatrix<f64>,
    /// Linearised line damping, diagonal (kPa/(ml/s)), n x n.
    pub d_v: DMatrix<f64>,
}

/// The simulated robot (see the module doc).
#[derive(Debug, Clone)]
pub struct SimPlant {
    params: SimParams,
    model: Model,
    st: State,
    env: Env,
    /// Where the fixture first grabbed the tip (the clamp anchor); None while not held.
    fixture_base: Option<Vector3<f64>>,
    /// Last flow command per channel (ml/s), finite.
    cmd: Arr,
    t: f64,
    rng: Rng,
    sample: Sample,
    sample_read: bool,
    /// Substep the decay factors below were computed for (they are exp(-h/tau)).
    cached_h: f64,
    lag_decay: Arr,
    relax_decay: Arr,
    scratch: Mat,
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
            lag_decay: [0.0; N],
            relax_decay: [0.0; N],
            scratch: [[0.0; N]; N],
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
            t.damping_kpa[i] = a.damping(self.st.flow[i]);
            t.extension_mm[i] = self.st.x[i];
            t.hysteresis_force_n[i] = self.st.f_h[i];
            t.relaxation_force_n[i] = a.k_r * (self.st.x[i] - self.st.x_r[i]);
            t.air_volume_ml[i] = self.st.air[i];
        }
        t
    }

    /// The linear model at 3.0 ml per actuator (see the module doc).
    pub fn linearised(&self) -> Linearised {
        self.linearised_at(&[DEFAULT_OPERATING_VOLUME_ML])
            .expect("the default operating volume is valid")
    }

    /// The linear model at an operating volume (ml; n values, or 1 for every actuator).
    pub fn linearised_at(&self, volume_ml: &[f64]) -> Result<Linearised, ConfigError> {
        let n = self.model.n;
        if volume_ml.len() != n && volume_ml.len() != 1 {
            return Err(ConfigError::new(
                "volume_ml",
                format!(
                    "expects {n} value(s) or 1 to broadcast, got {}",
                    volume_ml.len()
                ),
            ));
        }
        if volume_ml.iter().any(|v| !v.is_finite()) {
            return Err(ConfigError::new("volume_ml", "must be finite"));
        }
        let mut v0 = [0.0; N];
        for (i, v) in v0[..n].iter_mut().enumerate() {
            *v = volume_ml[if volume_ml.len() == 1 { 0 } else { i }];
        }
        let model = &self.model;
        let pressure_at = |v: &Arr, env: EnvLin| equilibrium(model, v, &self.st.air, env).pressure;

        let base = pressure_at(&v0, EnvLin::FREE);
        let mut k_v = DMatrix::zeros(n, n);
        for j in 0..n {
            let (mut up, mut down) = (v0, v0);
            up[j] += FD_VOLUME_ML;
            down[j] -= FD_VOLUME_ML;
            let (pu, pd) = (
                pressure_at(&up, EnvLin::FREE),
                pressure_at(&down, EnvLin::FREE),
            );
            for i in 0..n {
                k_v[(i, j)] = (pu[i] - pd[i]) / (2.0 * FD_VOLUME_ML);
            }
        }
        let v0_vec = DVector::from_column_slice(&v0[..n]);
        let p0 = DVector::from_column_slice(&base[..n]) - &k_v * &v0_vec;

        // a_i: a compressive load along actuator i's axis (the actuator-space force e_i).
        let mut a_per = DVector::zeros(n);
        for i in 0..n {
            let load = |f: f64| EnvLin {
                k: 0.0,
                b: -model.u[i] * f,
            };
            let (pu, pd) = (
                pressure_at(&v0, load(FD_FORCE_N)),
                pressure_at(&v0, load(-FD_FORCE_N)),
            );
            a_per[i] = 2.0 * FD_FORCE_N / (pu[i] - pd[i]);
        }

        let axes: &[usize] = if model.axes == 1 { &[2] } else { &[0, 1, 2] };
        let h = DMatrix::from_fn(axes.len(), n, |r, j| model.u[j][axes[r]]);
        let d_v = DMatrix::from_fn(n, n, |i, j| {
            if i == j {
                damping_slope(&model.act[i], model.flow_limit)
            } else {
                0.0
            }
        });
        Ok(Linearised {
            k_v,
            p0,
            a: a_per.mean(),
            a_per_actuator: a_per,
            h,
            d_v,
        })
    }

    fn env_lin(&self) -> EnvLin {
        EnvLin::of(self.env, self.model.k_fix)
    }

    /// exp(-h/tau) of the pump lags and the relaxation elements, recomputed only when the
    /// substep changes (it normally never does).
    fn prepare_decays(&mut self, h: f64) {
        if h == self.cached_h {
            return;
        }
        for i in 0..self.model.n {
            let a = &self.model.act[i];
            self.lag_decay[i] = (-h / a.lag_s).exp();
            self.relax_decay[i] = (-h / a.tau_r).exp();
        }
        self.cached_h = h;
    }

    /// Advance the pumps by h. Returns true if a pump was commanded into a volume limit.
    fn step_pumps(&mut self, h: f64) -> bool {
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
    fn substep(&mut self, h: f64) -> bool {
        let blocked = self.step_pumps(h);
        let env = self.env_lin();
        let sol = solve(&self.model, &self.st, false, env, &mut self.scratch);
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

    /// Take a new sample from the current state (noise drawn here, once per channel).
    fn measure(&mut self, flags: u32) {
        let m = &self.model;
        let mut s = Sample::default();
        for i in 0..m.n {
            let a = &m.act[i];
            let raw =
                self.st.pressure[i] + a.damping(self.st.flow[i]) + a.noise * self.rng.normal();
            s.pressure_kpa[i] = quantise(raw, m.resolution);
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

/// Least-squares slope through the origin of the line damping over q uniform on
/// [-q_max, q_max] (kPa/(ml/s)), as a constant-flow inflate/deflate experiment would fit it.
fn damping_slope(a: &Actuator, q_max: f64) -> f64 {
    const SAMPLES: usize = 20_000;
    let (mut qp, mut qq) = (0.0, 0.0);
    for k in 0..=SAMPLES {
        let q = q_max * (2.0 * k as f64 / SAMPLES as f64 - 1.0);
        qp += q * a.damping(q);
        qq += q * q;
    }
    qp / qq
}

impl Plant for SimPlant {
    fn is_simulated(&self) -> bool {
        true
    }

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
            self.prepare_decays(h);
            for _ in 0..steps as u64 {
                if self.substep(h) {
                    flags |= device_flags::VOLUME_LIMIT;
                }
            }
            self.t += period_s;
        }
        self.measure(flags);
    }

    /// The physics of skipped real-time slots, with the command in force (the pumps kept
    /// running); the next `read` sees where it got to.
    fn elapse(&mut self, extra_s: f64) {
        let cmd = self.cmd;
        self.write(&cmd[..self.model.n], extra_s);
    }

    /// Returns false, changing nothing, for a command with non-finite values or a negative air
    /// volume.
    fn sim_command(&mut self, cmd: &SimCommand) -> bool {
        let finite = |v: &[f64; 3]| v.iter().all(|x| x.is_finite());
        let mask = self.model.mask;
        match *cmd {
            SimCommand::Free => {
                self.env = Env::Free;
                self.fixture_base = None;
            }
            SimCommand::Load { force_n } => {
                if !finite(&force_n) {
                    return false;
                }
                self.env = Env::Load(Vector3::from(force_n).component_mul(&mask));
                self.fixture_base = None;
            }
            SimCommand::Clamp => {
                self.fixture_base = Some(self.st.tip);
                self.env = Env::Fixture(self.st.tip);
            }
            SimCommand::Displace { offset_mm } => {
                if !finite(&offset_mm) {
                    return false;
                }
                let base = self.fixture_base.unwrap_or(self.st.tip);
                self.fixture_base = Some(base);
                self.env = Env::Fixture(base + Vector3::from(offset_mm).component_mul(&mask));
            }
            SimCommand::AirVolume { ml } => {
                if !(ml.is_finite() && ml >= 0.0) {
                    return false;
                }
                for i in 0..self.model.n {
                    self.st.air[i] = ml;
                }
            }
        }
        true
    }

    /// Zeroes the flow commands and halts the pumps (the actual flow too: a stop is not a
    /// ramp). The next sample shows the result; volumes stay where they are.
    fn safe_stop(&mut self) {
        self.cmd = [0.0; N];
        self.st.flow = [0.0; N];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TICK: f64 = 0.004;

    /// Noise and quantisation of the transducer off.
    fn quiet(mut p: SimParams) -> SimParams {
        p.set("pressure_noise_kpa", &[0.0]).unwrap();
        p.set("pressure_resolution_kpa", &[0.0]).unwrap();
        p
    }

    /// Only the named effects of the body left (hysteresis and relaxation off unless kept).
    fn ideal_body(mut p: SimParams) -> SimParams {
        p.set("hysteresis_force_n", &[0.0]).unwrap();
        p.set("relaxation_fraction", &[0.0]).unwrap();
        p
    }

    fn starting_at(mut p: SimParams, volume_ml: f64) -> SimParams {
        p.set("initial_volume_ml", &[volume_ml]).unwrap();
        p
    }

    fn plant(p: SimParams) -> SimPlant {
        SimPlant::new(p, 1).unwrap()
    }

    /// Run at a constant flow command for `secs`; returns the last sample.
    fn run(p: &mut SimPlant, cmd: &[f64], secs: f64) -> Sample {
        let mut s = Sample::default();
        for _ in 0..(secs / TICK).round() as usize {
            p.write(cmd, TICK);
        }
        p.read(&mut s);
        s
    }

    /// Hold the pump volumes at `target` with a proportional volume loop (no overshoot), for
    /// `secs`; returns the last sample.
    fn hold(p: &mut SimPlant, target: &[f64], secs: f64) -> Sample {
        let n = p.channels();
        let mut s = Sample::default();
        for _ in 0..(secs / TICK).round() as usize {
            p.read(&mut s);
            let mut q = [0.0; N];
            for i in 0..n {
                let t = target[if target.len() == 1 { 0 } else { i }];
                q[i] = (10.0 * (t - s.volume_ml[i])).clamp(-5.0, 5.0);
            }
            p.write(&q[..n], TICK);
        }
        p.read(&mut s);
        s
    }

    fn close(x: f64, want: f64, rel: f64) -> bool {
        (x - want).abs() <= rel * want.abs()
    }

    fn bits(s: &Sample) -> Vec<u64> {
        let mut v: Vec<u64> = s.pressure_kpa.iter().map(|x| x.to_bits()).collect();
        v.extend(s.volume_ml.iter().map(|x| x.to_bits()));
        v.extend(s.force_true_n.iter().map(|x| x.to_bits()));
        v.push(s.device_flags as u64);
        v
    }

    // ---------------------------------------------------------------- parameters

    #[test]
    fn spec_table_is_indexed_by_id_and_names_are_unique() {
        for (i, s) in SPECS.iter().enumerate() {
            assert_eq!(s.id as usize, i, "{}", s.name);
        }
        let names = SimParams::names();
        assert_eq!(names.len(), COUNT + 2);
        for (i, a) in names.iter().enumerate() {
            assert!(!names[i + 1..].contains(a), "{a} twice");
        }
        let p = SimParams::see();
        for name in names {
            assert!(p.get(name).is_some(), "{name}");
        }
    }

    #[test]
    fn presets_are_valid_and_sized() {
        let sfa = SimParams::sfa();
        let see = SimParams::see();
        sfa.validate().unwrap();
        see.validate().unwrap();
        assert_eq!((sfa.n(), sfa.axes()), (1, 1));
        assert_eq!((see.n(), see.axes()), (3, 3));
        assert_eq!(see.get("n"), Some(vec![3.0]));
        assert_eq!(see.get("azimuth_deg"), Some(vec![0.0, 120.0, 240.0]));
        assert_eq!(see.get("backbone_stiffness_n_mm").unwrap().len(), 3);
        assert_eq!(see.get("pump_lag_s"), Some(vec![0.015; 3]));
        assert_eq!(see.get("flow_limit_ml_s"), Some(vec![5.0]));
    }

    #[test]
    fn set_broadcasts_and_checks_length_and_rule() {
        let mut p = SimParams::see();
        p.set("pump_lag_s", &[0.02]).unwrap();
        assert_eq!(p.get("pump_lag_s"), Some(vec![0.02; 3]));
        p.set("stiffness_n_mm", &[0.01, 0.02, 0.03]).unwrap();
        assert_eq!(p.get("stiffness_n_mm"), Some(vec![0.01, 0.02, 0.03]));
        p.set("backbone_stiffness_n_mm", &[0.5]).unwrap();
        assert_eq!(p.get("backbone_stiffness_n_mm"), Some(vec![0.5; 3]));

        let before = p.clone();
        let e = p.set("pump_lag_s", &[0.0]).unwrap_err();
        assert_eq!(e.field, "pump_lag_s");
        assert!(e.rule.starts_with("must be > 0 and finite"), "{}", e.rule);
        let e = p.set("pump_lag_s", &[f64::NAN]).unwrap_err();
        assert_eq!(e.field, "pump_lag_s");
        let e = p.set("stiffness_n_mm", &[0.01, 0.02]).unwrap_err();
        assert_eq!(e.field, "stiffness_n_mm");
        assert!(e.rule.contains("expects 3"), "{}", e.rule);
        let e = p.set("flow_limit_ml_s", &[1.0, 2.0]).unwrap_err();
        assert_eq!(e.field, "flow_limit_ml_s");
        let e = p.set("area_beta", &[1.0]).unwrap_err();
        assert_eq!(e.rule, "must be >= 0 and < 1 (got 1)");
        let e = p.set("inclination_deg", &[90.0]).unwrap_err();
        assert_eq!(e.field, "inclination_deg");
        assert_eq!(p, before, "a refused set changes nothing");

        let e = p.set("pump_lag", &[0.1]).unwrap_err();
        assert_eq!(e.field, "pump_lag");
        assert!(e
            .rule
            .starts_with("unknown parameter; known: n, axes, azimuth_deg"));
        assert!(e.rule.contains("pump_lag_s"));
        let e = p.set("n", &[2.0]).unwrap_err();
        assert_eq!(e.field, "n");
        assert!(e.rule.starts_with("read-only"));
        assert_eq!(p.get("nope"), None);
    }

    #[test]
    fn validate_catches_cross_field_rules() {
        let mut p = SimParams::see();
        p.set("compliance_coupling_ml_kpa", &[-4e-4]).unwrap();
        let e = p.validate().unwrap_err();
        assert_eq!(e.field, "compliance_coupling_ml_kpa");
        assert!(SimPlant::new(p, 1).is_err());

        let mut p = SimParams::sfa();
        p.set("backbone_stiffness_n_mm", &[0.0]).unwrap();
        assert_eq!(p.validate().unwrap_err().field, "backbone_stiffness_n_mm");
        // The SEE's three inclined actuators restrain the plate on their own...
        let mut p = SimParams::see();
        p.set("backbone_stiffness_n_mm", &[0.0]).unwrap();
        p.validate().unwrap();
        // ...but not when they are all parallel.
        p.set("inclination_deg", &[0.0]).unwrap();
        assert_eq!(p.validate().unwrap_err().field, "backbone_stiffness_n_mm");

        let mut p = SimParams::sfa();
        p.set("initial_volume_ml", &[6.0]).unwrap();
        assert_eq!(p.validate().unwrap_err().field, "initial_volume_ml");
    }

    #[test]
    fn vary_stays_within_the_fraction_and_leaves_specs_alone() {
        let base = SimParams::see();
        let mut p = base.clone();
        p.vary(&mut Rng::new(3), 0.1);
        p.validate().unwrap();
        assert_ne!(p, base);
        for s in &SPECS {
            let (b, v) = (base.get(s.name).unwrap(), p.get(s.name).unwrap());
            for (b, v) in b.iter().zip(&v) {
                if s.varied {
                    assert!(
                        (v - b).abs() <= 0.1 * b.abs() + 1e-15,
                        "{}: {b} -> {v}",
                        s.name
                    );
                } else {
                    assert_eq!(b, v, "{} must not be varied", s.name);
                }
            }
        }
        let k = p.get("stiffness_n_mm").unwrap();
        assert!(
            k[0] / 0.01803 != k[1] / 0.02031,
            "independent factors per actuator"
        );
        assert_ne!(
            p.get("inclination_deg").unwrap()[0],
            30.0,
            "the inclination is varied"
        );
        let mut q = base.clone();
        q.vary(&mut Rng::new(3), 0.1);
        assert_eq!(p, q, "same seed, same robot");
        // The linear model follows the varied robot.
        let l = SimPlant::new(p, 1).unwrap().linearised();
        assert!((l.k_v[(0, 0)] - 43.31).abs() > 1e-3);
    }

    // ---------------------------------------------------------------- linear model

    #[test]
    fn sfa_linearisation_hits_the_paper() {
        let l = SimPlant::sfa(1).linearised();
        assert!(close(l.k_v[(0, 0)], 44.0, 0.02), "k_v {}", l.k_v);
        assert!(close(l.a, 1.0 / 48.5, 0.02), "1/a {}", 1.0 / l.a);
        assert_eq!(l.a_per_actuator.len(), 1);
        assert_eq!(l.h, DMatrix::from_element(1, 1, 1.0));
        // Without smoothing the slope through the origin over [-5, 5] would be
        // (12.5 (13.10 + 16.82) + 125/3 (1.66 + 3.00)) / (250/3) = 6.82; smoothing lowers it.
        let d = l.d_v[(0, 0)];
        assert!(d > 6.5 && d < 6.82, "d_v {d}");
        assert!(l.p0[0].abs() < 20.0, "p0 {}", l.p0[0]);
    }

    #[test]
    fn see_linearisation_hits_the_paper() {
        let l = SimPlant::see(1).linearised();
        let want = [43.31, 48.64, 44.18];
        for i in 0..3 {
            assert!(close(l.k_v[(i, i)], want[i], 0.03), "k_v {}", l.k_v);
            assert!(
                close(l.a_per_actuator[i], 1.0 / 48.5, 0.02),
                "a {}",
                l.a_per_actuator
            );
            for j in 0..3 {
                if i != j {
                    let k = l.k_v[(i, j)];
                    assert!(k > 0.5 && k < 2.5, "off-diagonal {i}{j}: {k}");
                }
            }
        }
        let s = 30f64.to_radians().sin();
        let c = 30f64.to_radians().cos();
        assert!((l.h[(0, 0)] - s).abs() < 1e-12 && (l.h[(1, 0)]).abs() < 1e-12);
        assert!((l.h[(1, 1)] - s * 120f64.to_radians().sin()).abs() < 1e-12);
        assert!((l.h[(2, 2)] - c).abs() < 1e-12);
        assert_eq!(l.d_v.shape(), (3, 3));
        assert_eq!(l.d_v[(0, 1)], 0.0);
    }

    #[test]
    fn transmission_is_nonlinear_below_2_5_ml() {
        for plant in [SimPlant::sfa(1), SimPlant::see(1)] {
            let a3 = plant.linearised().a_per_actuator;
            let a1 = plant.linearised_at(&[1.0]).unwrap().a_per_actuator;
            let a25 = plant.linearised_at(&[2.5]).unwrap().a_per_actuator;
            for i in 0..a3.len() {
                assert!(
                    (a1[i] - a3[i]).abs() >= 0.10 * a3[i],
                    "a(1) {} a(3) {}",
                    a1[i],
                    a3[i]
                );
                assert!((a25[i] - a3[i]).abs() <= 0.01 * a3[i], "a(2.5) {}", a25[i]);
            }
        }
    }

    #[test]
    fn linearised_at_checks_its_input() {
        let p = SimPlant::see(1);
        assert_eq!(p.linearised_at(&[3.0, 3.0]).unwrap_err().field, "volume_ml");
        assert_eq!(p.linearised_at(&[f64::NAN]).unwrap_err().field, "volume_ml");
        let l = p.linearised_at(&[3.0, 3.0, 3.0]).unwrap();
        assert_eq!(l, p.linearised());
    }

    /// The linear model is what the running plant does: pump a little more into one actuator,
    /// let it settle, and compare the pressure change with k_v.
    #[test]
    fn linearisation_matches_the_running_plant() {
        for p in [SimParams::sfa(), SimParams::see()] {
            let mut plant = plant(starting_at(ideal_body(quiet(p)), 3.0));
            let n = plant.channels();
            let l = plant.linearised();
            let before = plant.truth().pressure_kpa;
            let mut target = [3.0; N];
            target[0] = 3.05;
            let s = hold(&mut plant, &target[..n], 2.0);
            assert!((s.volume_ml[0] - 3.05).abs() < 1e-9);
            let after = plant.truth().pressure_kpa;
            for i in 0..n {
                let dp = (after[i] - before[i]) / 0.05;
                let tol = if i == 0 { 0.01 * l.k_v[(0, 0)] } else { 0.1 };
                assert!(
                    (dp - l.k_v[(i, 0)]).abs() < tol,
                    "dP{i}/dV0 {dp} vs {}",
                    l.k_v[(i, 0)]
                );
            }
            // p0 + k_v V is the pressure at the operating point.
            let p_lin = l.p0[0] + (0..n).map(|j| l.k_v[(0, j)] * 3.0).sum::<f64>();
            assert!((before[0] - p_lin).abs() < 1e-6);
        }
    }

    /// A Cartesian load on the free SEE is what H a (P - P_free) estimates.
    #[test]
    fn see_load_is_recovered_by_the_linear_model() {
        let mut plant = plant(starting_at(ideal_body(quiet(SimParams::see())), 3.0));
        let l = plant.linearised();
        let before = plant.truth().pressure_kpa;
        let load = [1.5, -1.0, 4.0];
        assert!(plant.sim_command(&SimCommand::Load { force_n: load }));
        let s = run(&mut plant, &[0.0; 3], 0.5);
        let after = plant.truth().pressure_kpa;
        let f_act = DVector::from_fn(3, |i, _| l.a_per_actuator[i] * (after[i] - before[i]));
        let f = &l.h * f_act;
        for k in 0..3 {
            assert!(
                (f[k] - load[k]).abs() < 0.05 * 4.0,
                "axis {k}: {} vs {}",
                f[k],
                load[k]
            );
            assert_eq!(s.force_true_n[k], load[k]);
        }
        assert!(s.force_true_n[3].is_nan());
    }

    // ---------------------------------------------------------------- determinism

    #[test]
    fn same_seed_same_samples_bit_for_bit() {
        let trace = |seed: u64| {
            let mut p = SimPlant::see(seed);
            let mut s = Sample::default();
            let mut out = Vec::new();
            for k in 0..1000 {
                p.read(&mut s);
                out.push(bits(&s));
                let q = (k as f64 * 0.05).sin() * 2.0;
                p.write(&[q, -0.5 * q, 1.0], TICK);
                if k == 500 {
                    p.sim_command(&SimCommand::Clamp);
                }
            }
            out
        };
        let a = trace(7);
        assert_eq!(a, trace(7));
        let b = trace(8);
        assert_ne!(a, b);
        let differing = a.iter().zip(&b).filter(|(x, y)| x[0] != y[0]).count();
        assert!(
            differing > 900,
            "noise differs in most samples ({differing})"
        );
    }

    #[test]
    fn noise_has_the_set_size() {
        let mut p = SimPlant::sfa(5);
        let truth = p.truth().pressure_kpa[0];
        let mut s = Sample::default();
        let xs: Vec<f64> = (0..4000)
            .map(|_| {
                p.write(&[0.0], TICK);
                p.read(&mut s);
                s.pressure_kpa[0] - truth
            })
            .collect();
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let sd = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64).sqrt();
        assert!(
            mean.abs() < 0.03 && close(sd, 0.3, 0.1),
            "mean {mean} sd {sd}"
        );
        for x in &xs {
            let q = (x + truth) / 0.05;
            assert!((q - q.round()).abs() < 1e-6, "quantised to 0.05 kPa");
        }
    }

    #[test]
    fn read_marks_stale_samples() {
        let mut p = SimPlant::sfa(1);
        let mut s = Sample::default();
        p.read(&mut s);
        assert!(s.fresh);
        p.read(&mut s);
        assert!(!s.fresh);
        p.write(&[0.0], TICK);
        p.read(&mut s);
        assert!(s.fresh);
        assert!(s.force_true_n[0] == 0.0 && s.force_true_n[1].is_nan());
        assert!((p.time_s() - TICK).abs() < 1e-15);
        assert!(p.is_simulated());
    }

    // ---------------------------------------------------------------- pumps

    #[test]
    fn pump_flow_is_clipped_and_lags() {
        let mut p = plant(SimParams::sfa());
        p.write(&[1.0], 0.015);
        let q = p.truth().flow_ml_s[0];
        assert!(
            close(q, 1.0 - (-1.0f64).exp(), 0.01),
            "63 % after one lag: {q}"
        );
        // The volume is the integral of the lagged flow: t - tau (1 - e^-1) ml at 1 ml/s.
        let v = p.truth().pump_volume_ml[0];
        assert!(
            (v - (0.015 - 0.015 * (1.0 - (-1.0f64).exp()))).abs() < 1.5e-4,
            "{v}"
        );
        p.write(&[20.0], 0.3);
        let q = p.truth().flow_ml_s[0];
        assert!(q <= 5.0 && q > 4.99, "clipped at 5 ml/s: {q}");
        p.write(&[-20.0], 0.2);
        assert!(p.truth().flow_ml_s[0] >= -5.0);
    }

    #[test]
    fn pump_volume_stays_in_range_with_the_flag_set_at_the_limit() {
        let mut p = plant(starting_at(SimParams::sfa(), 4.9));
        let s = run(&mut p, &[5.0], 0.5);
        assert_eq!(s.volume_ml[0], 5.0);
        assert_ne!(s.device_flags & device_flags::VOLUME_LIMIT, 0);
        assert_eq!(s.device_flags & device_flags::FAULT_MASK, 0);
        assert_eq!(p.truth().flow_ml_s[0], 0.0, "the pump stopped");
        let s = run(&mut p, &[-1.0], 0.1);
        assert_eq!(s.device_flags, 0, "moving away clears it");
        assert!(s.volume_ml[0] < 5.0);
        let s = run(&mut p, &[-5.0], 2.0);
        assert_eq!(s.volume_ml[0], 0.0);
        assert_ne!(s.device_flags & device_flags::VOLUME_LIMIT, 0);
        let s = run(&mut p, &[0.0], 0.1);
        assert_eq!(
            s.device_flags, 0,
            "resting at a limit is not being stopped by it"
        );
    }

    #[test]
    fn pump_volume_is_quantised_to_steps() {
        let mut p = plant(SimParams::sfa());
        let mut s = Sample::default();
        for k in 0..200 {
            p.write(&[0.1234 + 0.01 * (k % 7) as f64], 0.0037);
            p.read(&mut s);
            let steps = s.volume_ml[0] / 1e-4;
            assert!((steps - steps.round()).abs() < 1e-6, "{}", s.volume_ml[0]);
        }
        let t = p.truth();
        assert_eq!(t.pump_volume_ml[0], s.volume_ml[0]);
        assert!((t.pump_volume_ml[0] - p.st.pump_pos[0]).abs() <= 0.5e-4 + 1e-12);
    }

    #[test]
    fn safe_stop_halts_the_pumps() {
        let mut p = SimPlant::see(1);
        run(&mut p, &[2.0, 2.0, 2.0], 0.2);
        p.safe_stop();
        assert_eq!(p.truth().flow_ml_s[..3], [0.0; 3]);
        let v = p.truth().pump_volume_ml;
        p.write(&[], TICK);
        assert_eq!(p.truth().pump_volume_ml, v, "no command is zero flow");
        p.write(&[f64::NAN, f64::INFINITY, 0.0], TICK);
        assert_eq!(
            p.truth().pump_volume_ml,
            v,
            "a non-finite command is zero flow"
        );
    }

    // ---------------------------------------------------------------- environment

    #[test]
    fn clamp_turns_volume_into_force() {
        let params = starting_at(ideal_body(quiet(SimParams::sfa())), 3.0);
        let mut p = plant(params.clone());
        assert!(p.sim_command(&SimCommand::Clamp));
        run(&mut p, &[0.0], 0.2);
        let (f0, z0) = (p.truth().force_n[2], p.truth().tip_mm[2]);
        assert!(f0.abs() < 1e-9);
        hold(&mut p, &[3.1], 2.0);
        let t = p.truth();
        let (df, dz) = (t.force_n[2] - f0, t.tip_mm[2] - z0);
        // A/c per ml, softened by the air (dV_air/dP at the mean pressure) and the fixture in
        // series with the actuator's own stiffness at fixed volume (A^2/c + k).
        let a = 20e-3 * (1.0 - 0.6 * (-3.0f64 / 0.6).exp());
        let p_mean = 0.5 * (t.pressure_kpa[0] + 137.0);
        let c = 7.076e-4 + 0.02 * 101.325 / (101.325 + p_mean).powi(2);
        let series = 20.0 / (20.0 + a * a / c + 0.01882);
        let want = a / c * 0.1 * series;
        assert!(
            close(df, want, 0.05),
            "dF {df} vs {want} (A/c * 0.1 = {})",
            a / 7.076e-4 * 0.1
        );
        assert!(
            dz > 0.0 && dz < 0.2,
            "tip barely moves: {dz} mm (free: ~4.8 mm)"
        );
        assert!((t.force_n[2] - p.sample.force_true_n[0]).abs() < 1e-12);
        // Free again: no contact force.
        p.sim_command(&SimCommand::Free);
        let s = run(&mut p, &[0.0], 0.1);
        assert_eq!(s.force_true_n[0], 0.0);
    }

    #[test]
    fn load_raises_the_pressure_by_force_over_a() {
        let mut p = plant(starting_at(quiet(SimParams::sfa()), 3.0));
        let a = p.linearised().a;
        let before = run(&mut p, &[0.0], 0.2).pressure_kpa[0];
        assert!(p.sim_command(&SimCommand::Load {
            force_n: [3.0, -2.0, 4.0]
        }));
        let s = run(&mut p, &[0.0], 0.5);
        let dp = s.pressure_kpa[0] - before;
        // Hysteresis (0.06 N against the 6.8 mm compression) takes ~1.5 % of it.
        assert!(close(dp, 4.0 / a, 0.03), "dP {dp} vs 4/a = {}", 4.0 / a);
        assert_eq!(s.force_true_n[0], 4.0, "only z counts for the SFA");
        assert!(
            p.truth().tip_mm[0].abs() < 1e-9,
            "the guide carries no lateral load"
        );
    }

    #[test]
    fn displace_pushes_through_the_fixture() {
        let mut p = plant(starting_at(ideal_body(quiet(SimParams::sfa())), 3.0));
        p.sim_command(&SimCommand::Clamp);
        run(&mut p, &[0.0], 0.1);
        let z0 = p.truth().tip_mm[2];
        p.sim_command(&SimCommand::Displace {
            offset_mm: [5.0, 0.0, -1.0],
        });
        let s = run(&mut p, &[0.0], 0.1);
        let t = p.truth();
        // The actuator at fixed volume is a spring A^2/c + k ~ 0.58 N/mm in series with the
        // 20 N/mm fixture: ~0.56 N for 1 mm, the tip following by ~0.97 mm.
        assert!(
            s.force_true_n[0] > 0.5 && s.force_true_n[0] < 0.6,
            "{}",
            s.force_true_n[0]
        );
        assert!(
            (t.tip_mm[2] - z0 + 0.97).abs() < 0.02,
            "{}",
            t.tip_mm[2] - z0
        );
        assert!(
            t.tip_mm[0].abs() < 1e-9,
            "no lateral displacement for the SFA"
        );
        // A second displacement is from the clamp anchor, not cumulative.
        p.sim_command(&SimCommand::Displace {
            offset_mm: [0.0, 0.0, -1.0],
        });
        let s2 = run(&mut p, &[0.0], 0.1);
        assert!((s2.force_true_n[0] - s.force_true_n[0]).abs() < 1e-6);
        assert!(!p.sim_command(&SimCommand::Displace {
            offset_mm: [f64::NAN, 0.0, 0.0]
        }));
    }

    // ---------------------------------------------------------------- named effects

    /// Clamped at constant volume the body relaxes: the contact force rises with the
    /// relaxation time constant while the pressure (and so the estimate) stays put.
    #[test]
    fn stress_relaxation_makes_the_contact_force_drift() {
        let mut params = quiet(SimParams::sfa());
        params.set("hysteresis_force_n", &[0.0]).unwrap();
        let mut p = plant(params);
        hold(&mut p, &[3.0], 1.0); // inflate fast: the Maxwell element is stretched
        p.sim_command(&SimCommand::Clamp);
        let force = |p: &SimPlant| p.truth().force_n[2];
        let (f0, p0) = (force(&p), p.truth().pressure_kpa[0]);
        run(&mut p, &[0.0], 20.0);
        let f_tau = force(&p);
        run(&mut p, &[0.0], 100.0);
        let (f_inf, p_inf) = (force(&p), p.truth().pressure_kpa[0]);
        let rise = f_inf - f0;
        // k_r (x - x_r): 0.04 * 0.0188 N/mm * ~140 mm stretched during the 1 s inflation.
        assert!(rise > 0.07 && rise < 0.12, "rise {rise} N");
        let frac = (f_tau - f0) / rise;
        assert!(close(frac, 1.0 - (-1.0f64).exp(), 0.05), "at tau: {frac}");
        assert!((p_inf - p0).abs() < 0.05 * rise * 48.5, "dP {}", p_inf - p0);
    }

    #[test]
    fn hysteresis_makes_the_pressure_history_dependent() {
        let gap = |f_h: f64| {
            let mut params = quiet(SimParams::sfa());
            params.set("relaxation_fraction", &[0.0]).unwrap();
            params.set("hysteresis_force_n", &[f_h]).unwrap();
            let mut p = plant(params);
            hold(&mut p, &[2.5], 2.0);
            let from_below = p.truth().pressure_kpa[0];
            hold(&mut p, &[3.5], 1.0);
            hold(&mut p, &[2.5], 2.0);
            let from_above = p.truth().pressure_kpa[0];
            (from_below - from_above, p.linearised_at(&[2.5]).unwrap().a)
        };
        let (d, a) = gap(0.06);
        // 2 F_h / a (a = A + k c / A, ~3 % above A_m).
        assert!(
            close(d, 2.0 * 0.06 / a, 0.05),
            "gap {d} kPa vs {}",
            2.0 * 0.06 / a
        );
        let a_m = 20e-3 * (1.0 - 0.6 * (-2.5f64 / 0.6).exp());
        assert!(close(d, 2.0 * 0.06 / a_m, 0.1));
        let (d0, _) = gap(0.0);
        assert!(d0.abs() < 0.05, "no hysteresis, no gap: {d0}");
    }

    #[test]
    fn entrapped_air_softens_the_line() {
        let with_air = |ml: f64| {
            let mut p = SimParams::sfa();
            p.set("air_volume_ml", &[ml]).unwrap();
            SimPlant::new(p, 1).unwrap().linearised().k_v[(0, 0)]
        };
        let (k0, k_default, k_more) = (with_air(0.0), with_air(0.02), with_air(0.2));
        assert!(
            k0 > k_default && k_default > k_more,
            "{k0} {k_default} {k_more}"
        );
        assert!(k_more < 0.99 * k_default);

        // Against a clamp the fluid is most of the stiffness, so air shows far more.
        let clamped_force_per_01ml = |air: f64| {
            let mut p = plant(starting_at(ideal_body(quiet(SimParams::sfa())), 3.0));
            assert!(p.sim_command(&SimCommand::AirVolume { ml: air }));
            run(&mut p, &[0.0], 0.2);
            p.sim_command(&SimCommand::Clamp);
            let f0 = p.truth().force_n[2];
            hold(&mut p, &[3.1], 2.0);
            assert_eq!(p.truth().air_volume_ml[0], air);
            p.truth().force_n[2] - f0
        };
        let (f_default, f_more) = (clamped_force_per_01ml(0.02), clamped_force_per_01ml(0.2));
        assert!(f_more < 0.8 * f_default, "{f_more} vs {f_default}");
        let mut p = SimPlant::sfa(1);
        assert!(!p.sim_command(&SimCommand::AirVolume { ml: -0.1 }));
    }

    /// A lot of air against a clamp is where an explicit air law would oscillate (its loop gain
    /// is |dV_air/dP| / c > 1); the linearised-implicit one settles.
    #[test]
    fn a_hard_pull_on_a_clamped_actuator_cavitates_instead_of_going_below_vacuum() {
        let mut p = plant(starting_at(SimParams::sfa(), 2.0));
        p.sim_command(&SimCommand::Clamp);
        let before = hold(&mut p, &[2.0], 1.0);
        let floor = -(1.0 - MIN_ABSOLUTE_FRACTION) * 101.325;
        let mut lowest = f64::INFINITY;
        for _ in 0..250 {
            p.write(&[-5.0], TICK); // 1 s: the pump empties towards 0 ml
            lowest = lowest.min(p.truth().pressure_kpa[0]);
        }
        assert!(
            lowest > floor - 1.0,
            "chamber at {lowest} kPa, below the cavitation floor"
        );
        assert!(
            lowest < floor + 5.0,
            "the pull never reached the floor: {lowest} kPa"
        );
        // The cavity closes as liquid returns: back at 2.0 ml, the pressure is what it was.
        let after = hold(&mut p, &[2.0], 3.0);
        assert!(
            (after.pressure_kpa[0] - before.pressure_kpa[0]).abs() < 10.0,
            "{} kPa before, {} after",
            before.pressure_kpa[0],
            after.pressure_kpa[0]
        );
    }

    #[test]
    fn much_air_against_a_clamp_settles() {
        let mut params = starting_at(ideal_body(quiet(SimParams::sfa())), 3.0);
        params.set("air_volume_ml", &[1.0]).unwrap();
        let mut p = plant(params);
        p.sim_command(&SimCommand::Clamp);
        hold(&mut p, &[3.1], 2.0);
        let mut last = p.truth().pressure_kpa[0];
        for _ in 0..50 {
            p.write(&[0.0], TICK);
            let now = p.truth().pressure_kpa[0];
            assert!((now - last).abs() < 1e-3, "{last} -> {now}");
            last = now;
        }
        // The missing liquid is the air's isothermal compression: V_air0 (1 - Patm / (Patm + P)).
        let t = p.truth();
        let compressed = 1.0 * (1.0 - 101.325 / (101.325 + t.pressure_kpa[0]));
        let missing = t.pump_volume_ml[0] - t.volume_ml[0];
        assert!(
            (missing - compressed).abs() < 1e-6,
            "{missing} vs {compressed}"
        );
        // Compare with the static equilibrium of the same fixture and volume.
        let st = equilibrium(
            &p.model,
            &p.st.v_pump,
            &p.st.air,
            EnvLin::of(p.env, p.model.k_fix),
        );
        assert!(
            (st.pressure[0] - last).abs() < 0.01,
            "{} vs {last}",
            st.pressure[0]
        );
    }

    #[test]
    fn line_damping_adds_to_the_transducer_reading() {
        for (q, want) in [
            (2.0, 13.10 * (2.0f64 / 0.3).tanh() + 1.66 * 2.0),
            (-2.0, -16.82 * (2.0f64 / 0.3).tanh() - 3.00 * 2.0),
        ] {
            let mut p = plant(starting_at(quiet(SimParams::sfa()), 2.5));
            let s = run(&mut p, &[q], 0.3);
            let t = p.truth();
            assert!((t.flow_ml_s[0] - q).abs() < 1e-6);
            let extra = s.pressure_kpa[0] - t.pressure_kpa[0];
            assert!((extra - want).abs() < 1e-6, "q {q}: {extra} vs {want}");
            assert!((t.damping_kpa[0] - extra).abs() < 1e-9);
        }
        // Smooth through zero flow: no step at q = 0.
        let a = Model::new(&SimParams::sfa()).act[0];
        assert!(a.damping(1e-6).abs() < 1e-4 && a.damping(-1e-6).abs() < 1e-4);
        assert!(a.damping(0.1) > 4.0 && a.damping(-0.1) < -5.0);
    }

    #[test]
    fn substeps_do_not_change_the_physics_much() {
        let final_state = |period: f64| {
            let mut p = plant(quiet(SimParams::see()));
            for _ in 0..(2.0 / period).round() as usize {
                p.write(&[1.5, 1.0, 0.5], period);
            }
            p.truth()
        };
        let (a, b) = (final_state(0.004), final_state(0.001));
        for i in 0..3 {
            assert!((a.pressure_kpa[i] - b.pressure_kpa[i]).abs() < 0.05);
        }
    }
}
