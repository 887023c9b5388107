//! sfa_core: intrinsic force sensing and control for hydraulic soft robots
//! (Lindenroth et al., "Towards intrinsic force sensing and control in parallel soft robots").
//!
//! Pure Rust, no pyo3, no simulator (the simulated robot and the device emulator are in
//! `sfa_sim`); `ARCHITECTURE.md` is the map.

/// The law as small pure functions (`filter`, `estimator`, `pid`), its configuration, and one
/// control step with its modes and faults.
pub mod control;
/// What changes around a simulated robot (`SimCommand`), and the queue that applies it at a
/// tick boundary: kept out of the `Plant` trait and the loop's commands.
pub mod environment;
pub mod error;
/// The robot behind one trait, and the serial pump host built on `sfa_proto`.
pub mod plant;
/// Lossless recording of the loop to MCAP, on its own thread.
pub mod record;
/// The loop's handle and worker thread, stats and histograms, and OS real-time scheduling
/// (`sched`).
pub mod runtime;
/// Below `control`, `runtime`, `plant` and `record`, what they share: one measurement, the
/// channel and axis bounds, the device flags.
pub mod sample;
/// Below the folders too: the record layout the step writes.
pub mod telemetry;

pub use control::{ControllerConfig, Fault, Mode};
pub use environment::{SimCommand, SimRobot};
pub use error::{ConfigError, CoreError};
pub use plant::{Plant, Sample, MAX_AXES, MAX_CHANNELS};
pub use runtime::{ClockKind, Command, LoopHandle, Stats};
