//! An emulator serving on its own named thread, owned by a handle whose `Drop` stops and joins
//! it, and the pseudo-terminal pair it can serve on. The Python `Emulator` and the tests both
//! run emulators through this.

use std::sync::Arc;
use std::thread::{self, JoinHandle};

use serialport::{SerialPort, TTYPort};
use sfa_core::error::CoreError;

use super::bench::Bench;
use super::control::{EmulatorControl, EmulatorStats};
use super::serve::Emulator;

/// Name of the serving thread.
pub const THREAD_NAME: &str = "sfa-emulator";

/// A pseudo-terminal pair. The emulator serves `master`; hosts open `path` (the slave
/// device). `slave` keeps the slave side open: with no open slave, reads on the master fail.
/// It is also a third handle to inject bytes into the host -> device direction.
pub struct Pty {
    pub master: TTYPort,
    pub slave: TTYPort,
    pub path: String,
}

impl Pty {
    pub fn open() -> Result<Self, CoreError> {
        let pty_error = |reason: String| CoreError::Serial {
            port: "pty pair".into(),
            reason,
        };
        let (master, slave) = TTYPort::pair().map_err(|e| pty_error(e.to_string()))?;
        let path = slave
            .name()
            .ok_or_else(|| pty_error("the pty has no name".into()))?;
        Ok(Self {
            master,
            slave,
            path,
        })
    }
}

/// An emulator serving on the thread [`THREAD_NAME`]. Dropping it stops serving and joins.
///
/// Invariant: the port (and `keep_open`) close only when the thread ends, so a host sees the
/// link drop exactly when `stop` returns or the handle is dropped.
pub struct RunningEmulator {
    /// Stop, reset, cut.
    pub control: Arc<EmulatorControl>,
    pub stats: Arc<EmulatorStats>,
    pub bench: Arc<Bench>,
    thread: Option<JoinHandle<(Emulator, Result<(), CoreError>)>>,
}

impl RunningEmulator {
    /// Serve `emulator` on `port` until stopped. `keep_open` (the slave end of a pty, say) is
    /// held open for as long as it serves.
    pub fn spawn(
        mut emulator: Emulator,
        port: Box<dyn SerialPort>,
        keep_open: Option<Box<dyn SerialPort>>,
    ) -> Result<Self, CoreError> {
        let (control, stats, bench) = (emulator.control(), emulator.stats(), emulator.bench());
        let thread = thread::Builder::new()
            .name(THREAD_NAME.into())
            .spawn(move || {
                let _keep_open = keep_open;
                let served = emulator.serve(port);
                (emulator, served)
            })
            .map_err(|e| CoreError::Thread(e.to_string()))?;
        Ok(Self {
            control,
            stats,
            bench,
            thread: Some(thread),
        })
    }

    /// True until serving ended (stopped, or the port failed).
    pub fn is_running(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Stop serving and wait for the thread; the port is closed when this returns. Gives back
    /// the emulator and what `serve` returned (None if already stopped).
    pub fn stop(&mut self) -> Option<(Emulator, Result<(), CoreError>)> {
        self.control.stop();
        let thread = self.thread.take()?;
        match thread.join() {
            Ok(done) => Some(done),
            // the serving thread panicked: there is no emulator to give back; say so loudly
            Err(payload) => std::panic::resume_unwind(payload),
        }
    }
}

impl Drop for RunningEmulator {
    fn drop(&mut self) {
        self.control.stop();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
