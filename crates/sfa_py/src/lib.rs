//! softforce._core: the thin pyo3 layer over sfa_core, with no control logic.
//!
//! It converts types, maps core errors to Python exceptions and releases the GIL around every
//! wait (`Python::detach`), checking for signals so Ctrl-C stops a long run.

// One module per thing it exposes: `errors` (the exception hierarchy), `gil` (locks and
// signal checks around the GIL), `args` (integer arguments, checked in one place), `config`
// (config dicts), `plants` (SimPlant, SerialPlant), `python_plant` (PythonPlant: a user's
// model in the loop), `bringup` (its procedures' arguments and
// records), `emulator` (Emulator), `control_loop` (Loop), `recorder` (Recorder), `live`
// (LiveServer), `netft` (NetFT).

use pyo3::prelude::*;

mod args;
mod bringup;
mod config;
mod control_loop;
mod emulator;
mod errors;
mod gil;
mod live;
mod netft;
mod plants;
mod python_plant;
mod recorder;

use config::{config_fields, h_from_geometry, paper_config, validate_config};
use control_loop::{fault_names, flag_names, mode_names, telemetry_fields, PyLoop};
use emulator::PyEmulator;
use errors::{
    ConfigError, ControllerError, RealtimeError, RecordingError, SensorError, SerialError,
    SoftforceError, StoppedError,
};
use plants::{PySerialPlant, PySimPlant};

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("SoftforceError", py.get_type::<SoftforceError>())?;
    m.add("ConfigError", py.get_type::<ConfigError>())?;
    m.add("ControllerError", py.get_type::<ControllerError>())?;
    m.add("RealtimeError", py.get_type::<RealtimeError>())?;
    m.add("StoppedError", py.get_type::<StoppedError>())?;
    m.add("FAULTS", fault_names())?;
    m.add("FAULT_AUTHORITY", control_loop::fault_authority())?;
    m.add_function(wrap_pyfunction!(control_loop::may_step_past, m)?)?;
    m.add("WATCHDOG_MAX_MS", sfa_core::plant::serial::WATCHDOG_MAX_MS)?;
    m.add(
        "LINK_TIMEOUT_MAX_MS",
        sfa_core::plant::serial::LINK_TIMEOUT_MAX_MS,
    )?;
    m.add("FLAGS", flag_names())?;
    m.add("CAPABILITY_BITS", capability_bits())?;
    m.add("DEVICE_FLAG_BITS", device_flag_bits())?;
    m.add("MODES", mode_names())?;
    m.add("TELEMETRY_FIELDS", telemetry_fields())?;
    m.add("PROTOBUF_FIXED_POINT", protobuf_fixed_point())?;
    m.add(
        "RECORD_ENCODINGS",
        sfa_core::record::Encoding::NAMES.to_vec(),
    )?;
    m.add(
        "RECORD_COMPRESSIONS",
        sfa_core::record::Compression::NAMES.to_vec(),
    )?;
    m.add("CONFIG_FIELDS", config_fields())?;
    m.add("SerialError", py.get_type::<SerialError>())?;
    m.add("RecordingError", py.get_type::<RecordingError>())?;
    m.add_class::<recorder::PyRecorder>()?;
    m.add_class::<live::PyLiveServer>()?;
    m.add_class::<PySimPlant>()?;
    m.add_class::<python_plant::PyPythonPlant>()?;
    m.add_class::<PyLoop>()?;
    m.add_class::<PySerialPlant>()?;
    m.add_class::<PyEmulator>()?;
    m.add("SensorError", py.get_type::<SensorError>())?;
    m.add_class::<netft::PyNetFT>()?;
    m.add_function(wrap_pyfunction!(paper_config, m)?)?;
    m.add_function(wrap_pyfunction!(plants::probe_port, m)?)?;
    m.add_function(wrap_pyfunction!(validate_config, m)?)?;
    m.add_function(wrap_pyfunction!(h_from_geometry, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}

/// The fixed-point fields of the protobuf encoding (sfa_core's `record::proto::PROTO_FIELDS`):
/// (record field, message field, integer unit, counts per record unit). What this build
/// writes; a file's own `protobuf_fixed_point` metadata is what reading it uses.
fn protobuf_fixed_point() -> Vec<(&'static str, &'static str, &'static str, f64)> {
    use sfa_core::record::proto::PROTO_FIELDS;
    PROTO_FIELDS
        .iter()
        .filter_map(|p| {
            p.scale()
                .map(|(unit, per_unit, _)| (p.field, p.name, unit, per_unit))
        })
        .collect()
}

/// The protocol's capability bits by name (sfa_proto::capability): the bring-up reads them.
fn capability_bits() -> Vec<(&'static str, u32)> {
    use sfa_proto::capability as c;
    [
        ("HOST_CLOCKED", c::HOST_CLOCKED),
        ("RESERVOIR_VALVE", c::RESERVOIR_VALVE),
        ("HOME_SWITCH", c::HOME_SWITCH),
    ]
    .map(|(name, bit)| (name, u32::from(bit)))
    .to_vec()
}

/// The SAMPLE status and fault bits by name (sfa_proto::device_flags).
fn device_flag_bits() -> Vec<(&'static str, u32)> {
    use sfa_proto::device_flags as d;
    vec![
        ("VOLUME_LIMIT", d::VOLUME_LIMIT),
        ("STALL", d::STALL),
        ("LIMIT_SWITCH", d::LIMIT_SWITCH),
        ("OVER_PRESSURE", d::OVER_PRESSURE),
        ("WATCHDOG", d::WATCHDOG),
        ("AT_HOME", d::AT_HOME),
        ("VALVE_OPEN", d::VALVE_OPEN),
    ]
}
