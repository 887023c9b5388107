//! Configuration dicts to and from `ControllerConfig`, the paper configs and validation.

use nalgebra::{DMatrix, DVector};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use sfa_core::control::config::{FieldValue, ValueKind};
use sfa_core::control::{geometry, ControllerConfig};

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

/// A configuration from a dict holding every field of `ControllerConfig::FIELDS` and no other.
pub(crate) fn config_from_dict(d: &Bound<'_, PyDict>) -> PyResult<ControllerConfig> {
    let py = d.py();
    let known = || ControllerConfig::FIELDS.iter().map(|f| f.name);
    for key in d.keys() {
        let key: String = key.extract()?;
        if !known().any(|name| name == key) {
            return Err(field_error(
                py,
                &key,
                format!(
                    "unknown configuration field; known: {}",
                    known().collect::<Vec<_>>().join(", ")
                ),
            ));
        }
    }
    // Every field is set below (a missing one is an error): the base only gives the struct.
    let mut cfg = ControllerConfig::sfa_paper();
    for field in ControllerConfig::FIELDS {
        let name = field.name;
        let value = match field.kind {
            ValueKind::Scalar => FieldValue::Scalar(get_f64(d, name)?),
            ValueKind::Int => FieldValue::Int(u64::from(get_u32(d, name)?)),
            ValueKind::Vector(_) => FieldValue::Vector(get_vector(d, name)?),
            ValueKind::Matrix(..) => FieldValue::Matrix(get_matrix(d, name)?),
            ValueKind::Choice(names) => {
                FieldValue::Name(get_item(d, name)?.extract::<String>().map_err(|_| {
                    field_error(py, name, format!("must be one of {}", names.join(", ")))
                })?)
            }
        };
        cfg.set(name, value).map_err(|e| config_error(py, &e))?;
    }
    Ok(cfg)
}

pub(crate) fn matrix_to_list<'py>(
    py: Python<'py>,
    m: &DMatrix<f64>,
) -> PyResult<Bound<'py, PyList>> {
    let rows: Vec<Vec<f64>> = m.row_iter().map(|r| r.iter().copied().collect()).collect();
    PyList::new(py, rows)
}

/// Every field of `ControllerConfig::FIELDS` as a plain Python value (lists for arrays).
pub(crate) fn config_to_dict<'py>(
    py: Python<'py>,
    c: &ControllerConfig,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for field in ControllerConfig::FIELDS {
        match c.get(field.name).expect("every name in FIELDS has a value") {
            FieldValue::Scalar(x) => d.set_item(field.name, x)?,
            FieldValue::Int(i) => d.set_item(field.name, i)?,
            FieldValue::Vector(v) => d.set_item(field.name, v.as_slice())?,
            FieldValue::Matrix(m) => d.set_item(field.name, matrix_to_list(py, &m)?)?,
            FieldValue::Name(s) => d.set_item(field.name, s)?,
        }
    }
    Ok(d)
}

/// Every configuration field as (name, kind, shape, unit, description), from the one table in
/// sfa_core; kind "scalar" | "int" | "vector" | "matrix" | "choice", shape e.g. "n" or
/// "m x n" (for a choice, its names: "paper|compensated").
pub(crate) fn config_fields() -> Vec<(&'static str, &'static str, String, &'static str, String)> {
    ControllerConfig::FIELDS
        .iter()
        .map(|f| (f.name, f.kind.name(), f.kind.shape(), f.unit, f.summary()))
        .collect()
}

/// The paper's configuration for "sfa" or "see", as a dict of fields.
#[pyfunction]
pub(crate) fn paper_config<'py>(py: Python<'py>, robot: &str) -> PyResult<Bound<'py, PyDict>> {
    let cfg = ControllerConfig::paper(robot).map_err(|e| config_error(py, &e))?;
    config_to_dict(py, &cfg)
}

/// Check a configuration dict; raises ConfigError naming the first field that breaks a rule.
#[pyfunction]
pub(crate) fn validate_config(py: Python<'_>, cfg: &Bound<'_, PyDict>) -> PyResult<()> {
    config_from_dict(cfg)?
        .validate()
        .map_err(|e| config_error(py, &e))
}

/// H (m x n, as rows) from the actuator axes: column i is the unit axis of actuator i at
/// `azimuth_deg[i]` about z, inclined `incline_deg[i]` from z (one value applies to all),
/// restricted to the rows of `axes` ("xyz" for the SEE, "z" for the single SFA).
#[pyfunction]
pub(crate) fn h_from_geometry<'py>(
    py: Python<'py>,
    azimuth_deg: Vec<f64>,
    incline_deg: Vec<f64>,
    axes: &str,
) -> PyResult<Bound<'py, PyList>> {
    let h = geometry::h_from_geometry(&azimuth_deg, &incline_deg, axes)
        .map_err(|e| config_error(py, &e))?;
    matrix_to_list(py, &h)
}
