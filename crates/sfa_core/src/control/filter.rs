//! The pressure filter: an exponential moving average (paper: 100 Hz cutoff at 250 Hz).

use nalgebra::DVector;

/// EMA coefficient for a first-order low-pass with cutoff `cutoff_hz` sampled at `rate_hz`:
/// alpha = 1 - exp(-2 pi f_c / f_s). Paper values give alpha = 0.9189.
pub fn ema_alpha(cutoff_hz: f64, rate_hz: f64) -> f64 {
    1.0 - (-2.0 * std::f64::consts::PI * cutoff_hz / rate_hz).exp()
}

/// The tare: subtract each transducer's zero offset (one value per channel, or one for all)
/// from the raw pressures, in place. Allocation-free. Applied before the EMA, so everything
/// downstream sees gauge pressure.
pub fn subtract_offset(pressure_kpa: &mut DVector<f64>, offset_kpa: &DVector<f64>) {
    for (i, p) in pressure_kpa.iter_mut().enumerate() {
        *p -= crate::control::config::each(offset_kpa, i);
    }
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
    fn the_tare_subtracts_one_offset_per_channel_or_one_for_all() {
        let mut p = DVector::from_vec(vec![10.0, 20.0]);
        subtract_offset(&mut p, &DVector::from_vec(vec![1.5, -2.0]));
        assert_eq!(p.as_slice(), &[8.5, 22.0]);
        subtract_offset(&mut p, &DVector::from_element(1, 0.5));
        assert_eq!(p.as_slice(), &[8.0, 21.5]);
    }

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
