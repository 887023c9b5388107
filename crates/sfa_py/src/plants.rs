//! The plants a Loop drives: the simulated robot (`SimPlant`) and serial pumps (`SerialPlant`).

use std::sync::{Arc, Mutex};
use std::time::Duration;

use pyo3::prelude::*;
use pyo3::types::PyDict;

use sfa_core::control::ControllerConfig;
use sfa_core::environment::SimRobot;
use sfa_core::plant::serial::{
    Clocking, DeviceLimits, DriveLimits, HelloReply, MultiSerialPlant, SerialOptions,
    SerialPlant as CoreSerialPlant, SerialStatsHandle,
};
use sfa_core::plant::{LinkControl, Plant};
use sfa_sim::robot::{SimParams, SimPlant as CoreSimPlant};

use crate::args::int_arg;
use crate::config::matrix_to_list;
use crate::errors::{config_error, field_error, to_py, ControllerError};
use crate::gil::guard;
use crate::netft::PyNetFT;

/// A simulated robot. Consumed by the Controller that drives it.
#[pyclass(module = "softforce._core", name = "SimPlant")]
pub(crate) struct PySimPlant {
    kind: String,
    seed: u64,
    params: SimParams,
    plant: Mutex<Option<CoreSimPlant>>,
}

#[pymethods]
impl PySimPlant {
    /// kind: "sfa" | "see"; seed: an integer in [0, 2^64) (not a bool; `args`); variation:
    /// draw every physical parameter uniformly within +/- variation of its default (seeded);
    /// overrides: parameter name -> value(s).
    #[new]
    #[pyo3(signature = (kind, seed, variation=0.0, overrides=None))]
    fn new(
        py: Python<'_>,
        kind: &str,
        seed: &Bound<'_, PyAny>,
        variation: f64,
        overrides: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<Self> {
        let seed: u64 = int_arg(seed, "seed")?;
        let mut params = SimParams::preset(kind)
            .and_then(|p| p.drawn(seed, variation))
            .map_err(|e| config_error(py, &e))?;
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
    pub(crate) fn channels(&self) -> usize {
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
    pub(crate) fn take(&self, py: Python<'_>) -> PyResult<Box<dyn SimRobot>> {
        take_robot(
            py,
            &self.plant,
            "this SimPlant already drives a Controller; make a new SimPlant",
        )
    }
}

/// Move a simulated robot out of its Python wrapper (a robot drives one Controller).
pub(crate) fn take_robot<R: SimRobot + 'static>(
    py: Python<'_>,
    slot: &Mutex<Option<R>>,
    already_taken: &str,
) -> PyResult<Box<dyn SimRobot>> {
    guard(py, slot)
        .take()
        .map(|r| Box::new(r) as Box<dyn SimRobot>)
        .ok_or_else(|| ControllerError::new_err(already_taken.to_string()))
}

/// Move the plant out of its Python wrapper (a plant drives one Controller or Emulator).
pub(crate) fn take_plant<P: Plant + 'static>(
    py: Python<'_>,
    slot: &Mutex<Option<P>>,
    already_taken: &str,
) -> PyResult<Box<dyn Plant>> {
    guard(py, slot)
        .take()
        .map(|p| Box::new(p) as Box<dyn Plant>)
        .ok_or_else(|| ControllerError::new_err(already_taken.to_string()))
}

/// Pump controller on a serial port, speaking the protocol of docs/protocol.md. Opening it
/// performs the HELLO handshake and sets the device watchdog. Consumed by one Controller.
#[pyclass(module = "softforce._core", name = "SerialPlant")]
pub(crate) struct PySerialPlant {
    port: String,
    pub(crate) channels: usize,
    /// "host" or "free": what `open` negotiated (kept after a Controller takes the plant).
    clocking: &'static str,
    /// Each board's link counters, also once a Controller has taken the plant.
    stats: Vec<SerialStatsHandle>,
    /// One board (`SerialPlant(port, ...)`)...
    plant: Mutex<Option<CoreSerialPlant>>,
    /// ...or several (`SerialPlant.boards(ports, ...)`): exactly one of the two was set.
    boards: Mutex<Option<MultiSerialPlant>>,
    /// Each board's port and channel count, in channel order.
    board_list: Vec<(String, usize)>,
    /// The lab's reference force/torque sensor, if one was attached.
    force_sensor: Mutex<Option<Py<PyNetFT>>>,
    /// Every board's link, for `estop` from any thread, also while a drive or a Controller
    /// has the plant.
    link: Arc<dyn LinkControl>,
    /// Each board's serial number (24 hex digits; None for a version-2 device), in board
    /// order: fixed at open, since a reconnect to another serial is refused.
    serials: Vec<Option<String>>,
}

/// The link options from the Python keywords (None: the link's own default,
/// `SerialOptions::default()`, the one place it is written).
fn serial_options(
    py: Python<'_>,
    watchdog_ms: Option<&Bound<'_, PyAny>>,
    link_timeout_periods: Option<&Bound<'_, PyAny>>,
    lock_memory: bool,
    clocking: &Bound<'_, PyAny>,
) -> PyResult<SerialOptions> {
    let clocking = match clocking.extract::<String>() {
        Ok(name) => Clocking::parse(&name),
        Err(_) => Clocking::parse(
            &clocking
                .repr()
                .map_or_else(|_| "?".into(), |r| r.to_string()),
        ),
    }
    .map_err(|e| to_py(py, e.into()))?;
    let defaults = SerialOptions::default();
    Ok(SerialOptions {
        watchdog_ms: match watchdog_ms {
            Some(v) => int_arg(v, "watchdog_ms")?,
            None => defaults.watchdog_ms,
        },
        link_timeout_periods: match link_timeout_periods {
            Some(v) => int_arg(v, "link_timeout_periods")?,
            None => defaults.link_timeout_periods,
        },
        lock_memory,
        clocking,
        ..defaults
    })
}

fn serial_of(plant: &CoreSerialPlant) -> Option<String> {
    plant
        .serial_number()
        .map(|s| sfa_core::plant::serial::serial_hex(&s))
}

fn clocking_name(host_clocked: &[bool]) -> &'static str {
    if host_clocked.iter().all(|&h| h) {
        "host"
    } else if host_clocked.iter().all(|&h| !h) {
        "free"
    } else {
        "mixed"
    }
}

fn hello_dict<'py>(py: Python<'py>, h: &HelloReply) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("protocol_version", h.protocol_version)?;
    d.set_item("channels", h.channels)?;
    d.set_item("sample_rate_hz", h.sample_rate_hz)?;
    d.set_item("watchdog_ms", h.watchdog_ms)?;
    let limits = DeviceLimits::from_hello(h);
    d.set_item("pressure_max_kpa", limits.pressure_max_kpa)?;
    d.set_item("volume_min_ml", limits.volume_min_ml)?;
    d.set_item("volume_max_ml", limits.volume_max_ml)?;
    d.set_item("flow_max_ml_s", limits.flow_max_ml_s)?;
    // None: a protocol version-2 device (no identity)
    d.set_item(
        "serial_number",
        h.identity
            .map(|i| sfa_core::plant::serial::serial_hex(&i.serial)),
    )?;
    d.set_item("boot_id", h.identity.map(|i| i.boot_id))?;
    // None: the device answered a plain HELLO or speaks revision 0 (no capability block)
    d.set_item("capabilities", h.caps.map(|c| c.supported))?;
    d.set_item("capabilities_enabled", h.caps.map(|c| c.enabled))?;
    Ok(d)
}

fn link_stats_dict<'py>(
    py: Python<'py>,
    handle: &SerialStatsHandle,
) -> PyResult<Bound<'py, PyDict>> {
    let s = handle.snapshot();
    let d = PyDict::new(py);
    d.set_item("frames_ok", s.frames_ok)?;
    d.set_item("frames_bad", s.frames_bad)?;
    d.set_item("samples", s.samples)?;
    d.set_item("device_seq_gaps", s.device_seq_gaps)?;
    d.set_item("device_errors", s.device_errors)?;
    d.set_item("frames_sent", s.frames_sent)?;
    d.set_item("write_errors", s.write_errors)?;
    d.set_item("rtt_count", s.rtt_count)?;
    d.set_item("rtt_median_us", s.rtt_median_us)?;
    d.set_item("rtt_p99_us", s.rtt_p99_us)?;
    d.set_item("reconnects", s.reconnects)?;
    d.set_item("link_fault", s.link_fault.map(|f| f.name()))?;
    let a = s.rtt_all;
    d.set_item("rtt_all_count", a.count)?;
    d.set_item("rtt_all_mean_us", a.mean_ns / 1e3)?;
    d.set_item("rtt_all_p50_us", a.p50_ns as f64 / 1e3)?;
    d.set_item("rtt_all_p99_us", a.p99_ns as f64 / 1e3)?;
    d.set_item("rtt_all_p999_us", a.p999_ns as f64 / 1e3)?;
    d.set_item("rtt_all_max_us", a.max_ns as f64 / 1e3)?;
    let buckets: Vec<(f64, u64)> = handle
        .rtt_buckets()
        .into_iter()
        .map(|(edge_ns, n)| (edge_ns as f64 / 1e3, n))
        .collect();
    d.set_item("rtt_all_buckets_us", buckets)?;
    Ok(d)
}

#[pymethods]
impl PySerialPlant {
    /// The defaults are the Python wrapper's (`softforce.SerialPlant`).
    // One argument per keyword of the Python constructor it mirrors.
    #[allow(clippy::too_many_arguments)]
    #[new]
    fn new(
        py: Python<'_>,
        port: &str,
        baudrate: &Bound<'_, PyAny>,
        channels: &Bound<'_, PyAny>,
        watchdog_ms: Option<&Bound<'_, PyAny>>,
        link_timeout_periods: Option<&Bound<'_, PyAny>>,
        lock_memory: bool,
        clocking: &Bound<'_, PyAny>,
    ) -> PyResult<Self> {
        let options = serial_options(py, watchdog_ms, link_timeout_periods, lock_memory, clocking)?;
        let baudrate: u32 = int_arg(baudrate, "baudrate")?;
        let channels: usize = int_arg(channels, "channels")?;
        let port_name = port.to_string();
        let plant = py
            .detach(|| CoreSerialPlant::open(&port_name, baudrate, channels, options))
            .map_err(|e| to_py(py, e))?;
        let serials = vec![serial_of(&plant)];
        Ok(Self {
            port: port.to_string(),
            channels,
            clocking: clocking_name(&[plant.host_clocked()]),
            stats: vec![plant.stats_handle()],
            link: plant.link().expect("a serial plant has a link"),
            plant: Mutex::new(Some(plant)),
            boards: Mutex::new(None),
            board_list: vec![(port.to_string(), channels)],
            force_sensor: Mutex::new(None),
            serials,
        })
    }

    /// Several pump boards as one plant: `ports[i]` has `channels[i]` channels, mapped in
    /// order (board 0's channels first). Every board is opened with the same options; a board
    /// that fails to open closes the ones opened before it.
    #[staticmethod]
    #[allow(clippy::too_many_arguments)]
    fn boards(
        py: Python<'_>,
        ports: Vec<String>,
        baudrate: &Bound<'_, PyAny>,
        channels: Vec<Bound<'_, PyAny>>,
        watchdog_ms: Option<&Bound<'_, PyAny>>,
        link_timeout_periods: Option<&Bound<'_, PyAny>>,
        lock_memory: bool,
        clocking: &Bound<'_, PyAny>,
    ) -> PyResult<Self> {
        let options = serial_options(py, watchdog_ms, link_timeout_periods, lock_memory, clocking)?;
        let baudrate: u32 = int_arg(baudrate, "baudrate")?;
        if ports.is_empty() || ports.len() != channels.len() {
            return Err(to_py(
                py,
                sfa_core::ConfigError::new(
                    "channels",
                    format!(
                        "needs one channel count per port: {} counts for {} ports",
                        channels.len(),
                        ports.len()
                    ),
                )
                .into(),
            ));
        }
        let counts = channels
            .iter()
            .map(|c| int_arg::<usize>(c, "channels"))
            .collect::<PyResult<Vec<_>>>()?;
        let list: Vec<(String, usize)> = ports.into_iter().zip(counts).collect();
        let opened = py.detach(|| {
            let boards = list
                .iter()
                .map(|(port, n)| CoreSerialPlant::open(port, baudrate, *n, options.clone()))
                .collect::<Result<Vec<_>, _>>()?;
            MultiSerialPlant::new(boards)
        });
        let plant = opened.map_err(|e| to_py(py, e))?;
        let host: Vec<bool> = plant.boards().iter().map(|b| b.host_clocked()).collect();
        let serials = plant.boards().iter().map(serial_of).collect();
        Ok(Self {
            port: list
                .iter()
                .map(|(p, _)| p.as_str())
                .collect::<Vec<_>>()
                .join(" + "),
            channels: plant.channels(),
            clocking: clocking_name(&host),
            stats: plant.boards().iter().map(|b| b.stats_handle()).collect(),
            link: plant.link().expect("a serial plant has a link"),
            plant: Mutex::new(None),
            boards: Mutex::new(Some(plant)),
            board_list: list,
            force_sensor: Mutex::new(None),
            serials,
        })
    }

    /// Attach the lab's reference force/torque sensor: the plant a Controller takes then
    /// reports its force (`force_true_n`) and torque (`torque_true_nm`), time-aligned to the
    /// pump samples. Replaces a sensor attached before.
    fn attach_force_sensor(&self, py: Python<'_>, sensor: Py<PyNetFT>) {
        *guard(py, &self.force_sensor) = Some(sensor);
    }

    /// The attached reference sensor, or None.
    #[getter]
    fn force_sensor(&self, py: Python<'_>) -> Option<Py<PyNetFT>> {
        guard(py, &self.force_sensor)
            .as_ref()
            .map(|s| s.clone_ref(py))
    }

    /// Each board's port and channel count, in channel order.
    #[getter]
    fn board_ports(&self) -> Vec<(String, usize)> {
        self.board_list.clone()
    }

    #[getter]
    fn port(&self) -> &str {
        &self.port
    }

    #[getter]
    fn channels(&self) -> usize {
        self.channels
    }

    /// The link's counters since open (also while a Controller drives the plant): frames,
    /// samples, device errors, reconnects, and every round trip's distribution (`rtt_all_*`,
    /// us; bucket upper edges: 0.1 us wide to 100 us, 10 us wide to 10 ms), and its non-empty
    /// buckets as (upper edge us, count) in `rtt_all_buckets_us`, to merge several links'.
    fn link_stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        if let [one] = &self.stats[..] {
            return link_stats_dict(py, one);
        }
        let d = PyDict::new(py);
        let boards = self
            .stats
            .iter()
            .map(|h| link_stats_dict(py, h))
            .collect::<PyResult<Vec<_>>>()?;
        d.set_item("boards", boards)?;
        Ok(d)
    }

    /// Each board's serial number (24 hex digits, None for a version-2 device), board order.
    #[getter]
    fn serial_numbers(&self) -> Vec<Option<String>> {
        self.serials.clone()
    }

    /// Each board's boot ID in the session now (None for a version-2 device), board order:
    /// `open`'s, or the new one after a reconnect accepted a reboot.
    #[getter]
    fn boot_ids(&self) -> Vec<Option<u32>> {
        self.stats.iter().map(SerialStatsHandle::boot_id).collect()
    }

    /// Who clocks the device in this session: "host" or "free".
    #[getter]
    fn clocking(&self) -> &str {
        self.clocking
    }

    #[getter]
    fn available(&self, py: Python<'_>) -> bool {
        guard(py, &self.plant).is_some() || guard(py, &self.boards).is_some()
    }

    /// What the device said in its HELLO reply (None once a Controller has taken the plant);
    /// for several boards, {"boards": [one dict per board], "channels": all of them}.
    fn hello<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        if let Some(plant) = guard(py, &self.plant).as_ref() {
            return Ok(Some(hello_dict(py, plant.hello())?));
        }
        let slot = guard(py, &self.boards);
        let Some(multi) = slot.as_ref() else {
            return Ok(None);
        };
        let d = PyDict::new(py);
        let boards = multi
            .boards()
            .iter()
            .map(|b| hello_dict(py, b.hello()))
            .collect::<PyResult<Vec<_>>>()?;
        d.set_item("boards", boards)?;
        d.set_item("channels", multi.channels())?;
        Ok(Some(d))
    }

    /// Bring-up (`crate::bringup`): (supported, enabled) capability bits of the session.
    fn capabilities(&self, py: Python<'_>) -> PyResult<(u16, u16)> {
        Ok(crate::bringup::capabilities(
            self.single(py)?.as_ref().expect("single"),
        ))
    }

    /// Bring-up: ZERO, confirmed by the device.
    fn zero(&self, py: Python<'_>) -> PyResult<()> {
        self.without_gil(py, |p| p.zero())?
            .map_err(|e| to_py(py, e))
    }

    /// Bring-up: SET_VALVE with `open_mask` (bit i opens channel i), confirmed by the device.
    fn set_valve(&self, py: Python<'_>, open_mask: &Bound<'_, PyAny>) -> PyResult<()> {
        let mask = crate::bringup::valve_mask(open_mask)?;
        self.without_gil(py, move |p| p.set_valve(mask))?
            .map_err(|e| to_py(py, e))
    }

    /// Bring-up: move the pumps until `until` ("home", "volume" to `volume_ml`, "elapsed"),
    /// a fault (the raw pressure beyond `pressure_min_kpa` / `pressure_max_kpa` among them;
    /// None: the loop's defaults), `timeout_s`, an e-stop or Ctrl-C; returns the samples and
    /// how it ended (a dict).
    #[pyo3(signature = (flow_ml_s, until, timeout_s, volume_ml=None, pressure_min_kpa=None,
                        pressure_max_kpa=None))]
    #[allow(clippy::too_many_arguments)]
    fn drive<'py>(
        &self,
        py: Python<'py>,
        flow_ml_s: Vec<f64>,
        until: &str,
        timeout_s: f64,
        volume_ml: Option<Vec<f64>>,
        pressure_min_kpa: Option<f64>,
        pressure_max_kpa: Option<f64>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let defaults = ControllerConfig::sfa_paper();
        let limits = DriveLimits {
            pressure_min_kpa: pressure_min_kpa.unwrap_or(defaults.limits.pressure_min_kpa),
            pressure_max_kpa: pressure_max_kpa.unwrap_or(defaults.limits.pressure_max_kpa),
        };
        let until = crate::bringup::until(py, until, volume_ml, flow_ml_s.len())?;
        let (record, raised) = self.without_gil(py, |p| {
            crate::bringup::drive_checking_signals(p, &flow_ml_s, until, timeout_s, limits)
        })?;
        let record = record.map_err(|e| to_py(py, e))?;
        // A signal's exception reaches the caller itself, so it can tell SIGINT from SIGTERM.
        if let Some(raised) = raised {
            return Err(raised);
        }
        crate::bringup::record_dict(py, record, timeout_s)
    }

    /// E-stop from any thread (never blocks, takes no lock of the plant's): STOP on the wire at
    /// once and no flow forwarded until `clear_estop`. Ends a running drive (a worker thread's
    /// too); also works while a Controller has the plant (its loop then sees only STOPs).
    fn estop(&self) {
        self.link.estop();
    }

    /// A person's release of `estop`: drives may move the pumps again.
    fn clear_estop(&self) -> PyResult<()> {
        if self.link.release_estop(self.link.estop_generation()) {
            Ok(())
        } else {
            Err(ControllerError::new_err(
                "estop() was called again while the e-stop was being released: it stays on",
            ))
        }
    }

    /// True while an `estop` is on.
    #[getter]
    fn estopped(&self) -> bool {
        self.link.estopped()
    }
}

impl PySerialPlant {
    /// The one-board plant, not yet taken by a Controller (bring-up runs on one board).
    pub(crate) fn single<'a>(
        &'a self,
        py: Python<'_>,
    ) -> PyResult<std::sync::MutexGuard<'a, Option<CoreSerialPlant>>> {
        if self.board_list.len() > 1 {
            return Err(field_error(
                py,
                "port",
                "bring-up runs on one board at a time: open each board's port on its own",
            ));
        }
        let slot = guard(py, &self.plant);
        if slot.is_none() {
            return Err(ControllerError::new_err(
                "this SerialPlant already drives a Controller; open the port again",
            ));
        }
        Ok(slot)
    }

    /// Take the one-board plant out for a call without the GIL; `restore` puts it back.
    /// Run `f` on the single-board plant without the GIL, then put the plant back, whatever
    /// `f` returned.
    fn without_gil<R: Send>(
        &self,
        py: Python<'_>,
        f: impl FnOnce(&mut CoreSerialPlant) -> R + Send,
    ) -> PyResult<R> {
        let mut plant = self.take_single(py)?;
        let (plant, out) = py.detach(move || {
            let out = f(&mut plant);
            (plant, out)
        });
        self.restore_single(py, plant);
        Ok(out)
    }

    fn take_single(&self, py: Python<'_>) -> PyResult<CoreSerialPlant> {
        Ok(self.single(py)?.take().expect("single checked it"))
    }

    fn restore_single(&self, py: Python<'_>, plant: CoreSerialPlant) {
        *guard(py, &self.plant) = Some(plant);
    }
}

impl PySerialPlant {
    /// The plant for a loop with `axes` Cartesian axes: the pumps, with the reference sensor
    /// on top when one is attached (checked before anything is taken).
    pub(crate) fn take(&self, py: Python<'_>, axes: usize) -> PyResult<Box<dyn Plant>> {
        const TAKEN: &str = "this SerialPlant already drives a Controller; open the port again";
        let sensor = guard(py, &self.force_sensor)
            .as_ref()
            .map(|s| s.clone_ref(py));
        if let Some(sensor) = &sensor {
            sensor.borrow(py).check_wrap(py, axes)?;
        }
        let inner = if self.board_list.len() > 1 {
            take_plant(py, &self.boards, TAKEN)
        } else {
            take_plant(py, &self.plant, TAKEN)
        }?;
        match sensor {
            Some(sensor) => sensor.borrow(py).wrap(py, inner, axes),
            None => Ok(inner),
        }
    }
}

impl PySerialPlant {
    /// The device's HELLO limits against `cfg`, before the plant is taken (a refused config
    /// consumes nothing).
    pub(crate) fn check_device_limits(
        &self,
        py: Python<'_>,
        cfg: &ControllerConfig,
    ) -> PyResult<()> {
        if let Some(plant) = guard(py, &self.plant).as_ref() {
            return plant.check_config(cfg).map_err(|e| config_error(py, &e));
        }
        match guard(py, &self.boards).as_ref() {
            Some(multi) => multi.check_config(cfg).map_err(|e| config_error(py, &e)),
            None => Ok(()), // already taken: take() says so
        }
    }
}

/// Ask the device on `port` who it is (a plain HELLO; nothing is armed or moved) and return
/// its HELLO reply as a dict, as `SerialPlant.hello()` does. `SerialError` when the port
/// cannot be opened (missing, busy) or nothing answers within `timeout_ms`.
#[pyfunction]
#[pyo3(signature = (port, baudrate, timeout_ms))]
pub(crate) fn probe_port<'py>(
    py: Python<'py>,
    port: &str,
    baudrate: &Bound<'_, PyAny>,
    timeout_ms: &Bound<'_, PyAny>,
) -> PyResult<Bound<'py, PyDict>> {
    let baudrate: u32 = int_arg(baudrate, "baudrate")?;
    let timeout_ms: u64 = int_arg(timeout_ms, "timeout_ms")?;
    if !(10..=10_000).contains(&timeout_ms) {
        return Err(field_error(py, "timeout_ms", "must be in 10..=10000"));
    }
    let name = port.to_string();
    let hello = py
        .detach(|| {
            sfa_core::plant::serial::probe(&name, baudrate, Duration::from_millis(timeout_ms))
        })
        .map_err(|e| match e {
            sfa_core::CoreError::Timeout { .. } => to_py(
                py,
                sfa_core::CoreError::Serial {
                    port: name.clone(),
                    reason: e.to_string(),
                },
            ),
            other => to_py(py, other),
        })?;
    hello_dict(py, &hello)
}
