//! The control law: pure functions (`filter`, `estimator`, `pid`, `geometry`), the
//! configuration they read (`config`), and one step of the loop (`step`) with its modes
//! (`mode`) and faults (`fault`), the sensor plausibility checks (`plausibility`), force trajectories (`trajectory`) and its online
//! re-calibration (`online`). Nothing here knows of clocks, threads or I/O.

pub mod config;
pub mod estimator;
pub mod fault;
pub mod filter;
pub mod geometry;
pub mod mode;
pub mod online;
pub mod pid;
pub mod plausibility;
pub mod step;
pub mod trajectory;

pub use config::ControllerConfig;
pub use fault::{may_step_past, Authority, Fault};
pub use mode::Mode;
pub use step::ControlStep;
pub use trajectory::{Playback, Trajectory};
