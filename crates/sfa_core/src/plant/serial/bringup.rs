//! Bring-up on a `SerialPlant` before a control loop takes it (`docs/bringup.md`): the device
//! commands the loop never sends (ZERO, SET_VALVE), confirmed by the device, and `drive`, which
//! moves the pumps from the caller's thread under the bring-up's own rules.
//!
//! Why not through the loop: homing must empty a syringe past the counter's `volume_min` (the
//! counter is not trusted until it is homed, and the device's home switch is the real end stop),
//! which the loop's volume guard rightly forbids; and tare must see the transducer's raw reading,
//! before the loop's `pressure_offset_kpa` corrects it. So bring-up runs on the plant alone, at
//! the device's rate, and hands the plant to a `Controller` (or closes it) when done.
//!
//! Invariants:
//! - a device request waits for the device's answer: a SAMPLE acknowledging its seq or a later
//!   one (the device answers in order, so an ERROR for it would have come first), or an ERROR
//!   for its seq; at most one is in flight, and a port failure answers it with an error; the
//!   acknowledging sample is published before the request returns, so the newest sample then
//!   shows the device after it acted;
//! - `drive` ends every run with the pumps commanded to zero flow and a STOP, whatever ended it
//!   (done, timeout, a device fault flag, a latched link fault, samples too old, the caller's
//!   `keep_going` saying stop), and keeps every sample it recorded up to then; it records only
//!   samples newer than the one waiting when it began.

use std::sync::mpsc;
use std::time::{Duration, Instant};

use sfa_proto::{capability, ErrorReply, Message};

use super::plant::SerialPlant;
use crate::error::{ConfigError, CoreError};
use crate::plant::{device_flags, LinkControl, Plant, Sample, MAX_CHANNELS};
use crate::runtime::sched;

/// A device command from another thread, for the I/O thread to send.
pub(super) struct DeviceRequest {
    pub(super) message: Message,
    /// Ok once the device acknowledged it, or why not. Capacity 1, used once: never blocks.
    pub(super) reply: mpsc::SyncSender<Result<(), String>>,
}

/// A request on the wire, waiting for its answer.
pub(super) struct PendingRequest {
    pub(super) seq: u8,
    pub(super) reply: mpsc::SyncSender<Result<(), String>>,
}

impl PendingRequest {
    /// True when a SAMPLE acknowledging `ack_seq` acknowledges this request too: its seq or a
    /// later one within half the sequence space.
    pub(super) fn acknowledged_by(&self, ack_seq: u8) -> bool {
        ack_seq.wrapping_sub(self.seq) < 128
    }

    pub(super) fn refused_by(&self, e: &ErrorReply) -> bool {
        e.offending_seq == self.seq
    }
}

/// The shortest silence (no new sample) a `drive` takes for a lost link.
pub const MIN_LINK_SILENCE: Duration = Duration::from_millis(500);
/// A `drive` to volume targets: flow = remaining / this, clamped to the asked flow (the
/// reference device's SET_VOLUME law), so a stroke is at constant flow until its last
/// `flow * tau` ml.
const TARGET_TAU_S: f64 = 0.1;
/// A channel is at its volume target within this (ml): 5 pump steps of the reference robot.
pub const TARGET_TOLERANCE_ML: f64 = 5e-4;

/// When a `drive` is done.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Until {
    /// Every pump on its home switch (AT_HOME): needs HOME_SWITCH enabled.
    AtHome,
    /// Every channel at its volume (ml), each moving toward it at its |flow|.
    Volume([f64; MAX_CHANNELS]),
    /// The flows for `timeout_s` (zero flows: a rest, as for a tare); ends as Done.
    Elapsed,
}

/// Why a `drive` ended.
#[derive(Debug, Clone, PartialEq)]
pub enum DriveEnd {
    Done,
    /// Not done within its timeout.
    Timeout,
    /// A fault: a device fault flag, a link fault, samples too old. The text says which.
    Fault(String),
    /// The caller's `keep_going` said stop (Ctrl-C).
    Interrupted,
}

/// The samples a `drive` recorded (every fresh one, in order) and why it ended.
#[derive(Debug, Clone, PartialEq)]
pub struct DriveRecord {
    pub channels: usize,
    /// Device time of each sample (s).
    pub time_s: Vec<f64>,
    /// Row-major, `channels` per sample: the device's raw readings.
    pub pressure_kpa: Vec<f64>,
    pub volume_ml: Vec<f64>,
    pub device_flags: Vec<u32>,
    pub end: DriveEnd,
}

impl DriveRecord {
    fn push(&mut self, s: &Sample) {
        let n = self.channels;
        self.time_s.push(s.time_s);
        self.pressure_kpa.extend_from_slice(&s.pressure_kpa[..n]);
        self.volume_ml.extend_from_slice(&s.volume_ml[..n]);
        self.device_flags.push(s.device_flags);
    }
}

/// The flow of one channel toward `target_ml` from `volume_ml` at most `flow_ml_s` (its
/// magnitude), and whether it is there. A pure function, the law of `Until::Volume`.
pub fn toward_target(volume_ml: f64, target_ml: f64, flow_ml_s: f64) -> (f64, bool) {
    let remaining = target_ml - volume_ml;
    if remaining.abs() <= TARGET_TOLERANCE_ML {
        return (0.0, true);
    }
    let q = flow_ml_s.abs();
    ((remaining / TARGET_TAU_S).clamp(-q, q), false)
}

/// What a fault flag set means, for the report.
fn fault_flags_text(flags: u32) -> String {
    let names = [
        (device_flags::STALL, "STALL (a pump motor stalled)"),
        (device_flags::LIMIT_SWITCH, "LIMIT_SWITCH"),
        (device_flags::OVER_PRESSURE, "OVER_PRESSURE"),
        (
            device_flags::WATCHDOG,
            "WATCHDOG (the device watchdog tripped)",
        ),
    ];
    let set: Vec<&str> = names
        .iter()
        .filter(|(bit, _)| flags & bit != 0)
        .map(|(_, name)| *name)
        .collect();
    format!("device fault flags {flags:#06x}: {}", set.join(", "))
}

impl SerialPlant {
    /// The capabilities the device enabled for this session (0 after a plain HELLO).
    pub fn capabilities_enabled(&self) -> u16 {
        self.hello.caps.map_or(0, |c| c.enabled)
    }

    fn require(&self, cap: u16, field: &str, what: &str) -> Result<(), CoreError> {
        if self.capabilities_enabled() & cap != 0 {
            return Ok(());
        }
        Err(ConfigError::new(
            field,
            format!(
                "needs a device with {what}; the device on {} did not enable it (capabilities \
                 supported {:#06x})",
                self.port_name(),
                self.hello.caps.map_or(0, |c| c.supported)
            ),
        )
        .into())
    }

    /// ZERO: every volume counter becomes 0 at the current pump position (confirmed); the
    /// counters are trusted from then on (`LinkControl::zero_volumes`).
    pub fn zero(&self) -> Result<(), CoreError> {
        self.handle.zero_volumes()
    }

    /// SET_VALVE: bit i of `open_mask` opens channel i's reservoir valve, the rest close
    /// (confirmed). Needs RESERVOIR_VALVE; the error names `valve`.
    pub fn set_valve(&self, open_mask: u16) -> Result<(), CoreError> {
        self.require(capability::RESERVOIR_VALVE, "valve", "a reservoir valve")?;
        if open_mask >> self.channels != 0 {
            return Err(ConfigError::new(
                "open_mask",
                format!("has bits past the {} channels", self.channels),
            )
            .into());
        }
        self.handle.device_request(Message::SetValve { open_mask })
    }

    /// Move the pumps from the caller's thread at the device's rate until `until`, a fault,
    /// `timeout_s`, or `keep_going()` false; record every fresh sample. `flow_ml_s`: one flow
    /// per channel (ml/s; for `Volume` its magnitude). Ends with zero flow and STOP (module
    /// invariant). Errors only for arguments; how the run ended is in the record.
    pub fn drive(
        &mut self,
        flow_ml_s: &[f64],
        until: Until,
        timeout_s: f64,
        keep_going: &mut dyn FnMut() -> bool,
    ) -> Result<DriveRecord, CoreError> {
        let n = self.channels;
        if flow_ml_s.len() != n || flow_ml_s.iter().any(|q| !q.is_finite()) {
            return Err(ConfigError::new(
                "flow_ml_s",
                format!("needs {n} finite values (one per channel)"),
            )
            .into());
        }
        if let Some(q) = flow_ml_s.iter().find(|q| q.abs() > self.flow_max_ml_s) {
            return Err(ConfigError::new(
                "flow_ml_s",
                format!(
                    "{q} ml/s is beyond the device's {} ml/s",
                    self.flow_max_ml_s
                ),
            )
            .into());
        }
        if !(timeout_s.is_finite() && timeout_s > 0.0 && timeout_s <= 3600.0) {
            return Err(ConfigError::new("timeout_s", "must be in (0, 3600] s").into());
        }
        match until {
            Until::AtHome => self.require(capability::HOME_SWITCH, "until", "a home switch")?,
            Until::Volume(targets) => {
                let (lo, hi) = (
                    sfa_proto::nl_to_ml(self.hello.volume_min_nl),
                    sfa_proto::nl_to_ml(self.hello.volume_max_nl),
                );
                if let Some(v) = targets[..n].iter().find(|v| !(lo..=hi).contains(*v)) {
                    return Err(ConfigError::new(
                        "volume_ml",
                        format!("{v} ml is outside the device's range [{lo}, {hi}] ml"),
                    )
                    .into());
                }
            }
            Until::Elapsed => {}
        }
        let period_s = 1.0 / f64::from(self.hello.sample_rate_hz.max(1));
        let period = Duration::from_secs_f64(period_s);
        // The newest sample may age the loop's link timeout, but at least MIN_LINK_SILENCE:
        // bring-up moves slowly and the device watchdog stops the pumps of a host that fell
        // silent, so a short scheduling hiccup of a loaded machine is not worth aborting for.
        let max_age_ns = ((f64::from(self.link_timeout_periods) * period_s * 1e9) as u64)
            .max(MIN_LINK_SILENCE.as_nanos() as u64);
        let mut record = DriveRecord {
            channels: n,
            time_s: Vec::new(),
            pressure_kpa: Vec::new(),
            volume_ml: Vec::new(),
            device_flags: Vec::new(),
            end: DriveEnd::Timeout,
        };
        let start = Instant::now();
        let mut sample = Sample::default();
        let mut newest_ns = sched::now_ns();
        // The sample already in the mailbox was taken before this drive (before the device
        // request that may have preceded it, e.g. closing the valves): it is the floor, never
        // a record, so every recorded sample postdates the drive's start.
        self.read(&mut sample);
        let mut newest_time_s = if sample.fresh {
            sample.time_s
        } else {
            f64::NEG_INFINITY
        };
        let mut flows = [0.0; MAX_CHANNELS];
        let mut next = start;
        record.end = loop {
            self.read(&mut sample);
            if sample.fresh && sample.time_s > newest_time_s {
                newest_time_s = sample.time_s;
                newest_ns = sample.host_time_ns.unwrap_or_else(sched::now_ns);
                record.push(&sample);
            }
            if let Some(fault) = self.link_fault() {
                let why = self.port_error().unwrap_or_default();
                break DriveEnd::Fault(format!("link fault {}: {why}", fault.name()));
            }
            if sample.device_flags & device_flags::FAULT_MASK != 0 {
                break DriveEnd::Fault(fault_flags_text(sample.device_flags));
            }
            let age_ns = sched::now_ns().saturating_sub(newest_ns);
            if age_ns > max_age_ns {
                break DriveEnd::Fault(format!(
                    "link lost: no sample for {:.0} ms",
                    age_ns as f64 / 1e6
                ));
            }
            if !keep_going() {
                break DriveEnd::Interrupted;
            }
            let done = match until {
                Until::AtHome => {
                    flows[..n].copy_from_slice(flow_ml_s);
                    sample.device_flags & device_flags::AT_HOME != 0
                }
                Until::Volume(targets) => {
                    let mut all = true;
                    for i in 0..n {
                        let (q, there) =
                            toward_target(sample.volume_ml[i], targets[i], flow_ml_s[i]);
                        flows[i] = q;
                        all &= there;
                    }
                    all
                }
                Until::Elapsed => {
                    flows[..n].copy_from_slice(flow_ml_s);
                    start.elapsed().as_secs_f64() >= timeout_s
                }
            };
            if done {
                break DriveEnd::Done;
            }
            if start.elapsed().as_secs_f64() >= timeout_s {
                break DriveEnd::Timeout;
            }
            self.write(&flows[..n], period_s);
            next += period;
            let now = Instant::now();
            if next > now {
                std::thread::sleep(next - now);
            } else {
                next = now; // behind (a descheduled caller): no burst of catch-up writes
            }
        };
        self.write(&[0.0; MAX_CHANNELS][..n], period_s);
        self.safe_stop();
        Ok(record)
    }

    /// The newest sample now (for a report of where the pumps are), without waiting.
    pub fn latest_sample(&mut self) -> Sample {
        let mut s = Sample::default();
        self.read(&mut s);
        s
    }
}
