//! Errors of the core. The binding maps each variant to a Python exception
//! (`ConfigError` and `ParameterError` to `ValueError` subclasses).

use thiserror::Error;

/// A configuration or parameter value broke a rule. `field` names the field exactly
/// as the user spells it (`k_v`, `rate_hz`, `pump_lag_s`); `rule` says what it must satisfy.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{field}: {rule}")]
pub struct ConfigError {
    pub field: String,
    pub rule: String,
}

impl ConfigError {
    pub fn new(field: impl Into<String>, rule: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            rule: rule.into(),
        }
    }
}

/// Everything else the core can refuse or fail at.
#[derive(Debug, Error)]
pub enum CoreError {
    #[error("invalid configuration: {0}")]
    Config(#[from] ConfigError),
    #[error("the controller is not running (call start() first, or it was stopped)")]
    NotRunning,
    #[error("the controller was stopped (stop() from another thread) before the run ended")]
    Stopped,
    #[error("the loop thread died (fault internal_error): {message}")]
    LoopDied { message: String },
    #[error("the controller was already started; a Controller runs once")]
    AlreadyStarted,
    #[error("the command queue is full ({capacity} commands); the loop is not draining it")]
    CommandQueueFull { capacity: usize },
    #[error("the plant has no simulated environment (real hardware)")]
    NotSimulated,
    #[error("the loop thread could not be started: {0}")]
    Thread(String),
    #[error("real-time scheduling was required but not granted: {0}")]
    RealtimeDenied(String),
    #[error("serial port {port}: {reason}")]
    Serial { port: String, reason: String },
    #[error("a recording is already running on this controller; stop it first")]
    RecordingBusy,
    #[error("recording {path}: {reason}")]
    Record { path: String, reason: String },
    #[error("timed out after {timeout_ms} ms waiting for {what}")]
    Timeout { what: String, timeout_ms: u64 },
    #[error(
        "estop() was called while clear_fault() ran: the e-stop stays latched and the pumps \
         stay stopped; call clear_fault() again once whoever pressed it is done"
    )]
    EstopDuringClear,
    #[error("force/torque sensor {address}: {reason}")]
    Sensor { address: String, reason: String },
    #[error(
        "{what} refused: the volume counters are untrusted since {reason}; home the pumps \
         (softforce bringup home, then open a new SerialPlant) or zero them where they are \
         (Controller.zero_volumes(), in idle) first; flow mode and idle stay allowed"
    )]
    VolumesUntrusted { what: &'static str, reason: String },
    #[error("zero_volumes refused: {0}")]
    ZeroRefused(String),
}
