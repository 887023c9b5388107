//! The pressure filter: an exponential moving average (paper: 100 Hz cutoff at 250 Hz).

use nalgebra::DVector;

/// EMA coefficient for a first-order low-pass with cutoff `cutoff_hz` sampled at `rate_hz`:
/// alpha = 1 - exp(-2 pi f_c / f_s). Paper values give alpha = 0.9189.
pub fn ema_alpha(cutoff_hz: f64, rate_hz: f64) -> f64 {
    1.0 - (-2.0 * std::f64::consts::PI * cutoff_hz / rate_hz).exp()
}

/// One EMA step in place: y += alpha (x - y). Allocation-free.
pub fn ema_update(y: &mut DVector<f64>, x: &DVector<f64>, alpha: f64) {
    for (yi, xi) in y.iter_mut().zip(x.iter()) {
        *yi += alpha * (xi - *yi);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alpha_of_the_paper() {
        // 1 - exp(-2 pi 100 / 250) = 1 - exp(-2.513274) = 0.918997
        assert!((ema_alpha(100.0, 250.0) - 0.918_997).abs() < 1e-6);
    }

    #[test]
    fn step_by_hand() {
        let mut y = DVector::from_vec(vec![0.0, 10.0]);
        let x = DVector::from_vec(vec![1.0, 0.0]);
        ema_update(&mut y, &x, 0.25);
        assert_eq!(y.as_slice(), &[0.25, 7.5]);
        ema_update(&mut y, &x, 0.25);
        assert_eq!(y.as_slice(), &[0.4375, 5.625]);
    }

    #[test]
    fn converges_to_a_constant_input() {
        let mut y = DVector::zeros(1);
        let x = DVector::from_element(1, 3.0);
        for _ in 0..100 {
            ema_update(&mut y, &x, ema_alpha(10.0, 250.0));
        }
        assert!((y[0] - 3.0).abs() < 1e-6);
    }
}
