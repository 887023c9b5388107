//! `PythonPlant`: a simulated robot whose physics is a Python object the user wrote, driven by
//! the loop on the virtual clock.

// Design: the loop thread calls the model every tick (`read()` before the step, `write()` after
// it), attaching to the interpreter for each call. That is sound only on the virtual clock,
// where ticks run while the Python caller waits in `run_for` with the GIL released; the real
// time clock is refused (`PyLoop::new`), because no Python call has a bounded duration. sfa_core
// stays free of pyo3: this file owns the `Plant` impl holding the `Py<PyAny>`.
//
// Invariant: once the model raised (or returned a malformed reading) it is never called again,
// since its state is unknown; `link_fault()` then reports `plant_error` every tick, the reads
// repeat the last good sample, and the message stays readable in `PythonPlant.error`.
// `safe_stop` never calls Python: it runs as the loop thread ends, where a Python call could
// only add an unbounded wait to the stop. Every join of the loop thread detaches from the
// interpreter first (`PyLoop::stop`, and `PyLoop`'s drop for a Loop collected unstopped): the
// tick a shutdown may still run (a pending e-stop's, or one in flight after a cancelled
// `run_for`) calls the model, and needs the GIL.
//
// Cost: a thread the interpreter does not know gets a new thread state at every attach and
// loses it at the detach (in CPython 3.11 with a fresh frame stack chunk, an mmap and a
// munmap): about 25 us per call, two calls a tick. The loop thread therefore keeps one thread
// state for its whole life (`keep_thread_state`), made at its first call and never freed
// (freeing it would take the GIL once more as the thread ends, in `safe_stop`'s place): one
// thread state per PythonPlant, a few kB.

use std::sync::{Arc, Mutex};

use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use sfa_core::control::{ControllerConfig, Fault};
use sfa_core::environment::{SimCommand, SimRobot};
use sfa_core::plant::{Plant, Sample, MAX_AXES, MAX_CHANNELS};
use sfa_core::runtime::ClockKind;
use sfa_core::ConfigError as CoreConfigError;

use crate::errors::config_error;
use crate::gil::guard;

/// The keys a model's `read()` may return; the first two are required.
const KEYS: [&str; 4] = [
    "pressure_kpa",
    "volume_ml",
    "force_true_n",
    "extension_true_mm",
];

/// Why the model was stopped: the text (which call, the exception) and the exception itself.
struct Failure {
    text: String,
    exception: Option<PyErr>,
}

type SharedFailure = Arc<Mutex<Option<Failure>>>;

/// What `read()` returned, checked: the model's sizes, every value finite (the reference
/// sensors may be NaN: no valid sample this tick, as a Net F/T's stale one).
struct Reading {
    pressure_kpa: Vec<f64>,
    volume_ml: Vec<f64>,
    force_true_n: Option<Vec<f64>>,
    extension_true_mm: Option<Vec<f64>>,
}

/// The values under `key`: a sequence of floats (a list, a tuple, a numpy array).
fn values(value: &Bound<'_, PyAny>, key: &str) -> Result<Vec<f64>, CoreConfigError> {
    value.extract::<Vec<f64>>().map_err(|_| {
        CoreConfigError::new(
            key,
            "read() must give a sequence of numbers (a list, a tuple or a numpy array)",
        )
    })
}

/// `read()`'s dict parsed and checked; `sizes` the model's (n, axes) once known (None: the
/// first read, which fixes them). The error names the key and the rule.
fn parse_reading(
    result: &Bound<'_, PyAny>,
    sizes: Option<(usize, usize)>,
) -> Result<Reading, CoreConfigError> {
    let reading = extract_reading(result)?;
    let first = (
        reading.pressure_kpa.len(),
        reading.force_true_n.as_ref().map_or(0, Vec::len),
    );
    check_sizes(&reading, sizes.unwrap_or(first), sizes.is_none())?;
    check_finite(&reading)?;
    Ok(reading)
}

/// The keys of `read()`'s dict as numbers: the two required, the two optional (absent or
/// None: no such sensor), and no other key (a typo is refused, not dropped).
fn extract_reading(result: &Bound<'_, PyAny>) -> Result<Reading, CoreConfigError> {
    let dict = result.cast::<PyDict>().map_err(|_| {
        let got = result
            .get_type()
            .name()
            .map_or_else(|_| "?".into(), |n| n.to_string());
        CoreConfigError::new(
            "read",
            format!("must return a dict with pressure_kpa and volume_ml; got {got}"),
        )
    })?;
    for key in dict.keys() {
        let name = key.extract::<String>().unwrap_or_else(|_| key.to_string());
        if !KEYS.contains(&name.as_str()) {
            return Err(CoreConfigError::new(
                name,
                format!("read() returned an unknown key; known: {}", KEYS.join(", ")),
            ));
        }
    }
    let get = |key: &str| dict.get_item(key).ok().flatten().filter(|v| !v.is_none());
    let required = |key: &str| match get(key) {
        Some(value) => values(&value, key),
        None => Err(CoreConfigError::new(
            key,
            "missing from read()'s dict (n values, one per actuator)",
        )),
    };
    let optional = |key: &str| get(key).map(|v| values(&v, key)).transpose();
    Ok(Reading {
        pressure_kpa: required("pressure_kpa")?,
        volume_ml: required("volume_ml")?,
        force_true_n: optional("force_true_n")?,
        extension_true_mm: optional("extension_true_mm")?,
    })
}

/// Every sequence of the model's size: n per actuator, `axes` of the reference force (0:
/// none, and then none may appear). `first`: these sizes come from this very reading.
fn check_sizes(r: &Reading, (n, axes): (usize, usize), first: bool) -> Result<(), CoreConfigError> {
    if first && !(1..=MAX_CHANNELS).contains(&n) {
        return Err(CoreConfigError::new(
            "pressure_kpa",
            format!("needs 1..={MAX_CHANNELS} values (one per actuator); got {n}"),
        ));
    }
    if first && axes > MAX_AXES {
        return Err(CoreConfigError::new(
            "force_true_n",
            format!("needs at most {MAX_AXES} values (one per force axis); got {axes}"),
        ));
    }
    let sized = |key: &str, v: Option<&Vec<f64>>, len: usize, what: &str| match v {
        Some(v) if v.len() != len => Err(CoreConfigError::new(
            key,
            format!("read() gave {} values; the model has {len} {what}", v.len()),
        )),
        _ => Ok(()),
    };
    sized("pressure_kpa", Some(&r.pressure_kpa), n, "actuators")?;
    sized("volume_ml", Some(&r.volume_ml), n, "actuators")?;
    sized(
        "extension_true_mm",
        r.extension_true_mm.as_ref(),
        n,
        "actuators",
    )?;
    sized("force_true_n", r.force_true_n.as_ref(), axes, "force axes")?;
    if axes > 0 && r.force_true_n.is_none() {
        return Err(CoreConfigError::new(
            "force_true_n",
            format!("missing from read(), which gave {axes} force axes before"),
        ));
    }
    Ok(())
}

/// Pressures and volumes finite; the reference sensors finite or NaN (no valid sample this
/// tick, as a Net F/T's stale one).
fn check_finite(r: &Reading) -> Result<(), CoreConfigError> {
    let finite = |key: &str, v: Option<&Vec<f64>>, nan_ok: bool| {
        let bad = v.and_then(|v| {
            v.iter()
                .position(|x| !(x.is_finite() || (nan_ok && x.is_nan())))
                .map(|i| (i, v[i]))
        });
        match bad {
            None => Ok(()),
            Some((i, x)) => Err(CoreConfigError::new(
                key,
                format!(
                    "read() gave {x} at index {i}; every value must be finite{}",
                    if nan_ok {
                        " or NaN (no valid sample)"
                    } else {
                        ""
                    }
                ),
            )),
        }
    };
    finite("pressure_kpa", Some(&r.pressure_kpa), false)?;
    finite("volume_ml", Some(&r.volume_ml), false)?;
    finite("force_true_n", r.force_true_n.as_ref(), true)?;
    finite("extension_true_mm", r.extension_true_mm.as_ref(), true)
}

/// The model's name for messages: its class.
fn model_name(model: &Bound<'_, PyAny>) -> String {
    model
        .get_type()
        .name()
        .map_or_else(|_| "the model".into(), |n| n.to_string())
}

/// The `Plant` the loop drives: the model behind the `Plant` calls.
struct ModelPlant {
    model: Py<PyAny>,
    name: String,
    n: usize,
    axes: usize,
    /// The last good sample, with the model's physics time.
    sample: Sample,
    /// The flow of the last `write` (ml/s), for `elapse`.
    flow_ml_s: [f64; MAX_CHANNELS],
    failure: SharedFailure,
    failed: bool,
    /// The loop thread has its own thread state (`keep_thread_state`).
    thread_state_kept: bool,
}

/// Give the calling thread a thread state of its own and release the GIL, keeping the state:
/// each later `Python::attach` on this thread then only takes the GIL.
fn keep_thread_state() {
    // SAFETY: the interpreter is initialised (a PythonPlant was made by it); Ensure takes the
    // GIL with a new thread state for this thread, SaveThread releases the GIL and keeps the
    // state registered for the thread (its gilstate counter stays at 1, so no later Release
    // frees it).
    unsafe {
        let _ = pyo3::ffi::PyGILState_Ensure();
        let _ = pyo3::ffi::PyEval_SaveThread();
    }
}

impl ModelPlant {
    /// `Python::attach` on the loop thread, through its kept thread state.
    fn attach<R>(&mut self, f: impl FnOnce(&mut Self, Python<'_>) -> R) -> R {
        if !self.thread_state_kept {
            keep_thread_state();
            self.thread_state_kept = true;
        }
        Python::attach(|py| f(self, py))
    }

    /// Stop calling the model: keep why (`call` said, then the exception or the bad key).
    fn fail(&mut self, py: Python<'_>, call: &str, err: Failed) {
        self.failed = true;
        let (text, exception) = match err {
            Failed::Raised(e) => {
                let text = format!("{}.{call} raised {e}", self.name);
                (text, Some(e.clone_ref(py)))
            }
            Failed::Malformed(e) => (format!("{}.{call}: {e}", self.name), None),
        };
        *guard(py, &self.failure) = Some(Failure { text, exception });
    }

    fn read_model(&self, py: Python<'_>) -> Result<Reading, Failed> {
        let result = self
            .model
            .bind(py)
            .call_method0("read")
            .map_err(Failed::Raised)?;
        parse_reading(&result, Some((self.n, self.axes))).map_err(Failed::Malformed)
    }

    fn store(&mut self, r: &Reading) {
        let n = self.n;
        self.sample.pressure_kpa[..n].copy_from_slice(&r.pressure_kpa);
        self.sample.volume_ml[..n].copy_from_slice(&r.volume_ml);
        if let Some(f) = &r.force_true_n {
            self.sample.force_true_n[..f.len()].copy_from_slice(f);
        }
        if let Some(e) = &r.extension_true_mm {
            self.sample.extension_true_mm[..n].copy_from_slice(e);
        }
    }

    /// Call `method` with `args` if the model has it: false (nothing changed) if it has not;
    /// an exception fails the plant.
    fn call_optional<A>(&mut self, method: &str, args: A) -> bool
    where
        A: for<'py> pyo3::call::PyCallArgs<'py>,
    {
        if self.failed {
            return false;
        }
        self.attach(|this, py| {
            let model = this.model.bind(py).clone();
            if !model.hasattr(method).unwrap_or(false) {
                return false;
            }
            match model.call_method1(method, args) {
                Ok(_) => true,
                Err(e) => {
                    this.fail(py, &format!("{method}()"), Failed::Raised(e));
                    false
                }
            }
        })
    }
}

enum Failed {
    Raised(PyErr),
    Malformed(CoreConfigError),
}

impl Plant for ModelPlant {
    fn channels(&self) -> usize {
        self.n
    }
    fn axes(&self) -> usize {
        self.axes
    }
    fn read(&mut self, out: &mut Sample) {
        if !self.failed {
            let reading = self.attach(|this, py| match this.read_model(py) {
                Ok(r) => Some(r),
                Err(e) => {
                    this.fail(py, "read()", e);
                    None
                }
            });
            if let Some(r) = reading {
                self.store(&r);
            }
        }
        *out = self.sample;
        out.fresh = !self.failed; // the model is sampled every tick while it lives
    }
    fn write(&mut self, flow_cmd_ml_s: &[f64], period_s: f64) {
        let n = self.n;
        for i in 0..n {
            let q = flow_cmd_ml_s.get(i).copied().unwrap_or(0.0);
            self.flow_ml_s[i] = if q.is_finite() { q } else { 0.0 };
        }
        self.advance(period_s);
    }
    fn link_fault(&self) -> Option<Fault> {
        self.failed.then_some(Fault::PlantError)
    }
    /// The model's force axes must be the configuration's (or none: no reference sensor).
    fn check_config(&self, cfg: &ControllerConfig) -> Result<(), CoreConfigError> {
        if self.axes != 0 && self.axes != cfg.m() {
            return Err(CoreConfigError::new(
                "force_true_n",
                format!(
                    "the model reports {} force axes; the configuration has m = {}",
                    self.axes,
                    cfg.m()
                ),
            ));
        }
        Ok(())
    }
    /// An injected stall's skipped slots: the model runs them with the last flow.
    fn elapse(&mut self, extra_s: f64) {
        self.advance(extra_s);
    }
}

impl ModelPlant {
    /// `write(flow_ml_s, dt_s)` on the model, and the physics time advanced.
    fn advance(&mut self, dt_s: f64) {
        if self.failed || !(dt_s.is_finite() && dt_s > 0.0) {
            return;
        }
        let n = self.n;
        self.attach(|this, py| {
            let called = PyList::new(py, &this.flow_ml_s[..n])
                .and_then(|flow| this.model.bind(py).call_method1("write", (flow, dt_s)));
            match called {
                Ok(_) => this.sample.time_s += dt_s,
                Err(e) => this.fail(py, "write()", Failed::Raised(e)),
            }
        });
    }
}

impl SimRobot for ModelPlant {
    /// Free, clamp and load go to the model's `release()`, `clamp()` and `set_load(force_n)`
    /// (a float, z, for a model of at most one force axis; else (x, y, z)); displace and air
    /// to `displace(offset_mm)` and `set_air_volume(ml)`. False where the model lacks the
    /// method (Python's `PythonPlant` says so before sending); transducer faults are the
    /// model's own business (false).
    fn sim_command(&mut self, command: &SimCommand) -> bool {
        match *command {
            SimCommand::Free => self.call_optional("release", ()),
            SimCommand::Clamp => self.call_optional("clamp", ()),
            SimCommand::Load { force_n } if self.axes <= 1 => {
                self.call_optional("set_load", (force_n[2],))
            }
            SimCommand::Load { force_n } => {
                self.call_optional("set_load", ((force_n[0], force_n[1], force_n[2]),))
            }
            SimCommand::Displace { offset_mm } => {
                self.call_optional("displace", ((offset_mm[0], offset_mm[1], offset_mm[2]),))
            }
            SimCommand::AirVolume { ml } => self.call_optional("set_air_volume", (ml,)),
            SimCommand::Transducer { .. } => false,
        }
    }
}

/// A robot model written in Python, in the loop on the virtual clock. Consumed by the
/// Controller that drives it.
#[pyclass(module = "softforce._core", name = "PythonPlant")]
pub(crate) struct PyPythonPlant {
    model: Py<PyAny>,
    name: String,
    n: usize,
    axes: usize,
    plant: Mutex<Option<ModelPlant>>,
    failure: SharedFailure,
}

#[pymethods]
impl PyPythonPlant {
    /// `model` has `read()` (a dict: pressure_kpa and volume_ml, n values each; optionally
    /// force_true_n, m values, and extension_true_mm, n values) and `write(flow_ml_s, dt_s)`.
    /// Its first `read()` is called here and fixes n and m; a malformed one is a ConfigError
    /// naming the key.
    #[new]
    fn new(py: Python<'_>, model: Bound<'_, PyAny>) -> PyResult<Self> {
        let name = model_name(&model);
        for method in ["read", "write"] {
            let callable = model
                .getattr(method)
                .map(|m| m.is_callable())
                .unwrap_or(false);
            if !callable {
                return Err(config_error(
                    py,
                    &CoreConfigError::new(
                        "model",
                        format!(
                            "{name} has no {method}() method; a model needs read() and \
                             write(flow_ml_s, dt_s)"
                        ),
                    ),
                ));
            }
        }
        let first = model.call_method0("read")?;
        let reading = parse_reading(&first, None).map_err(|e| {
            config_error(
                py,
                &CoreConfigError::new(e.field.clone(), format!("{name}.read(): {}", e.rule)),
            )
        })?;
        let n = reading.pressure_kpa.len();
        let axes = reading.force_true_n.as_ref().map_or(0, Vec::len);
        let failure: SharedFailure = Arc::new(Mutex::new(None));
        let mut plant = ModelPlant {
            model: model.clone().unbind(),
            name: name.clone(),
            n,
            axes,
            sample: Sample::default(),
            flow_ml_s: [0.0; MAX_CHANNELS],
            failure: failure.clone(),
            failed: false,
            thread_state_kept: false,
        };
        plant.store(&reading);
        Ok(Self {
            model: model.unbind(),
            name,
            n,
            axes,
            plant: Mutex::new(Some(plant)),
            failure,
        })
    }

    /// The model object.
    #[getter]
    fn model(&self, py: Python<'_>) -> Py<PyAny> {
        self.model.clone_ref(py)
    }

    /// The model's class name.
    #[getter]
    fn name(&self) -> &str {
        &self.name
    }

    /// Number of actuators (pump channels), n: the length of read()'s pressure_kpa.
    #[getter]
    pub(crate) fn channels(&self) -> usize {
        self.n
    }

    /// Number of reference force axes (the length of read()'s force_true_n; 0 without).
    #[getter]
    fn axes(&self) -> usize {
        self.axes
    }

    /// True while no Controller has taken this plant.
    #[getter]
    fn available(&self, py: Python<'_>) -> bool {
        guard(py, &self.plant).is_some()
    }

    /// Why the model was stopped (fault plant_error): the call and the exception or the
    /// malformed key; None while it runs.
    #[getter]
    fn error(&self, py: Python<'_>) -> Option<String> {
        guard(py, &self.failure).as_ref().map(|f| f.text.clone())
    }

    /// The exception the model raised (None: it has not, or its reading was malformed).
    #[getter]
    fn exception(&self, py: Python<'_>) -> Option<Py<PyAny>> {
        guard(py, &self.failure)
            .as_ref()
            .and_then(|f| f.exception.as_ref())
            .map(|e| e.value(py).clone().into_any().unbind())
    }
}

impl PyPythonPlant {
    /// The config against the model before the plant is taken (a refusal consumes nothing):
    /// the virtual clock only, and the model's force axes the config's.
    pub(crate) fn check(
        &self,
        py: Python<'_>,
        cfg: &ControllerConfig,
        clock: ClockKind,
    ) -> PyResult<()> {
        if clock != ClockKind::Virtual {
            return Err(config_error(
                py,
                &CoreConfigError::new(
                    "clock",
                    "a PythonPlant runs on the virtual clock only: the loop calls the model \
                     under the GIL every tick, and no Python call has a bounded time",
                ),
            ));
        }
        match guard(py, &self.plant).as_ref() {
            Some(plant) => plant.check_config(cfg).map_err(|e| config_error(py, &e)),
            None => Ok(()), // already taken: take() says so
        }
    }

    pub(crate) fn take(&self, py: Python<'_>) -> PyResult<Box<dyn SimRobot>> {
        crate::plants::take_robot(
            py,
            &self.plant,
            "this PythonPlant already drives a Controller; make a new PythonPlant",
        )
    }
}
