//! The device side of the serial pump protocol: a pump controller emulator.
//!
//! [`Emulator`] runs any [`Plant`](sfa_core::plant::Plant) (in production the simulated robot, `SimPlant`) on its own
//! clock at the device sample rate and serves it over a serial port exactly as pump firmware
//! would (see `docs/protocol.md`): it answers HELLO, applies SET_FLOW / SET_VOLUME / STOP / ZERO
//! / SET_WATCHDOG as they arrive, streams one SAMPLE per period once a host said HELLO, replies
//! ERROR to bad frames, and zeroes its pumps when the host goes quiet (device watchdog).
//!
//! The device watchdog (protocol v2, `docs/protocol.md` section 8) has three states:
//! *unarmed* at power-up and after a reset, *armed* by SET_WATCHDOG and fed by every accepted
//! host frame, *tripped* when an armed watchdog went `watchdog_ms` without one. Only
//! SET_WATCHDOG leaves the tripped state, so pumps never restart on their own after the host
//! went silent: whoever commands them again must first re-arm.
//!
//! The protocol logic is in [`Device`] (no I/O, testable without a port); `serve` adds the port
//! and the clock. Another thread drives a serving emulator through its [`EmulatorControl`]
//! (stop, reboot the device, cut the cable for a while) and the lab around it through its
//! [`Bench`] (the simulated environment, a stalled pump). This is a simulator, so its timing
//! is plain `std::thread::sleep` / read timeouts on an absolute-deadline grid, not real-time.
//!
//! Identity (protocol v3): the device answers HELLO with its serial number
//! (`EmulatorOptions::serial`) and a boot ID drawn anew whenever it powers up (a new `Device`,
//! i.e. each start of an emulator) and at each reset (the emulated reboot), always different
//! from the one before; `protocol_version` 2 emulates an older firmware without identity.
//!
//! Invariants:
//! - the flow applied to the plant is zero on every channel unless the watchdog is armed: while
//!   unarmed or tripped SET_FLOW / SET_VOLUME are refused (NOT_ARMED, WATCHDOG_TRIPPED), and a
//!   trip zeroes every pump mode, so after re-arming the pumps stay at zero until a new
//!   SET_FLOW / SET_VOLUME arrives;
//! - a tripped watchdog stays tripped (WATCHDOG flag in every SAMPLE) until SET_WATCHDOG;
//! - a pump stalled on the [`Bench`] gets zero flow, and every SAMPLE carries STALL meanwhile;
//! - a refused frame changes nothing: it is not acknowledged and does not feed the watchdog;
//! - a flow never pushes a volume counter past `[volume_min_ml, volume_max_ml]` from inside,
//!   nor inflates while any pressure is above `pressure_max_kpa`;
//! - every chunk received is counted once: `frames_ok + frames_bad`, and every decoded host frame
//!   once: `commands_applied + commands_refused`.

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
