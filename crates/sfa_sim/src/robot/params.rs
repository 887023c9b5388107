//! The robot's parameters: one table of named specs (shape, rule, varied or fixed), the
//! presets for the paper's SFA and SEE, validation and per-robot variation.

use super::cholesky::cholesky_solve;
use super::{Arr, Mat, N};
use crate::rng::Rng;
use nalgebra::{Matrix3, Vector3};
use sfa_core::control::geometry::actuator_axis;
use sfa_core::error::ConfigError;

/// How many values a parameter holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Shape {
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
pub(super) enum Rule {
    Positive,
    NonNegative,
    Finite,
    Fraction,
    Inclination,
    Substep,
}

impl Rule {
    pub(super) fn holds(self, v: f64) -> bool {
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

    pub(super) fn text(self) -> &'static str {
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
pub(super) enum P {
    AzimuthDeg,
    InclinationDeg,
    AreaMm2,
    AreaBeta,
    AreaVolumeScaleMl,
    AreaGrowthPerMl,
    TiltDegPerMl,
    ComplianceMlKpa,
    ComplianceCouplingMlKpa,
    StiffnessNMm,
    StiffeningPerMm,
    PreloadN,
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
    LineComplianceMlKpa,
    PressureNoiseKpa,
    PressureDriftKpa,
    PressureDriftTauS,
    PressureResolutionKpa,
    FixtureStiffnessNMm,
    PulleyFrictionFraction,
    MaxSubstepS,
}

pub(super) const COUNT: usize = 37;

pub(super) struct Spec {
    pub(super) id: P,
    pub(super) name: &'static str,
    pub(super) shape: Shape,
    pub(super) rule: Rule,
    /// Whether `SimParams::vary` perturbs it (physical properties of the robot, not specs of
    /// the pump, the sensor or the lab).
    pub(super) varied: bool,
}

pub(super) const fn spec(
    id: P,
    name: &'static str,
    shape: Shape,
    rule: Rule,
    varied: bool,
) -> Spec {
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
pub(super) const VARIED: bool = true;
pub(super) const FIXED: bool = false;

#[rustfmt::skip]
pub(super) const SPECS: [Spec; COUNT] = [
    spec(P::AzimuthDeg,              "azimuth_deg",                PerActuator, Finite,      FIXED),
    spec(P::InclinationDeg,          "inclination_deg",            PerActuator, Inclination, VARIED),
    spec(P::AreaMm2,                 "area_mm2",                   PerActuator, Positive,    VARIED),
    spec(P::AreaBeta,                "area_beta",                  PerActuator, Fraction,    VARIED),
    spec(P::AreaVolumeScaleMl,       "area_volume_scale_ml",       PerActuator, Positive,    VARIED),
    spec(P::AreaGrowthPerMl,         "area_growth_per_ml",         PerActuator, NonNegative, VARIED),
    spec(P::TiltDegPerMl,            "tilt_deg_per_ml",            PerActuator, Finite,      VARIED),
    spec(P::ComplianceMlKpa,         "compliance_ml_kpa",          PerActuator, Positive,    VARIED),
    spec(P::ComplianceCouplingMlKpa, "compliance_coupling_ml_kpa", Scalar,      Finite,      VARIED),
    spec(P::StiffnessNMm,            "stiffness_n_mm",             PerActuator, Positive,    VARIED),
    spec(P::StiffeningPerMm,         "stiffening_per_mm",          PerActuator, NonNegative, VARIED),
    spec(P::PreloadN,                "preload_n",                  PerActuator, Finite,      VARIED),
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
    spec(P::LineComplianceMlKpa,     "line_compliance_ml_kpa",     PerActuator, NonNegative, VARIED),
    spec(P::PressureNoiseKpa,        "pressure_noise_kpa",         PerActuator, NonNegative, VARIED),
    spec(P::PressureDriftKpa,        "pressure_drift_kpa",         PerActuator, NonNegative, VARIED),
    spec(P::PressureDriftTauS,       "pressure_drift_tau_s",       PerActuator, Positive,    VARIED),
    spec(P::PressureResolutionKpa,   "pressure_resolution_kpa",    Scalar,      NonNegative, FIXED),
    spec(P::FixtureStiffnessNMm,     "fixture_stiffness_n_mm",     Scalar,      Positive,    FIXED),
    spec(P::PulleyFrictionFraction,  "pulley_friction_fraction",   Scalar,      NonNegative, VARIED),
    spec(P::MaxSubstepS,             "max_substep_s",              Scalar,      Substep,     FIXED),
];

/// Read-only structural names, listed first by `SimParams::names`.
pub(super) const READ_ONLY: [&str; 2] = ["n", "axes"];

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

/// Every parameter of the simulated robot, by name.
///
/// # Parameters (`SimParams`, by name; "per actuator" accepts n values or 1 to broadcast)
///
/// | name | default SFA / SEE | stands for |
/// |---|---|---|
/// | `n`, `axes` | 1, 1 / 3, 3 | actuators and reported force axes (read-only: pick the preset) |
/// | `azimuth_deg` | 0 / 4, 122, 235 | direction of each actuator's axis about z (not varied) |
/// | `inclination_deg` | 0 / 43.5, 47, 44.5 | tilt of each actuator's axis from z, deflated |
/// | `tilt_deg_per_ml` | 0 / -2 | change of the inclination per ml in the chamber |
/// | `area_mm2` | 16.8099 / 16.8005, 16.8121, 16.8024 | effective area scale of each chamber (fitted) |
/// | `area_beta` | 0.6 | fraction of the area missing when deflated (the folds) |
/// | `area_volume_scale_ml` | 0.75 | volume over which the folds open |
/// | `area_growth_per_ml` | 0.05 | growth of the area per ml as the walls swell |
/// | `compliance_ml_kpa` | 5.076e-4 / 5.267e-4, 4.477e-4, 5.125e-4 | radial compliance of each chamber (fitted, less the line's) |
/// | `compliance_coupling_ml_kpa` | -1.0e-4 | off-diagonal of C (shared silicone; SEE only) |
/// | `stiffness_n_mm` | 0.00909 / 0.00901, 0.01024, 0.00922 | elastic stiffness of each actuator at rest (fitted) |
/// | `stiffening_per_mm` | 0.01 | growth of the elastic tangent stiffness per mm of extension |
/// | `preload_n` | -0.41 / 0 | the mount's axial force at zero extension (negative: pre-stretched) |
/// | `backbone_stiffness_n_mm` | 1000, 1000, 0 / 0, 0, 0.0035 | plate restraint (x, y, z) |
/// | `relaxation_fraction` | 0.08 | Maxwell stiffness as a fraction of the elastic one |
/// | `relaxation_tau_s` | 20 | stress relaxation time constant |
/// | `hysteresis_force_n` | 0.065 | yield force of the hysteresis element |
/// | `hysteresis_stiffness_n_mm` | 0.06 | stiffness of the hysteresis element before it yields |
/// | `air_volume_ml` | 0.02 | air entrapped in each line (at atmospheric pressure) |
/// | `atmospheric_kpa` | 101.325 | absolute pressure of the atmosphere (not varied) |
/// | `flow_limit_ml_s` | 5 | pump flow limit (not varied) |
/// | `pump_lag_s` | 0.015 | pump first-order lag |
/// | `pump_step_ml` | 1e-4 | syringe step: delivered and reported volume quantum (not varied) |
/// | `volume_max_ml` | 5 | syringe capacity (not varied) |
/// | `initial_volume_ml` | 0 | volume at construction, at rest (relaxed, hysteresis virgin) (not varied) |
/// | `damping_offset_in_kpa`, `damping_slope_in` | 13.10, 1.66 | damping law while inflating |
/// | `damping_offset_out_kpa`, `damping_slope_out` | 16.82, 3.00 | damping law while deflating |
/// | `damping_smoothing_ml_s` | 0.3 | flow over which the damping offset builds up |
/// | `line_compliance_ml_kpa` | 2e-4 | compliance of the line between pump and chamber |
/// | `pressure_noise_kpa` | 0.3 | transducer noise (standard deviation) |
/// | `pressure_drift_kpa` | 1.5 | stationary standard deviation of the transducer's zero drift |
/// | `pressure_drift_tau_s` | 300 | correlation time of the drift |
/// | `pressure_resolution_kpa` | 0.05 | transducer quantum (not varied) |
/// | `fixture_stiffness_n_mm` | 20 | stiffness of the clamp / displacement fixture (not varied) |
/// | `pulley_friction_fraction` | 0.0125 | friction of the pulley the load's cable runs over, as a fraction of the load |
/// | `max_substep_s` | 0.001 | longest physics substep inside one `write` (not varied) |
///
/// `SimParams::vary` multiplies every parameter not marked "not varied" (and not `n`, `axes`,
/// `azimuth_deg`) by its own uniform factor in [1 - fraction, 1 + fraction]; the inclination is
/// varied too (30 deg +/- 3 deg at 10 %: a plausible build error), the azimuth is not (a factor on
/// an angle of 0 or 240 deg makes no sense).
///
/// `set` checks each value's own rule and the slice length; `validate` (run by `SimPlant::new`)
/// adds the rules that involve several fields, so fields may be set in any order.
#[derive(Debug, Clone, PartialEq)]
pub struct SimParams {
    pub(super) n: usize,
    pub(super) axes: usize,
    /// `values[id][..len]`: n values for per-actuator parameters, 1 for scalars, 3 for axes.
    pub(super) values: [Arr; COUNT],
}

/// The largest fraction `SimParams::drawn` varies the parameters by (`vary` clamps to it).
pub const MAX_VARIATION: f64 = 0.5;

/// Mixed into the seed of the variation stream (`SimParams::drawn`).
const VARIATION_STREAM_SALT: u64 = 0x005E_ED0F_5A11;

impl SimParams {
    /// The preset robot called `kind`: "sfa" ([`SimParams::sfa`]) or "see" ([`SimParams::see`]).
    pub fn preset(kind: &str) -> Result<Self, ConfigError> {
        match kind {
            "sfa" => Ok(Self::sfa()),
            "see" => Ok(Self::see()),
            other => Err(ConfigError::new(
                "kind",
                format!("must be 'sfa' or 'see'; got {other:?}"),
            )),
        }
    }

    /// A robot drawn around these parameters ([`SimParams::vary`] by `variation`, which must be
    /// in [0, MAX_VARIATION]; 0 leaves them as they are). The draws come from their own stream seeded by
    /// `seed`, apart from the plant's noise (seeded by the same seed), so that drawing a robot
    /// does not shift its noise.
    pub fn drawn(mut self, seed: u64, variation: f64) -> Result<Self, ConfigError> {
        if !(variation.is_finite() && (0.0..=MAX_VARIATION).contains(&variation)) {
            return Err(ConfigError::new(
                "variation",
                format!(
                    "must be in [0, {MAX_VARIATION}] (a build error beyond that is another \
                     robot); got {variation}"
                ),
            ));
        }
        if variation > 0.0 {
            self.vary(&mut Rng::new(seed ^ VARIATION_STREAM_SALT), variation);
        }
        Ok(self)
    }

    /// The paper's single SFA on a linear guide (n = 1, force axis z).
    pub fn sfa() -> Self {
        let mut p = Self::common(1, 1);
        p.put(P::AzimuthDeg, &[0.0]);
        p.put(P::InclinationDeg, &[0.0]);
        // The chamber's share of the 7.076e-4 ml/kPa fitted compliance; the line holds the rest
        // (line_compliance_ml_kpa): at rest the two add, so statics are as fitted.
        p.put(P::ComplianceMlKpa, &[5.076e-4]);
        // Mounted pre-stretched: the body pulls back with 0.41 N at zero extension, so the
        // pressure at a volume lies ~24 kPa below the paper's K_V V (which has no intercept).
        p.put(P::PreloadN, &[-0.41]);
        // Fitted (scripts/fit_sim_presets.py) so that linearised() gives k_v = 44.0 kPa/ml at
        // 3.0 ml and a force transmission averaging 48.5 kPa/N over 2.5..5 ml.
        p.put(P::StiffnessNMm, &[0.00909]);
        p.put(P::AreaMm2, &[16.8099]);
        // The linear guide: stiff laterally, free along z.
        p.put(P::BackboneStiffnessNMm, &[1000.0, 1000.0, 0.0]);
        p
    }

    /// The paper's SEE: three SFAs about 120 deg apart on one tip plate (n = 3, force axes
    /// x, y, z). The paper's H assumes 120 deg and 30 deg; the robot as built is not that
    /// exact: its azimuths are a few degrees off, and its actuators lean out 43.5..47 deg when
    /// deflated and stand up by 2 deg per ml (37.5..41 deg at 60 %, 35.5..39 deg at 80 %).
    pub fn see() -> Self {
        let mut p = Self::common(3, 3);
        p.put(P::AzimuthDeg, &[4.0, 122.0, 235.0]);
        p.put(P::InclinationDeg, &[43.5, 47.0, 44.5]);
        p.put(P::TiltDegPerMl, &[-2.0]);
        // The chambers' share of the fitted 7.267e-4, 6.477e-4, 7.125e-4 ml/kPa (less the line's).
        p.put(P::ComplianceMlKpa, &[5.267e-4, 4.477e-4, 5.125e-4]);
        // Fitted (scripts/fit_sim_presets.py) so that linearised() gives the paper's K_V
        // diagonal (43.31, 48.64, 44.18) at 3.0 ml and a force transmission averaging
        // 48.5 kPa/N over 2.5..5 ml for every actuator.
        p.put(P::StiffnessNMm, &[0.00901, 0.01024, 0.00922]);
        p.put(P::AreaMm2, &[16.8005, 16.8121, 16.8024]);
        // The elastic core joining the actuators resists axial motion of the plate only.
        p.put(P::BackboneStiffnessNMm, &[0.0, 0.0, 0.0035]);
        p
    }

    /// Defaults shared by both presets.
    pub(super) fn common(n: usize, axes: usize) -> Self {
        let mut p = Self {
            n,
            axes,
            values: [[0.0; N]; COUNT],
        };
        p.put(P::AreaMm2, &[20.0]);
        p.put(P::AreaBeta, &[0.6]);
        p.put(P::AreaVolumeScaleMl, &[0.75]);
        p.put(P::AreaGrowthPerMl, &[0.05]);
        p.put(P::TiltDegPerMl, &[0.0]);
        p.put(P::StiffeningPerMm, &[0.01]);
        p.put(P::PreloadN, &[0.0]);
        p.put(P::ComplianceCouplingMlKpa, &[-1.0e-4]);
        p.put(P::RelaxationFraction, &[0.08]);
        p.put(P::RelaxationTauS, &[20.0]);
        p.put(P::HysteresisForceN, &[0.065]);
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
        p.put(P::LineComplianceMlKpa, &[2e-4]);
        p.put(P::PressureNoiseKpa, &[0.3]);
        p.put(P::PressureDriftKpa, &[1.5]);
        p.put(P::PressureDriftTauS, &[300.0]);
        p.put(P::PressureResolutionKpa, &[0.05]);
        p.put(P::FixtureStiffnessNMm, &[20.0]);
        p.put(P::PulleyFrictionFraction, &[0.0125]);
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
        for i in 0..self.n {
            let tilted = self.inclination_deg_at(i, v_max);
            if !Inclination.holds(tilted) {
                return Err(ConfigError::new(
                    "tilt_deg_per_ml",
                    format!(
                        "with inclination_deg it must keep every actuator's inclination in [0, 90) \
                         degrees up to volume_max_ml; actuator {i} reaches {tilted:.1} at {v_max} ml"
                    ),
                ));
            }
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

    /// Make this a robot nobody has measured yet: multiply every physical parameter (see
    /// `SimParams` for which) by its own factor uniform in [1 - fraction, 1 + fraction].
    /// `fraction` is clamped to [0, MAX_VARIATION]. Draws that would break a cross-field rule (e.g. a
    /// compliance matrix no longer positive definite) are redrawn, so valid parameters stay
    /// valid for any fraction a real build error could have.
    pub fn vary(&mut self, rng: &mut Rng, fraction: f64) {
        let f = if fraction.is_finite() {
            fraction.clamp(0.0, MAX_VARIATION)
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

    pub(super) fn len_of(&self, shape: Shape) -> usize {
        match shape {
            PerActuator => self.n,
            Scalar => 1,
            Axis3 => 3,
        }
    }

    /// Store values (broadcasting a single one) without checks: presets and `set` only.
    pub(super) fn put(&mut self, id: P, values: &[f64]) {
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
    pub(super) fn v(&self, id: P) -> f64 {
        self.values[id as usize][0]
    }

    /// Actuator i's value of a per-actuator parameter.
    pub(super) fn at(&self, id: P, i: usize) -> f64 {
        self.values[id as usize][i]
    }

    pub(super) fn axis3(&self, id: P) -> Vector3<f64> {
        let v = &self.values[id as usize];
        Vector3::new(v[0], v[1], v[2])
    }

    /// Unit axis of actuator i, deflated.
    pub(super) fn axis(&self, i: usize) -> Vector3<f64> {
        let [x, y, z] = actuator_axis(self.at(P::AzimuthDeg, i), self.at(P::InclinationDeg, i));
        Vector3::new(x, y, z)
    }

    /// Inclination of actuator i (degrees) with `volume_ml` in its chamber.
    pub(super) fn inclination_deg_at(&self, i: usize, volume_ml: f64) -> f64 {
        self.at(P::InclinationDeg, i) + self.at(P::TiltDegPerMl, i) * volume_ml
    }

    /// C (ml/kPa): per-actuator compliance on the diagonal, the coupling off it.
    pub(super) fn compliance_matrix(&self) -> Mat {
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

pub(super) fn find_spec(name: &str) -> Option<&'static Spec> {
    SPECS.iter().find(|s| s.name == name)
}
