//! The linear model the physics implies (`SimPlant::linearised`), by finite differences of
//! the plant's own equilibrium: what a test may compare the paper's K_V, P_0, a, H, D_V with.

use super::model::Actuator;
use super::plant::SimPlant;
use super::solver::{equilibrium, EnvLin};
use super::{Arr, DEFAULT_OPERATING_VOLUME_ML, FD_FORCE_N, FD_VOLUME_ML, N};
use nalgebra::{DMatrix, DVector};
use sfa_core::error::ConfigError;

/// The linear model the plant implies.
///
/// Computed numerically from the plant's own equilibrium solver by central differences at an
/// operating volume (3.0 ml = 60 % by default), in the free environment, hysteresis and noise
/// off, stress relaxation *fully relaxed* (the Maxwell element carries no force: the long-time
/// stiffness a patient experimenter measures; a sweep faster than `relaxation_tau_s` sees up to
/// `relaxation_fraction` more), with the line's current air. `k_v = dP/dV`, `p0 = P - k_v V`,
/// `a_i = dF/dP_i` under a small load along actuator i's axis, `h` the axes restricted to the
/// reported ones, `d_v` the least-squares slope through the origin of `P_d(q)` over q uniform on
/// [-flow_limit, flow_limit]. Defaults give, at 3.0 ml: SFA k_v = 44.00, p0 = -24 kPa (the
/// preload), 1/a = 50.2 kPa/N (48.5 averaged over 2.5..5 ml); SEE k_v diagonal 43.31, 48.64,
/// 44.18, 1/a 48.5 averaged over 2.5..5 ml per actuator, h the tilted axes at 3 ml;
/// d_v = 6.80 kPa/(ml/s) (the paper's 4.46 is its own fit over 0..5 ml/s). The fitted values
/// come from `scripts/fit_sim_presets.py`.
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

impl SimPlant {
    /// The linear model at 3.0 ml per actuator (see `Linearised`).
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

        let base_state = equilibrium(model, &v0, &self.st.air, EnvLin::FREE);
        let base = base_state.pressure;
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
                b: -base_state.u[i] * f,
            };
            let (pu, pd) = (
                pressure_at(&v0, load(FD_FORCE_N)),
                pressure_at(&v0, load(-FD_FORCE_N)),
            );
            a_per[i] = 2.0 * FD_FORCE_N / (pu[i] - pd[i]);
        }

        let axes: &[usize] = if model.axes == 1 { &[2] } else { &[0, 1, 2] };
        let h = DMatrix::from_fn(axes.len(), n, |r, j| base_state.u[j][axes[r]]);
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
}

/// Least-squares slope through the origin of the line damping over q uniform on
/// [-q_max, q_max] (kPa/(ml/s)), as a constant-flow inflate/deflate experiment would fit it.
pub(super) fn damping_slope(a: &Actuator, q_max: f64) -> f64 {
    const SAMPLES: usize = 20_000;
    let (mut qp, mut qq) = (0.0, 0.0);
    for k in 0..=SAMPLES {
        let q = q_max * (2.0 * k as f64 / SAMPLES as f64 - 1.0);
        qp += q * a.damping(q);
        qq += q * q;
    }
    qp / qq
}
