//! The model: everything that does not change after construction (actuators, compliance,
//! the plate), and the small linear-algebra helpers the solve uses.

use super::params::{SimParams, P};
use super::{Arr, Mat, CAVITY_COMPLIANCE_ML_PER_KPA, MIN_ABSOLUTE_FRACTION, N};
use nalgebra::{Matrix3, Vector3};

/// Per-actuator constants, in the units the physics uses.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Actuator {
    /// Plateau area * 1e-3: N/kPa and ml/mm.
    pub(super) area: f64,
    pub(super) beta: f64,
    pub(super) area_scale_ml: f64,
    pub(super) k: f64,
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
    pub(super) noise: f64,
}

impl Actuator {
    /// Effective area at chamber volume `v_act` (N/kPa = ml/mm): nonlinear below ~2.5 ml.
    pub(super) fn transmission(&self, v_act: f64) -> f64 {
        self.area * (1.0 - self.beta * (-v_act.max(0.0) / self.area_scale_ml).exp())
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

/// Solve `m x = b` for symmetric positive definite `m` (its leading n x n block), in place: the
/// lower triangle of `m` becomes its Cholesky factor, `b` the solution. Returns false (and
/// leaves `b` unspecified) if `m` is not positive definite.
pub(super) fn cholesky_solve(n: usize, m: &mut Mat, b: &mut Arr) -> bool {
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
