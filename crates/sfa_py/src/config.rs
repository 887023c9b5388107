//! Configuration dicts to and from `ControllerConfig`, the paper configs and validation.

use nalgebra::{DMatrix, DVector};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use sfa_core::control::ControllerConfig;

use crate::errors::{config_error, field_error};

pub(crate) fn get_item<'py>(d: &Bound<'py, PyDict>, key: &str) -> PyResult<Bound<'py, PyAny>> {
    d.get_item(key)?
        .ok_or_else(|| field_error(d.py(), key, "is missing from the configuration"))
}

pub(crate) fn get_f64(d: &Bound<'_, PyDict>, key: &str) -> PyResult<f64> {
    get_item(d, key)?
        .extract::<f64>()
        .map_err(|_| field_error(d.py(), key, "must be a number"))
}

pub(crate) fn get_u32(d: &Bound<'_, PyDict>, key: &str) -> PyResult<u32> {
    get_item(d, key)?
        .extract::<u32>()
        .map_err(|_| field_error(d.py(), key, "must be a whole number >= 0"))
}

pub(crate) fn get_vector(d: &Bound<'_, PyDict>, key: &str) -> PyResult<DVector<f64>> {
    let v: Vec<f64> = get_item(d, key)?
        .extract()
        .map_err(|_| field_error(d.py(), key, "must be a 1-D sequence of numbers"))?;
    Ok(DVector::from_vec(v))
}

pub(crate) fn get_matrix(d: &Bound<'_, PyDict>, key: &str) -> PyResult<DMatrix<f64>> {
    let rows: Vec<Vec<f64>> = get_item(d, key)?
        .extract()
        .map_err(|_| field_error(d.py(), key, "must be a 2-D sequence of numbers"))?;
    let ncols = rows.first().map_or(0, Vec::len);
    if rows.iter().any(|r| r.len() != ncols) {
        return Err(field_error(
            d.py(),
            key,
            "rows must all have the same length",
        ));
    }
    Ok(DMatrix::from_fn(rows.len(), ncols, |i, j| rows[i][j]))
}

pub(crate) fn config_from_dict(d: &Bound<'_, PyDict>) -> PyResult<ControllerConfig> {
    let known = config_keys();
    for key in d.keys() {
        let key: String = key.extract()?;
        if !known.contains(&key.as_str()) {
            return Err(field_error(
                d.py(),
                &key,
                format!("unknown configuration field; known: {}", known.join(", ")),
            ));
        }
    }
    Ok(ControllerConfig {
        rate_hz: get_f64(d, "rate_hz")?,
        ema_cutoff_hz: get_f64(d, "ema_cutoff_hz")?,
        k_v: get_matrix(d, "k_v")?,
        p0: get_vector(d, "p0")?,
        d_v: get_matrix(d, "d_v")?,
        a: get_f64(d, "a")?,
        h: get_matrix(d, "h")?,
        g_p: get_vector(d, "g_p")?,
        g_i: get_vector(d, "g_i")?,
        g_d: get_vector(d, "g_d")?,
        derivative_cutoff_hz: get_f64(d, "derivative_cutoff_hz")?,
        flow_limit_ml_s: get_f64(d, "flow_limit_ml_s")?,
        volume_min_ml: get_f64(d, "volume_min_ml")?,
        volume_max_ml: get_f64(d, "volume_max_ml")?,
        pressure_max_kpa: get_f64(d, "pressure_max_kpa")?,
        pressure_min_kpa: get_f64(d, "pressure_min_kpa")?,
        volume_gain_per_s: get_f64(d, "volume_gain_per_s")?,
        stale_limit_ticks: get_u32(d, "stale_limit_ticks")?,
        overrun_fault_streak: get_u32(d, "overrun_fault_streak")?,
        telemetry_capacity: get_u32(d, "telemetry_capacity")? as usize,
        spin_us: get_u32(d, "spin_us")?,
    })
}

pub(crate) fn config_keys() -> [&'static str; 21] {
    [
        "rate_hz",
        "ema_cutoff_hz",
        "k_v",
        "p0",
        "d_v",
        "a",
        "h",
        "g_p",
        "g_i",
        "g_d",
        "derivative_cutoff_hz",
        "flow_limit_ml_s",
        "volume_min_ml",
        "volume_max_ml",
        "pressure_max_kpa",
        "pressure_min_kpa",
        "volume_gain_per_s",
        "stale_limit_ticks",
        "overrun_fault_streak",
        "telemetry_capacity",
        "spin_us",
    ]
}

pub(crate) fn matrix_to_list<'py>(
    py: Python<'py>,
    m: &DMatrix<f64>,
) -> PyResult<Bound<'py, PyList>> {
    let rows: Vec<Vec<f64>> = m.row_iter().map(|r| r.iter().copied().collect()).collect();
    PyList::new(py, rows)
}

pub(crate) fn config_to_dict<'py>(
    py: Python<'py>,
    c: &ControllerConfig,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("rate_hz", c.rate_hz)?;
    d.set_item("ema_cutoff_hz", c.ema_cutoff_hz)?;
    d.set_item("k_v", matrix_to_list(py, &c.k_v)?)?;
    d.set_item("p0", c.p0.as_slice())?;
    d.set_item("d_v", matrix_to_list(py, &c.d_v)?)?;
    d.set_item("a", c.a)?;
    d.set_item("h", matrix_to_list(py, &c.h)?)?;
    d.set_item("g_p", c.g_p.as_slice())?;
    d.set_item("g_i", c.g_i.as_slice())?;
    d.set_item("g_d", c.g_d.as_slice())?;
    d.set_item("derivative_cutoff_hz", c.derivative_cutoff_hz)?;
    d.set_item("flow_limit_ml_s", c.flow_limit_ml_s)?;
    d.set_item("volume_min_ml", c.volume_min_ml)?;
    d.set_item("volume_max_ml", c.volume_max_ml)?;
    d.set_item("pressure_max_kpa", c.pressure_max_kpa)?;
    d.set_item("pressure_min_kpa", c.pressure_min_kpa)?;
    d.set_item("volume_gain_per_s", c.volume_gain_per_s)?;
    d.set_item("stale_limit_ticks", c.stale_limit_ticks)?;
    d.set_item("overrun_fault_streak", c.overrun_fault_streak)?;
    d.set_item("telemetry_capacity", c.telemetry_capacity)?;
    d.set_item("spin_us", c.spin_us)?;
    Ok(d)
}

/// The paper's configuration for "sfa" or "see", as a dict of fields.
#[pyfunction]
pub(crate) fn paper_config<'py>(py: Python<'py>, robot: &str) -> PyResult<Bound<'py, PyDict>> {
    let cfg = match robot {
        "sfa" => ControllerConfig::sfa_paper(),
        "see" => ControllerConfig::see_paper(),
        other => {
            return Err(field_error(
                py,
                "robot",
                format!("must be 'sfa' or 'see'; got {other:?}"),
            ))
        }
    };
    config_to_dict(py, &cfg)
}

/// Check a configuration dict; raises ConfigError naming the first field that breaks a rule.
#[pyfunction]
pub(crate) fn validate_config(py: Python<'_>, cfg: &Bound<'_, PyDict>) -> PyResult<()> {
    config_from_dict(cfg)?
        .validate()
        .map_err(|e| config_error(py, &e))
}
