//! `SerialPlant`: real syringe pumps behind the serial protocol (`protocol`, `docs/protocol.md`).

use crate::error::ConfigError;
use sfa_proto::WATCHDOG_MIN_MS;
use std::time::Duration;

/// Name of the I/O thread (visible in `top -H`, debuggers, panics).
pub const IO_THREAD_NAME: &str = "sfa-serial-io";
/// How long `Drop` waits for the I/O thread.
const SHUTDOWN_JOIN_LIMIT: Duration = Duration::from_secs(1);
/// How long the final STOP may wait for the port on shutdown.
const FINAL_STOP_WRITE_LIMIT: Duration = Duration::from_millis(50);
/// Interval between HELLO retries during the handshake.
const HELLO_RETRY: Duration = Duration::from_millis(100);
/// Recent round-trip times kept for median / p99.
pub const RTT_RING_LEN: usize = 256;
/// How long the I/O thread sleeps at a time while its port is closed (it is unparked at once
/// for a reconnect, an e-stop or shutdown).
const PORT_DOWN_POLL: Duration = Duration::from_millis(20);
/// What `reconnect` waits beyond its two handshake steps (reopening the port, the I/O
/// thread finishing its current iteration, scheduling on a loaded machine).
const RECONNECT_SLACK: Duration = Duration::from_secs(1);
/// Upward creep of the device-to-host clock offset (ppm of elapsed host time). Above any
/// crystal's drift (±100 ppm), so a device clock running slow is tracked; small, so a sample
/// delayed by a stall hardly moves the estimate.
pub const OFFSET_CREEP_PPM: u64 = 200;

/// Longest device watchdog a host may set (ms). A host that falls silent has its pumps stopped
/// by the device within this, whatever else fails; and the I/O thread feeds the watchdog at a
/// quarter of it, so the keepalive is never rarer than every 250 ms.
pub const WATCHDOG_MAX_MS: u16 = 1000;
/// Longest link timeout (ms): `link_timeout_periods` loop periods, checked against the loop's
/// rate before it starts (and the device's rate at `open`, for bring-up's drives). It bounds
/// how long a silent device goes unnoticed and how long a flow command the loop stopped
/// renewing keeps running.
pub const LINK_TIMEOUT_MAX_MS: f64 = 250.0;

/// `link_timeout_periods` periods at `rate_hz` must be at most `LINK_TIMEOUT_MAX_MS`; `whose`
/// names the rate in the message ("the loop's rate_hz", "the device's sample rate").
pub fn check_link_timeout(
    link_timeout_periods: u32,
    rate_hz: f64,
    whose: &str,
) -> Result<(), ConfigError> {
    let timeout_ms = f64::from(link_timeout_periods) * 1000.0 / rate_hz;
    if timeout_ms > LINK_TIMEOUT_MAX_MS {
        return Err(ConfigError::new(
            "link_timeout_periods",
            format!(
                "{link_timeout_periods} periods at {whose} {rate_hz} Hz is {timeout_ms:.0} ms; \
                 the link timeout must be at most {LINK_TIMEOUT_MAX_MS:.0} ms (here at most {} \
                 periods)",
                (LINK_TIMEOUT_MAX_MS * rate_hz / 1000.0).floor()
            ),
        ));
    }
    Ok(())
}

/// Options of a serial link.
#[derive(Debug, Clone, PartialEq)]
pub struct SerialOptions {
    /// Device watchdog timeout set at open (ms, 10..=1000): the device zeroes its pumps when
    /// the host is silent this long.
    pub watchdog_ms: u16,
    /// Loop periods the newest sample may age (by its device timestamp) before the loop
    /// declares the link lost (>= 1, and at most `LINK_TIMEOUT_MAX_MS` of the loop's and the
    /// device's period; `Plant::link_timeout_periods`). Also how long a flow command the loop
    /// has not renewed may run: the I/O thread replaces it by STOP on its first iteration
    /// after that.
    pub link_timeout_periods: u32,
    /// How long one read of the I/O thread waits (ms, 1..=50). Bounds the latency from a
    /// `write` or an `estop` to the frame on the wire, and how fast the thread notices shutdown.
    pub read_timeout_ms: u64,
    /// How long `open` and `reconnect` wait for the HELLO reply, and then for the watchdog to
    /// be confirmed.
    pub hello_timeout_ms: u64,
    /// Lock the process's memory (`sched::lock_process_memory`) before arming the device
    /// watchdog. The loop locks it at its start anyway (by default); done there, after arming,
    /// the tens of milliseconds mlockall holds the memory map stall this plant's I/O thread, and
    /// a device watchdog shorter than that trips (`device_watchdog` at the loop's first tick).
    pub lock_memory: bool,
    /// Who clocks the device (`docs/protocol.md` section 8, host-clocked mode): `Auto` asks for
    /// host clocking and takes free-running when the device cannot; `Host` requires it; `Free`
    /// never asks (a plain HELLO, exactly protocol v2 revision 0).
    pub clocking: Clocking,
}

/// Who clocks the device's samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Clocking {
    /// Host-clocked when the device advertises HOST_CLOCKED, free-running otherwise.
    #[default]
    Auto,
    /// Host-clocked, or `open` fails with a `ConfigError` naming `clocking`.
    Host,
    /// Free-running: the device streams a SAMPLE per period of its own clock.
    Free,
}

impl Clocking {
    pub const NAMES: [&'static str; 3] = ["auto", "host", "free"];

    pub fn name(self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Host => "host",
            Self::Free => "free",
        }
    }

    pub fn parse(name: &str) -> Result<Self, ConfigError> {
        match name {
            "auto" => Ok(Self::Auto),
            "host" => Ok(Self::Host),
            "free" => Ok(Self::Free),
            other => Err(ConfigError::new(
                "clocking",
                format!("must be one of \"auto\", \"host\", \"free\" (got {other:?})"),
            )),
        }
    }
}

impl Default for SerialOptions {
    fn default() -> Self {
        Self {
            watchdog_ms: 100,
            link_timeout_periods: 10,
            read_timeout_ms: 1,
            hello_timeout_ms: 1000,
            lock_memory: true,
            clocking: Clocking::Auto,
        }
    }
}

impl SerialOptions {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(WATCHDOG_MIN_MS..=WATCHDOG_MAX_MS).contains(&self.watchdog_ms) {
            return Err(ConfigError::new(
                "watchdog_ms",
                format!(
                    "must be in {WATCHDOG_MIN_MS}..={WATCHDOG_MAX_MS} (the device watchdog \
                     cannot be switched off, and a silent host must have its pumps stopped \
                     within a second); got {}",
                    self.watchdog_ms
                ),
            ));
        }
        if self.link_timeout_periods == 0 {
            return Err(ConfigError::new("link_timeout_periods", "must be >= 1"));
        }
        if !(1..=50).contains(&self.read_timeout_ms) {
            return Err(ConfigError::new("read_timeout_ms", "must be in 1..=50"));
        }
        if !(10..=60_000).contains(&self.hello_timeout_ms) {
            return Err(ConfigError::new(
                "hello_timeout_ms",
                "must be in 10..=60000",
            ));
        }
        Ok(())
    }

    fn read_timeout(&self) -> Duration {
        Duration::from_millis(self.read_timeout_ms)
    }

    fn hello_timeout(&self) -> Duration {
        Duration::from_millis(self.hello_timeout_ms)
    }

    /// Keepalive interval: a quarter of the watchdog, so three lost frames in a row are fine.
    /// Host-clocked, the keepalive is also what keeps samples coming while the loop sends no
    /// new command (before its first, during an e-stop or a fault), so it is at most a quarter
    /// of the link timeout too (`hold_span_ns`): the loop never judges a link lost that is only
    /// idle.
    fn keepalive_ns(&self, host_clocked: bool, hold_span_ns: u64) -> u64 {
        let watchdog_ns = u64::from(self.watchdog_ms) * 250_000;
        if host_clocked {
            watchdog_ns.min(hold_span_ns / 4).max(1_000_000)
        } else {
            watchdog_ns
        }
    }

    /// The longest a `reconnect` call waits: both handshake steps plus slack.
    fn reconnect_limit(&self) -> Duration {
        2 * self.hello_timeout() + RECONNECT_SLACK
    }
}

mod bringup;
mod clock;
mod error;
mod identity;
mod io_thread;
mod limits;
mod link;
mod multi;
mod plant;
mod rtt;
mod shared;
#[cfg(test)]
mod tests;

pub use bringup::{
    beyond_pressure_limits, toward_target, DriveEnd, DriveLimits, DriveRecord, Until,
    TARGET_TOLERANCE_ML,
};
pub use identity::{identity_text, judge_rejoin, parse_serial_hex, serial_hex, Rejoin};
pub use limits::{check_config_against_device, DeviceLimits};
pub use link::write_all_within;
pub use link::{is_host_clocked, probe};
pub use multi::{MultiLink, MultiSerialPlant};
pub use plant::{LinkHandle, SerialPlant, SerialStatsHandle, ANSWER_WAIT_NS};
pub use sfa_proto::HelloReply;
pub use shared::SerialStats;
