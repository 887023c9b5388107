//! `LiveServer`: the Foxglove live view of a running loop (`sfa_live::LiveServer`).

use pyo3::prelude::*;
use pyo3::types::PyDict;

use sfa_live::{LiveServer, LiveStats};

/// A live view being served. `stop()` closes the server and joins its thread (GIL released);
/// dropping the object does the same.
#[pyclass(module = "softforce._core", name = "LiveServer", frozen)]
pub(crate) struct PyLiveServer {
    pub(crate) inner: LiveServer,
}

fn stats_dict<'py>(py: Python<'py>, s: &LiveStats) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("records", s.records)?;
    d.set_item("events", s.events)?;
    d.set_item("idle_periods", s.idle_periods)?;
    d.set_item("torn_reads", s.torn_reads)?;
    d.set_item("clients", s.clients)?;
    Ok(d)
}

#[pymethods]
impl PyLiveServer {
    /// records, events, idle_periods, torn_reads, clients.
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        stats_dict(py, &self.inner.stats())
    }

    /// Close the server and join its thread; returns the final counters. Idempotent.
    fn stop<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let stats = py.detach(|| self.inner.stop());
        stats_dict(py, &stats)
    }

    #[getter]
    fn port(&self) -> u16 {
        self.inner.port()
    }

    #[getter]
    fn host(&self) -> String {
        self.inner.host().to_string()
    }

    #[getter]
    fn url(&self) -> String {
        self.inner.url()
    }

    #[getter]
    fn rate_hz(&self) -> f64 {
        self.inner.rate_hz()
    }

    /// The server has ended (stopped, or the loop ended).
    #[getter]
    fn finished(&self) -> bool {
        self.inner.is_finished()
    }
}
