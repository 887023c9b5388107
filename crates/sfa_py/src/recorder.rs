//! `Recorder`: an MCAP recording of a running loop (sfa_core's `record::Recorder`).

use pyo3::prelude::*;
use pyo3::types::PyDict;

use sfa_core::record::{RecordStats, Recorder};

use crate::errors::to_py;

/// A recording in progress. `stop()` writes everything up to now, finishes the file and joins
/// the recorder thread (GIL released); dropping the object does the same.
#[pyclass(module = "softforce._core", name = "Recorder", frozen)]
pub(crate) struct PyRecorder {
    pub(crate) inner: Recorder,
}

fn stats_dict<'py>(py: Python<'py>, s: &RecordStats) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("records", s.records)?;
    d.set_item("dropped", s.dropped)?;
    d.set_item("events", s.events)?;
    d.set_item("payload_bytes", s.payload_bytes)?;
    d.set_item("error", s.error.clone())?;
    Ok(d)
}

#[pymethods]
impl PyRecorder {
    /// records, dropped, events, payload_bytes, error (None or the I/O error that ended it).
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        stats_dict(py, &self.inner.stats())
    }

    /// Finish the file and join the thread; raises RecordingError if an I/O error ended it.
    fn stop<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let stats = py.detach(|| self.inner.stop()).map_err(|e| to_py(py, e))?;
        stats_dict(py, &stats)
    }

    /// Say what ended the run (a signal's name: "SIGINT", "SIGTERM"), written as `ended_by`
    /// when the file is finished. Never blocks for long: safe in a Python signal handler.
    fn set_ended_by(&self, cause: &str) {
        self.inner.set_ended_by(cause);
    }

    #[getter]
    fn path(&self) -> String {
        self.inner.path().display().to_string()
    }

    /// The recording has ended (stopped, the loop ended, or an I/O error).
    #[getter]
    fn finished(&self) -> bool {
        self.inner.is_finished()
    }
}
