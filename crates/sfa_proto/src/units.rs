//! Unit conversions between SI-ish host units and the wire's integer units (saturating; NaN
//! becomes 0).

/// Round `x` to the nearest integer and clamp it into `[lo, hi]`; NaN gives 0.
fn quantize(x: f64, lo: f64, hi: f64) -> f64 {
    if x.is_nan() {
        0.0
    } else {
        round_half_away(x.clamp(lo, hi))
    }
}

/// `f64::round` (which is std only): to the nearest integer, halves away from zero. Exact for
/// every |x| < 2^63 (every value `quantize` passes, which is within i32 range).
fn round_half_away(x: f64) -> f64 {
    let truncated = x as i64 as f64;
    let fraction = x - truncated;
    if fraction >= 0.5 {
        truncated + 1.0
    } else if fraction <= -0.5 {
        truncated - 1.0
    } else {
        truncated
    }
}

/// kPa -> wire pressure (hPa = 0.1 kPa), saturating.
pub fn kpa_to_hpa(pressure_kpa: f64) -> i16 {
    quantize(pressure_kpa * 10.0, i16::MIN as f64, i16::MAX as f64) as i16
}

/// Wire pressure (hPa) -> kPa.
pub fn hpa_to_kpa(pressure_hpa: i16) -> f64 {
    pressure_hpa as f64 * 0.1
}

/// ml -> wire volume (nl), saturating.
pub fn ml_to_nl(volume_ml: f64) -> i32 {
    quantize(volume_ml * 1e6, i32::MIN as f64, i32::MAX as f64) as i32
}

/// Wire volume (nl) -> ml.
pub fn nl_to_ml(volume_nl: i32) -> f64 {
    volume_nl as f64 * 1e-6
}

/// ml/s -> wire flow (ul/s), saturating.
pub fn ml_s_to_ul_s(flow_ml_s: f64) -> i16 {
    quantize(flow_ml_s * 1e3, i16::MIN as f64, i16::MAX as f64) as i16
}

/// Wire flow (ul/s) -> ml/s.
pub fn ul_s_to_ml_s(flow_ul_s: i16) -> f64 {
    flow_ul_s as f64 * 1e-3
}
