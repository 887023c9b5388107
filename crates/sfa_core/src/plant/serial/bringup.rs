//! Bring-up on a `SerialPlant` before a control loop takes it (`docs/bringup.md`): the device
//! commands the loop never sends (ZERO, SET_VALVE), confirmed by the device, and `drive`, which
//! moves the pumps from the caller's thread under the bring-up's own rules.

// Why not through the loop: homing must empty a syringe past the counter's `volume_min` (the
// counter is not trusted until it is homed, and the device's home switch is the real end stop),
// which the loop's volume guard rightly forbids; and tare must see the transducer's raw reading,
// before the loop's `pressure_offset_kpa` corrects it. So bring-up runs on the plant alone, at
// the device's rate, and hands the plant to a `Controller` (or closes it) when done.

use std::time::{Duration, Instant};

use sfa_proto::{capability, Message};

use super::error::serial_error;
use super::limits::DeviceLimits;
use super::plant::SerialPlant;
use crate::error::{ConfigError, CoreError};
use crate::plant::{device_flags, LinkControl, Plant, Sample, MAX_CHANNELS};
use crate::runtime::sched;

/// SCHED_FIFO priority of the I/O thread during a drive: the loop's default for it (one
/// below the loop's 80).
const DRIVE_IO_FIFO_PRIORITY: i32 = 79;
/// Two fresh samples in a row beyond a drive's pressure limit end it: one reading is noise,
/// two are the line (the loop's debounce too).
const PRESSURE_DEBOUNCE_SAMPLES: u32 = 2;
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

/// The raw device pressure a `drive` stays within (kPa): the loop's `pressure_min_kpa` /
/// `pressure_max_kpa` by default, so bring-up is held to the same lines as the loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveLimits {
    pub pressure_min_kpa: f64,
    pub pressure_max_kpa: f64,
}

/// Why a `drive` ended.
#[derive(Debug, Clone, PartialEq)]
pub enum DriveEnd {
    Done,
    /// Not done within its timeout.
    Timeout,
    /// A fault: a device fault flag, a link fault, samples too old, a raw pressure beyond the
    /// drive's limits. The text says which.
    Fault(String),
    /// `estop()` on the link, from any thread (a GUI, a monitor, the CLI's signal handler).
    Estop,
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

/// Which channel's raw pressure is beyond `limits`, said as the fault it would be in the loop;
/// None when every channel is within them. A pure function.
pub fn beyond_pressure_limits(pressure_kpa: &[f64], limits: DriveLimits) -> Option<String> {
    pressure_kpa.iter().enumerate().find_map(|(i, &p)| {
        if p > limits.pressure_max_kpa {
            Some(format!(
                "over_pressure: channel {i} read {p:.1} kPa, above pressure_max_kpa {}",
                limits.pressure_max_kpa
            ))
        } else if p < limits.pressure_min_kpa {
            Some(format!(
                "under_pressure: channel {i} read {p:.1} kPa, below pressure_min_kpa {}",
                limits.pressure_min_kpa
            ))
        } else {
            None
        }
    })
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
    ///
    /// Like every device request here (`set_valve` too), it waits for the device's answer: a SAMPLE acknowledging its seq or a later
    /// one (the device answers in order, so an ERROR for it would have come first), or an ERROR
    /// for its seq; at most one is in flight, and a port failure answers it with an error; the
    /// acknowledging sample is published before the request returns, so the newest sample then
    /// shows the device after it acted.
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

    /// True while an `estop()` on this plant's link is on (until a person's `release_estop`).
    pub fn estopped(&self) -> bool {
        self.shared
            .estopped
            .load(std::sync::atomic::Ordering::SeqCst)
    }

    /// Move the pumps from the caller's thread at the device's rate until `until`, a fault,
    /// `timeout_s`, an e-stop, or `keep_going()` false; record every fresh sample.
    /// `flow_ml_s`: one flow per channel (ml/s; for `Volume` its magnitude). Ends with zero flow
    /// and STOP. Errors only for arguments and for an e-stop already on;
    /// how the run ended is in the record.
    ///
    /// Invariants:
    /// - `drive` ends every run with the pumps commanded to zero flow and a STOP, whatever ended it
    ///   (done, timeout, a device fault flag, a latched link fault, samples too old, a raw pressure
    ///   beyond the drive's limits, an `estop()` from any thread, the caller's `keep_going` saying
    ///   stop), and keeps every sample it recorded up to then; it records only samples newer than
    ///   the one waiting when it began;
    /// - a drive that ends `Done` on `AtHome` or `Volume` recorded at least one sample: it is
    ///   judged on samples it recorded, not on the one waiting when it began;
    /// - an e-stop ends a drive within one device period (the I/O thread sends STOP at once, and
    ///   forwards no flow until a person's `release_estop`), and a drive refuses to start while one
    ///   is on.
    pub fn drive(
        &mut self,
        flow_ml_s: &[f64],
        until: Until,
        timeout_s: f64,
        limits: DriveLimits,
        keep_going: &mut dyn FnMut() -> bool,
    ) -> Result<DriveRecord, CoreError> {
        let n = self.channels;
        if self.estopped() {
            return Err(serial_error(
                self.port_name(),
                "e-stopped: no drive until a person releases the e-stop (clear_estop())",
            ));
        }
        let device_max_kpa = DeviceLimits::from_hello(&self.hello).pressure_max_kpa;
        if !(limits.pressure_min_kpa.is_finite()
            && limits.pressure_max_kpa.is_finite()
            && limits.pressure_min_kpa < limits.pressure_max_kpa
            && limits.pressure_max_kpa <= device_max_kpa)
        {
            return Err(ConfigError::new(
                "pressure_max_kpa",
                format!(
                    "the drive's limits must be finite with pressure_min_kpa < pressure_max_kpa \
                     <= the device's {device_max_kpa} kPa; got [{}, {}] kPa",
                    limits.pressure_min_kpa, limits.pressure_max_kpa
                ),
            )
            .into());
        }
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
        // The newest sample may age the link timeout (in device periods; at most 250 ms, as
        // `open` checked), the loop's bound: bring-up moves the same pumps.
        let max_age_ns = (f64::from(self.link_timeout_periods) * period_s * 1e9) as u64;
        let mut beyond_streak = 0u32;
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
        // A drive moves the pumps as the loop does: its I/O thread gets the loop's real-time
        // priority where the OS grants it (best effort, as the loop's own request), so a busy
        // machine does not starve the samples the link timeout judges.
        let _ = self.handle.set_io_priority(DRIVE_IO_FIFO_PRIORITY);
        let mut last_wake_ns = sched::now_ns();
        record.end = loop {
            // This thread's own wake: late when it was descheduled (not the link's doing)
            let wake_ns = sched::now_ns();
            let woke_on_time = wake_ns.saturating_sub(last_wake_ns) <= 2 * period.as_nanos() as u64;
            last_wake_ns = wake_ns;
            self.read(&mut sample);
            if self.estopped() {
                break DriveEnd::Estop;
            }
            if sample.fresh && sample.time_s > newest_time_s {
                newest_time_s = sample.time_s;
                newest_ns = sample.host_time_ns.unwrap_or_else(sched::now_ns);
                record.push(&sample);
                let beyond = beyond_pressure_limits(&sample.pressure_kpa[..n], limits);
                beyond_streak = if beyond.is_some() {
                    beyond_streak + 1
                } else {
                    0
                };
                if let (Some(why), true) = (beyond, beyond_streak >= PRESSURE_DEBOUNCE_SAMPLES) {
                    break DriveEnd::Fault(why);
                }
            }
            if let Some(fault) = self.link_fault() {
                let why = self.port_error().unwrap_or_default();
                break DriveEnd::Fault(format!("link fault {}: {why}", fault.name()));
            }
            if sample.device_flags & device_flags::FAULT_MASK != 0 {
                break DriveEnd::Fault(fault_flags_text(sample.device_flags));
            }
            // Judged on an iteration that woke on time only (as the loop judges at its first
            // on-time tick): after this thread was descheduled, the I/O thread may not have
            // published what it read meanwhile yet. A link that is really silent is caught one
            // period later; a host frozen whole has its pumps stopped by the device watchdog.
            let age_ns = sched::now_ns().saturating_sub(newest_ns);
            if woke_on_time && age_ns > max_age_ns {
                break DriveEnd::Fault(format!(
                    "link lost: no sample for {:.0} ms",
                    age_ns as f64 / 1e6
                ));
            }
            if !keep_going() {
                break DriveEnd::Interrupted;
            }
            // AT_HOME and the volume targets are judged on a sample this drive recorded,
            // never on the floor: a drive that starts already there ends on its first fresh
            // sample, so a done record always holds where it ended (a pump powered up on its
            // switch homes with zero travel instead of an empty record).
            let recorded = !record.time_s.is_empty();
            let done = match until {
                Until::AtHome => {
                    flows[..n].copy_from_slice(flow_ml_s);
                    recorded && sample.device_flags & device_flags::AT_HOME != 0
                }
                Until::Volume(targets) => {
                    let mut all = true;
                    for i in 0..n {
                        let (q, there) =
                            toward_target(sample.volume_ml[i], targets[i], flow_ml_s[i]);
                        flows[i] = q;
                        all &= there;
                    }
                    recorded && all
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
