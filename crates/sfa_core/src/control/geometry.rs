//! Actuator geometry, the one place it is written: the unit axis of an actuator from its
//! azimuth and inclination, and the map H whose columns are those axes.

// The estimator's assumed H (`ControllerConfig::see_paper`), the simulated robot's real axes
// (`sfa_sim`, which varies the inclination per robot) and Python's
// `softforce.calibration.h_from_geometry` all call these.

use nalgebra::DMatrix;

use crate::error::ConfigError;

/// The unit axis `[x, y, z]` of an actuator at `azimuth_deg` about z, inclined `incline_deg`
/// from z.
pub fn actuator_axis(azimuth_deg: f64, incline_deg: f64) -> [f64; 3] {
    let (sin_az, cos_az) = azimuth_deg.to_radians().sin_cos();
    let (sin_inc, cos_inc) = incline_deg.to_radians().sin_cos();
    [sin_inc * cos_az, sin_inc * sin_az, cos_inc]
}

/// H from the actuator axes: column i is the unit axis of actuator i, at `azimuth_deg[i]`
/// about z and inclined `incline_deg[i]` from z (one value applies to all), restricted to the
/// rows of `axes` ("xyz" for the SEE, "z" for the single SFA).
///
/// Errors name the argument: `azimuth_deg` (one finite angle per actuator), `incline_deg`
/// (one value or one per actuator, each in [0, 90)), `axes` (distinct letters of "xyz").
pub fn h_from_geometry(
    azimuth_deg: &[f64],
    incline_deg: &[f64],
    axes: &str,
) -> Result<DMatrix<f64>, ConfigError> {
    let n = azimuth_deg.len();
    if n == 0 || !azimuth_deg.iter().all(|a| a.is_finite()) {
        return Err(ConfigError::new(
            "azimuth_deg",
            "must be one finite angle per actuator (degrees)",
        ));
    }
    if incline_deg.len() != 1 && incline_deg.len() != n {
        return Err(ConfigError::new(
            "incline_deg",
            format!(
                "needs 1 value or one per actuator ({n}); got {}",
                incline_deg.len()
            ),
        ));
    }
    if !incline_deg
        .iter()
        .all(|i| i.is_finite() && (0.0..90.0).contains(i))
    {
        return Err(ConfigError::new(
            "incline_deg",
            "must be >= 0 and < 90 (degrees)",
        ));
    }
    let rows: Vec<usize> = axes.chars().filter_map(|c| "xyz".find(c)).collect();
    let distinct = rows.iter().enumerate().all(|(k, r)| !rows[..k].contains(r));
    if axes.is_empty() || rows.len() != axes.chars().count() || !distinct {
        return Err(ConfigError::new(
            "axes",
            format!("must be distinct letters of 'xyz'; got {axes:?}"),
        ));
    }
    let incline = |i: usize| incline_deg[if incline_deg.len() == 1 { 0 } else { i }];
    Ok(DMatrix::from_fn(rows.len(), n, |row, col| {
        actuator_axis(azimuth_deg[col], incline(col))[rows[row]]
    }))
}

/// The paper's SEE: three actuators 120 degrees apart, each inclined `incline_deg` from z.
pub fn see_h(incline_deg: f64) -> DMatrix<f64> {
    h_from_geometry(&[0.0, 120.0, 240.0], &[incline_deg], "xyz")
        .expect("the SEE's geometry is valid for 0 <= incline_deg < 90")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_see_axes_are_unit_vectors_120_degrees_apart() {
        let h = see_h(30.0);
        let (s, c) = 30f64.to_radians().sin_cos();
        for col in 0..3 {
            assert!((h.column(col).norm() - 1.0).abs() < 1e-12);
            assert!((h[(2, col)] - c).abs() < 1e-12);
        }
        assert!((h[(0, 0)] - s).abs() < 1e-12);
        assert!((h[(1, 1)] - s * 120f64.to_radians().sin()).abs() < 1e-12);
    }

    #[test]
    fn one_vertical_sfa_maps_to_z_alone() {
        let h = h_from_geometry(&[0.0], &[0.0], "z").unwrap();
        assert_eq!(h, DMatrix::from_element(1, 1, 1.0));
    }

    #[test]
    fn bad_geometry_names_the_argument() {
        let field =
            |az: &[f64], inc: &[f64], axes: &str| h_from_geometry(az, inc, axes).unwrap_err().field;
        assert_eq!(field(&[], &[30.0], "xyz"), "azimuth_deg");
        assert_eq!(field(&[f64::NAN], &[30.0], "xyz"), "azimuth_deg");
        assert_eq!(field(&[0.0, 120.0], &[1.0, 2.0, 3.0], "xyz"), "incline_deg");
        assert_eq!(field(&[0.0], &[95.0], "xyz"), "incline_deg");
        assert_eq!(field(&[0.0], &[30.0], "xw"), "axes");
        assert_eq!(field(&[0.0], &[30.0], "xx"), "axes");
        assert_eq!(field(&[0.0], &[30.0], ""), "axes");
    }
}
