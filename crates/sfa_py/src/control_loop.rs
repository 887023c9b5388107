//! The running loop (`Loop`), sim commands, stats and the fault list.

use numpy::{PyArray1, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use sfa_core::environment::SimCommand;
use sfa_core::plant::Plant;
use sfa_core::runtime::histogram::Summary;
use sfa_core::runtime::sched::RealtimeOptions;
use sfa_core::runtime::telemetry::{self, flags};
use sfa_core::runtime::{check_config, ClockKind, Command, LoopHandle};
use sfa_core::{Fault, Mode};

use crate::args::{int_arg, int_arg_in};
use crate::config::{config_from_dict, config_to_dict};
use crate::errors::{config_error, field_error, to_py};
use crate::gil::signal_checker;
use crate::live::PyLiveServer;
use crate::plants::{PySerialPlant, PySimPlant};
use crate::python_plant::PyPythonPlant;
use crate::recorder::PyRecorder;
use sfa_core::control::Trajectory;
use sfa_core::record::{Compression, Encoding, RecordOptions, Recorder};
use std::collections::BTreeMap;

/// The running loop. Python's `softforce.Controller` wraps this.
///
/// Frozen and lock-free on this side: `LoopHandle` is `Sync` and never holds a lock across a
/// wait, so any Python thread may call any method while another waits in `run_for`. Every call
/// that can wait (run_for, stop, clear_fault's reconnect, telemetry's copy) detaches from the
/// interpreter first; the rest read atomics.
#[pyclass(module = "softforce._core", name = "Loop", frozen)]
pub(crate) struct PyLoop {
    handle: LoopHandle,
}

impl Drop for PyLoop {
    /// A Loop dropped unstopped (a Controller never stopped, then collected: `del ctl`, a
    /// notebook cell run again) stops here, in the interpreter's dealloc, with the GIL held.
    /// Detach for the join, as `stop` does: a PythonPlant's loop thread needs the GIL for the
    /// tick it may still run (the one latching a pending e-stop, or one in flight after a
    /// cancelled `run_for`), and joining it while holding the GIL deadlocked.
    fn drop(&mut self) {
        Python::attach(|py| py.detach(|| self.handle.stop()));
    }
}

/// A simulated-environment change from its name and values (N or mm, xyz; ml for "air").
pub(crate) fn sim_command(py: Python<'_>, kind: &str, values: &[f64]) -> PyResult<SimCommand> {
    SimCommand::from_name(kind, values).map_err(|e| config_error(py, &e))
}

pub(crate) fn summary_dict<'py>(py: Python<'py>, s: &Summary) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("count", s.count)?;
    d.set_item("mean_ns", s.mean_ns)?;
    d.set_item("p50_ns", s.p50_ns)?;
    d.set_item("p99_ns", s.p99_ns)?;
    d.set_item("p999_ns", s.p999_ns)?;
    d.set_item("max_ns", s.max_ns)?;
    Ok(d)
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
        let clock = ClockKind::from_name(clock).map_err(|e| config_error(py, &e))?;
        let mut options = RealtimeOptions::default();
        if let Some(rt) = realtime {
            if let Some(v) = rt.get_item("fifo_priority")? {
                // SCHED_FIFO's 1..=99, or 0 for SCHED_OTHER
                options.fifo_priority = int_arg_in(&v, "fifo_priority", 0, 99)?;
            }
            if let Some(v) = rt.get_item("lock_memory")? {
                options.lock_memory = v.extract()?;
            }
            if let Some(v) = rt.get_item("cpu")? {
                options.cpu = if v.is_none() {
                    None
                } else {
                    Some(int_arg(&v, "cpu")?)
                };
            }
            if let Some(v) = rt.get_item("require")? {
                options.require = v.extract()?;
            }
        }
        // Check the config before taking the plant: a refused config consumes nothing.
        let handle = if let Ok(sim) = plant.cast::<PySimPlant>() {
            let sim = sim.borrow();
            check_config(&cfg, sim.channels()).map_err(|e| config_error(py, &e))?;
            let robot = sim.take(py)?;
            py.detach(|| LoopHandle::start_simulated(cfg, robot, clock, options))
        } else if let Ok(model) = plant.cast::<PyPythonPlant>() {
            let model = model.borrow();
            check_config(&cfg, model.channels()).map_err(|e| config_error(py, &e))?;
            model.check(py, &cfg, clock)?;
            let robot = model.take(py)?;
            // The loop thread attaches to the interpreter each tick: detached here, and in
            // every later call that lets it tick (run_for, stop).
            py.detach(|| LoopHandle::start_simulated(cfg, robot, clock, options))
        } else if let Ok(serial) = plant.cast::<PySerialPlant>() {
            let serial = serial.borrow();
            check_config(&cfg, serial.channels).map_err(|e| config_error(py, &e))?;
            serial.check_device_limits(py, &cfg)?;
            let plant: Box<dyn Plant> = serial.take(py, cfg.m())?;
            py.detach(|| LoopHandle::start(cfg, plant, clock, options))
        } else {
            return Err(field_error(
                py,
                "plant",
                "must be a softforce SimPlant, PythonPlant or SerialPlant",
            ));
        }
        .map_err(|e| to_py(py, e))?;
        Ok(Self { handle })
    }

    /// Telemetry record fields: (name, offset, length, "float" | "int").
    fn fields(&self) -> Vec<(&'static str, usize, usize, &'static str)> {
        self.handle
            .layout()
            .fields()
            .into_iter()
            .map(|f| (f.name, f.offset, f.len, f.kind.name()))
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
        self.handle.clock().name()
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

    /// ZERO the serial device's volume counters where the pumps are (idle, no fault), confirmed
    /// by the device; volume hold and force control are allowed again afterwards.
    fn zero_volumes(&self, py: Python<'_>) -> PyResult<()> {
        py.detach(|| self.handle.zero_volumes())
            .map_err(|e| to_py(py, e))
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

    /// Declare whether the tip may be in contact (online re-calibration runs out of contact).
    fn set_contact(&self, py: Python<'_>, in_contact: bool) -> PyResult<()> {
        py.detach(|| self.handle.set_contact(in_contact))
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

    /// A simulated-environment change: kind "free" | "load" | "clamp" | "displace" | "air" |
    /// "sensor_stuck" | "sensor_offset" | "sensor_healthy", with `values` (load: force_n[3];
    /// displace: offset_mm[3]; air: [ml]; sensor_stuck: [channel, kPa]; sensor_offset:
    /// [channel, kPa, duration_s]; sensor_healthy: [channel]).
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
        d.set_item("mode", Mode::name_of(s.mode))?;
        d.set_item("online_updates", s.online_updates)?;
        d.set_item("online_k_v_diag", s.online_k_v_diag)?;
        d.set_item("online_p0", s.online_p0)?;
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

    /// Play a force trajectory: knots at `times_s` with `forces_n` (knots x m, flat, N) and a
    /// hold flag per knot (the segment after it holds instead of ramping). Validated against
    /// the running config first (ConfigError naming `trajectory` and the knot).
    fn play(
        &self,
        py: Python<'_>,
        times_s: Vec<f64>,
        forces_n: Vec<f64>,
        hold: Vec<bool>,
    ) -> PyResult<()> {
        let cfg = py.detach(|| self.handle.config());
        let trajectory =
            Trajectory::new(&times_s, &forces_n, &hold, &cfg).map_err(|e| config_error(py, &e))?;
        py.detach(|| self.handle.play(trajectory))
            .map_err(|e| to_py(py, e))
    }

    /// A trajectory is being played.
    #[getter]
    fn playing(&self) -> bool {
        self.handle.is_playing()
    }

    /// Start recording every record, mode and fault change and command to a new MCAP file at
    /// `path`, with `metadata` (name -> {key: value}) as MCAP metadata. The file is created
    /// before this returns (RecordingError if it cannot be). `encoding`: "protobuf" | "json"
    /// (of /telemetry); `compression`: "zstd" | "lz4" | "none" (of the chunks); another value
    /// is a ConfigError naming it.
    #[pyo3(signature = (path, metadata=BTreeMap::new(), encoding="protobuf", compression="zstd"))]
    fn record(
        &self,
        py: Python<'_>,
        path: std::path::PathBuf,
        metadata: BTreeMap<String, BTreeMap<String, String>>,
        encoding: &str,
        compression: &str,
    ) -> PyResult<PyRecorder> {
        let one_of = |names: &[&str]| format!("must be one of {}", names.join(", "));
        let options = RecordOptions {
            encoding: Encoding::from_name(encoding).ok_or_else(|| {
                field_error(
                    py,
                    "encoding",
                    format!("{}; got {encoding:?}", one_of(&Encoding::NAMES)),
                )
            })?,
            compression: Compression::from_name(compression).ok_or_else(|| {
                field_error(
                    py,
                    "compression",
                    format!("{}; got {compression:?}", one_of(&Compression::NAMES)),
                )
            })?,
        };
        let metadata: Vec<_> = metadata.into_iter().collect();
        let inner = py
            .detach(|| Recorder::start(&self.handle, &path, &metadata, options))
            .map_err(|e| to_py(py, e))?;
        Ok(PyRecorder { inner })
    }

    /// Serve the loop live to Foxglove (a WebSocket server on `host`:`port`, 0 = a free
    /// port) at `rate_hz` records per second of wall time. The server is bound before this
    /// returns: a port in use is a ConfigError naming `port`.
    #[pyo3(signature = (host, port, rate_hz))]
    fn serve_live(
        &self,
        py: Python<'_>,
        host: String,
        port: &Bound<'_, PyAny>,
        rate_hz: f64,
    ) -> PyResult<PyLiveServer> {
        let port: u16 = int_arg(port, "port")?;
        let options = sfa_live::LiveOptions {
            host,
            port,
            rate_hz,
        };
        let inner = py
            .detach(|| sfa_live::LiveServer::start(&self.handle, options))
            .map_err(|e| to_py(py, e))?;
        Ok(PyLiveServer { inner })
    }

    /// Test hook: the loop thread panics at its next tick boundary.
    fn _inject_panic(&self, py: Python<'_>) -> PyResult<()> {
        self.handle
            .send(Command::InjectPanic)
            .map_err(|e| to_py(py, e))
    }

    /// Test hook: the next tick overruns by `periods` periods (virtual clock: that many slots
    /// are skipped, deterministically; real-time: the tick sleeps that long, as a descheduled
    /// thread would).
    fn _inject_stall(&self, py: Python<'_>, periods: u32) -> PyResult<()> {
        self.handle
            .send(Command::InjectStall { periods })
            .map_err(|e| to_py(py, e))
    }
}

/// Every fault's (code, name), from the one list in sfa_core.
pub(crate) fn fault_names() -> Vec<(u8, &'static str)> {
    Fault::ALL.iter().map(|f| (*f as u8, f.name())).collect()
}

/// Every fault's (name, authority, is a limit fault), from the one list in sfa_core.
pub(crate) fn fault_authority() -> Vec<(&'static str, &'static str, bool)> {
    Fault::ALL
        .iter()
        .map(|f| (f.name(), f.authority().name(), f.is_limit()))
        .collect()
}

/// May a procedure clear the fault `name` and go on (`sfa_core::control::may_step_past`)?
#[pyfunction]
#[pyo3(signature = (name, *, simulated, allow_faults))]
pub(crate) fn may_step_past(name: &str, simulated: bool, allow_faults: bool) -> PyResult<bool> {
    let fault = Fault::from_name(name).ok_or_else(|| {
        pyo3::exceptions::PyValueError::new_err(format!("no fault is called {name:?}"))
    })?;
    Ok(sfa_core::control::may_step_past(
        fault,
        simulated,
        allow_faults,
    ))
}

/// Every telemetry flag's (name, bit, meaning), from the one list in sfa_core.
pub(crate) fn flag_names() -> Vec<(&'static str, u32, &'static str)> {
    flags::ALL
        .iter()
        .map(|f| (f.name, f.bit, f.meaning))
        .collect()
}

/// Every mode's (code, name), from the one list in sfa_core.
pub(crate) fn mode_names() -> Vec<(u8, &'static str)> {
    (0u8..).zip(Mode::NAMES).collect()
}

/// Every telemetry field's (name, "float" | "int", size "1" | "n" | "m", unit), whatever n and
/// m, from the one list in sfa_core.
pub(crate) fn telemetry_fields() -> Vec<(&'static str, &'static str, &'static str, &'static str)> {
    telemetry::FIELDS
        .iter()
        .map(|f| (f.name, f.kind.name(), f.size.name(), f.unit))
        .collect()
}
