//! What the loop thread, the I/O thread and `LinkControl` share: statistics, atomics, the
//! sample and command slots.

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::{mpsc, Mutex, MutexGuard};

use sfa_proto::SampleFrame;

use crate::control::Fault;
use crate::plant::{LinkStats, Sample, MAX_CHANNELS};
use crate::runtime::histogram::{Histogram, Summary};

/// Detailed counters of a serial link (a superset of `plant::LinkStats`).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SerialStats {
    /// Valid device frames received (SAMPLE, ERROR, HELLO reply).
    pub frames_ok: u64,
    /// Chunks that failed to decode, and valid frames that make no sense here (a host frame,
    /// a SAMPLE with the wrong channel count).
    pub frames_bad: u64,
    /// SAMPLE frames received.
    pub samples: u64,
    /// Device frames missing according to the device's sequence numbers.
    pub device_seq_gaps: u64,
    /// ERROR replies from the device (it refused or could not read one of our frames).
    pub device_errors: u64,
    /// Host frames written.
    pub frames_sent: u64,
    /// Host frames that could not be written in time.
    pub write_errors: u64,
    /// Round trips measured (SET_FLOW / STOP sent -> SAMPLE acknowledging it).
    pub rtt_count: u64,
    /// Median / 99th percentile of the last `RTT_RING_LEN` round trips (us); NaN before any.
    pub rtt_median_us: f64,
    pub rtt_p99_us: f64,
    /// Successful `reconnect`s.
    pub reconnects: u64,
    /// The latched link fault (see `Plant::link_fault`).
    pub link_fault: Option<Fault>,
    /// Every round trip since `open` (ns; 100 ns buckets to 100 us, 10 us to 10 ms), where
    /// `rtt_median_us` / `rtt_p99_us` are the last `RTT_RING_LEN` only: the figure for a
    /// benchmark over minutes.
    pub rtt_all: Summary,
}

/// What the plant, its `LinkControl` handle and the I/O thread share. The loop thread only
/// touches atomics; the mutex is taken on a port failure, a reconnect and by `port_error`.
#[derive(Debug)]
pub(super) struct LinkShared {
    pub(super) shutdown: AtomicBool,
    /// Fault code latched by the I/O thread (0 = none); cleared only by a reconnect.
    pub(super) link_fault: AtomicU8,
    /// E-stop on: only STOP goes out.
    pub(super) estopped: AtomicBool,
    /// `estop()` calls so far: each one puts a STOP on the wire, even when released at once.
    pub(super) estop_calls: AtomicU64,
    /// Loop period (ns): the unit of `link_timeout_periods`; the device period until the
    /// first `write`.
    pub(super) period_ns: AtomicU64,
    pub(super) frames_ok: AtomicU64,
    pub(super) frames_bad: AtomicU64,
    pub(super) samples: AtomicU64,
    pub(super) device_seq_gaps: AtomicU64,
    pub(super) device_errors: AtomicU64,
    pub(super) frames_sent: AtomicU64,
    pub(super) write_errors: AtomicU64,
    pub(super) rtt_count: AtomicU64,
    pub(super) rtt_median_us: AtomicU64, // f64 bits
    pub(super) rtt_p99_us: AtomicU64,    // f64 bits
    pub(super) reconnects: AtomicU64,
    /// Every round trip since `open` (recorded by the I/O thread only).
    pub(super) rtt_hist: Histogram,
    /// Why the port failed, since the last successful reconnect.
    pub(super) port_error: Mutex<Option<String>>,
    /// Why the device's volume counters are not to be trusted (None: trusted). Set when the
    /// device rebooted (detected live, or by its boot ID at a reconnect), cleared only by a
    /// ZERO the device confirmed (`LinkHandle::zero_volumes`). Never touched by the loop
    /// thread: the control handle reads it before a volume or force command.
    pub(super) volumes_untrusted: Mutex<Option<String>>,
    /// The session's boot ID (protocol v3), `NO_BOOT_ID` for a version-2 device: the one of
    /// `open`, or of the last reboot a reconnect accepted.
    pub(super) boot_id: AtomicU64,
}

/// `LinkShared::boot_id` of a device without identity (protocol version 2).
pub(super) const NO_BOOT_ID: u64 = u64::MAX;

impl LinkShared {
    pub(super) fn new(period_ns: u64) -> Self {
        let nan = f64::NAN.to_bits();
        Self {
            shutdown: AtomicBool::new(false),
            link_fault: AtomicU8::new(0),
            estopped: AtomicBool::new(false),
            estop_calls: AtomicU64::new(0),
            period_ns: AtomicU64::new(period_ns),
            frames_ok: AtomicU64::new(0),
            frames_bad: AtomicU64::new(0),
            samples: AtomicU64::new(0),
            device_seq_gaps: AtomicU64::new(0),
            device_errors: AtomicU64::new(0),
            frames_sent: AtomicU64::new(0),
            write_errors: AtomicU64::new(0),
            rtt_count: AtomicU64::new(0),
            rtt_median_us: AtomicU64::new(nan),
            rtt_p99_us: AtomicU64::new(nan),
            reconnects: AtomicU64::new(0),
            rtt_hist: Histogram::new(),
            port_error: Mutex::new(None),
            volumes_untrusted: Mutex::new(None),
            boot_id: AtomicU64::new(NO_BOOT_ID),
        }
    }

    pub(super) fn snapshot(&self) -> SerialStats {
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        SerialStats {
            frames_ok: get(&self.frames_ok),
            frames_bad: get(&self.frames_bad),
            samples: get(&self.samples),
            device_seq_gaps: get(&self.device_seq_gaps),
            device_errors: get(&self.device_errors),
            frames_sent: get(&self.frames_sent),
            write_errors: get(&self.write_errors),
            rtt_count: get(&self.rtt_count),
            rtt_median_us: f64::from_bits(get(&self.rtt_median_us)),
            rtt_p99_us: f64::from_bits(get(&self.rtt_p99_us)),
            reconnects: get(&self.reconnects),
            link_fault: self.link_fault(),
            rtt_all: self.rtt_hist.summary(),
        }
    }

    /// What the loop publishes every tick: atomics only, nothing allocated.
    pub(super) fn link_stats(&self) -> LinkStats {
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        LinkStats {
            frames_ok: get(&self.frames_ok),
            frames_bad: get(&self.frames_bad),
            rtt_median_us: f64::from_bits(get(&self.rtt_median_us)),
            rtt_p99_us: f64::from_bits(get(&self.rtt_p99_us)),
        }
    }

    pub(super) fn link_fault(&self) -> Option<Fault> {
        Fault::from_code(self.link_fault.load(Ordering::Acquire))
    }

    /// Latch `fault` unless one is latched already: the first cause is the one reported.
    pub(super) fn latch(&self, fault: Fault) {
        let _ =
            self.link_fault
                .compare_exchange(0, fault as u8, Ordering::AcqRel, Ordering::Acquire);
    }

    /// The device rebooted, as seen on the wire (`why`): latch `DeviceReset` (unless another
    /// fault came first) and distrust the volume counters whatever was latched.
    pub(super) fn latch_device_reset(&self, why: &str) {
        self.latch(Fault::DeviceReset);
        self.distrust_volumes(format!(
            "the device rebooted ({why}): its volume counters restarted at 0"
        ));
    }

    /// Replace whatever link fault is latched with `fault` (a reconnect that found the device
    /// rebooted turns the `link_lost` it was clearing into `device_reset`).
    pub(super) fn set_fault(&self, fault: Fault) {
        self.link_fault.store(fault as u8, Ordering::Release);
    }

    /// Mark the volume counters untrusted; the first reason given is kept until trusted again.
    pub(super) fn distrust_volumes(&self, reason: String) {
        lock(&self.volumes_untrusted).get_or_insert(reason);
    }

    /// Why the volume counters are untrusted, or None.
    pub(super) fn untrusted_reason(&self) -> Option<String> {
        lock(&self.volumes_untrusted).clone()
    }

    pub(super) fn set_boot_id(&self, boot_id: Option<u32>) {
        let v = boot_id.map_or(NO_BOOT_ID, u64::from);
        self.boot_id.store(v, Ordering::Release);
    }

    /// The session's boot ID now (None for a version-2 device).
    pub(super) fn boot_id(&self) -> Option<u32> {
        u32::try_from(self.boot_id.load(Ordering::Acquire)).ok()
    }

    /// True while only STOP may go out: e-stop on or a link fault latched.
    pub(super) fn flow_blocked(&self) -> bool {
        self.estopped.load(Ordering::Acquire) || self.link_fault().is_some()
    }
}

pub(super) fn bump(counter: &AtomicU64) {
    counter.fetch_add(1, Ordering::Relaxed);
}

pub(super) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// A SAMPLE frame in plant units, measured at `time_s` on the device clock (unwrapped) and at
/// `host_time_ns` on the host's.
pub(super) fn plant_sample(s: &SampleFrame, time_s: f64, host_time_ns: u64) -> Sample {
    let mut out = Sample {
        device_flags: u32::from(s.flags),
        fresh: true,
        time_s,
        host_time_ns: Some(host_time_ns),
        ..Sample::default()
    };
    for i in 0..usize::from(s.channels).min(MAX_CHANNELS) {
        out.pressure_kpa[i] = sfa_proto::hpa_to_kpa(s.pressure_hpa[i]);
        out.volume_ml[i] = sfa_proto::nl_to_ml(s.volume_nl[i]);
        out.flow_ml_s[i] = sfa_proto::ul_s_to_ml_s(s.flow_ul_s[i]);
    }
    out
}

/// What the loop last asked the pumps to do, in wire units.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum HostCommand {
    Stop,
    Flow([i16; MAX_CHANNELS]),
}

/// A `reconnect` call waiting for the I/O thread.
pub(super) struct ReconnectRequest {
    /// When it was asked (host ns): a reconnect that finished earlier does not answer it.
    pub(super) asked_ns: u64,
    /// Ok, or why not (the caller adds the port). Capacity 1, used once: never blocks.
    pub(super) reply: mpsc::SyncSender<Result<(), String>>,
}
