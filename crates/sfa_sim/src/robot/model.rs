//! The model: everything that does not change after construction (actuators, compliance,
//! the plate), and the small linear-algebra helpers the solve uses.

use super::params::{SimParams, P};
use super::{Mat, CAVITY_COMPLIANCE_ML_PER_KPA, MIN_ABSOLUTE_FRACTION, N};
use nalgebra::{Matrix3, Vector3};
use sfa_core::control::geometry::actuator_axis;

/// Per-actuator constants, in the units the physics uses.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Actuator {
    /// Plateau area * 1e-3: N/kPa and ml/mm.
    pub(super) area: f64,
    pub(super) beta: f64,
    pub(super) area_scale_ml: f64,
    /// Fractional growth of the area per ml of chamber volume (the chamber swells).
    pub(super) area_growth: f64,
    /// (cos, sin) of the azimuth: it does not change, the inclination does.
    pub(super) azimuth_cos_sin: (f64, f64),
    /// Inclination deflated (degrees) and its change per ml of chamber volume.
    pub(super) incline_deg: f64,
    pub(super) tilt_deg_per_ml: f64,
    pub(super) k: f64,
    /// Fractional growth of the elastic tangent stiffness per mm of extension.
    pub(super) stiffening: f64,
    /// Axial force the mount presses the body with at zero extension (N).
    pub(super) preload: f64,
    pub(super) k_r: f64,
    pub(super) tau_r: f64,
    pub(super) f_h_max: f64,
    pub(super) k_h: f64,
    pub(super) lag_s: f64,
    pub(super) d_in: f64,
    pub(super) s_in: f64,
    pub(super) d_out: f64,
    pub(super) s_out: f64,
    pub(super) d_w: f64,
    /// Compliance of the line between pump and chamber (ml/kPa): the tubing swells with the
    /// pressure at the pump's end, so the chamber's flow lags the pump's through the damping.
    pub(super) line_c: f64,
    pub(super) noise: f64,
    /// Stationary standard deviation (kPa) and correlation time (s) of the transducer's zero.
    pub(super) drift: f64,
    pub(super) drift_tau_s: f64,
}

impl Actuator {
    /// Effective area at chamber volume `v_act` (N/kPa = ml/mm): strongly nonlinear below
    /// ~2.5 ml (the folds of the deflated chamber), then growing slowly as the walls swell.
    pub(super) fn transmission(&self, v_act: f64) -> f64 {
        let v = v_act.max(0.0);
        self.area
            * (1.0 - self.beta * (-v / self.area_scale_ml).exp())
            * (1.0 + self.area_growth * v)
    }

    /// The line damping at flow q (kPa) and its slope there (kPa per ml/s, > 0), from one tanh.
    pub(super) fn damping_and_slope(&self, q: f64) -> (f64, f64) {
        let (offset, slope) = if q >= 0.0 {
            (self.d_in, self.s_in)
        } else {
            (self.d_out, self.s_out)
        };
        let t = (q / self.d_w).tanh();
        (
            offset * t + slope * q,
            offset / self.d_w * (1.0 - t * t) + slope,
        )
    }

    /// Elastic axial force at extension x (N) and its tangent stiffness (N/mm): the mount's
    /// preload, linear in compression, strain-stiffening in extension
    /// (`F = F_0 + k (x + s x^2 / 2)` for x > 0).
    pub(super) fn elastic(&self, x: f64) -> (f64, f64) {
        let stretch = x.max(0.0);
        (
            self.preload + self.k * (x + 0.5 * self.stiffening * stretch * stretch),
            self.k * (1.0 + self.stiffening * stretch),
        )
    }

    /// Unit axis with `v_act` ml in the chamber: the inclination changes by `tilt_deg_per_ml`
    /// per ml (validate() keeps it in [0, 90) up to the syringe's capacity). The same as
    /// `actuator_axis(azimuth, inclination)`, with the azimuth's cosine and sine cached.
    pub(super) fn axis_at(&self, v_act: f64) -> Vector3<f64> {
        let incline = (self.incline_deg + self.tilt_deg_per_ml * v_act.max(0.0)).clamp(0.0, 89.9);
        let (sin_inc, cos_inc) = incline.to_radians().sin_cos();
        let (cos_az, sin_az) = self.azimuth_cos_sin;
        Vector3::new(sin_inc * cos_az, sin_inc * sin_az, cos_inc)
    }

    /// Line damping pressure at actual pump flow q (kPa): the paper's law, smoothed at q = 0.
    pub(super) fn damping(&self, q: f64) -> f64 {
        if q >= 0.0 {
            self.d_in * (q / self.d_w).tanh() + self.s_in * q
        } else {
            -self.d_out * (-q / self.d_w).tanh() + self.s_out * q
        }
    }
}

#[derive(Debug, Clone)]
pub(super) struct Model {
    pub(super) n: usize,
    pub(super) axes: usize,
    /// 1 on the reported axes: loads and displacements act only there (the SFA's guide
    /// carries the rest).
    pub(super) mask: Vector3<f64>,
    /// Deflated axes (the state carries the current ones: they tilt with inflation).
    pub(super) u: [Vector3<f64>; N],
    pub(super) act: [Actuator; N],
    pub(super) c: Mat,
    pub(super) k_s: Matrix3<f64>,
    pub(super) atm: f64,
    pub(super) flow_limit: f64,
    pub(super) pump_step: f64,
    pub(super) volume_max: f64,
    pub(super) resolution: f64,
    pub(super) k_fix: f64,
    /// Friction of the pulley the load's cable runs over, as a fraction of the cable's tension.
    pub(super) pulley_friction: f64,
    pub(super) max_substep: f64,
}

impl Model {
    pub(super) fn new(p: &SimParams) -> Self {
        let mut u = [Vector3::zeros(); N];
        let mut act = [Actuator::default(); N];
        for i in 0..p.n {
            u[i] = p.axis(i);
            let k = p.at(P::StiffnessNMm, i);
            act[i] = Actuator {
                area: p.at(P::AreaMm2, i) * 1e-3,
                beta: p.at(P::AreaBeta, i),
                area_scale_ml: p.at(P::AreaVolumeScaleMl, i),
                area_growth: p.at(P::AreaGrowthPerMl, i),
                azimuth_cos_sin: {
                    let [x, y, _] = actuator_axis(p.at(P::AzimuthDeg, i), 90.0);
                    (x, y)
                },
                incline_deg: p.at(P::InclinationDeg, i),
                tilt_deg_per_ml: p.at(P::TiltDegPerMl, i),
                k,
                stiffening: p.at(P::StiffeningPerMm, i),
                preload: p.at(P::PreloadN, i),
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
                line_c: p.at(P::LineComplianceMlKpa, i),
                noise: p.at(P::PressureNoiseKpa, i),
                drift: p.at(P::PressureDriftKpa, i),
                drift_tau_s: p.at(P::PressureDriftTauS, i),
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
            pulley_friction: p.v(P::PulleyFrictionFraction),
            max_substep: p.v(P::MaxSubstepS),
        }
    }

    /// Air volume in a line at gauge pressure `pressure`, its slope dV_air/dP (<= 0), and the
    /// pressure they were evaluated at (held above near-vacuum so the law stays finite).
    pub(super) fn air(&self, air0: f64, pressure: f64) -> (f64, f64, f64) {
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
pub(super) fn quantise(v: f64, quantum: f64) -> f64 {
    if quantum > 0.0 {
        (v / quantum).round() * quantum
    } else {
        v
    }
}
