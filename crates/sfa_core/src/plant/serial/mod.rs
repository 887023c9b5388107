//! `SerialPlant`: real syringe pumps behind the serial protocol (`protocol`, `docs/protocol.md`).
//!
//! `open` does the handshake on the caller's thread (HELLO, version / channel / unit checks,
//! SET_WATCHDOG confirmed by a SAMPLE that acknowledges it), then hands the port to a named I/O
//! thread, `sfa-serial-io`, which owns it from then on, through port failures and reconnects:
//!
//! ```text
//!  loop thread                   sfa-serial-io                                  device
//!  read() ◄── samples slot ◄──── SAMPLE: unwrap the device clock, map it    ◄── SAMPLE (250 Hz)
//!                                to the host clock (host_time_ns)
//!  link_fault() ◄── latch ◄───── port failed; WATCHDOG flag, ERROR 7;       ◄── ERROR,
//!                                device reset: ERROR 6, clock back, HELLO_REPLY  HELLO_REPLY
//!  write() ──► commands slot ──► SET_FLOW on every new command; keepalive   ──► SET_FLOW / STOP
//!  safe_stop() ─► (Stop)         re-sends the last one (STOP once it is old)
//!
//!  any thread, through LinkControl (`Plant::link`):
//!  estop() / release_estop() ──► atomics + unpark: STOP at once, then only STOP
//!  reconnect() ── request ─────► reopen the port if it failed, STOP, HELLO, ──► HELLO,
//!              ◄─ result ──────  SET_WATCHDOG (re-arms), reset timing, fault     SET_WATCHDOG
//!  set_io_priority() ──────────► pthread_setschedparam(SCHED_FIFO) on the I/O thread
//! ```
//!
//! The slots are wait-free triple buffers and everything else the loop touches is an atomic:
//! `read`, `write`, `link_fault`, `link_stats` never block, never allocate, make no syscall.
//!
//! Invariants:
//! - link loss by silence is judged on the loop thread, from `Sample::host_time_ns` (the
//!   device's own timestamp mapped to CLOCK_MONOTONIC) against `link_timeout_periods()`; the I/O
//!   thread has no timeout of its own, so neither a stall of this thread nor a backlog read late
//!   can fake or hide it. `host_time_ns` is never later than the sample's host receive time;
//! - the I/O thread latches a link fault only for what it sees on the wire: the port failing
//!   (`LinkLost`, reason in `port_error`), the device watchdog tripped (`DeviceWatchdog`), the
//!   device having restarted (`DeviceReset`). The first one latched stays until a successful
//!   `reconnect`. A fault is latched before the sample that shows it is published (the loop
//!   sees both in the same tick); samples of a device whose clock went back are not published;
//! - only STOP goes out while an e-stop is on, a link fault is latched, or a reconnect runs
//!   (which starts with one); while the port works, every `estop()` call puts at least one STOP
//!   on the wire within one I/O iteration (`read_timeout_ms`). A flow command the loop stopped
//!   renewing for `link_timeout_periods` periods is replaced by STOP; before the first `write`
//!   the keepalive is STOP;
//! - the device watchdog is fed while the port works: a frame at least every `watchdog_ms / 4`;
//! - the I/O thread never exits on a port failure: it closes the port and waits for `reconnect`
//!   (which reopens it by name) or shutdown;
//! - dropping the plant sends STOP (best effort) and joins the thread within 1 s; the
//!   `LinkControl` handle may outlive it and then reports that the plant is closed.

use crate::control::{ControllerConfig, Fault};
use crate::error::{ConfigError, CoreError};
use crate::plant::{device_flags, LinkControl, LinkStats, Plant, Sample, MAX_CHANNELS};
use crate::runtime::sched;
use serialport::{ClearBuffer, SerialPort};
use sfa_proto::{
    unit_exp, DecodeError, ErrorCode, Frame, FrameDecoder, HelloReply, Message, PerChannel,
    SampleFrame, MAX_WIRE_LEN, PROTOCOL_VERSION, WATCHDOG_MIN_MS,
};
use std::io;
use std::os::unix::thread::JoinHandleExt;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};
use std::thread::{JoinHandle, Thread};
use std::time::{Duration, Instant};
use triple_buffer::{triple_buffer, Input, Output};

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

/// Options of a serial link.
#[derive(Debug, Clone, PartialEq)]
pub struct SerialOptions {
    /// Device watchdog timeout set at open (ms, >= 10): the device zeroes its pumps when the
    /// host is silent this long.
    pub watchdog_ms: u16,
    /// Loop periods the newest sample may age (by its device timestamp) before the loop
    /// declares the link lost (>= 1; `Plant::link_timeout_periods`). Also how long the I/O
    /// thread keeps re-sending a flow command the loop has not renewed.
    pub link_timeout_periods: u32,
    /// How long one read of the I/O thread waits (ms, 1..=50). Bounds the latency from a
    /// `write` or an `estop` to the frame on the wire, and how fast the thread notices shutdown.
    pub read_timeout_ms: u64,
    /// How long `open` and `reconnect` wait for the HELLO reply, and then for the watchdog to
    /// be confirmed.
    pub hello_timeout_ms: u64,
}

impl Default for SerialOptions {
    fn default() -> Self {
        Self {
            watchdog_ms: 100,
            link_timeout_periods: 10,
            read_timeout_ms: 1,
            hello_timeout_ms: 1000,
        }
    }
}

impl SerialOptions {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.watchdog_ms < WATCHDOG_MIN_MS {
            return Err(ConfigError::new(
                "watchdog_ms",
                "must be >= 10 (the device watchdog cannot be switched off)",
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
    fn keepalive_ns(&self) -> u64 {
        u64::from(self.watchdog_ms) * 250_000
    }

    /// The longest a `reconnect` call waits: both handshake steps plus slack.
    fn reconnect_limit(&self) -> Duration {
        2 * self.hello_timeout() + RECONNECT_SLACK
    }
}

// ---------------------------------------------------------------------------------------------
// Device time: unwrapping and mapping to the host clock (pure)
// ---------------------------------------------------------------------------------------------

/// Signed difference `now - before` of two readings of a u32 clock that wraps at 2^32: the
/// shorter way round, so readings less than 2^31 µs (35.8 min) apart compare correctly across
/// a wrap.
fn wrapping_diff_us(now_us: u32, before_us: u32) -> i32 {
    now_us.wrapping_sub(before_us) as i32
}

/// Unwraps the device's u32 microsecond clock into a u64 timeline that starts at the first
/// reading.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct DeviceClock {
    last_raw_us: Option<u32>,
    unwrapped_us: u64,
}

impl DeviceClock {
    /// The unwrapped time (µs) of `raw_us`, or None when it is earlier than the previous
    /// reading (a device that restarted its clock); the clock then stays where it was.
    fn unwrap(&mut self, raw_us: u32) -> Option<u64> {
        match self.last_raw_us {
            None => self.unwrapped_us = u64::from(raw_us),
            Some(last_us) => {
                let step_us = wrapping_diff_us(raw_us, last_us);
                if step_us < 0 {
                    return None;
                }
                self.unwrapped_us += step_us as u64;
            }
        }
        self.last_raw_us = Some(raw_us);
        Some(self.unwrapped_us)
    }
}

/// Maps device time to the host's CLOCK_MONOTONIC.
///
/// The offset estimate is the smallest `host receive - device time` seen: the transit delay of
/// the quickest sample. A sample that waited (in the port, behind a stalled host) has a larger
/// difference and never raises the estimate, so it is stamped with when it was measured, not
/// when it was read. The estimate creeps up by `OFFSET_CREEP_PPM` of the elapsed host time so
/// a device clock slower than the host's is followed; a faster one lowers the minimum by itself.
/// Invariant: the mapped time of a sample is never later than its receive time.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct HostClockMap {
    /// (offset estimate in ns, host receive time of the last sample in ns)
    state: Option<(i64, u64)>,
}

impl HostClockMap {
    /// Take a sample measured at `device_ns` (unwrapped device time) and received at
    /// `host_rx_ns`; returns the instant it was measured on the host clock (ns).
    fn observe(&mut self, device_ns: u64, host_rx_ns: u64) -> u64 {
        let transit_ns = host_rx_ns as i64 - device_ns as i64;
        let offset_ns = match self.state {
            None => transit_ns,
            Some((offset_ns, last_rx_ns)) => {
                let elapsed_ns = host_rx_ns.saturating_sub(last_rx_ns);
                let creep_ns = (elapsed_ns.saturating_mul(OFFSET_CREEP_PPM) / 1_000_000) as i64;
                offset_ns.saturating_add(creep_ns).min(transit_ns)
            }
        };
        self.state = Some((offset_ns, host_rx_ns));
        device_ns.saturating_add_signed(offset_ns)
    }
}

// ---------------------------------------------------------------------------------------------
// Shared state, statistics, samples and commands
// ---------------------------------------------------------------------------------------------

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
}

/// What the plant, its `LinkControl` handle and the I/O thread share. The loop thread only
/// touches atomics; the mutex is taken on a port failure, a reconnect and by `port_error`.
#[derive(Debug)]
struct Shared {
    shutdown: AtomicBool,
    /// Fault code latched by the I/O thread (0 = none); cleared only by a reconnect.
    link_fault: AtomicU8,
    /// E-stop on: only STOP goes out.
    estopped: AtomicBool,
    /// `estop()` calls so far: each one puts a STOP on the wire, even when released at once.
    estop_calls: AtomicU64,
    /// Loop period (ns): the unit of `link_timeout_periods`; the device period until the
    /// first `write`.
    period_ns: AtomicU64,
    frames_ok: AtomicU64,
    frames_bad: AtomicU64,
    samples: AtomicU64,
    device_seq_gaps: AtomicU64,
    device_errors: AtomicU64,
    frames_sent: AtomicU64,
    write_errors: AtomicU64,
    rtt_count: AtomicU64,
    rtt_median_us: AtomicU64, // f64 bits
    rtt_p99_us: AtomicU64,    // f64 bits
    reconnects: AtomicU64,
    /// Why the port failed, since the last successful reconnect.
    port_error: Mutex<Option<String>>,
}

impl Shared {
    fn new(period_ns: u64) -> Self {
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
            port_error: Mutex::new(None),
        }
    }

    fn snapshot(&self) -> SerialStats {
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
        }
    }

    fn link_fault(&self) -> Option<Fault> {
        Fault::from_code(self.link_fault.load(Ordering::Acquire))
    }

    /// Latch `fault` unless one is latched already: the first cause is the one reported.
    fn latch(&self, fault: Fault) {
        let _ =
            self.link_fault
                .compare_exchange(0, fault as u8, Ordering::AcqRel, Ordering::Acquire);
    }

    /// True while only STOP may go out: e-stop on or a link fault latched.
    fn flow_blocked(&self) -> bool {
        self.estopped.load(Ordering::Acquire) || self.link_fault().is_some()
    }
}

fn bump(counter: &AtomicU64) {
    counter.fetch_add(1, Ordering::Relaxed);
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// A SAMPLE frame in plant units, measured at `time_s` on the device clock (unwrapped) and at
/// `host_time_ns` on the host's.
fn plant_sample(s: &SampleFrame, time_s: f64, host_time_ns: u64) -> Sample {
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
enum HostCommand {
    Stop,
    Flow([i16; MAX_CHANNELS]),
}

/// A `reconnect` call waiting for the I/O thread.
struct ReconnectRequest {
    /// When it was asked (host ns): a reconnect that finished earlier does not answer it.
    asked_ns: u64,
    /// Ok, or why not (the caller adds the port). Capacity 1, used once: never blocks.
    reply: mpsc::SyncSender<Result<(), String>>,
}

// ---------------------------------------------------------------------------------------------
// The plant and its handle
// ---------------------------------------------------------------------------------------------

/// Real pumps over a serial port. See the module docs.
pub struct SerialPlant {
    channels: usize,
    hello: HelloReply,
    flow_max_ml_s: f64,
    link_timeout_periods: u32,
    shared: Arc<Shared>,
    handle: Arc<LinkHandle>,
    samples: Output<Sample>,
    commands: Input<HostCommand>,
    io_thread: Option<JoinHandle<()>>,
    io_exited: mpsc::Receiver<()>,
}

fn serial_error(port: &str, reason: impl Into<String>) -> CoreError {
    CoreError::Serial {
        port: port.to_string(),
        reason: reason.into(),
    }
}

/// The reason of a handshake error, without the port (the caller names it once).
fn reason_of(e: CoreError) -> String {
    match e {
        CoreError::Serial { reason, .. } => reason,
        other => other.to_string(),
    }
}

impl SerialPlant {
    /// Open `port` at `baudrate`, handshake with a device that must have `channels` channels,
    /// set its watchdog, and start the I/O thread.
    pub fn open(
        port: &str,
        baudrate: u32,
        channels: usize,
        options: SerialOptions,
    ) -> Result<Self, CoreError> {
        options.validate()?;
        check_channels(channels)?;
        let link = Link::open(port, baudrate, &options)?;
        Self::start(link, baudrate, channels, options)
    }

    /// As `open`, on a port opened by the caller (its settings are kept; its timeout is set to
    /// `read_timeout_ms`). `port_name` names it in messages, and `reconnect` reopens that
    /// path (at the port's current baud rate) should the port fail.
    pub fn from_port(
        mut port: Box<dyn SerialPort>,
        port_name: &str,
        channels: usize,
        options: SerialOptions,
    ) -> Result<Self, CoreError> {
        options.validate()?;
        check_channels(channels)?;
        port.set_timeout(options.read_timeout())
            .map_err(|e| serial_error(port_name, e.to_string()))?;
        let baudrate = port
            .baud_rate()
            .map_err(|e| serial_error(port_name, format!("reading the baud rate: {e}")))?;
        Self::start(Link::new(port, port_name), baudrate, channels, options)
    }

    /// Handshake on `link`, then hand it to a new I/O thread.
    fn start(
        mut link: Link,
        baudrate: u32,
        channels: usize,
        options: SerialOptions,
    ) -> Result<Self, CoreError> {
        link.clear();
        let hello = link.handshake(channels, &options)?;
        let (first, first_rx_ns) = link.confirm_watchdog(&options)?;

        let device_period_ns = 1_000_000_000 / u64::from(hello.sample_rate_hz.max(1));
        let shared = Arc::new(Shared::new(device_period_ns));
        let (sample_in, sample_out) = triple_buffer(&Sample::default());
        let (command_in, command_out) = triple_buffer(&HostCommand::Stop);
        let (request_tx, request_rx) = mpsc::channel();
        let handle = Arc::new(LinkHandle {
            port_name: link.port_name.clone(),
            shared: Arc::clone(&shared),
            reconnect_requests: request_tx,
            reconnect_limit: options.reconnect_limit(),
            io_thread: OnceLock::new(),
            io_pthread: Mutex::new(None),
        });

        let mut rx = RxState::new(channels, Arc::clone(&shared), sample_in);
        rx.on_sample(&first, first_rx_ns);
        let io = IoThread {
            port_name: link.port_name.clone(),
            link: Some(link),
            rx,
            commands: command_out,
            reconnect_requests: request_rx,
            next_request: None,
            hello,
            baudrate,
            channels,
            options: options.clone(),
            write_limit: options.read_timeout(),
            held: HostCommand::Stop,
            held_since_ns: first_rx_ns,
            last_send_ns: first_rx_ns,
            estop_calls_seen: 0,
        };
        let (exited_tx, io_exited) = mpsc::sync_channel(1);
        let io_thread = std::thread::Builder::new()
            .name(IO_THREAD_NAME.into())
            .spawn(move || {
                let _signal = ExitSignal(exited_tx);
                io.run();
            })
            .map_err(|e| CoreError::Thread(format!("{IO_THREAD_NAME}: {e}")))?;
        let _ = handle.io_thread.set(io_thread.thread().clone());
        *lock(&handle.io_pthread) = Some(io_thread.as_pthread_t());

        Ok(Self {
            channels,
            flow_max_ml_s: sfa_proto::ul_s_to_ml_s(hello.flow_max_ul_s),
            hello,
            link_timeout_periods: options.link_timeout_periods,
            shared,
            handle,
            samples: sample_out,
            commands: command_in,
            io_thread: Some(io_thread),
            io_exited,
        })
    }

    /// What the device said in its HELLO reply at `open` (a reconnect requires the same).
    pub fn hello(&self) -> &HelloReply {
        &self.hello
    }

    pub fn port_name(&self) -> &str {
        &self.handle.port_name
    }

    pub fn serial_stats(&self) -> SerialStats {
        self.shared.snapshot()
    }

    /// Why the port failed, if it did since `open` or the last successful reconnect.
    pub fn port_error(&self) -> Option<String> {
        lock(&self.shared.port_error).clone()
    }
}

fn check_channels(channels: usize) -> Result<(), CoreError> {
    if (1..=MAX_CHANNELS).contains(&channels) {
        Ok(())
    } else {
        Err(ConfigError::new("channels", "must be in 1..=12").into())
    }
}

impl Plant for SerialPlant {
    fn channels(&self) -> usize {
        self.channels
    }

    /// No reference force sensor on real hardware: `force_true_n` stays NaN.
    fn axes(&self) -> usize {
        0
    }

    /// The newest sample; `fresh` says whether a new one arrived since the last `read`.
    fn read(&mut self, out: &mut Sample) {
        let updated = self.samples.update();
        *out = *self.samples.output_buffer();
        out.fresh = updated;
    }

    fn write(&mut self, flow_cmd_ml_s: &[f64], period_s: f64) {
        if period_s.is_finite() && period_s > 0.0 {
            self.shared
                .period_ns
                .store((period_s * 1e9) as u64, Ordering::Relaxed);
        }
        let limit = self.flow_max_ml_s;
        let mut raw = [0i16; MAX_CHANNELS];
        for (r, &q) in raw.iter_mut().zip(flow_cmd_ml_s).take(self.channels) {
            *r = sfa_proto::ml_s_to_ul_s(q.clamp(-limit, limit)); // NaN -> 0
        }
        self.commands.write(HostCommand::Flow(raw));
    }

    fn safe_stop(&mut self) {
        self.commands.write(HostCommand::Stop);
    }

    fn link_stats(&self) -> Option<LinkStats> {
        let s = self.shared.snapshot();
        Some(LinkStats {
            frames_ok: s.frames_ok,
            frames_bad: s.frames_bad,
            rtt_median_us: s.rtt_median_us,
            rtt_p99_us: s.rtt_p99_us,
        })
    }

    fn link_fault(&self) -> Option<Fault> {
        self.shared.link_fault()
    }

    fn link_timeout_periods(&self) -> Option<u32> {
        Some(self.link_timeout_periods)
    }

    fn link(&self) -> Option<Arc<dyn LinkControl>> {
        Some(self.handle.clone())
    }

    fn check_config(&self, cfg: &ControllerConfig) -> Result<(), ConfigError> {
        check_config_against_device(cfg, &self.hello, self.port_name())
    }
}

impl Drop for SerialPlant {
    fn drop(&mut self) {
        self.shared.shutdown.store(true, Ordering::Release);
        self.handle.unpark_io();
        // From here on the pthread may be joined or detached: no one may address it.
        lock(&self.handle.io_pthread).take();
        if let Some(thread) = self.io_thread.take() {
            match self.io_exited.recv_timeout(SHUTDOWN_JOIN_LIMIT) {
                Ok(()) | Err(RecvTimeoutError::Disconnected) => {
                    let _ = thread.join();
                }
                // Cannot happen short of a kernel that never returns from a timed read;
                // the thread is detached rather than hanging the caller.
                Err(RecvTimeoutError::Timeout) => {}
            }
        }
    }
}

/// Tells `Drop` that the I/O thread is done, on return and on panic alike.
struct ExitSignal(mpsc::SyncSender<()>);

impl Drop for ExitSignal {
    fn drop(&mut self) {
        let _ = self.0.try_send(());
    }
}

/// The link as other threads see it (`Plant::link`): e-stop, reconnect, I/O thread priority.
/// Shares only atomics and a request channel with the I/O thread; takes no lock of the loop's.
pub struct LinkHandle {
    port_name: String,
    shared: Arc<Shared>,
    reconnect_requests: mpsc::Sender<ReconnectRequest>,
    reconnect_limit: Duration,
    /// The I/O thread, to wake it (set right after it is spawned).
    io_thread: OnceLock<Thread>,
    /// Its pthread while it may be addressed: `SerialPlant::drop` takes it before joining.
    io_pthread: Mutex<Option<libc::pthread_t>>,
}

impl LinkHandle {
    fn unpark_io(&self) {
        if let Some(thread) = self.io_thread.get() {
            thread.unpark();
        }
    }
}

impl LinkControl for LinkHandle {
    fn port_name(&self) -> &str {
        &self.port_name
    }

    /// An atomic store, a counter bump and an unpark: never blocks. The I/O thread sends STOP
    /// within its next iteration (at most `read_timeout_ms` away while it reads), even if
    /// `release_estop` comes first, and then only STOP until `release_estop`.
    fn estop(&self) {
        self.shared.estopped.store(true, Ordering::Release);
        self.shared.estop_calls.fetch_add(1, Ordering::AcqRel);
        self.unpark_io();
    }

    /// Flow commands are forwarded again from the I/O thread's next iteration on: the loop's
    /// next `write` (commands it wrote while the e-stop was seen were dropped, not queued).
    fn release_estop(&self) {
        self.shared.estopped.store(false, Ordering::Release);
        self.unpark_io();
    }

    /// Done by the I/O thread; blocks until it finishes, at most `2 × hello_timeout_ms + 1 s`.
    /// Calls made while a reconnect runs share its outcome; a call made after one finished
    /// always gets a new attempt.
    fn reconnect(&self) -> Result<(), CoreError> {
        let (reply, reply_rx) = mpsc::sync_channel(1);
        let request = ReconnectRequest {
            asked_ns: sched::now_ns(),
            reply,
        };
        if self.reconnect_requests.send(request).is_err() {
            return Err(serial_error(
                &self.port_name,
                "cannot reconnect: the serial plant was closed",
            ));
        }
        self.unpark_io();
        match reply_rx.recv_timeout(self.reconnect_limit) {
            Ok(Ok(())) => Ok(()),
            Ok(Err(reason)) => Err(serial_error(&self.port_name, reason)),
            Err(RecvTimeoutError::Timeout) => Err(serial_error(
                &self.port_name,
                format!(
                    "reconnect did not finish within {} ms",
                    self.reconnect_limit.as_millis()
                ),
            )),
            Err(RecvTimeoutError::Disconnected) => Err(serial_error(
                &self.port_name,
                "cannot reconnect: the serial plant was closed",
            )),
        }
    }

    fn set_io_priority(&self, priority: i32) -> Result<(), String> {
        let pthread = lock(&self.io_pthread);
        let Some(thread) = *pthread else {
            return Err(format!(
                "{IO_THREAD_NAME} of {} has exited (the plant was closed)",
                self.port_name
            ));
        };
        let param = libc::sched_param {
            sched_priority: priority,
        };
        // SAFETY: `thread` is the I/O thread, not yet joined nor detached: `Drop` takes it out
        // of the mutex we hold before it joins. `param` is a valid sched_param.
        let rc = unsafe { libc::pthread_setschedparam(thread, libc::SCHED_FIFO, &param) };
        if rc == 0 {
            Ok(())
        } else {
            Err(format!(
                "SCHED_FIFO priority {priority} for {IO_THREAD_NAME}: {}",
                io::Error::from_raw_os_error(rc)
            ))
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Controller configuration against the device's limits (pure)
// ---------------------------------------------------------------------------------------------

/// Check `cfg` against the limits `hello` reported on `port`. A value may exceed a device limit
/// by less than half the wire unit (the limit was rounded to it). The error names the config
/// field, both values and their units.
pub fn check_config_against_device(
    cfg: &ControllerConfig,
    hello: &HelloReply,
    port: &str,
) -> Result<(), ConfigError> {
    let source = format!("HELLO_REPLY on {port}");
    let device_channels = usize::from(hello.channels);
    if cfg.n() != device_channels {
        return Err(ConfigError::new(
            "k_v",
            format!(
                "is {n} x {n} (n = {n} actuators) but the device has {device_channels} \
                 channels ({source})",
                n = cfg.n()
            ),
        ));
    }
    let rate_hz = f64::from(hello.sample_rate_hz);
    if cfg.rate_hz > rate_hz {
        return Err(ConfigError::new(
            "rate_hz",
            format!(
                "{} Hz is faster than the device's sample_rate {rate_hz} Hz ({source})",
                cfg.rate_hz
            ),
        ));
    }
    // Wire units -> base units by division by an exact power of ten (correctly rounded).
    let volume_min_ml = f64::from(hello.volume_min_nl) / 1e6;
    let volume_max_ml = f64::from(hello.volume_max_nl) / 1e6;
    let pressure_max_kpa = f64::from(hello.pressure_max_hpa) / 10.0;
    let flow_max_ml_s = f64::from(hello.flow_max_ul_s) / 1e3;
    let beyond = |value: f64, limit: f64, lsb: f64| value > limit + lsb / 2.0;
    if beyond(volume_min_ml, cfg.volume_min_ml, 1e-6) {
        return Err(ConfigError::new(
            "volume_min_ml",
            format!(
                "{} ml is below the device's volume_min {volume_min_ml} ml ({source})",
                cfg.volume_min_ml
            ),
        ));
    }
    if beyond(cfg.volume_max_ml, volume_max_ml, 1e-6) {
        return Err(ConfigError::new(
            "volume_max_ml",
            format!(
                "{} ml is beyond the device's volume_max {volume_max_ml} ml ({source})",
                cfg.volume_max_ml
            ),
        ));
    }
    if beyond(cfg.pressure_max_kpa, pressure_max_kpa, 0.1) {
        return Err(ConfigError::new(
            "pressure_max_kpa",
            format!(
                "{} kPa is beyond the device's pressure_max {pressure_max_kpa} kPa ({source})",
                cfg.pressure_max_kpa
            ),
        ));
    }
    if beyond(cfg.flow_limit_ml_s, flow_max_ml_s, 1e-3) {
        return Err(ConfigError::new(
            "flow_limit_ml_s",
            format!(
                "{} ml/s is beyond the device's flow_max {flow_max_ml_s} ml/s ({source})",
                cfg.flow_limit_ml_s
            ),
        ));
    }
    Ok(())
}

/// True when two HELLO replies describe the same device limits (the watchdog in force aside).
fn same_device(a: &HelloReply, b: &HelloReply) -> bool {
    HelloReply {
        watchdog_ms: b.watchdog_ms,
        ..*a
    } == *b
}

/// A reconnect must find the device `open` checked the configuration against.
fn check_same_device(at_open: &HelloReply, now: &HelloReply, port: &str) -> Result<(), CoreError> {
    if same_device(at_open, now) {
        Ok(())
    } else {
        Err(serial_error(
            port,
            format!("a different device answered: {now:?}; at open it was {at_open:?}"),
        ))
    }
}

// ---------------------------------------------------------------------------------------------
// Port I/O and the handshake
// ---------------------------------------------------------------------------------------------

/// Write all of `bytes`, retrying timeouts until `limit` has passed. Each attempt waits at most
/// the port's own timeout.
pub fn write_all_within(
    port: &mut dyn SerialPort,
    bytes: &[u8],
    limit: Duration,
) -> io::Result<()> {
    let deadline = Instant::now() + limit;
    let mut done = 0;
    while done < bytes.len() {
        match port.write(&bytes[done..]) {
            Ok(0) => return Err(io::ErrorKind::WriteZero.into()),
            Ok(n) => done += n,
            Err(e) if is_transient(&e) => {
                if Instant::now() >= deadline {
                    return Err(io::ErrorKind::TimedOut.into());
                }
            }
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

fn is_transient(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::TimedOut | io::ErrorKind::Interrupted | io::ErrorKind::WouldBlock
    )
}

/// The port with its decoder and sequence counter: used by the handshake, then by the thread.
struct Link {
    port: Box<dyn SerialPort>,
    port_name: String,
    decoder: FrameDecoder,
    tx_seq: u8,
    rx: [u8; 256],
}

impl Link {
    fn new(port: Box<dyn SerialPort>, port_name: &str) -> Self {
        Self {
            port,
            port_name: port_name.to_string(),
            decoder: FrameDecoder::new(),
            tx_seq: 0,
            rx: [0; 256],
        }
    }

    /// Open the port by name, with the I/O thread's read timeout.
    fn open(port_name: &str, baudrate: u32, options: &SerialOptions) -> Result<Self, CoreError> {
        let port = serialport::new(port_name, baudrate)
            .timeout(options.read_timeout())
            .open()
            .map_err(|e| serial_error(port_name, e.to_string()))?;
        Ok(Self::new(port, port_name))
    }

    /// Discard what either direction holds (bytes of an earlier session) and any partial
    /// frame in the decoder.
    fn clear(&mut self) {
        let _ = self.port.clear(ClearBuffer::All);
        self.decoder.reset();
    }

    /// Encode and write `message` with the next sequence number; returns that number.
    fn send(&mut self, message: Message, limit: Duration) -> io::Result<u8> {
        let seq = self.tx_seq;
        self.tx_seq = self.tx_seq.wrapping_add(1);
        let mut buf = [0u8; MAX_WIRE_LEN];
        let n = sfa_proto::encode(&Frame::new(seq, message), &mut buf)
            .map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, e))?;
        write_all_within(self.port.as_mut(), &buf[..n], limit)?;
        Ok(seq)
    }

    /// One read (waiting at most the port timeout); every completed chunk goes to `on_result`
    /// with the host time (CLOCK_MONOTONIC, ns) the read returned.
    fn receive(
        &mut self,
        mut on_result: impl FnMut(Result<Frame, DecodeError>, u64),
    ) -> io::Result<()> {
        let n = match self.port.read(&mut self.rx) {
            Ok(0) => {
                return Err(io::Error::new(
                    io::ErrorKind::UnexpectedEof,
                    "port closed (EOF)",
                ))
            }
            Ok(n) => n,
            Err(e) if is_transient(&e) => 0,
            Err(e) => return Err(e),
        };
        let rx_ns = sched::now_ns();
        for &b in &self.rx[..n] {
            if let Some(r) = self.decoder.push(b) {
                on_result(r, rx_ns);
            }
        }
        Ok(())
    }

    fn io_error(&self, what: &str, e: io::Error) -> CoreError {
        serial_error(&self.port_name, format!("{what}: {e}"))
    }

    /// Send HELLO (retrying) until the reply comes; check version, channels and units. The
    /// caller clears the port first.
    fn handshake(
        &mut self,
        channels: usize,
        options: &SerialOptions,
    ) -> Result<HelloReply, CoreError> {
        let limit = options.hello_timeout();
        let t0 = Instant::now();
        let mut last_hello: Option<Instant> = None;
        let mut reply: Option<Result<HelloReply, CoreError>> = None;
        while reply.is_none() {
            if t0.elapsed() > limit {
                return Err(CoreError::Timeout {
                    what: format!("the HELLO reply on {}", self.port_name),
                    timeout_ms: options.hello_timeout_ms,
                });
            }
            if last_hello.is_none_or(|t| t.elapsed() >= HELLO_RETRY) {
                // a leading delimiter ends whatever partial frame the device was holding
                write_all_within(self.port.as_mut(), &[sfa_proto::DELIMITER], limit)
                    .map_err(|e| self.io_error("writing HELLO", e))?;
                self.send(Message::Hello, limit)
                    .map_err(|e| self.io_error("writing HELLO", e))?;
                last_hello = Some(Instant::now());
            }
            let name = self.port_name.clone();
            self.receive(|r, _| match r {
                Ok(Frame {
                    message: Message::HelloReply(h),
                    ..
                }) => reply = Some(Ok(h)),
                Err(DecodeError::UnsupportedVersion { version, .. }) => {
                    reply = Some(Err(serial_error(
                        &name,
                        format!(
                            "device speaks protocol version {version}; this host speaks version {PROTOCOL_VERSION}"
                        ),
                    )))
                }
                _ => {} // samples of an earlier session, noise
            })
            .map_err(|e| self.io_error("waiting for the HELLO reply", e))?;
        }
        let hello = reply.expect("loop exits with a reply")?;
        self.check_hello(&hello, channels)?;
        Ok(hello)
    }

    fn check_hello(&self, h: &HelloReply, channels: usize) -> Result<(), CoreError> {
        if usize::from(h.channels) != channels {
            return Err(serial_error(
                &self.port_name,
                format!(
                    "device reports {} channels but {channels} were configured",
                    h.channels
                ),
            ));
        }
        if !h.has_standard_units() {
            return Err(serial_error(
                &self.port_name,
                format!(
                    "device reports unit exponents time/pressure/volume/flow = {}/{}/{}/{}; \
                     protocol v{PROTOCOL_VERSION} requires {}/{}/{}/{}",
                    h.time_exp,
                    h.pressure_exp,
                    h.volume_exp,
                    h.flow_exp,
                    unit_exp::TIME,
                    unit_exp::PRESSURE,
                    unit_exp::VOLUME,
                    unit_exp::FLOW
                ),
            ));
        }
        if h.sample_rate_hz == 0 || h.flow_max_ul_s <= 0 {
            return Err(serial_error(
                &self.port_name,
                format!(
                    "device reports sample_rate_hz {} and flow_max_ul_s {}; both must be > 0",
                    h.sample_rate_hz, h.flow_max_ul_s
                ),
            ));
        }
        Ok(())
    }

    /// Set (and so arm) the device watchdog and wait for a SAMPLE acknowledging it; returns
    /// that sample and when it arrived (host ns). A device that still reports its watchdog
    /// tripped in that sample is refused.
    fn confirm_watchdog(
        &mut self,
        options: &SerialOptions,
    ) -> Result<(SampleFrame, u64), CoreError> {
        let limit = options.hello_timeout();
        let timeout_ms = options.watchdog_ms;
        let seq = self
            .send(Message::SetWatchdog { timeout_ms }, limit)
            .map_err(|e| self.io_error("writing SET_WATCHDOG", e))?;
        let t0 = Instant::now();
        let mut outcome: Option<Result<(SampleFrame, u64), CoreError>> = None;
        while outcome.is_none() {
            if t0.elapsed() > limit {
                return Err(CoreError::Timeout {
                    what: format!("a SAMPLE acknowledging SET_WATCHDOG on {}", self.port_name),
                    timeout_ms: options.hello_timeout_ms,
                });
            }
            let name = self.port_name.clone();
            self.receive(|r, rx_ns| match r {
                Ok(Frame {
                    message: Message::Sample(s),
                    ..
                }) if s.ack_seq == seq && outcome.is_none() => {
                    outcome = Some(if u32::from(s.flags) & device_flags::WATCHDOG != 0 {
                        Err(serial_error(
                            &name,
                            "device still reports its watchdog tripped after SET_WATCHDOG",
                        ))
                    } else {
                        Ok((s, rx_ns))
                    })
                }
                Ok(Frame {
                    message: Message::Error(e),
                    ..
                }) if e.offending_seq == seq && outcome.is_none() => {
                    outcome = Some(Err(serial_error(
                        &name,
                        format!("device refused SET_WATCHDOG {timeout_ms} ms: {:?}", e.code),
                    )))
                }
                _ => {}
            })
            .map_err(|e| self.io_error("waiting for the watchdog to be confirmed", e))?;
        }
        outcome.expect("loop exits with an outcome")
    }
}

// ---------------------------------------------------------------------------------------------
// Round-trip statistics (pure)
// ---------------------------------------------------------------------------------------------

/// Fixed ring of recent round-trip times (us).
#[derive(Debug, Clone)]
struct RttRing {
    rtt_us: [u32; RTT_RING_LEN],
    len: usize,
    next: usize,
}

impl RttRing {
    fn new() -> Self {
        Self {
            rtt_us: [0; RTT_RING_LEN],
            len: 0,
            next: 0,
        }
    }

    fn push(&mut self, rtt_us: u32) {
        self.rtt_us[self.next] = rtt_us;
        self.next = (self.next + 1) % RTT_RING_LEN;
        self.len = (self.len + 1).min(RTT_RING_LEN);
    }

    /// (median, p99) in us; NaN when empty. Sorts a stack copy: no allocation.
    fn median_p99_us(&self) -> (f64, f64) {
        let mut sorted = self.rtt_us;
        let sorted = &mut sorted[..self.len];
        sorted.sort_unstable();
        (median(sorted), percentile_nearest_rank(sorted, 99.0))
    }
}

/// Median of sorted values (mean of the middle two for an even count); NaN when empty.
fn median(sorted: &[u32]) -> f64 {
    let n = sorted.len();
    match n {
        0 => f64::NAN,
        _ if n % 2 == 1 => f64::from(sorted[n / 2]),
        _ => (f64::from(sorted[n / 2 - 1]) + f64::from(sorted[n / 2])) / 2.0,
    }
}

/// Nearest-rank percentile of sorted values: the smallest value with at least `p` % of the
/// values at or below it; NaN when empty.
fn percentile_nearest_rank(sorted: &[u32], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    f64::from(sorted[rank.clamp(1, sorted.len()) - 1])
}

// ---------------------------------------------------------------------------------------------
// The I/O thread
// ---------------------------------------------------------------------------------------------

/// The I/O thread: owns the port (None while it is closed after a failure).
struct IoThread {
    link: Option<Link>,
    rx: RxState,
    commands: Output<HostCommand>,
    reconnect_requests: mpsc::Receiver<ReconnectRequest>,
    /// A request asked after the last reconnect finished: the next one to serve.
    next_request: Option<ReconnectRequest>,
    /// The device as `open` found it; a reconnect must find the same.
    hello: HelloReply,
    /// Where `reconnect` reopens a failed port, and at what rate.
    port_name: String,
    baudrate: u32,
    channels: usize,
    options: SerialOptions,
    write_limit: Duration,
    /// The command re-sent as keepalive, and when the loop gave it (host ns).
    held: HostCommand,
    held_since_ns: u64,
    last_send_ns: u64,
    /// `Shared::estop_calls` already answered with a STOP.
    estop_calls_seen: u64,
}

/// The receiving half of the I/O thread's state (separate so the decoder callback can borrow
/// it while the link is borrowed).
struct RxState {
    channels: usize,
    shared: Arc<Shared>,
    samples: Input<Sample>,
    clock: DeviceClock,
    host_clock: HostClockMap,
    /// When each sequence number was last sent (host ns), until a SAMPLE acknowledges it.
    sent_at_ns: [Option<u64>; 256],
    last_rx_seq: Option<u8>,
    rtt: RttRing,
}

impl IoThread {
    fn shared(&self) -> &Shared {
        &self.rx.shared
    }

    fn run(mut self) {
        while !self.shared().shutdown.load(Ordering::Acquire) {
            self.serve_reconnect_requests();
            if self.link.is_some() {
                self.exchange();
            } else {
                self.discard_commands(); // nowhere to send them, and never late
                std::thread::park_timeout(PORT_DOWN_POLL);
            }
        }
        // Shutdown: best-effort STOP, whatever the link does.
        self.write_limit = FINAL_STOP_WRITE_LIMIT;
        let _ = self.send(HostCommand::Stop, sched::now_ns());
    }

    /// One read (at most `read_timeout_ms`), then whatever is due on the wire.
    fn exchange(&mut self) {
        let Some(link) = self.link.as_mut() else {
            return;
        };
        let rx = &mut self.rx;
        if let Err(e) = link.receive(|r, rx_ns| rx.on_result(r, rx_ns)) {
            return self.port_failed("read", e);
        }
        if let Some(command) = self.due_command(sched::now_ns()) {
            if let Err(e) = self.send(command, sched::now_ns()) {
                self.port_failed("write", e);
            }
        }
    }

    /// Close the port and latch `LinkLost`; the thread stays, for a reconnect.
    fn port_failed(&mut self, what: &str, e: io::Error) {
        self.link = None;
        self.held = HostCommand::Stop;
        let reason = format!("{} {what} failed: {e}", self.port_name);
        *lock(&self.shared().port_error) = Some(reason);
        self.shared().latch(Fault::LinkLost);
    }

    /// Consume the loop's pending command without forwarding it.
    fn discard_commands(&mut self) {
        self.commands.update();
    }

    /// The loop's command hold span: `link_timeout_periods` loop periods (ns).
    fn hold_span_ns(&self) -> u64 {
        let period_ns = self.shared().period_ns.load(Ordering::Relaxed);
        period_ns.saturating_mul(u64::from(self.options.link_timeout_periods))
    }

    /// What must go on the wire now, if anything: the loop's new command at once; STOP at
    /// once for a new e-stop or when flow became blocked; otherwise the keepalive, which
    /// re-sends the held command (STOP once the loop stopped renewing a flow).
    fn due_command(&mut self, now_ns: u64) -> Option<HostCommand> {
        let estop_calls = self.shared().estop_calls.load(Ordering::Acquire);
        let new_estop = estop_calls != self.estop_calls_seen;
        self.estop_calls_seen = estop_calls;
        let new_command = self
            .commands
            .update()
            .then(|| *self.commands.output_buffer());
        let keepalive_due = now_ns.saturating_sub(self.last_send_ns) >= self.options.keepalive_ns();

        if new_estop || self.shared().flow_blocked() {
            // e-stop or link fault: the loop's commands are dropped, only STOP goes out
            let was_flowing = self.held != HostCommand::Stop;
            self.held = HostCommand::Stop;
            self.held_since_ns = now_ns;
            return (new_estop || was_flowing || keepalive_due).then_some(HostCommand::Stop);
        }
        if let Some(command) = new_command {
            self.held = command;
            self.held_since_ns = now_ns;
            return Some(command);
        }
        if !keepalive_due {
            return None;
        }
        if matches!(self.held, HostCommand::Flow(_))
            && now_ns.saturating_sub(self.held_since_ns) > self.hold_span_ns()
        {
            self.held = HostCommand::Stop; // the loop stopped renewing its command
        }
        Some(self.held)
    }

    /// Write one command; a timeout is counted, any other error means the port is gone.
    fn send(&mut self, command: HostCommand, now_ns: u64) -> io::Result<()> {
        let Some(link) = self.link.as_mut() else {
            return Ok(());
        };
        let message = match command {
            HostCommand::Stop => Message::Stop,
            HostCommand::Flow(values) => Message::SetFlow {
                flow_ul_s: PerChannel {
                    channels: self.channels as u8,
                    values,
                },
            },
        };
        self.last_send_ns = now_ns;
        match link.send(message, self.write_limit) {
            Ok(seq) => {
                self.rx.sent_at_ns[usize::from(seq)] = Some(sched::now_ns());
                bump(&self.rx.shared.frames_sent);
                Ok(())
            }
            Err(e) if is_transient(&e) => {
                bump(&self.rx.shared.write_errors);
                Ok(())
            }
            Err(e) => Err(e),
        }
    }

    /// Serve a reconnect request, if one waits: one reconnect, whose outcome also answers
    /// every request asked while it ran (they asked for the link it just made, or failed to
    /// make). One asked after it finished gets a reconnect of its own, next iteration.
    fn serve_reconnect_requests(&mut self) {
        let Some(first) = self
            .next_request
            .take()
            .or_else(|| self.reconnect_requests.try_recv().ok())
        else {
            return;
        };
        let outcome = self.reconnect().map_err(reason_of);
        let finished_ns = sched::now_ns();
        let _ = first.reply.try_send(outcome.clone());
        while let Ok(request) = self.reconnect_requests.try_recv() {
            if request.asked_ns > finished_ns {
                self.next_request = Some(request);
                break;
            }
            let _ = request.reply.try_send(outcome.clone());
        }
    }

    /// Reopen the port if it failed, STOP, HELLO (same checks as `open`, same device),
    /// SET_WATCHDOG confirmed (re-arms a tripped device), then reset the timing and the
    /// latched fault. No flow command is forwarded during it, and one the loop wrote during
    /// it is dropped. On failure a working port stays open and `LinkLost` is latched (unless
    /// another fault is).
    fn reconnect(&mut self) -> Result<(), CoreError> {
        self.held = HostCommand::Stop;
        let result = self.handshake_again();
        let now_ns = sched::now_ns();
        self.discard_commands();
        self.held = HostCommand::Stop;
        self.held_since_ns = now_ns;
        self.last_send_ns = now_ns;
        match result {
            Ok((first, first_rx_ns)) => {
                self.rx.reset_timing();
                *lock(&self.shared().port_error) = None;
                self.shared().link_fault.store(0, Ordering::Release);
                self.rx.on_sample(&first, first_rx_ns);
                bump(&self.shared().reconnects);
                Ok(())
            }
            Err(e) => {
                self.shared().latch(Fault::LinkLost);
                Err(e)
            }
        }
    }

    fn handshake_again(&mut self) -> Result<(SampleFrame, u64), CoreError> {
        let mut link = match self.link.take() {
            Some(link) => link,
            None => Link::open(&self.port_name, self.baudrate, &self.options)?,
        };
        link.clear();
        // No flow while reconnecting: stop what the pumps may still be doing (after a
        // delimiter, which ends any partial frame the device holds).
        let _ = write_all_within(
            link.port.as_mut(),
            &[sfa_proto::DELIMITER],
            self.write_limit,
        );
        let _ = link.send(Message::Stop, self.write_limit);
        let outcome = link
            .handshake(self.channels, &self.options)
            .and_then(|hello| check_same_device(&self.hello, &hello, &self.port_name))
            .and_then(|()| link.confirm_watchdog(&self.options));
        self.link = Some(link); // a port error shows at the next read and closes it then
        outcome
    }
}

impl RxState {
    fn new(channels: usize, shared: Arc<Shared>, samples: Input<Sample>) -> Self {
        Self {
            channels,
            shared,
            samples,
            clock: DeviceClock::default(),
            host_clock: HostClockMap::default(),
            sent_at_ns: [None; 256],
            last_rx_seq: None,
            rtt: RttRing::new(),
        }
    }

    /// Forget the device's clock, its sequence numbers and our pending sends: a reconnect
    /// starts a new session (a rebooted device's clock restarts at 0).
    fn reset_timing(&mut self) {
        self.clock = DeviceClock::default();
        self.host_clock = HostClockMap::default();
        self.sent_at_ns = [None; 256];
        self.last_rx_seq = None;
    }

    fn on_result(&mut self, result: Result<Frame, DecodeError>, rx_ns: u64) {
        let frame = match result {
            Ok(frame) => frame,
            Err(_) => return bump(&self.shared.frames_bad),
        };
        if let Some(prev) = self.last_rx_seq {
            let gap = frame.seq.wrapping_sub(prev).wrapping_sub(1);
            self.shared
                .device_seq_gaps
                .fetch_add(u64::from(gap), Ordering::Relaxed);
        }
        self.last_rx_seq = Some(frame.seq);
        match frame.message {
            Message::Sample(s) if usize::from(s.channels) == self.channels => {
                bump(&self.shared.frames_ok);
                bump(&self.shared.samples);
                self.on_sample(&s, rx_ns);
            }
            Message::Error(e) => {
                bump(&self.shared.frames_ok);
                bump(&self.shared.device_errors);
                self.on_error(e.code);
            }
            Message::HelloReply(_) => {
                bump(&self.shared.frames_ok);
                // Every HELLO we sent was answered before the handshake ended (the device
                // answers in order): a device that announces itself has restarted.
                self.shared.latch(Fault::DeviceReset);
            }
            _ => bump(&self.shared.frames_bad), // a host frame, or a sample of the wrong size
        }
    }

    fn on_error(&self, code: ErrorCode) {
        match code {
            ErrorCode::WatchdogTripped => self.shared.latch(Fault::DeviceWatchdog),
            // The handshake armed it, so a device that says it was never armed restarted.
            ErrorCode::NotArmed => self.shared.latch(Fault::DeviceReset),
            _ => {}
        }
    }

    fn on_sample(&mut self, s: &SampleFrame, rx_ns: u64) {
        let Some(device_us) = self.clock.unwrap(s.device_time_us) else {
            // The device clock went back: it restarted. Its samples are on a timeline this
            // session does not share (and its volume counters restarted): not published.
            return self.shared.latch(Fault::DeviceReset);
        };
        if u32::from(s.flags) & device_flags::WATCHDOG != 0 {
            self.shared.latch(Fault::DeviceWatchdog);
        }
        let host_time_ns = self.host_clock.observe(device_us * 1000, rx_ns);
        self.samples
            .write(plant_sample(s, device_us as f64 * 1e-6, host_time_ns));
        if let Some(sent_ns) = self.sent_at_ns[usize::from(s.ack_seq)].take() {
            let rtt_us = (rx_ns.saturating_sub(sent_ns) / 1000).min(u64::from(u32::MAX)) as u32;
            self.rtt.push(rtt_us);
            let (median_us, p99_us) = self.rtt.median_p99_us();
            self.shared
                .rtt_median_us
                .store(median_us.to_bits(), Ordering::Relaxed);
            self.shared
                .rtt_p99_us
                .store(p99_us.to_bits(), Ordering::Relaxed);
            bump(&self.shared.rtt_count);
        }
    }
}

#[cfg(test)]
mod tests {
    //! The pure parts: device clock, host clock map, config checks, options. The real serial
    //! path (an emulator or a scripted device on a pseudo-terminal pair) is tested in
    //! `sfa_sim/tests/serial_link.rs`, beside the emulator.

    use super::*;
    use proptest::prelude::Rng;
    use proptest::test_runner::{RngAlgorithm, TestRng};

    const BAUD: u32 = 115_200;
    const PERIOD_NS: u64 = 4_000_000;

    /// A seeded stream of uniform numbers in [0, 1) (proptest's ChaCha; the simulator's
    /// SplitMix64 lives in sfa_sim, which depends on this crate).
    struct Uniform(TestRng);

    impl Uniform {
        fn new(seed: u8) -> Self {
            Self(TestRng::from_seed(RngAlgorithm::ChaCha, &[seed; 32]))
        }
        fn uniform(&mut self) -> f64 {
            (self.0.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
        }
    }

    // -----------------------------------------------------------------------------------------
    // Pure: device clock, host clock map, config check
    // -----------------------------------------------------------------------------------------

    #[test]
    fn device_clock_unwraps_across_the_u32_wrap_and_refuses_going_back() {
        assert_eq!(wrapping_diff_us(3, u32::MAX), 4);
        assert_eq!(wrapping_diff_us(u32::MAX, 3), -4);
        let mut clock = DeviceClock::default();
        let start = u32::MAX - 5_000; // 5 ms before the wrap
        assert_eq!(clock.unwrap(start), Some(u64::from(start)));
        let (mut raw, mut expected) = (start, u64::from(start));
        for _ in 0..10 {
            raw = raw.wrapping_add(4_000);
            expected += 4_000;
            assert_eq!(clock.unwrap(raw), Some(expected));
        }
        assert!(expected > u64::from(u32::MAX) && raw < 50_000, "wrapped");
        assert_eq!(
            clock.unwrap(raw),
            Some(expected),
            "the same reading is not going back"
        );
        // 1 us earlier: the device restarted its clock; the timeline stays where it was
        assert_eq!(clock.unwrap(raw - 1), None);
        assert_eq!(clock.unwrap(0), None);
        assert_eq!(clock.unwrap(raw + 4_000), Some(expected + 4_000));
    }

    /// The host clock when the device clock read 0, in these tests (ns): the host booted
    /// about 17 min before the device.
    const HOST_AT_DEVICE_ZERO_NS: u64 = 1_000_000_000_000;
    /// The quickest transit of a sample (ns).
    const TRANSIT_NS: u64 = 300_000;

    /// A sample measured at host time `measured_ns` by a device whose clock runs `drift_ppm`
    /// fast, received `TRANSIT_NS + delay_ns` later: (device ns, host receive ns).
    fn synthetic(measured_ns: u64, drift_ppm: f64, delay_ns: u64) -> (u64, u64) {
        let since_zero_ns = (measured_ns - HOST_AT_DEVICE_ZERO_NS) as f64;
        let device_ns = (since_zero_ns * (1.0 + drift_ppm * 1e-6)).round() as u64;
        (device_ns, measured_ns + TRANSIT_NS + delay_ns)
    }

    /// Run a stream of 250 Hz samples with a random extra delay of 0..2 ms through a map;
    /// returns the largest |stamp - (measured + TRANSIT_NS)| after the first second, and
    /// checks on every sample that the stamp is never later than the receive time.
    fn stream_error_ns(drift_ppm: f64, duration_s: u64) -> i64 {
        let mut rng = Uniform::new(7);
        let mut map = HostClockMap::default();
        let mut worst_ns = 0i64;
        for k in 1..=duration_s * 250 {
            let measured_ns = HOST_AT_DEVICE_ZERO_NS + k * PERIOD_NS;
            let delay_ns = (rng.uniform() * 2e6) as u64;
            let (device_ns, rx_ns) = synthetic(measured_ns, drift_ppm, delay_ns);
            let stamp_ns = map.observe(device_ns, rx_ns);
            assert!(stamp_ns <= rx_ns, "stamped after it arrived");
            if k > 250 {
                let error_ns = stamp_ns as i64 - (measured_ns + TRANSIT_NS) as i64;
                worst_ns = worst_ns.max(error_ns.abs());
            }
        }
        worst_ns
    }

    #[test]
    fn host_clock_map_stamps_a_steady_stream_with_its_measurement_time() {
        // jitter of up to 2 ms on every sample; the stamp stays within 0.2 ms of the
        // measurement time plus the quickest transit
        let worst_ns = stream_error_ns(0.0, 10);
        assert!(worst_ns < 200_000, "{worst_ns} ns");
    }

    #[test]
    fn host_clock_map_tracks_a_device_clock_drifting_100_ppm_either_way() {
        // over 100 s a 100 ppm drift is 10 ms; tracked, the stamp stays within 0.5 ms
        for drift_ppm in [100.0, -100.0] {
            let worst_ns = stream_error_ns(drift_ppm, 100);
            assert!(worst_ns < 500_000, "{drift_ppm} ppm: {worst_ns} ns");
        }
    }

    #[test]
    fn host_clock_map_stamps_a_backlog_after_a_500_ms_stall_as_old() {
        let mut map = HostClockMap::default();
        let mut rng = Uniform::new(3);
        let at = |k: u64| HOST_AT_DEVICE_ZERO_NS + k * PERIOD_NS;
        for k in 1..=500 {
            let (device_ns, rx_ns) = synthetic(at(k), 0.0, (rng.uniform() * 2e6) as u64);
            map.observe(device_ns, rx_ns);
        }
        // the host stalls for 500 ms; the 125 samples measured meanwhile wait in the port and
        // are all read at once when it resumes
        let read_ns = at(625) + TRANSIT_NS;
        let mut ages_ns = vec![];
        for k in 501..=625 {
            let (device_ns, _) = synthetic(at(k), 0.0, 0);
            let stamp_ns = map.observe(device_ns, read_ns);
            let error_ns = stamp_ns as i64 - (at(k) + TRANSIT_NS) as i64;
            assert!(
                (0..300_000).contains(&error_ns),
                "sample {k}: {error_ns} ns"
            );
            ages_ns.push(read_ns - stamp_ns);
        }
        assert!(
            ages_ns[0] > 490_000_000,
            "oldest looks {} ms old",
            ages_ns[0] / 1_000_000
        );
        assert!(
            ages_ns[124] < 1_000_000,
            "newest looks {} ns old",
            ages_ns[124]
        );
        // and the stream after the stall is stamped as well as before it
        for k in 626..=700 {
            let (device_ns, rx_ns) = synthetic(at(k), 0.0, (rng.uniform() * 2e6) as u64);
            let error_ns = map.observe(device_ns, rx_ns) as i64 - (at(k) + TRANSIT_NS) as i64;
            assert!(
                (0..300_000).contains(&error_ns),
                "sample {k}: {error_ns} ns"
            );
        }
    }

    #[test]
    fn device_time_maps_smoothly_across_the_u32_wrap() {
        let (mut clock, mut map) = (DeviceClock::default(), HostClockMap::default());
        let raw_start = u32::MAX - 2_000_000; // 2 s before the wrap
        let host_start_ns = 5_000_000_000;
        for k in 0..1000u64 {
            let raw = raw_start.wrapping_add((k * 4_000) as u32);
            let device_us = clock.unwrap(raw).expect("never backwards");
            assert_eq!(device_us, u64::from(raw_start) + k * 4_000);
            let measured_ns = host_start_ns + k * PERIOD_NS;
            let stamp_ns = map.observe(device_us * 1000, measured_ns + TRANSIT_NS);
            assert_eq!(stamp_ns, measured_ns + TRANSIT_NS, "sample {k}");
        }
    }

    #[test]
    fn sample_frames_convert_to_plant_units() {
        let mut f = SampleFrame {
            device_time_us: 123,
            flags: device_flags::STALL as u16,
            ack_seq: 0,
            channels: 2,
            pressure_hpa: [0; MAX_CHANNELS],
            volume_nl: [0; MAX_CHANNELS],
            flow_ul_s: [0; MAX_CHANNELS],
        };
        f.pressure_hpa[1] = 1321;
        f.volume_nl[1] = 2_500_000;
        f.flow_ul_s[1] = -250;
        let s = plant_sample(&f, 12.5, 77);
        assert!((s.pressure_kpa[1] - 132.1).abs() < 1e-9);
        assert!((s.volume_ml[1] - 2.5).abs() < 1e-12);
        assert!((s.flow_ml_s[1] + 0.25).abs() < 1e-12);
        assert!(s.flow_ml_s[2].is_nan());
        assert!(s.force_true_n.iter().all(|f| f.is_nan()));
        assert_eq!(s.device_flags, device_flags::STALL);
        assert_eq!((s.time_s, s.host_time_ns, s.fresh), (12.5, Some(77), true));
    }

    #[test]
    fn rtt_ring_median_and_p99() {
        let mut r = RttRing::new();
        assert!(r.median_p99_us().0.is_nan());
        for us in 1..=100 {
            r.push(us);
        }
        assert_eq!(r.median_p99_us(), (50.5, 99.0));
        for _ in 0..RTT_RING_LEN {
            r.push(7); // the old values are overwritten
        }
        assert_eq!(r.median_p99_us(), (7.0, 7.0));
        assert_eq!(percentile_nearest_rank(&[1, 2, 3], 99.0), 3.0);
        assert_eq!(percentile_nearest_rank(&[5], 0.0), 5.0);
        assert_eq!(median(&[1, 2, 9]), 2.0);
    }

    /// What the device of `sf.Emulator` reports by default (sfa_sim's serial-link tests check
    /// that its emulator reports exactly this): pressure 800 kPa, volume 0..5 ml, 250 Hz,
    /// 5 ml/s, watchdog 100 ms.
    fn python_emulator_hello(channels: usize) -> HelloReply {
        HelloReply {
            protocol_version: PROTOCOL_VERSION,
            channels: channels as u8,
            sample_rate_hz: 250,
            watchdog_ms: 100,
            time_exp: unit_exp::TIME,
            pressure_exp: unit_exp::PRESSURE,
            volume_exp: unit_exp::VOLUME,
            flow_exp: unit_exp::FLOW,
            pressure_max_hpa: sfa_proto::kpa_to_hpa(800.0),
            volume_min_nl: 0,
            volume_max_nl: sfa_proto::ml_to_nl(5.0),
            flow_max_ul_s: sfa_proto::ml_s_to_ul_s(5.0),
        }
    }

    /// A change to the paper's SFA config or to the device's HELLO reply.
    type Edit = fn(&mut ControllerConfig, &mut HelloReply);

    #[test]
    fn config_beyond_the_device_names_the_field_and_both_values() {
        let port = "/dev/pts/3";
        let check = |edit: Edit| {
            let mut cfg = ControllerConfig::sfa_paper();
            let mut hello = python_emulator_hello(1);
            edit(&mut cfg, &mut hello);
            check_config_against_device(&cfg, &hello, port).unwrap_err()
        };
        let cases: [(Edit, &str, &[&str]); 6] = [
            (
                |_, h| h.volume_max_nl = 4_000_000,
                "volume_max_ml",
                &["5 ml", "volume_max 4 ml"],
            ),
            (
                |_, h| h.volume_min_nl = 500_000,
                "volume_min_ml",
                &["0 ml", "volume_min 0.5 ml"],
            ),
            (
                |_, h| h.pressure_max_hpa = 3000,
                "pressure_max_kpa",
                &["800 kPa", "pressure_max 300 kPa"],
            ),
            (
                |_, h| h.flow_max_ul_s = 2000,
                "flow_limit_ml_s",
                &["5 ml/s", "flow_max 2 ml/s"],
            ),
            (
                |c, _| c.rate_hz = 500.0,
                "rate_hz",
                &["500 Hz", "sample_rate 250 Hz"],
            ),
            (
                |_, h| h.channels = 3,
                "k_v",
                &["n = 1 actuators", "3 channels"],
            ),
        ];
        for (edit, field, words) in cases {
            let err = check(edit);
            println!("{err}");
            assert_eq!(err.field, field, "{err}");
            for w in words.iter().chain(&["HELLO_REPLY on /dev/pts/3"]) {
                assert!(err.rule.contains(w), "{err} should say {w:?}");
            }
        }
        // exactly the example of the design: field volume_max_ml, both values with units
        let err = check(|_, h| h.volume_max_nl = 4_000_000);
        assert_eq!(
            err.rule,
            "5 ml is beyond the device's volume_max 4 ml (HELLO_REPLY on /dev/pts/3)"
        );
        // within half a wire unit of a limit is within it (the device rounded it)
        let mut cfg = ControllerConfig::sfa_paper();
        cfg.volume_max_ml = 5.000_000_4;
        assert_eq!(
            check_config_against_device(&cfg, &python_emulator_hello(1), port),
            Ok(())
        );
    }

    #[test]
    fn same_device_ignores_only_the_watchdog_in_force() {
        let a = python_emulator_hello(3);
        assert!(same_device(
            &a,
            &HelloReply {
                watchdog_ms: 500,
                ..a
            }
        ));
        assert!(!same_device(
            &a,
            &HelloReply {
                volume_max_nl: 1,
                ..a
            }
        ));
        assert!(!same_device(&a, &HelloReply { channels: 2, ..a }));
    }

    #[test]
    fn options_and_channels_are_validated() {
        let bad = |f: fn(&mut SerialOptions)| {
            let mut o = SerialOptions::default();
            f(&mut o);
            o.validate().unwrap_err().field
        };
        assert_eq!(bad(|o| o.watchdog_ms = 0), "watchdog_ms");
        assert_eq!(bad(|o| o.watchdog_ms = 9), "watchdog_ms");
        assert_eq!(bad(|o| o.link_timeout_periods = 0), "link_timeout_periods");
        assert_eq!(bad(|o| o.read_timeout_ms = 0), "read_timeout_ms");
        assert_eq!(bad(|o| o.hello_timeout_ms = 0), "hello_timeout_ms");
        let err = SerialPlant::open("/dev/null", BAUD, 13, SerialOptions::default())
            .err()
            .unwrap();
        assert!(
            matches!(err, CoreError::Config(ref c) if c.field == "channels"),
            "{err}"
        );
        let err = SerialPlant::open("/nonexistent/tty", BAUD, 3, SerialOptions::default())
            .err()
            .unwrap();
        assert!(
            matches!(err, CoreError::Serial { ref port, .. } if port == "/nonexistent/tty"),
            "{err}"
        );
    }
}
