//! Bring-up on a `SerialPlant` (`sfa_core::plant::serial`, its `bringup.rs`): ZERO, SET_VALVE
//! and `drive`, each without the GIL. The plant is taken out of its slot for the call and put
//! back after it, whatever happened.

use pyo3::prelude::*;
use pyo3::types::PyDict;

use sfa_core::plant::serial::{DriveEnd, DriveLimits, SerialPlant as CoreSerialPlant, Until};
use sfa_core::plant::MAX_CHANNELS;

use crate::args::int_arg;
use crate::errors::{field_error, to_py};
use crate::plants::PySerialPlant;
use crate::signal_checker;

pub(crate) fn capabilities(plant: &CoreSerialPlant) -> PyResult<(u16, u16)> {
    let caps = plant.hello().caps.unwrap_or_default();
    Ok((caps.supported, caps.enabled))
}

/// Run `f` on the plant without the GIL, then put the plant back.
fn without_gil<R: Send>(
    py: Python<'_>,
    me: &PySerialPlant,
    f: impl FnOnce(&mut CoreSerialPlant) -> R + Send,
) -> PyResult<R> {
    let mut plant = me.take_single(py)?;
    let (plant, out) = py.detach(move || {
        let out = f(&mut plant);
        (plant, out)
    });
    me.restore_single(py, plant);
    Ok(out)
}

pub(crate) fn zero(py: Python<'_>, me: &PySerialPlant) -> PyResult<()> {
    without_gil(py, me, |p| p.zero())?.map_err(|e| to_py(py, e))
}

pub(crate) fn set_valve(
    py: Python<'_>,
    me: &PySerialPlant,
    mask: &Bound<'_, PyAny>,
) -> PyResult<()> {
    let mask: u16 = int_arg(mask, "open_mask")?;
    without_gil(py, me, move |p| p.set_valve(mask))?.map_err(|e| to_py(py, e))
}

pub(crate) fn drive<'py>(
    py: Python<'py>,
    me: &PySerialPlant,
    flow_ml_s: Vec<f64>,
    until: &str,
    timeout_s: f64,
    volume_ml: Option<Vec<f64>>,
    limits: DriveLimits,
) -> PyResult<Bound<'py, PyDict>> {
    let until = match (until, volume_ml) {
        ("home", None) => Until::AtHome,
        ("elapsed", None) => Until::Elapsed,
        ("volume", Some(v)) => {
            if v.len() != flow_ml_s.len() || v.len() > MAX_CHANNELS {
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
    };
    let mut signal = None;
    let record = without_gil(py, me, |p| {
        let mut keep_going = signal_checker(&mut signal);
        p.drive(&flow_ml_s, until, timeout_s, limits, &mut keep_going)
    })?
    .map_err(|e| to_py(py, e))?;
    // A signal whose handler raised (Ctrl-C's KeyboardInterrupt, the CLI's SIGTERM) ended the
    // run with the pumps already stopped: the caller gets that exception itself, so it can tell
    // SIGINT from SIGTERM. A run that ended otherwise returns its record.
    if let Some(raised) = signal {
        return Err(raised);
    }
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
