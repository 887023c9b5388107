//! sfa_core: intrinsic force sensing and control for hydraulic soft robots
//! (Lindenroth et al., "Towards intrinsic force sensing and control in parallel soft robots").
//!
//! Pure Rust, no pyo3. The math lives in small pure functions (`filter`, `estimator`, `pid`),
//! the robot behind one trait (`plant`: the simulator in `sim`, serial pumps in `serial`),
//! and the real-time machinery in `runtime`.

pub mod config;
pub mod control;
pub mod emulator;
pub mod error;
pub mod estimator;
pub mod filter;
pub mod histogram;
pub mod pid;
pub mod plant;
pub mod protocol;
pub mod rng;
pub mod rt;
pub mod runtime;
pub mod serial;
pub mod sim;
pub mod telemetry;

pub use config::ControllerConfig;
pub use control::{Fault, Mode};
pub use error::{ConfigError, CoreError};
pub use plant::{Plant, Sample, SimCommand, MAX_AXES, MAX_CHANNELS};
pub use runtime::{ClockKind, Command, LoopHandle, Stats};
