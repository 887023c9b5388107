//! The errors of a serial link: a `CoreError::Serial` naming its port, and its reason alone.

use crate::error::CoreError;

/// A serial error on `port`.
pub(super) fn serial_error(port: &str, reason: impl Into<String>) -> CoreError {
    CoreError::Serial {
        port: port.to_string(),
        reason: reason.into(),
    }
}

/// The reason of a handshake error, without the port (the caller names it once).
pub(super) fn reason_of(e: CoreError) -> String {
    match e {
        CoreError::Serial { reason, .. } => reason,
        other => other.to_string(),
    }
}
