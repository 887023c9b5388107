//! Locks and signal checks around the GIL, shared by every wrapper: below them all, so no
//! wrapper imports the module root.

use std::sync::{Mutex, MutexGuard};

use pyo3::prelude::*;
use pyo3::sync::MutexExt;

/// Lock a mutex of the binding without holding the GIL while waiting for it (pyo3's
/// `lock_py_attached`), so no lock can deadlock against the interpreter. A poisoned lock still
/// holds consistent data here (each critical section is a plain move or copy).
pub(crate) fn guard<'a, T>(py: Python<'_>, m: &'a Mutex<T>) -> MutexGuard<'a, T> {
    m.lock_py_attached(py).unwrap_or_else(|e| e.into_inner())
}

/// Poll for Python signals from a thread that released the GIL; remember the first error.
pub(crate) fn signal_checker(slot: &mut Option<PyErr>) -> impl FnMut() -> bool + '_ {
    move || match Python::attach(|py| py.check_signals()) {
        Ok(()) => true,
        Err(e) => {
            *slot = Some(e);
            false
        }
    }
}
