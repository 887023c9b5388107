//! softforce._core: the thin pyo3 layer over sfa_core.
//!
//! It converts types, maps core errors to Python exceptions and releases the GIL around every
//! wait (`Python::detach`), checking for signals so Ctrl-C stops a long run. No control logic
//! lives here.

use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;

use serialport::SerialPort;

use nalgebra::{DMatrix, DVector};
use numpy::{PyArray1, PyArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::{PyException, PyValueError};
use pyo3::prelude::*;
use pyo3::sync::MutexExt;
use pyo3::types::{PyDict, PyList};

use sfa_core::control::ControllerConfig;
use sfa_core::plant::serial::{SerialOptions, SerialPlant as CoreSerialPlant};
use sfa_core::plant::{Plant, SimCommand};
use sfa_core::runtime::histogram::Summary;
use sfa_core::runtime::sched::RealtimeOptions;
use sfa_core::runtime::telemetry::FieldKind;
use sfa_core::runtime::{check_config, ClockKind, Command, LoopHandle};
use sfa_core::{ConfigError as CoreConfigError, CoreError, Fault};
use sfa_sim::emulator::{
    Bench, Emulator as CoreEmulator, EmulatorControl, EmulatorOptions, EmulatorStats,
};
use sfa_sim::rng::Rng;
use sfa_sim::robot::{SimParams, SimPlant as CoreSimPlant};

create_exception!(
    _core,
    SoftforceError,
    PyException,
    "Base of every softforce error."
);
create_exception!(
    _core,
    ConfigError,
    PyValueError,
    "A configuration value or argument broke a rule. `.field` names it, `.rule` says the rule."
);
create_exception!(
    _core,
    ControllerError,
    SoftforceError,
    "The controller cannot do what was asked (not running, queue full, no simulator...)."
);
create_exception!(
    _core,
    StoppedError,
    ControllerError,
    "run_for ended early because stop() was called (from another thread or a signal handler)."
);
create_exception!(
    _core,
    RealtimeError,
    ControllerError,
    "Real-time scheduling was required (require_realtime=True) but not granted."
);
create_exception!(
    _core,
    SerialError,
    SoftforceError,
    "The serial link to the pump controller failed to open or handshake."
);

fn config_error(py: Python<'_>, e: &CoreConfigError) -> PyErr {
    let err = ConfigError::new_err(e.to_string());
    let value = err.value(py);
    let _ = value.setattr("field", &e.field);
    let _ = value.setattr("rule", &e.rule);
    err
}

fn to_py(py: Python<'_>, e: CoreError) -> PyErr {
    match e {
        CoreError::Config(c) => config_error(py, &c),
        CoreError::RealtimeDenied(_) => RealtimeError::new_err(e.to_string()),
        CoreError::Serial { .. } => SerialError::new_err(e.to_string()),
        CoreError::Stopped => StoppedError::new_err(e.to_string()),
        other => ControllerError::new_err(other.to_string()),
    }
}

fn field_error(py: Python<'_>, field: &str, rule: impl Into<String>) -> PyErr {
    config_error(py, &CoreConfigError::new(field, rule))
}

// ---------------------------------------------------------------- config conversion

fn get_item<'py>(d: &Bound<'py, PyDict>, key: &str) -> PyResult<Bound<'py, PyAny>> {
    d.get_item(key)?
        .ok_or_else(|| field_error(d.py(), key, "is missing from the configuration"))
}

fn get_f64(d: &Bound<'_, PyDict>, key: &str) -> PyResult<f64> {
    get_item(d, key)?
        .extract::<f64>()
        .map_err(|_| field_error(d.py(), key, "must be a number"))
}

fn get_u32(d: &Bound<'_, PyDict>, key: &str) -> PyResult<u32> {
    get_item(d, key)?
        .extract::<u32>()
        .map_err(|_| field_error(d.py(), key, "must be a whole number >= 0"))
}

fn get_vector(d: &Bound<'_, PyDict>, key: &str) -> PyResult<DVector<f64>> {
    let v: Vec<f64> = get_item(d, key)?
        .extract()
        .map_err(|_| field_error(d.py(), key, "must be a 1-D sequence of numbers"))?;
    Ok(DVector::from_vec(v))
}

fn get_matrix(d: &Bound<'_, PyDict>, key: &str) -> PyResult<DMatrix<f64>> {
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

fn config_from_dict(d: &Bound<'_, PyDict>) -> PyResult<ControllerConfig> {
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

fn config_keys() -> [&'static str; 21] {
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

fn matrix_to_list<'py>(py: Python<'py>, m: &DMatrix<f64>) -> PyResult<Bound<'py, PyList>> {
    let rows: Vec<Vec<f64>> = m.row_iter().map(|r| r.iter().copied().collect()).collect();
    PyList::new(py, rows)
}

fn config_to_dict<'py>(py: Python<'py>, c: &ControllerConfig) -> PyResult<Bound<'py, PyDict>> {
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
fn paper_config<'py>(py: Python<'py>, robot: &str) -> PyResult<Bound<'py, PyDict>> {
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
fn validate_config(py: Python<'_>, cfg: &Bound<'_, PyDict>) -> PyResult<()> {
    config_from_dict(cfg)?
        .validate()
        .map_err(|e| config_error(py, &e))
}

// ---------------------------------------------------------------- simulated plant

/// A simulated robot. Consumed by the Controller that drives it.
#[pyclass(module = "softforce._core", name = "SimPlant")]
struct PySimPlant {
    kind: String,
    seed: u64,
    params: SimParams,
    plant: Mutex<Option<CoreSimPlant>>,
}

fn params_for(py: Python<'_>, kind: &str) -> PyResult<SimParams> {
    match kind {
        "sfa" => Ok(SimParams::sfa()),
        "see" => Ok(SimParams::see()),
        other => Err(field_error(
            py,
            "kind",
            format!("must be 'sfa' or 'see'; got {other:?}"),
        )),
    }
}

#[pymethods]
impl PySimPlant {
    /// kind: "sfa" | "see"; variation: draw every physical parameter uniformly within
    /// +/- variation of its default (seeded); overrides: parameter name -> value(s).
    #[new]
    #[pyo3(signature = (kind, seed=0, variation=0.0, overrides=None))]
    fn new(
        py: Python<'_>,
        kind: &str,
        seed: u64,
        variation: f64,
        overrides: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<Self> {
        let mut params = params_for(py, kind)?;
        if !(variation.is_finite() && (0.0..1.0).contains(&variation)) {
            return Err(field_error(
                py,
                "variation",
                format!("must be in [0, 1); got {variation}"),
            ));
        }
        if variation > 0.0 {
            // A separate stream from the plant's noise, so variation does not shift the noise.
            let mut rng = Rng::new(seed ^ 0x005E_ED0F_5A11);
            params.vary(&mut rng, variation);
        }
        if let Some(overrides) = overrides {
            for (name, value) in overrides.iter() {
                let name: String = name.extract()?;
                let values: Vec<f64> = match value.extract::<f64>() {
                    Ok(x) => vec![x],
                    Err(_) => value.extract().map_err(|_| {
                        field_error(py, &name, "must be a number or a sequence of numbers")
                    })?,
                };
                params
                    .set(&name, &values)
                    .map_err(|e| config_error(py, &e))?;
            }
        }
        let plant = CoreSimPlant::new(params.clone(), seed).map_err(|e| config_error(py, &e))?;
        Ok(Self {
            kind: kind.to_string(),
            seed,
            params,
            plant: Mutex::new(Some(plant)),
        })
    }

    #[getter]
    fn kind(&self) -> &str {
        &self.kind
    }

    #[getter]
    fn seed(&self) -> u64 {
        self.seed
    }

    /// Number of actuators (pump channels).
    #[getter]
    fn channels(&self) -> usize {
        self.params.n()
    }

    /// True while no Controller has taken this plant.
    #[getter]
    fn available(&self, py: Python<'_>) -> bool {
        guard(py, &self.plant).is_some()
    }

    /// Every parameter with its value(s).
    fn params<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for name in SimParams::names() {
            if let Some(v) = self.params.get(name) {
                if v.len() == 1 {
                    d.set_item(*name, v[0])?;
                } else {
                    d.set_item(*name, v)?;
                }
            }
        }
        Ok(d)
    }

    /// The linear model this plant implies (k_v, p0, a, a_per_actuator, h, d_v), computed from
    /// the plant's own physics at `volume_ml` (default 3.0 ml per actuator).
    #[pyo3(signature = (volume_ml=None))]
    fn linearised<'py>(
        &self,
        py: Python<'py>,
        volume_ml: Option<Vec<f64>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let plant =
            CoreSimPlant::new(self.params.clone(), self.seed).map_err(|e| config_error(py, &e))?;
        let lin = match volume_ml {
            Some(v) => {
                if v.len() != plant.channels() {
                    return Err(field_error(
                        py,
                        "volume_ml",
                        format!("needs {} values; got {}", plant.channels(), v.len()),
                    ));
                }
                plant.linearised_at(&v).map_err(|e| config_error(py, &e))?
            }
            None => plant.linearised(),
        };
        let d = PyDict::new(py);
        d.set_item("k_v", matrix_to_list(py, &lin.k_v)?)?;
        d.set_item("p0", lin.p0.as_slice())?;
        d.set_item("a", lin.a)?;
        d.set_item("a_per_actuator", lin.a_per_actuator.as_slice())?;
        d.set_item("h", matrix_to_list(py, &lin.h)?)?;
        d.set_item("d_v", matrix_to_list(py, &lin.d_v)?)?;
        Ok(d)
    }

    /// Names of every parameter that can be overridden.
    #[staticmethod]
    fn param_names() -> Vec<&'static str> {
        SimParams::names().to_vec()
    }
}

impl PySimPlant {
    fn take(&self, py: Python<'_>) -> PyResult<Box<dyn Plant>> {
        take_plant(
            py,
            &self.plant,
            "this SimPlant already drives a Controller; make a new SimPlant",
        )
    }
}

/// Lock a mutex of the binding without holding the GIL while waiting for it (pyo3's
/// `lock_py_attached`), so no lock can deadlock against the interpreter. A poisoned lock still
/// holds consistent data here (each critical section is a plain move or copy).
fn guard<'a, T>(py: Python<'_>, m: &'a Mutex<T>) -> MutexGuard<'a, T> {
    m.lock_py_attached(py).unwrap_or_else(|e| e.into_inner())
}

/// Move the plant out of its Python wrapper (a plant drives one Controller or Emulator).
fn take_plant<P: Plant + 'static>(
    py: Python<'_>,
    slot: &Mutex<Option<P>>,
    already_taken: &str,
) -> PyResult<Box<dyn Plant>> {
    guard(py, slot)
        .take()
        .map(|p| Box::new(p) as Box<dyn Plant>)
        .ok_or_else(|| ControllerError::new_err(already_taken.to_string()))
}

// ---------------------------------------------------------------- serial pumps

/// Pump controller on a serial port, speaking the protocol of docs/protocol.md. Opening it
/// performs the HELLO handshake and sets the device watchdog. Consumed by one Controller.
#[pyclass(module = "softforce._core", name = "SerialPlant")]
struct PySerialPlant {
    port: String,
    channels: usize,
    plant: Mutex<Option<CoreSerialPlant>>,
}

#[pymethods]
impl PySerialPlant {
    #[new]
    #[pyo3(signature = (port, baudrate=115200, channels=3, watchdog_ms=100, link_timeout_periods=10))]
    fn new(
        py: Python<'_>,
        port: &str,
        baudrate: u32,
        channels: usize,
        watchdog_ms: u16,
        link_timeout_periods: u32,
    ) -> PyResult<Self> {
        let options = SerialOptions {
            watchdog_ms,
            link_timeout_periods,
            ..SerialOptions::default()
        };
        let port_name = port.to_string();
        let plant = py
            .detach(|| CoreSerialPlant::open(&port_name, baudrate, channels, options))
            .map_err(|e| to_py(py, e))?;
        Ok(Self {
            port: port.to_string(),
            channels,
            plant: Mutex::new(Some(plant)),
        })
    }

    #[getter]
    fn port(&self) -> &str {
        &self.port
    }

    #[getter]
    fn channels(&self) -> usize {
        self.channels
    }

    #[getter]
    fn available(&self, py: Python<'_>) -> bool {
        guard(py, &self.plant).is_some()
    }

    /// What the device said in its HELLO reply (None once a Controller has taken the plant).
    fn hello<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let slot = guard(py, &self.plant);
        let Some(plant) = slot.as_ref() else {
            return Ok(None);
        };
        let h = plant.hello();
        let d = PyDict::new(py);
        d.set_item("protocol_version", h.protocol_version)?;
        d.set_item("channels", h.channels)?;
        d.set_item("sample_rate_hz", h.sample_rate_hz)?;
        d.set_item("watchdog_ms", h.watchdog_ms)?;
        d.set_item("pressure_max_kpa", f64::from(h.pressure_max_hpa) / 10.0)?;
        d.set_item("volume_min_ml", f64::from(h.volume_min_nl) * 1e-6)?;
        d.set_item("volume_max_ml", f64::from(h.volume_max_nl) * 1e-6)?;
        d.set_item("flow_max_ml_s", f64::from(h.flow_max_ul_s) * 1e-3)?;
        Ok(Some(d))
    }
}

impl PySerialPlant {
    fn take(&self, py: Python<'_>) -> PyResult<Box<dyn Plant>> {
        take_plant(
            py,
            &self.plant,
            "this SerialPlant already drives a Controller; open the port again",
        )
    }
}

/// The simulated robot behind the serial protocol: a pump controller without pumps.
/// Serves on a port path, or on a fresh pseudo-terminal pair (`start_pty`).
#[pyclass(module = "softforce._core", name = "Emulator")]
struct PyEmulator {
    plant: Mutex<Option<Box<dyn Plant>>>,
    options: EmulatorOptions,
    /// Stop, reset and cut requests to the serving thread.
    control: Arc<EmulatorControl>,
    stats: Mutex<Option<Arc<EmulatorStats>>>,
    bench: Mutex<Option<Arc<Bench>>>,
    thread: Mutex<Option<JoinHandle<()>>>,
    path: Mutex<Option<String>>,
}

fn emulator_error(e: impl std::fmt::Display, port: &str) -> PyErr {
    SerialError::new_err(format!("serial port {port}: {e}"))
}

#[pymethods]
impl PyEmulator {
    /// `plant`: the SimPlant it serves (consumed). Device limits follow the config defaults:
    /// 0..volume_max_ml, flow 5 ml/s, pressure 800 kPa.
    #[new]
    #[pyo3(signature = (plant, sample_rate_hz=250, watchdog_ms=100, volume_max_ml=5.0,
                        pressure_max_kpa=800.0, corrupt_every_n_frames=0))]
    fn new(
        py: Python<'_>,
        plant: &Bound<'_, PySimPlant>,
        sample_rate_hz: u16,
        watchdog_ms: u16,
        volume_max_ml: f64,
        pressure_max_kpa: f64,
        corrupt_every_n_frames: u32,
    ) -> PyResult<Self> {
        let options = EmulatorOptions {
            sample_rate_hz,
            watchdog_ms,
            volume_max_ml,
            pressure_max_kpa,
            corrupt_every_n_frames,
            ..EmulatorOptions::default()
        };
        options.validate().map_err(|e| config_error(py, &e))?;
        Ok(Self {
            plant: Mutex::new(Some(plant.borrow().take(py)?)),
            options,
            control: Arc::new(EmulatorControl::new()),
            stats: Mutex::new(None),
            bench: Mutex::new(None),
            thread: Mutex::new(None),
            path: Mutex::new(None),
        })
    }

    /// Serve on a new pseudo-terminal pair in a background thread; returns the path of the
    /// end a host opens (e.g. /dev/pts/5).
    fn start_pty(&self, py: Python<'_>) -> PyResult<String> {
        let (master, slave) =
            serialport::TTYPort::pair().map_err(|e| emulator_error(e, "pty pair"))?;
        let path = slave
            .name()
            .ok_or_else(|| emulator_error("the pty has no name", "pty pair"))?;
        // Keep the slave end open for the emulator's lifetime: with no open slave, reads on the
        // master fail and a host opening the path late would miss nothing but the first frames.
        self.spawn(py, Box::new(master), Some(Box::new(slave)), path.clone())?;
        Ok(path)
    }

    /// Serve on `path` in a background thread.
    #[pyo3(signature = (path, baudrate=115200))]
    fn start(&self, py: Python<'_>, path: &str, baudrate: u32) -> PyResult<()> {
        let port = serialport::new(path, baudrate)
            .timeout(Duration::from_millis(1))
            .open()
            .map_err(|e| emulator_error(e, path))?;
        self.spawn(py, port, None, path.to_string())
    }

    /// Serve on `path` until Ctrl-C (the GIL is released meanwhile).
    #[pyo3(signature = (path, baudrate=115200))]
    fn serve(&self, py: Python<'_>, path: &str, baudrate: u32) -> PyResult<()> {
        self.start(py, path, baudrate)?;
        let mut signal = None;
        py.detach(|| {
            let mut keep_going = signal_checker(&mut signal);
            while keep_going() && Python::attach(|py| self.running(py)) {
                std::thread::sleep(Duration::from_millis(50));
            }
        });
        self.stop(py);
        match signal {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// Stop serving and join the thread (the port closes: a host sees the link drop).
    fn stop(&self, py: Python<'_>) {
        self.control.stop();
        let thread = guard(py, &self.thread).take();
        if let Some(t) = thread {
            py.detach(|| {
                let _ = t.join();
            });
        }
    }

    #[getter]
    fn path(&self, py: Python<'_>) -> Option<String> {
        guard(py, &self.path).clone()
    }

    #[getter]
    fn running(&self, py: Python<'_>) -> bool {
        guard(py, &self.thread)
            .as_ref()
            .is_some_and(|t| !t.is_finished())
    }

    /// Change the simulated environment (the lab, outside the protocol): kind "free" | "load" |
    /// "clamp" | "displace" | "air", values as for Loop.sim.
    #[pyo3(signature = (kind, values=Vec::new()))]
    fn sim(&self, py: Python<'_>, kind: &str, values: Vec<f64>) -> PyResult<()> {
        let command = sim_command(py, kind, &values)?;
        self.serving_bench(py)?.send(command);
        Ok(())
    }

    /// Reboot the emulated pump controller; the robot keeps its state. Returns once the device
    /// has rebooted (within a device period): unarmed, silent until the next HELLO, its clock
    /// and volume counters from 0.
    fn reset(&self, py: Python<'_>) -> PyResult<()> {
        let stats = self.serving_stats(py)?;
        let before = stats.snapshot().resets;
        self.control.reset();
        let rebooted = py.detach(|| {
            let deadline = std::time::Instant::now() + RESET_TIMEOUT;
            while stats.snapshot().resets == before {
                if std::time::Instant::now() > deadline {
                    return false;
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            true
        });
        if rebooted {
            Ok(())
        } else {
            Err(ControllerError::new_err(format!(
                "the emulator did not reboot within {} s",
                RESET_TIMEOUT.as_secs_f64()
            )))
        }
    }

    /// Behave as if the cable were cut for `seconds` from now (returns at once): the device
    /// discards what it receives and sends nothing; its physics and watchdog run on.
    fn cut(&self, py: Python<'_>, seconds: f64) -> PyResult<()> {
        if !(seconds.is_finite() && seconds > 0.0) {
            return Err(field_error(py, "seconds", "must be a finite number > 0"));
        }
        let duration = Duration::try_from_secs_f64(seconds)
            .map_err(|_| field_error(py, "seconds", "is too long for a duration"))?;
        self.serving_stats(py)?;
        self.control.cut(duration);
        Ok(())
    }

    /// Stall (`on`) or free the motor of pump `channel` (0-based): it stops and the device sets
    /// the STALL flag in its SAMPLEs until freed.
    #[pyo3(signature = (channel, on=true))]
    fn stall(&self, py: Python<'_>, channel: i64, on: bool) -> PyResult<()> {
        let bench = self.serving_bench(py)?;
        // a negative channel is out of range like any other; the bench names the range
        let channel = usize::try_from(channel).unwrap_or(usize::MAX);
        bench.stall(channel, on).map_err(|e| config_error(py, &e))
    }

    /// The lab's readings: the simulated force sensor (N) and the flow each of the robot's
    /// pumps is driven at (ml/s, one per channel). Empty lists before the emulator serves.
    fn bench_readings(&self, py: Python<'_>) -> (Vec<f64>, Vec<f64>) {
        match guard(py, &self.bench).as_ref() {
            Some(bench) => {
                let r = bench.readings();
                (r.force_true_n.to_vec(), r.pump_flows_ml_s().to_vec())
            }
            None => (Vec::new(), Vec::new()),
        }
    }

    /// Device-side counters: frames_ok, frames_bad, commands_applied, watchdog_trips, ...
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        if let Some(stats) = guard(py, &self.stats).as_ref() {
            let s = stats.snapshot();
            d.set_item("frames_ok", s.frames_ok)?;
            d.set_item("frames_bad", s.frames_bad)?;
            d.set_item("commands_applied", s.commands_applied)?;
            d.set_item("commands_refused", s.commands_refused)?;
            d.set_item("watchdog_trips", s.watchdog_trips)?;
            d.set_item("samples_sent", s.samples_sent)?;
            d.set_item("frames_corrupted", s.frames_corrupted)?;
            d.set_item("write_errors", s.write_errors)?;
            d.set_item("read_errors", s.read_errors)?;
            d.set_item("skipped_periods", s.skipped_periods)?;
            d.set_item("fifo_priority", s.fifo_priority)?;
            d.set_item("resets", s.resets)?;
            d.set_item("cut_bytes_dropped", s.cut_bytes_dropped)?;
            d.set_item("cut_frames_dropped", s.cut_frames_dropped)?;
        }
        Ok(d)
    }
}

/// Longest wait of `Emulator.reset()` for the serving thread to reboot the device.
const RESET_TIMEOUT: Duration = Duration::from_secs(1);

impl PyEmulator {
    fn not_serving() -> PyErr {
        ControllerError::new_err("the emulator is not serving (start it first)")
    }

    /// The bench of the serving emulator.
    fn serving_bench(&self, py: Python<'_>) -> PyResult<Arc<Bench>> {
        if !self.running(py) {
            return Err(Self::not_serving());
        }
        let bench = guard(py, &self.bench);
        bench.as_ref().map(Arc::clone).ok_or_else(Self::not_serving)
    }

    /// The counters of the serving emulator.
    fn serving_stats(&self, py: Python<'_>) -> PyResult<Arc<EmulatorStats>> {
        if !self.running(py) {
            return Err(Self::not_serving());
        }
        let stats = guard(py, &self.stats);
        stats.as_ref().map(Arc::clone).ok_or_else(Self::not_serving)
    }

    fn spawn(
        &self,
        py: Python<'_>,
        port: Box<dyn serialport::SerialPort>,
        keep_open: Option<Box<dyn serialport::SerialPort>>,
        path: String,
    ) -> PyResult<()> {
        let plant = guard(py, &self.plant)
            .take()
            .ok_or_else(|| ControllerError::new_err("this Emulator was already started"))?;
        let mut emulator =
            CoreEmulator::with_control(plant, self.options.clone(), Arc::clone(&self.control))
                .map_err(|e| to_py(py, e))?;
        *guard(py, &self.stats) = Some(emulator.stats());
        *guard(py, &self.bench) = Some(emulator.bench());
        let thread = std::thread::Builder::new()
            .name("sfa-emulator".into())
            .spawn(move || {
                let _keep_open = keep_open;
                let _ = emulator.serve(port);
            })
            .map_err(|e| ControllerError::new_err(e.to_string()))?;
        *guard(py, &self.thread) = Some(thread);
        *guard(py, &self.path) = Some(path);
        Ok(())
    }
}

impl Drop for PyEmulator {
    fn drop(&mut self) {
        self.control.stop();
        if let Some(t) = self.thread.get_mut().ok().and_then(|t| t.take()) {
            let _ = t.join();
        }
    }
}

// ---------------------------------------------------------------- controller

/// The running loop. Python's `softforce.Controller` wraps this.
///
/// Frozen and lock-free on this side: `LoopHandle` is `Sync` and never holds a lock across a
/// wait, so any Python thread may call any method while another waits in `run_for`. Every call
/// that can wait (run_for, stop, clear_fault's reconnect, telemetry's copy) detaches from the
/// interpreter first; the rest read atomics.
#[pyclass(module = "softforce._core", name = "Loop", frozen)]
struct PyLoop {
    handle: LoopHandle,
}

/// A simulated-environment change from its name and values (N or mm, xyz; ml for "air").
fn sim_command(py: Python<'_>, kind: &str, values: &[f64]) -> PyResult<SimCommand> {
    let three = |field: &str| -> PyResult<[f64; 3]> {
        match values {
            [x, y, z] if values.iter().all(|v| v.is_finite()) => Ok([*x, *y, *z]),
            _ => Err(field_error(py, field, "needs 3 finite values (x, y, z)")),
        }
    };
    Ok(match kind {
        "free" => SimCommand::Free,
        "clamp" => SimCommand::Clamp,
        "load" => SimCommand::Load {
            force_n: three("force_n")?,
        },
        "displace" => SimCommand::Displace {
            offset_mm: three("offset_mm")?,
        },
        "air" => match values {
            [ml] if ml.is_finite() && *ml >= 0.0 => SimCommand::AirVolume { ml: *ml },
            _ => {
                return Err(field_error(
                    py,
                    "air_volume_ml",
                    "needs one finite value >= 0",
                ))
            }
        },
        other => {
            return Err(field_error(
                py,
                "kind",
                format!("unknown sim command {other:?}"),
            ))
        }
    })
}

/// Poll for Python signals from a thread that released the GIL; remember the first error.
fn signal_checker(slot: &mut Option<PyErr>) -> impl FnMut() -> bool + '_ {
    move || match Python::attach(|py| py.check_signals()) {
        Ok(()) => true,
        Err(e) => {
            *slot = Some(e);
            false
        }
    }
}

fn summary_dict<'py>(py: Python<'py>, s: &Summary) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("count", s.count)?;
    d.set_item("mean_ns", s.mean_ns)?;
    d.set_item("p50_ns", s.p50_ns)?;
    d.set_item("p99_ns", s.p99_ns)?;
    d.set_item("p999_ns", s.p999_ns)?;
    d.set_item("max_ns", s.max_ns)?;
    Ok(d)
}

impl PySerialPlant {
    /// The device's HELLO limits against `cfg`, before the plant is taken (a refused config
    /// consumes nothing).
    fn check_device_limits(&self, py: Python<'_>, cfg: &ControllerConfig) -> PyResult<()> {
        match guard(py, &self.plant).as_ref() {
            Some(plant) => plant.check_config(cfg).map_err(|e| config_error(py, &e)),
            None => Ok(()), // already taken: take() says so
        }
    }
}

#[pymethods]
impl PyLoop {
    /// Validate `config`, take `plant` and start the loop thread.
    /// clock: "virtual" | "realtime"; realtime: dict of fifo_priority, lock_memory, cpu, require.
    #[new]
    #[pyo3(signature = (config, plant, clock="virtual", realtime=None))]
    fn new(
        py: Python<'_>,
        config: &Bound<'_, PyDict>,
        plant: &Bound<'_, PyAny>,
        clock: &str,
        realtime: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<Self> {
        let cfg = config_from_dict(config)?;
        let clock = match clock {
            "virtual" => ClockKind::Virtual,
            "realtime" => ClockKind::Realtime,
            other => {
                return Err(field_error(
                    py,
                    "clock",
                    format!("must be 'virtual' or 'realtime'; got {other:?}"),
                ))
            }
        };
        let mut options = RealtimeOptions::default();
        if let Some(rt) = realtime {
            if let Some(v) = rt.get_item("fifo_priority")? {
                options.fifo_priority = v.extract()?;
            }
            if let Some(v) = rt.get_item("lock_memory")? {
                options.lock_memory = v.extract()?;
            }
            if let Some(v) = rt.get_item("cpu")? {
                options.cpu = v.extract()?;
            }
            if let Some(v) = rt.get_item("require")? {
                options.require = v.extract()?;
            }
        }
        // Check the config before taking the plant: a refused config consumes nothing.
        let plant: Box<dyn Plant> = if let Ok(sim) = plant.cast::<PySimPlant>() {
            let sim = sim.borrow();
            check_config(&cfg, sim.channels()).map_err(|e| config_error(py, &e))?;
            sim.take(py)?
        } else if let Ok(serial) = plant.cast::<PySerialPlant>() {
            let serial = serial.borrow();
            check_config(&cfg, serial.channels).map_err(|e| config_error(py, &e))?;
            serial.check_device_limits(py, &cfg)?;
            serial.take(py)?
        } else {
            return Err(field_error(
                py,
                "plant",
                "must be a softforce SimPlant or SerialPlant",
            ));
        };
        let handle = py
            .detach(|| LoopHandle::start(cfg, plant, clock, options))
            .map_err(|e| to_py(py, e))?;
        Ok(Self { handle })
    }

    /// Telemetry record fields: (name, offset, length, "float" | "int").
    fn fields(&self) -> Vec<(&'static str, usize, usize, &'static str)> {
        self.handle
            .layout()
            .fields()
            .into_iter()
            .map(|f| {
                let kind = match f.kind {
                    FieldKind::Float => "float",
                    FieldKind::Int => "int",
                };
                (f.name, f.offset, f.len, kind)
            })
            .collect()
    }

    #[getter]
    fn width(&self) -> usize {
        self.handle.layout().width()
    }

    #[getter]
    fn n(&self) -> usize {
        self.handle.layout().n
    }

    #[getter]
    fn m(&self) -> usize {
        self.handle.layout().m
    }

    #[getter]
    fn simulated(&self) -> bool {
        self.handle.is_simulated()
    }

    #[getter]
    fn running(&self) -> bool {
        self.handle.is_running()
    }

    #[getter]
    fn clock(&self) -> &'static str {
        match self.handle.clock() {
            ClockKind::Virtual => "virtual",
            ClockKind::Realtime => "realtime",
        }
    }

    /// The configuration the loop runs with (gains as last set).
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let cfg = py.detach(|| self.handle.config());
        config_to_dict(py, &cfg)
    }

    fn set_volume(&self, py: Python<'_>, volume_ml: Vec<f64>) -> PyResult<()> {
        py.detach(|| self.handle.set_volume(&volume_ml))
            .map_err(|e| to_py(py, e))
    }

    fn set_force(&self, py: Python<'_>, force_n: Vec<f64>) -> PyResult<()> {
        py.detach(|| self.handle.set_force(&force_n))
            .map_err(|e| to_py(py, e))
    }

    fn set_flow(&self, py: Python<'_>, flow_ml_s: Vec<f64>) -> PyResult<()> {
        py.detach(|| self.handle.set_flow(&flow_ml_s))
            .map_err(|e| to_py(py, e))
    }

    fn hold(&self, py: Python<'_>) -> PyResult<()> {
        py.detach(|| self.handle.hold()).map_err(|e| to_py(py, e))
    }

    fn idle(&self, py: Python<'_>) -> PyResult<()> {
        py.detach(|| self.handle.idle()).map_err(|e| to_py(py, e))
    }

    /// E-stop: never blocks (atomics only), so it is safe from any thread and from a Python
    /// signal handler. The loop latches `estop` at its next tick; a serial link sends STOP now.
    fn estop(&self) {
        self.handle.estop();
    }

    /// Leave the fault; after a link fault on a serial plant, reconnect first (blocks up to the
    /// handshake timeout, GIL released; raises SerialError naming the port).
    fn clear_fault(&self, py: Python<'_>) -> PyResult<()> {
        py.detach(|| self.handle.clear_fault())
            .map_err(|e| to_py(py, e))
    }

    fn set_gains(
        &self,
        py: Python<'_>,
        g_p: Vec<f64>,
        g_i: Vec<f64>,
        g_d: Vec<f64>,
    ) -> PyResult<()> {
        py.detach(|| self.handle.set_gains(&g_p, &g_i, &g_d))
            .map_err(|e| to_py(py, e))
    }

    /// A simulated-environment change: kind "free" | "load" | "clamp" | "displace" | "air",
    /// with `values` (load: force_n[3]; displace: offset_mm[3]; air: [ml]).
    #[pyo3(signature = (kind, values=Vec::new()))]
    fn sim(&self, py: Python<'_>, kind: &str, values: Vec<f64>) -> PyResult<()> {
        let command = sim_command(py, kind, &values)?;
        py.detach(|| self.handle.sim(command))
            .map_err(|e| to_py(py, e))
    }

    /// Virtual clock: run that many seconds of ticks now. Real-time: wait that long.
    /// Releases the GIL; Ctrl-C cancels the rest and raises KeyboardInterrupt; a stop() from
    /// another thread ends it within one period and raises ControllerError.
    fn run_for(&self, py: Python<'_>, seconds: f64) -> PyResult<()> {
        let mut signal = None;
        let result = py.detach(|| self.handle.run_for(seconds, signal_checker(&mut signal)));
        if let Some(e) = signal {
            return Err(e);
        }
        result.map_err(|e| to_py(py, e))
    }

    /// Every record since the last call, as a float64 array of shape (records, width).
    fn telemetry<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let width = self.handle.layout().width();
        let flat = py.detach(|| self.handle.take_telemetry());
        let rows = flat.len() / width;
        let array = PyArray1::from_vec(py, flat);
        Ok(array.reshape([rows, width])?.into_any())
    }

    /// The fault's name, or None.
    #[getter]
    fn fault(&self) -> Option<&'static str> {
        self.handle.fault().map(|f| f.name())
    }

    /// Why the loop thread died (fault internal_error), or None.
    #[getter]
    fn panic_message(&self) -> Option<String> {
        self.handle.panic_message().map(str::to_string)
    }

    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = self.handle.stats();
        let d = PyDict::new(py);
        d.set_item("ticks", s.ticks)?;
        d.set_item("overruns", s.overruns)?;
        d.set_item("skipped", s.skipped)?;
        d.set_item("stale", s.stale)?;
        d.set_item("telemetry_dropped", s.telemetry_dropped)?;
        d.set_item("commands", s.commands)?;
        d.set_item("elapsed_s", s.elapsed_s)?;
        d.set_item("lateness", summary_dict(py, &s.lateness)?)?;
        d.set_item("compute", summary_dict(py, &s.compute)?)?;
        d.set_item("fault", s.fault.map(|f| f.name()))?;
        d.set_item(
            "mode",
            ["idle", "volume", "force", "flow"][usize::from(s.mode.min(3))],
        )?;
        match s.realtime {
            Some(r) => {
                let rt = PyDict::new(py);
                rt.set_item("timer_slack_ns", r.timer_slack_ns)?;
                rt.set_item("fifo_priority", r.fifo_priority)?;
                rt.set_item("io_fifo_priority", r.io_fifo_priority)?;
                rt.set_item("memory_locked", r.memory_locked)?;
                rt.set_item("cpu", r.cpu)?;
                rt.set_item("refused", r.refused)?;
                d.set_item("realtime", rt)?;
            }
            None => d.set_item("realtime", py.None())?,
        }
        if let Some(link) = s.link {
            d.set_item("frames_ok", link.frames_ok)?;
            d.set_item("frames_bad", link.frames_bad)?;
            d.set_item("link_timeouts", s.link_timeouts)?;
            d.set_item("rtt_median_us", link.rtt_median_us)?;
            d.set_item("rtt_p99_us", link.rtt_p99_us)?;
        }
        Ok(d)
    }

    /// Stop the loop (pumps to zero flow) and join its thread, from any thread; telemetry
    /// stays readable.
    fn stop(&self, py: Python<'_>) {
        py.detach(|| self.handle.stop());
    }

    /// Test hook: the loop thread panics at its next tick boundary.
    fn _inject_panic(&self, py: Python<'_>) -> PyResult<()> {
        self.handle
            .send(Command::InjectPanic)
            .map_err(|e| to_py(py, e))
    }

    /// Test hook: the next tick overruns by `periods` periods (virtual clock: that many slots
    /// are skipped, deterministically; real-time: the tick busy-waits that long).
    fn _inject_stall(&self, py: Python<'_>, periods: u32) -> PyResult<()> {
        self.handle
            .send(Command::InjectStall { periods })
            .map_err(|e| to_py(py, e))
    }
}

/// Every fault's (code, name), from the one list in sfa_core.
fn fault_names() -> Vec<(u8, &'static str)> {
    Fault::ALL.iter().map(|f| (*f as u8, f.name())).collect()
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("SoftforceError", py.get_type::<SoftforceError>())?;
    m.add("ConfigError", py.get_type::<ConfigError>())?;
    m.add("ControllerError", py.get_type::<ControllerError>())?;
    m.add("RealtimeError", py.get_type::<RealtimeError>())?;
    m.add("StoppedError", py.get_type::<StoppedError>())?;
    m.add("FAULTS", fault_names())?;
    m.add("SerialError", py.get_type::<SerialError>())?;
    m.add_class::<PySimPlant>()?;
    m.add_class::<PyLoop>()?;
    m.add_class::<PySerialPlant>()?;
    m.add_class::<PyEmulator>()?;
    m.add_function(wrap_pyfunction!(paper_config, m)?)?;
    m.add_function(wrap_pyfunction!(validate_config, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
