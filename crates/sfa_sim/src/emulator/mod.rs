//! The device side of the serial pump protocol: a pump controller emulator.

mod bench;
mod bringup;
mod control;
mod device;
mod options;
pub mod rdt;
mod running;
mod serve;
pub mod testing;
#[cfg(test)]
mod tests;

pub use bench::{Bench, BenchReadings};
pub use bringup::{washout, BringupOptions};
pub use control::{EmulatorControl, EmulatorStats, EmulatorStatsSnapshot};
pub use device::{Device, WatchdogState};
pub use options::{EmulatorOptions, DEFAULT_SERIAL};
pub use rdt::{RdtOptions, RunningRdt};
pub use running::{Pty, RunningEmulator, THREAD_NAME};
pub use serve::{serve_path, Emulator};
