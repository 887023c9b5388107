//! The control law: pure functions, the configuration they read, and one step of the loop with
//! its modes and faults, the sensor plausibility checks, force trajectories and its online
//! re-calibration. Nothing here knows of clocks, threads or I/O.

/// The configuration the pure functions read.
pub mod config;
/// Pure functions of the law.
pub mod estimator;
/// The step's faults.
pub mod fault;
/// Pure functions of the law.
pub mod filter;
/// Pure functions of the law.
pub mod geometry;
/// The step's modes.
pub mod mode;
/// The step's online re-calibration.
pub mod online;
/// Pure functions of the law.
pub mod pid;
/// The step's sensor plausibility checks.
pub mod plausibility;
/// One step of the loop.
pub mod step;
/// The step's force trajectories.
pub mod trajectory;

pub use config::ControllerConfig;
pub use fault::{may_step_past, Authority, Fault};
pub use mode::Mode;
pub use step::ControlStep;
pub use trajectory::{Playback, Trajectory};
