//! Intrinsic force estimation (paper, Section II): from line pressure and pump volume to force.
//!
//!   P_ext  = P - K_V V - D_V dV/dt - P_0      (external pressure, kPa, actuator space)
//!   f_act  = a P_ext                           (actuator-space force, N)
//!   f_cart = H f_act                           (Cartesian force, N)
//!
//! Each step is a pure, allocation-free function writing into a caller's buffer.

use nalgebra::{DMatrix, DVector};

/// P_ext = P - K_V V - D_V q - P_0, written into `out`.
pub fn external_pressure(
    pressure_kpa: &DVector<f64>,
    volume_ml: &DVector<f64>,
    flow_ml_s: &DVector<f64>,
    k_v: &DMatrix<f64>,
    d_v: &DMatrix<f64>,
    p0: &DVector<f64>,
    out: &mut DVector<f64>,
) {
    out.copy_from(pressure_kpa);
    out.gemv(-1.0, k_v, volume_ml, 1.0);
    out.gemv(-1.0, d_v, flow_ml_s, 1.0);
    out.axpy(-1.0, p0, 1.0);
}

/// f_act = a P_ext, written into `out`.
pub fn actuator_force(p_ext_kpa: &DVector<f64>, a_n_per_kpa: f64, out: &mut DVector<f64>) {
    out.copy_from(p_ext_kpa);
    *out *= a_n_per_kpa;
}

/// f_cart = H f_act, written into `out`.
pub fn cartesian_force(h: &DMatrix<f64>, force_act_n: &DVector<f64>, out: &mut DVector<f64>) {
    out.gemv(1.0, h, force_act_n, 0.0);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn external_pressure_by_hand() {
        // P = [200, 150], V = [3, 2], q = [1, -0.5],
        // K_V = [[40, 2], [1, 45]], D_V = diag(4, 5), P0 = [1, -1]
        // K_V V = [124, 93]; D_V q = [4, -2.5]
        // P_ext = [200-124-4-1, 150-93+2.5+1] = [71, 60.5]
        let p = DVector::from_vec(vec![200.0, 150.0]);
        let v = DVector::from_vec(vec![3.0, 2.0]);
        let q = DVector::from_vec(vec![1.0, -0.5]);
        let k_v = DMatrix::from_row_slice(2, 2, &[40.0, 2.0, 1.0, 45.0]);
        let d_v = DMatrix::from_row_slice(2, 2, &[4.0, 0.0, 0.0, 5.0]);
        let p0 = DVector::from_vec(vec![1.0, -1.0]);
        let mut out = DVector::zeros(2);
        external_pressure(&p, &v, &q, &k_v, &d_v, &p0, &mut out);
        assert_eq!(out.as_slice(), &[71.0, 60.5]);
    }

    #[test]
    fn paper_transmission_maps_48_5_kpa_to_1_n() {
        let p_ext = DVector::from_element(1, 48.5 * 4.0);
        let mut f = DVector::zeros(1);
        actuator_force(&p_ext, 1.0 / 48.5, &mut f);
        assert!((f[0] - 4.0).abs() < 1e-12);
    }

    #[test]
    fn cartesian_by_hand() {
        let h = DMatrix::from_row_slice(2, 2, &[1.0, -1.0, 0.5, 0.5]);
        let f_act = DVector::from_vec(vec![2.0, 4.0]);
        let mut out = DVector::zeros(2);
        cartesian_force(&h, &f_act, &mut out);
        assert_eq!(out.as_slice(), &[-2.0, 3.0]);
    }
}
