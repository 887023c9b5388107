//! sfa_core: intrinsic force sensing and control for hydraulic soft robots
//! (Lindenroth et al., "Towards intrinsic force sensing and control in parallel soft robots").
//!
//! Pure Rust, no pyo3, no simulator. Four folders, one job each:
//! - [`control`]: the law as small pure functions (`filter`, `estimator`, `pid`), its
//!   configuration, and one control step with its modes and faults;
//! - [`runtime`]: the loop's handle and worker thread, stats and histograms, and OS real-time
//!   scheduling (`sched`);
//! - [`plant`]: the robot behind one trait, and the serial pump host built on `sfa_proto`;
//! - [`record`]: lossless recording of the loop to MCAP, on its own thread;
//!
//! and below all of them, what they share: [`sample`] (one measurement, the channel and axis
//! bounds, the device flags) and [`telemetry`] (the record layout the step writes).
//!
//! The simulated robot and the device emulator are in `sfa_sim`; see `ARCHITECTURE.md`.

pub mod control;
pub mod error;
pub mod plant;
pub mod record;
pub mod runtime;
pub mod sample;
pub mod telemetry;

pub use control::{ControllerConfig, Fault, Mode};
pub use error::{ConfigError, CoreError};
pub use plant::{Plant, Sample, SimCommand, MAX_AXES, MAX_CHANNELS};
pub use runtime::{ClockKind, Command, LoopHandle, Stats};
