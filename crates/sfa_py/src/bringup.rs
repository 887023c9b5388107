//! Bring-up on a `SerialPlant` (`sfa_core::plant::serial`, its `bringup.rs`): the arguments
//! of ZERO, SET_VALVE and `drive` checked, and a drive's record as a dict. `PySerialPlant` runs
//! each call without the GIL (`plants.rs`); this file does not know it.

use pyo3::prelude::*;
use pyo3::types::PyDict;

use sfa_core::plant::serial::{
    DriveEnd, DriveLimits, DriveRecord, SerialPlant as CoreSerialPlant, Until,
};
use sfa_core::plant::MAX_CHANNELS;
use sfa_core::CoreError;

use crate::args::int_arg;
use crate::errors::field_error;
use crate::gil::signal_checker;

/// (supported, enabled) capability bits of the session.
pub(crate) fn capabilities(plant: &CoreSerialPlant) -> (u16, u16) {
    let caps = plant.hello().caps.unwrap_or_default();
    (caps.supported, caps.enabled)
}

/// SET_VALVE's `open_mask`, checked (bit i opens channel i).
pub(crate) fn valve_mask(mask: &Bound<'_, PyAny>) -> PyResult<u16> {
    int_arg(mask, "open_mask")
}

/// `until` ("home", "volume" to `volume_ml`, "elapsed") as the core's stop condition for a
/// drive of `channels` channels; the error names the argument.
pub(crate) fn until(
    py: Python<'_>,
    until: &str,
    volume_ml: Option<Vec<f64>>,
    channels: usize,
) -> PyResult<Until> {
    Ok(match (until, volume_ml) {
        ("home", None) => Until::AtHome,
        ("elapsed", None) => Until::Elapsed,
        ("volume", Some(v)) => {
            if v.len() != channels || v.len() > MAX_CHANNELS {
                return Err(field_error(py, "volume_ml", "needs one value per channel"));
            }
            let mut t = [0.0; MAX_CHANNELS];
            t[..v.len()].copy_from_slice(&v);
            Until::Volume(t)
        }
        ("volume", None) => {
            return Err(field_error(
                py,
                "volume_ml",
                "is needed with until='volume'",
            ))
        }
        ("home" | "elapsed", Some(_)) => {
            return Err(field_error(py, "volume_ml", "is only for until='volume'"))
        }
        (other, _) => {
            return Err(field_error(
                py,
                "until",
                format!("must be 'home', 'volume' or 'elapsed'; got {other:?}"),
            ))
        }
    })
}

/// The drive, on a thread without the GIL, polling for Python signals: its result, and the
/// exception a signal's handler raised (Ctrl-C's KeyboardInterrupt, the CLI's SIGTERM), which
/// ended the drive with the pumps already stopped.
pub(crate) fn drive_checking_signals(
    plant: &mut CoreSerialPlant,
    flow_ml_s: &[f64],
    until: Until,
    timeout_s: f64,
    limits: DriveLimits,
) -> (Result<DriveRecord, CoreError>, Option<PyErr>) {
    let mut signal = None;
    let mut keep_going = signal_checker(&mut signal);
    let result = plant.drive(flow_ml_s, until, timeout_s, limits, &mut keep_going);
    drop(keep_going);
    (result, signal)
}

/// A drive's samples and how it ended, as the dict Python's bring-up reads.
pub(crate) fn record_dict(
    py: Python<'_>,
    record: DriveRecord,
    timeout_s: f64,
) -> PyResult<Bound<'_, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("channels", record.channels)?;
    d.set_item("time_s", record.time_s)?;
    d.set_item("pressure_kpa", record.pressure_kpa)?;
    d.set_item("volume_ml", record.volume_ml)?;
    d.set_item("device_flags", record.device_flags)?;
    let (end, reason) = match record.end {
        DriveEnd::Done => ("done", String::new()),
        DriveEnd::Timeout => ("timeout", format!("not done within {timeout_s} s")),
        DriveEnd::Fault(why) => ("fault", why),
        DriveEnd::Estop => ("estop", "e-stopped (estop() on the plant)".to_string()),
        // Only a signal stops a drive this way, and its exception was raised above: kept for
        // a keep_going that returns false without one.
        DriveEnd::Interrupted => ("interrupted", "interrupted".to_string()),
    };
    d.set_item("end", end)?;
    d.set_item("reason", reason)?;
    Ok(d)
}
