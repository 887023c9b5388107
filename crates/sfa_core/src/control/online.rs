//! Online re-calibration (`OnlineUpdate::Rls`): while the robot is declared out of contact,
//! each settled sample updates each actuator's K_V diagonal entry and P_0 by recursive least
//! squares with forgetting. Allocation-free.

use nalgebra::DVector;

use crate::control::config::{Estimator, LawConfig, StepConfig};
use crate::control::estimator::compensated_free_terms_kpa;
use crate::sample::MAX_CHANNELS;

/// Starting covariance of (k, p0): (kPa/ml)^2 and kPa^2, a few kPa/ml and ten kPa of doubt.
const START_COV: [f64; 2] = [4.0, 100.0];

/// The recursive least squares per actuator, so that what the tubing and entrapped air do to
/// the P-V law after the calibration is tracked without a new one. The model per actuator i,
/// with everything else of the configuration held:
///
///   y_i = P_i - sum_{j != i} K_ij V_j - R_i - (D_V q)_i  =  k_i V_i + p0_i
///
/// (R_i what the compensated estimator's free P(V) has beyond the linear law when it runs,
/// its table, hysteresis and unrelaxed stress, `compensated_free_terms_kpa`; else 0).
/// Regressing on the same model the estimator subtracts keeps P_0 from absorbing the
/// hysteresis, which the estimator would then take out a second time. Two safeguards keep it from
/// wandering: the covariance is capped at its starting value (a pose held for minutes would
/// otherwise blow it up in the direction the data do not excite), and the parameters never
/// leave the trust region around the calibration the loop started with.
#[derive(Debug, Clone)]
pub struct OnlineCalibration {
    /// (k_ii, p0_i) the loop started with: the centre of the trust region.
    base: [[f64; 2]; MAX_CHANNELS],
    cov: [[[f64; 2]; 2]; MAX_CHANNELS],
    updates: u64,
}

impl OnlineCalibration {
    pub fn new(law: &LawConfig) -> Self {
        let mut base = [[0.0; 2]; MAX_CHANNELS];
        for (i, b) in base.iter_mut().enumerate().take(law.n()) {
            *b = [law.k_v[(i, i)], law.p0[i]];
        }
        let start = [[START_COV[0], 0.0], [0.0, START_COV[1]]];
        Self {
            base,
            cov: [start; MAX_CHANNELS],
            updates: 0,
        }
    }

    /// Settled samples that updated the parameters so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// One settled sample (filtered pressure, volume, flow, and the compensated estimator's
    /// play and relaxation memories): update `cfg.law.k_v`'s diagonal and `cfg.law.p0` in place.
    pub fn update(
        &mut self,
        cfg: &mut StepConfig,
        pressure_kpa: &DVector<f64>,
        volume_ml: &DVector<f64>,
        flow_ml_s: &DVector<f64>,
        play_ml: &DVector<f64>,
        relaxed_ml: &DVector<f64>,
    ) {
        let n = cfg.n();
        let lambda = cfg.online.online_forgetting;
        for i in 0..n {
            let mut y = pressure_kpa[i];
            for j in 0..n {
                if j != i {
                    y -= cfg.law.k_v[(i, j)] * volume_ml[j];
                }
                y -= cfg.law.d_v[(i, j)] * flow_ml_s[j];
            }
            if cfg.compensated.estimator == Estimator::Compensated {
                y -= compensated_free_terms_kpa(
                    &cfg.compensated,
                    i,
                    pressure_kpa,
                    volume_ml,
                    play_ml,
                    relaxed_ml,
                );
            }
            let phi = [volume_ml[i], 1.0];
            let theta = [cfg.law.k_v[(i, i)], cfg.law.p0[i]];
            let (theta, cov) = rls_step(theta, self.cov[i], phi, y, lambda);
            self.cov[i] = cap_covariance(cov);
            let [k0, p0] = self.base[i];
            let dk = cfg.online.online_trust_k_fraction * k0.abs();
            let dp = cfg.online.online_trust_p0_kpa;
            cfg.law.k_v[(i, i)] = theta[0].clamp(k0 - dk, k0 + dk);
            cfg.law.p0[i] = theta[1].clamp(p0 - dp, p0 + dp);
        }
        self.updates += 1;
    }
}

/// One recursive least-squares step with forgetting `lambda` for y = phi . theta.
pub fn rls_step(
    theta: [f64; 2],
    cov: [[f64; 2]; 2],
    phi: [f64; 2],
    y: f64,
    lambda: f64,
) -> ([f64; 2], [[f64; 2]; 2]) {
    let p_phi = [
        cov[0][0] * phi[0] + cov[0][1] * phi[1],
        cov[1][0] * phi[0] + cov[1][1] * phi[1],
    ];
    let denom = lambda + phi[0] * p_phi[0] + phi[1] * p_phi[1];
    let gain = [p_phi[0] / denom, p_phi[1] / denom];
    let err = y - (phi[0] * theta[0] + phi[1] * theta[1]);
    let theta = [theta[0] + gain[0] * err, theta[1] + gain[1] * err];
    let mut out = [[0.0; 2]; 2];
    for r in 0..2 {
        for c in 0..2 {
            // (P - K phi^T P) / lambda; phi^T P = p_phi^T (P symmetric)
            out[r][c] = (cov[r][c] - gain[r] * p_phi[c]) / lambda;
        }
    }
    (theta, out)
}

/// Scale the covariance down so that neither variance exceeds its starting value.
fn cap_covariance(cov: [[f64; 2]; 2]) -> [[f64; 2]; 2] {
    let scale = (START_COV[0] / cov[0][0])
        .min(START_COV[1] / cov[1][1])
        .min(1.0);
    if !(scale.is_finite() && scale > 0.0) {
        return [[START_COV[0], 0.0], [0.0, START_COV[1]]];
    }
    let mut out = cov;
    for row in &mut out {
        for v in row {
            *v *= scale;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::ControllerConfig;

    #[test]
    fn rls_recovers_a_line_from_varied_samples() {
        let (mut theta, mut cov) = ([40.0, 0.0], [[START_COV[0], 0.0], [0.0, START_COV[1]]]);
        for k in 0..400 {
            let v = 2.5 + (k % 7) as f64 * 0.3;
            let y = 46.0 * v - 12.0;
            (theta, cov) = rls_step(theta, cov, [v, 1.0], y, 0.999);
            cov = cap_covariance(cov);
        }
        assert!(
            (theta[0] - 46.0).abs() < 0.05 && (theta[1] + 12.0).abs() < 0.2,
            "{theta:?}"
        );
    }

    #[test]
    fn the_trust_region_holds_against_a_bad_excitation() {
        let mut cfg = StepConfig::from(ControllerConfig::sfa_paper());
        cfg.online.online_trust_k_fraction = 0.1;
        cfg.online.online_trust_p0_kpa = 5.0;
        let mut online = OnlineCalibration::new(&cfg.law);
        // a pressure far from anything the calibration allows, at one volume
        let (p, v, q) = (
            DVector::from_element(1, 500.0),
            DVector::from_element(1, 3.0),
            DVector::zeros(1),
        );
        for _ in 0..10_000 {
            online.update(&mut cfg, &p, &v, &q, &v, &v);
        }
        assert!(
            (cfg.law.k_v[(0, 0)] - 44.0).abs() <= 4.4 + 1e-9,
            "{}",
            cfg.law.k_v
        );
        assert!(cfg.law.p0[0].abs() <= 5.0 + 1e-9, "{}", cfg.law.p0);
        assert_eq!(online.updates(), 10_000);
    }
}
