//! The exception hierarchy, and core errors mapped to it (`to_py`, `config_error`).

use pyo3::create_exception;
use pyo3::exceptions::{PyException, PyValueError};
use pyo3::prelude::*;

use sfa_core::{ConfigError as CoreConfigError, CoreError};

// Each class is named in the module Python imports it from (`softforce._core.ConfigError`, not
// `_core.ConfigError`), so pickle finds it again: a sweep's worker process sends its errors
// back through a pipe.

create_exception!(
    softforce._core,
    SoftforceError,
    PyException,
    "Base of every softforce error."
);
create_exception!(
    softforce._core,
    ConfigError,
    PyValueError,
    "A configuration value or argument broke a rule. `.field` names it, `.rule` says the rule."
);
create_exception!(
    softforce._core,
    ControllerError,
    SoftforceError,
    "The controller cannot do what was asked (not running, queue full, no simulator...)."
);
create_exception!(
    softforce._core,
    StoppedError,
    ControllerError,
    "run_for ended early because stop() was called (from another thread or a signal handler)."
);
create_exception!(
    softforce._core,
    RealtimeError,
    ControllerError,
    "Real-time scheduling was required (require_realtime=True) but not granted."
);
create_exception!(
    softforce._core,
    SerialError,
    SoftforceError,
    "The serial link to the pump controller failed to open or handshake."
);

create_exception!(
    softforce._core,
    RecordingError,
    SoftforceError,
    "A recording could not be started or written (the path and the OS's reason in the message)."
);

create_exception!(
    softforce._core,
    SensorError,
    SoftforceError,
    "The reference force/torque sensor could not be reached (bind failed, no data at start)."
);

pub(crate) fn config_error(py: Python<'_>, e: &CoreConfigError) -> PyErr {
    let err = ConfigError::new_err(e.to_string());
    let value = err.value(py);
    let _ = value.setattr("field", &e.field);
    let _ = value.setattr("rule", &e.rule);
    err
}

pub(crate) fn to_py(py: Python<'_>, e: CoreError) -> PyErr {
    match e {
        CoreError::Config(c) => config_error(py, &c),
        CoreError::RealtimeDenied(_) => RealtimeError::new_err(e.to_string()),
        CoreError::Serial { .. } => SerialError::new_err(e.to_string()),
        CoreError::Stopped => StoppedError::new_err(e.to_string()),
        CoreError::Record { .. } => RecordingError::new_err(e.to_string()),
        CoreError::Sensor { .. } => SensorError::new_err(e.to_string()),
        other => ControllerError::new_err(other.to_string()),
    }
}

pub(crate) fn field_error(py: Python<'_>, field: &str, rule: impl Into<String>) -> PyErr {
    config_error(py, &CoreConfigError::new(field, rule))
}
