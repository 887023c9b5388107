//! The control law: pure functions (`filter`, `estimator`, `pid`), the configuration they
//! read (`config`), and one step of the loop with its modes and faults (`step`). Nothing here
//! knows of clocks, threads or I/O.

pub mod config;
pub mod estimator;
pub mod filter;
pub mod geometry;
pub mod pid;
pub mod step;

pub use config::ControllerConfig;
pub use step::{ControlStep, Fault, Mode};
