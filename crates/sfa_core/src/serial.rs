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

use crate::config::ControllerConfig;
use crate::control::Fault;
use crate::error::{ConfigError, CoreError};
use crate::plant::{device_flags, LinkControl, LinkStats, Plant, Sample, MAX_CHANNELS};
use crate::protocol::{
    self, unit_exp, DecodeError, ErrorCode, Frame, FrameDecoder, HelloReply, Message, PerChannel,
    SampleFrame, MAX_WIRE_LEN, PROTOCOL_VERSION, WATCHDOG_MIN_MS,
};
use crate::rt;
use serialport::{ClearBuffer, SerialPort};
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
        out.pressure_kpa[i] = protocol::hpa_to_kpa(s.pressure_hpa[i]);
        out.volume_ml[i] = protocol::nl_to_ml(s.volume_nl[i]);
        out.flow_ml_s[i] = protocol::ul_s_to_ml_s(s.flow_ul_s[i]);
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
            flow_max_ml_s: protocol::ul_s_to_ml_s(hello.flow_max_ul_s),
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
            *r = protocol::ml_s_to_ul_s(q.clamp(-limit, limit)); // NaN -> 0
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
            asked_ns: rt::now_ns(),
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
pub(crate) fn write_all_within(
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
        let n = protocol::encode(&Frame::new(seq, message), &mut buf)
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
        let rx_ns = rt::now_ns();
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
                write_all_within(self.port.as_mut(), &[protocol::DELIMITER], limit)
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
        let _ = self.send(HostCommand::Stop, rt::now_ns());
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
        if let Some(command) = self.due_command(rt::now_ns()) {
            if let Err(e) = self.send(command, rt::now_ns()) {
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
                self.rx.sent_at_ns[usize::from(seq)] = Some(rt::now_ns());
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
        let finished_ns = rt::now_ns();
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
        let now_ns = rt::now_ns();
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
        let _ = write_all_within(link.port.as_mut(), &[protocol::DELIMITER], self.write_limit);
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
    //! Pure parts first (device clock, host clock map, config check), then the real serial
    //! path: an emulator (or a scripted fake device) on the master of a pseudo-terminal pair,
    //! the SerialPlant on its slave device, opened by path. Timing bounds are upper bounds
    //! with slack for a loaded 2-core test machine, each stated with the property it checks.

    use super::*;
    use crate::emulator::test_support::*;
    use crate::emulator::{Device, EmulatorOptions};
    use crate::protocol::{frame_type, ErrorReply};
    use crate::rng::Rng;
    use serialport::TTYPort;
    use std::sync::atomic::AtomicI64;

    const BAUD: u32 = 115_200;
    const PERIOD: Duration = Duration::from_millis(4);
    const PERIOD_NS: u64 = 4_000_000;

    fn open(path: &str, channels: usize, options: SerialOptions) -> SerialPlant {
        SerialPlant::open(path, BAUD, channels, options).expect("open serial plant")
    }

    /// Options for tests that are not about the command hold: 250 periods = 1 s. (On a
    /// loaded 2-core VM, a thread of the test process was seen descheduled for over 200 ms.)
    fn tolerant() -> SerialOptions {
        SerialOptions {
            link_timeout_periods: 250,
            ..SerialOptions::default()
        }
    }

    #[derive(Debug, Default)]
    struct LoopRun {
        ticks: u64,
        fresh: u64,
        last: Sample,
    }

    /// A 250 Hz loop on an absolute-deadline grid, as the runtime runs it: missed slots are
    /// skipped, not replayed in a burst. `each_tick` runs before `read` (test hook).
    fn run_loop(
        plant: &mut SerialPlant,
        duration: Duration,
        flow_ml_s: &[f64],
        mut each_tick: impl FnMut(u64),
    ) -> LoopRun {
        let t0 = Instant::now();
        let mut run = LoopRun::default();
        let mut slot = 0u32;
        while t0.elapsed() < duration {
            each_tick(run.ticks);
            plant.read(&mut run.last);
            run.fresh += u64::from(run.last.fresh);
            plant.write(flow_ml_s, PERIOD.as_secs_f64());
            run.ticks += 1;
            slot += 1;
            let now = Instant::now();
            while t0 + PERIOD * slot <= now {
                slot += 1; // skip missed slots
            }
            std::thread::sleep((t0 + PERIOD * slot).saturating_duration_since(now));
        }
        run
    }

    /// One loop tick without the pacing (for `wait_until`, which polls every millisecond).
    fn tick(plant: &mut SerialPlant, sample: &mut Sample, flow_ml_s: f64) {
        plant.read(sample);
        plant.write(&[flow_ml_s], PERIOD.as_secs_f64());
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
        let mut rng = Rng::new(7);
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
        let mut rng = Rng::new(3);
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

    /// What the device of `sf.Emulator` reports by default: the binding builds it with
    /// pressure 800 kPa and volume 0..volume_max_ml of the SimPlant (5 ml), at 250 Hz and
    /// 5 ml/s (the `EmulatorOptions` defaults).
    fn python_emulator_hello(channels: usize) -> HelloReply {
        let (plant, _) = test_plant(channels);
        let options = EmulatorOptions {
            pressure_max_kpa: 800.0,
            volume_max_ml: 5.0,
            ..EmulatorOptions::default()
        };
        Device::new(plant, options).unwrap().hello_reply()
    }

    #[test]
    fn the_paper_configs_fit_the_default_emulated_devices() {
        let sfa = ControllerConfig::sfa_paper();
        let see = ControllerConfig::see_paper();
        assert_eq!(
            check_config_against_device(&sfa, &python_emulator_hello(1), "/dev/pts/3"),
            Ok(())
        );
        assert_eq!(
            check_config_against_device(&see, &python_emulator_hello(3), "/dev/pts/3"),
            Ok(())
        );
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

    // -----------------------------------------------------------------------------------------
    // A scripted device, for what the emulator does not do
    // -----------------------------------------------------------------------------------------

    /// What the fake device does, changed from the test thread while it serves.
    #[derive(Debug, Default)]
    struct FakeState {
        stop: AtomicBool,
        /// Sends SAMPLEs (from the first HELLO on, as the protocol says).
        streaming: AtomicBool,
        /// Armed by SET_WATCHDOG; an unarmed device refuses SET_FLOW with NOT_ARMED.
        armed: AtomicBool,
        /// Tripped: refuses SET_FLOW with WATCHDOG_TRIPPED until SET_WATCHDOG.
        tripped: AtomicBool,
        /// Whether a trip also shows as the WATCHDOG flag in SAMPLEs.
        trip_flag: AtomicBool,
        /// Host time (us since the fake started) at which the device clock read 0.
        clock_zero_us: AtomicI64,
        /// Send one HELLO_REPLY nobody asked for.
        announce: AtomicBool,
        /// Host frames received, by frame type.
        received: [AtomicU64; 8],
        /// The flow channel 0 runs at (ul/s).
        flow_ul_s: AtomicI64,
    }

    /// A device written in the test against the protocol module, on the pty master. Behaves
    /// as protocol v2 says: a watchdog trip lasts until SET_WATCHDOG re-arms it, and a device
    /// that reboots is silent until HELLO, not armed, its clock restarting at 0.
    struct FakeDevice {
        state: Arc<FakeState>,
        /// The host instant the fake's times count from.
        started: Instant,
        thread: Option<JoinHandle<()>>,
    }

    impl FakeDevice {
        fn start(port: TTYPort, channels: u8) -> Self {
            let state = Arc::new(FakeState::default());
            let started = Instant::now();
            let wire = FakeWire::new(port, channels, Arc::clone(&state), started);
            let thread = std::thread::Builder::new()
                .name("test-fake-device".into())
                .spawn(move || wire.serve())
                .expect("spawn fake device");
            Self {
                state,
                started,
                thread: Some(thread),
            }
        }

        fn now_us(&self) -> i64 {
            self.started.elapsed().as_micros() as i64
        }

        fn count(&self, frame_type: u8) -> u64 {
            self.state.received[usize::from(frame_type)].load(Ordering::Acquire)
        }

        fn flow_ul_s(&self) -> i64 {
            self.state.flow_ul_s.load(Ordering::Acquire)
        }

        /// Power cycle: pumps off, unarmed, silent until HELLO, clock from 0.
        fn reboot(&self) {
            let s = &self.state;
            s.streaming.store(false, Ordering::Release);
            s.armed.store(false, Ordering::Release);
            s.tripped.store(false, Ordering::Release);
            s.flow_ul_s.store(0, Ordering::Release);
            s.clock_zero_us.store(self.now_us(), Ordering::Release);
        }

        /// The watchdog fires: pumps off, SET_FLOW refused; flagged in SAMPLEs if `flag`.
        fn trip(&self, flag: bool) {
            self.state.trip_flag.store(flag, Ordering::Release);
            self.state.flow_ul_s.store(0, Ordering::Release);
            self.state.tripped.store(true, Ordering::Release);
        }
    }

    impl Drop for FakeDevice {
        fn drop(&mut self) {
            self.state.stop.store(true, Ordering::Release);
            if let Some(t) = self.thread.take() {
                let _ = t.join();
            }
        }
    }

    /// The fake device's side of the port.
    struct FakeWire {
        port: TTYPort,
        channels: u8,
        state: Arc<FakeState>,
        started: Instant,
        decoder: FrameDecoder,
        tx_seq: u8,
        ack_seq: u8,
    }

    impl FakeWire {
        fn new(port: TTYPort, channels: u8, state: Arc<FakeState>, started: Instant) -> Self {
            Self {
                port,
                channels,
                state,
                started,
                decoder: FrameDecoder::new(),
                tx_seq: 0,
                ack_seq: 0,
            }
        }

        fn hello(&self) -> HelloReply {
            let mut h = python_emulator_hello(usize::from(self.channels));
            h.watchdog_ms = 100;
            h
        }

        fn serve(mut self) {
            self.port.set_timeout(Duration::from_millis(1)).unwrap();
            let mut next_tick = Instant::now() + PERIOD;
            let mut buf = [0u8; 256];
            while !self.state.stop.load(Ordering::Acquire) {
                match io::Read::read(&mut self.port, &mut buf) {
                    Ok(n) => {
                        for &b in &buf[..n] {
                            if let Some(Ok(frame)) = self.decoder.push(b) {
                                if let Some(reply) = self.apply(&frame) {
                                    self.send(reply);
                                }
                            }
                        }
                    }
                    Err(e) if e.kind() == io::ErrorKind::TimedOut => {}
                    // no host on the line: pace the retries as a device would
                    Err(_) => std::thread::sleep(Duration::from_millis(1)),
                }
                if self.state.announce.swap(false, Ordering::AcqRel) {
                    self.send(Message::HelloReply(self.hello()));
                }
                let now = Instant::now();
                if now >= next_tick {
                    while next_tick <= now {
                        next_tick += PERIOD;
                    }
                    if self.state.streaming.load(Ordering::Acquire) {
                        let sample = self.sample();
                        self.send(Message::Sample(sample));
                    }
                }
            }
        }

        fn apply(&mut self, frame: &Frame) -> Option<Message> {
            let s = Arc::clone(&self.state);
            let kind = frame.message.frame_type();
            s.received[usize::from(kind) % 8].fetch_add(1, Ordering::AcqRel);
            let refuse = |code| {
                Some(Message::Error(ErrorReply {
                    code,
                    offending_seq: frame.seq,
                    offending_type: kind,
                }))
            };
            let reply = match frame.message {
                Message::Hello => {
                    s.streaming.store(true, Ordering::Release);
                    Some(Message::HelloReply(self.hello()))
                }
                Message::SetWatchdog { .. } => {
                    s.armed.store(true, Ordering::Release);
                    s.tripped.store(false, Ordering::Release);
                    None
                }
                Message::SetFlow { flow_ul_s } => {
                    if !s.armed.load(Ordering::Acquire) {
                        return refuse(ErrorCode::NotArmed);
                    }
                    if s.tripped.load(Ordering::Acquire) {
                        return refuse(ErrorCode::WatchdogTripped);
                    }
                    let q = i64::from(flow_ul_s.values[0]);
                    s.flow_ul_s.store(q, Ordering::Release);
                    None
                }
                Message::Stop => {
                    s.flow_ul_s.store(0, Ordering::Release);
                    None
                }
                _ => None,
            };
            self.ack_seq = frame.seq;
            reply
        }

        fn now_us(&self) -> i64 {
            self.started.elapsed().as_micros() as i64
        }

        fn sample(&self) -> SampleFrame {
            let s = &self.state;
            let time_us = self.now_us() - s.clock_zero_us.load(Ordering::Acquire);
            let tripped = s.tripped.load(Ordering::Acquire);
            let flagged = tripped && s.trip_flag.load(Ordering::Acquire);
            let mut frame = SampleFrame {
                device_time_us: time_us as u32, // wraps, as a device clock does
                flags: if flagged {
                    device_flags::WATCHDOG as u16
                } else {
                    0
                },
                ack_seq: self.ack_seq,
                channels: self.channels,
                pressure_hpa: [0; MAX_CHANNELS],
                volume_nl: [0; MAX_CHANNELS],
                flow_ul_s: [0; MAX_CHANNELS],
            };
            frame.flow_ul_s[0] = s.flow_ul_s.load(Ordering::Acquire) as i16;
            frame
        }

        fn send(&mut self, message: Message) {
            let mut buf = [0u8; MAX_WIRE_LEN];
            let n = protocol::encode(&Frame::new(self.tx_seq, message), &mut buf).unwrap();
            self.tx_seq = self.tx_seq.wrapping_add(1);
            let _ = write_all_within(&mut self.port, &buf[..n], Duration::from_millis(5));
        }
    }

    /// A fake device with `channels` channels on a fresh pty; the plant opened on it.
    fn fake_link(channels: u8, options: SerialOptions) -> (FakeDevice, SerialPlant, Pty) {
        let link = pty();
        let master = link.master.try_clone_native().unwrap();
        let fake = FakeDevice::start(master, channels);
        let sp = open(&link.path, usize::from(channels), options);
        (fake, sp, link) // the pty's own handles keep the line open
    }

    /// Run the loop at `flow_ml_s` until `cond` holds (None after `limit`).
    fn tick_until(
        sp: &mut SerialPlant,
        flow_ml_s: f64,
        limit: Duration,
        mut cond: impl FnMut(&SerialPlant, &Sample) -> bool,
    ) -> Option<Duration> {
        let mut s = Sample::default();
        wait_until(limit, || {
            tick(sp, &mut s, flow_ml_s);
            cond(sp, &s)
        })
    }

    // -----------------------------------------------------------------------------------------
    // Over a pty: the emulator
    // -----------------------------------------------------------------------------------------

    #[test]
    fn handshake_flow_rate_and_rtt_over_pty() {
        let _lock = pty_lock();
        let link = pty();
        let (plant, probe) = test_plant(3);
        let emu = RunningEmulator::start(plant, EmulatorOptions::default(), link.master);
        let mut sp = open(&link.path, 3, tolerant());
        assert_eq!((sp.channels(), sp.axes()), (3, 0));
        assert_eq!(sp.link_timeout_periods(), Some(250));
        let h = *sp.hello();
        assert_eq!(
            (
                h.protocol_version,
                h.channels,
                h.sample_rate_hz,
                h.watchdog_ms
            ),
            (PROTOCOL_VERSION, 3, 250, 100)
        );
        // (the new thread names itself when it starts, so wait for it)
        let named = wait_until(Duration::from_secs(1), || io_thread_stat().is_some());
        assert!(named.is_some(), "the I/O thread is named {IO_THREAD_NAME}");

        let mut first = Sample::default();
        sp.read(&mut first);
        assert!(first.fresh, "the sample that confirmed the watchdog");
        let v0 = probe.volume_ml(0);
        let (host0, dev0) = (sp.serial_stats(), emu.stats.snapshot());
        let (t0, t0_ns) = (Instant::now(), rt::now_ns());
        let run = run_loop(&mut sp, Duration::from_secs(2), &[0.5, 0.0, -0.25], |_| {});
        let elapsed_s = t0.elapsed().as_secs_f64();
        let dev = emu.stats.snapshot();
        // every sample sent arrives (wait for the ones in flight)
        let sent = dev.samples_sent - dev0.samples_sent;
        let arrived = wait_until(Duration::from_secs(1), || {
            sp.serial_stats().samples - host0.samples >= sent
        });
        let st = sp.serial_stats();
        let skipped = dev.skipped_periods - dev0.skipped_periods;
        let grid_hz = (sent + skipped) as f64 / elapsed_s;
        let rate_hz = sent as f64 / elapsed_s;
        println!(
            "pty link: loop {} ticks, {} fresh; device sent {sent} samples ({rate_hz:.1} Hz) \
             + skipped {skipped} periods = {grid_hz:.1} Hz; RTT median {:.0} us, p99 {:.0} us \
             over {} round trips; {st:?}",
            run.ticks, run.fresh, st.rtt_median_us, st.rtt_p99_us, st.rtt_count
        );
        assert!(
            arrived.is_some(),
            "sent {sent}, host received {}",
            st.samples - host0.samples
        );
        // one period grid at 250 Hz; one SAMPLE per period except the periods the
        // (not real-time) emulator counted as skipped
        assert!(
            (240.0..260.0).contains(&grid_hz),
            "device grid {grid_hz} Hz"
        );
        assert!(rate_hz > 125.0, "samples arrive at {rate_hz} Hz");
        assert!(
            run.fresh <= run.ticks && run.fresh * 4 > run.ticks,
            "{run:?}"
        );
        // commanded flow moved the emulated volume (0.5 ml/s for ~2 s) and is measured: the
        // device's measured flow reaches Sample::flow_ml_s (NaN past n)
        let moved_ml = probe.volume_ml(0) - v0;
        assert!(
            (moved_ml - 0.5 * elapsed_s).abs() < 0.1,
            "moved {moved_ml} ml"
        );
        let last = run.last;
        assert!(
            (last.flow_ml_s[0] - 0.5).abs() < 0.01,
            "{:?}",
            last.flow_ml_s
        );
        assert!(
            (last.flow_ml_s[2] + 0.25).abs() < 0.01,
            "{:?}",
            last.flow_ml_s
        );
        assert!(last.flow_ml_s[3].is_nan());
        // the device clock reaches Sample::time_s, and host_time_ns is that clock on the
        // host's: both advance alike (to 20 ms: the first sample's extra transit, which later
        // quicker ones take out of the offset estimate), and a sample on a working link is
        // young (under 250 ms, a loaded VM's scheduling)
        let (t_first, t_last) = (first.host_time_ns.unwrap(), last.host_time_ns.unwrap());
        let device_span_s = last.time_s - first.time_s;
        let host_span_s = (t_last - t_first) as f64 * 1e-9;
        assert!(
            (device_span_s - host_span_s).abs() < 0.02,
            "device {device_span_s} s vs host {host_span_s} s"
        );
        assert!(
            device_span_s > elapsed_s / 2.0,
            "{device_span_s} s in {elapsed_s} s"
        );
        assert!(
            t_first <= t0_ns,
            "measured before it arrived, before the run"
        );
        let age_ns = rt::now_ns() - t_last;
        assert!(age_ns < 250_000_000, "the newest sample is {age_ns} ns old");
        // stop, let it settle: the reported volume and pressure are the plant's
        sp.write(&[0.0; 3], 0.004);
        assert!(wait_until(Duration::from_secs(1), || probe.flow_ml_s(0) == 0.0).is_some());
        let mut s = Sample::default();
        let settled = wait_until(Duration::from_secs(1), || {
            sp.read(&mut s);
            s.fresh && (s.volume_ml[0] - probe.volume_ml(0)).abs() < 2e-6
        });
        assert!(
            settled.is_some(),
            "{} ml vs {} ml",
            s.volume_ml[0],
            probe.volume_ml(0)
        );
        assert!((s.pressure_kpa[0] - K_KPA_PER_ML * s.volume_ml[0]).abs() < 0.06);
        assert!(s.force_true_n.iter().all(|f| f.is_nan()));
        // round trip measured
        let ls = sp.link_stats().unwrap();
        assert!(
            ls.rtt_median_us.is_finite() && ls.rtt_median_us < 50_000.0,
            "{ls:?}"
        );
        assert!(
            ls.rtt_p99_us.is_finite() && ls.rtt_p99_us < 50_000.0,
            "{ls:?}"
        );
        assert_eq!(sp.link_fault(), None, "{ls:?}");
        assert_eq!((ls.frames_bad, st.device_errors), (0, 0));
        assert_eq!(emu.stats.snapshot().watchdog_trips, 0);
    }

    #[test]
    fn corrupted_bytes_are_counted_and_survived() {
        let _lock = pty_lock();
        let mut link = pty();
        let mut injector = link.master.try_clone_native().unwrap();
        let (plant, _) = test_plant(3);
        let options = EmulatorOptions {
            corrupt_every_n_frames: 10,
            ..EmulatorOptions::default()
        };
        let emu = RunningEmulator::start(plant, options, link.master);
        let mut sp = open(&link.path, 3, tolerant());
        let mut injections = 0u64;
        let run = run_loop(&mut sp, Duration::from_secs(1), &[0.1; 3], |tick| {
            use std::io::Write;
            if tick % 25 == 0 {
                // garbage into device -> host, a bit-flipped STOP into host -> device, both
                // from third handles on the pty
                injector.write_all(&[0x42, 0x00, 0x17, 0xFF, 0x00]).unwrap();
                let mut buf = [0u8; MAX_WIRE_LEN];
                let n = protocol::encode_stop(3, &mut buf).unwrap();
                buf[2] ^= 0x40;
                link.slave.write_all(&buf[..n]).unwrap();
                injections += 1;
            }
        });
        let counted = wait_until(Duration::from_secs(1), || {
            emu.stats.snapshot().frames_bad >= injections
        });
        let ls = sp.link_stats().unwrap();
        let es = emu.stats.snapshot();
        println!("{injections} injections, {run:?}\nhost {ls:?}\ndevice {es:?}");
        assert!(
            counted.is_some(),
            "device counted {} bad of {injections}",
            es.frames_bad
        );
        // each deliberately corrupted device frame and each injected garbage chunk is a bad
        // frame at the host (up to CRC-16's 2^-16 miss rate)
        assert!(es.frames_corrupted >= 5, "{es:?}");
        assert!(ls.frames_bad >= es.frames_corrupted + injections, "{ls:?}");
        assert!(
            sp.serial_stats().device_errors >= 1,
            "the device replied ERROR"
        );
        // and the link survived: no fault latched, samples kept coming
        assert_eq!(sp.link_fault(), None, "{ls:?}");
        assert!(ls.frames_ok > 100, "{ls:?}");
        assert!(run.fresh * 4 > run.ticks, "{run:?}");
        assert_eq!(es.watchdog_trips, 0);
    }

    #[test]
    fn a_silent_device_leaves_its_last_sample_aging_for_the_loop_to_judge() {
        let _lock = pty_lock();
        let link = pty();
        // a second handle keeps the line open after the emulator stops: silence, not hang-up
        let _keep_open = link.master.try_clone_native().unwrap();
        let (plant, _) = test_plant(1);
        let mut emu = RunningEmulator::start(plant, EmulatorOptions::default(), link.master);
        let mut sp = open(&link.path, 1, SerialOptions::default());
        let run = run_loop(&mut sp, Duration::from_millis(100), &[0.0], |_| {});
        assert!(run.fresh > 0);
        emu.stop();
        // What the loop judges: the newest sample ages past link_timeout_periods (10 x 4 ms)
        // after the last one, which came before the emulator stopped; 500 ms for a loaded VM.
        let timeout_ns = u64::from(sp.link_timeout_periods().unwrap()) * PERIOD_NS;
        let mut s = Sample::default();
        let aged = wait_until(Duration::from_secs(1), || {
            tick(&mut sp, &mut s, 0.0);
            rt::now_ns() - s.host_time_ns.unwrap() > timeout_ns
        });
        let aged = aged.expect("the newest sample never aged");
        println!("silent device: newest sample older than the link timeout after {aged:?}");
        assert!(aged <= Duration::from_millis(500), "{aged:?}");
        // from then on nothing is fresh and the sample's time stands still
        let stood_at = s.host_time_ns;
        let run = run_loop(&mut sp, Duration::from_millis(100), &[0.0], |_| {});
        assert_eq!(run.fresh, 0, "{run:?}");
        assert_eq!(run.last.host_time_ns, stood_at);
        // and nothing on the host side latched: the loop decides link loss now
        assert_eq!(sp.link_fault(), None);
        assert!(sp.port_error().is_none(), "the port itself is fine");
        let t = Instant::now();
        drop(sp);
        assert!(
            t.elapsed() < Duration::from_secs(1),
            "drop took {:?}",
            t.elapsed()
        );
    }

    #[test]
    fn vanished_port_is_link_lost_and_drop_is_prompt() {
        let _lock = pty_lock();
        let Pty {
            master,
            slave,
            path,
        } = pty();
        drop(slave);
        let (plant, _) = test_plant(2);
        let mut emu = RunningEmulator::start(plant, EmulatorOptions::default(), master);
        let mut sp = open(&path, 2, SerialOptions::default());
        let control = sp.link().unwrap();
        run_loop(&mut sp, Duration::from_millis(50), &[0.2, 0.2], |_| {});
        emu.stop(); // closes the master: the slave side hangs up
        let lost_after = wait_until(Duration::from_secs(1), || {
            sp.link_fault() == Some(Fault::LinkLost)
        });
        let lost_after = lost_after.expect("link_lost never latched");
        println!(
            "vanished port: link_lost after {lost_after:?}: {:?}",
            sp.port_error()
        );
        // the next read (1 ms timeout) fails; 500 ms for a loaded VM
        assert!(lost_after <= Duration::from_millis(500));
        let reason = sp.port_error().expect("the reason is kept");
        assert!(reason.contains(&path), "{reason}");
        // the loop's calls keep working, and return at once, on a dead link
        let t = Instant::now();
        let mut s = Sample::default();
        for _ in 0..100 {
            sp.read(&mut s);
            sp.write(&[1.0, 1.0], 0.004);
        }
        sp.safe_stop();
        assert!(
            t.elapsed() < Duration::from_millis(250),
            "{:?}",
            t.elapsed()
        );
        assert!(!s.fresh);
        // the I/O thread is still there: a reconnect is tried, and fails naming the port
        // (nothing is at that path any more) well within its bound
        let t = Instant::now();
        let err = control.reconnect().unwrap_err();
        println!(
            "reconnect to a vanished port: {err} after {:?}",
            t.elapsed()
        );
        assert!(
            matches!(&err, CoreError::Serial { port, .. } if *port == path),
            "{err}"
        );
        assert!(t.elapsed() < Duration::from_millis(2 * 1000 + 1000));
        assert_eq!(sp.link_fault(), Some(Fault::LinkLost));
        let t = Instant::now();
        drop(sp);
        assert!(
            t.elapsed() < Duration::from_secs(1),
            "drop took {:?}",
            t.elapsed()
        );
    }

    #[test]
    fn safe_stop_and_drop_send_stop() {
        let _lock = pty_lock();
        let link = pty();
        let (plant, probe) = test_plant(1);
        let emu = RunningEmulator::start(plant, EmulatorOptions::default(), link.master);
        // a long watchdog and command hold, so that only an explicit STOP zeroes the pump fast
        let options = SerialOptions {
            watchdog_ms: 5000,
            link_timeout_periods: 1000,
            ..SerialOptions::default()
        };
        let mut sp = open(&link.path, 1, options);
        sp.write(&[1.0], 0.004);
        assert!(wait_until(Duration::from_secs(1), || probe.flow_ml_s(0) == 1.0).is_some());
        sp.safe_stop();
        let stopped = wait_until(Duration::from_secs(1), || probe.flow_ml_s(0) == 0.0);
        println!("safe_stop: pump zero after {stopped:?}");
        assert!(stopped.expect("pump never stopped") < Duration::from_millis(250));
        // a new command after safe_stop runs the pump again; dropping the plant stops it
        sp.write(&[0.5], 0.004);
        assert!(wait_until(Duration::from_secs(1), || probe.flow_ml_s(0) == 0.5).is_some());
        let t = Instant::now();
        drop(sp);
        assert!(t.elapsed() < Duration::from_secs(1));
        let stopped = wait_until(Duration::from_secs(1), || probe.flow_ml_s(0) == 0.0);
        println!("drop: pump zero after {stopped:?}");
        assert!(stopped.expect("pump never stopped") < Duration::from_millis(250));
        assert_eq!(emu.stats.snapshot().watchdog_trips, 0);
    }

    #[test]
    fn a_loop_that_stops_writing_gets_its_pumps_stopped() {
        let _lock = pty_lock();
        let link = pty();
        let (plant, probe) = test_plant(1);
        let emu = RunningEmulator::start(plant, EmulatorOptions::default(), link.master);
        let mut sp = open(&link.path, 1, SerialOptions::default());
        let written = Instant::now();
        sp.write(&[1.0], 0.004); // then the loop "hangs": no more writes
        assert!(wait_until(Duration::from_secs(1), || probe.flow_ml_s(0) == 1.0).is_some());
        let stopped = wait_until(Duration::from_secs(1), || probe.flow_ml_s(0) == 0.0);
        assert!(stopped.is_some(), "the stale flow was never stopped");
        let held_for = written.elapsed();
        println!("stale command held for {held_for:?}");
        // hold = 10 periods x 4 ms = 40 ms, then STOP at the next keepalive (<= 25 ms later),
        // applied at the next device tick (<= 4 ms), plus slack
        assert!(held_for >= Duration::from_millis(40), "{held_for:?}");
        assert!(
            held_for <= Duration::from_millis(40 + 25 + 4 + 50),
            "{held_for:?}"
        );
        assert_eq!(
            emu.stats.snapshot().watchdog_trips,
            0,
            "keepalive fed the watchdog"
        );
    }

    #[test]
    fn estop_stops_the_pumps_at_once_and_holds_them_until_released() {
        let _lock = pty_lock();
        let link = pty();
        let (plant, probe) = test_plant(1);
        let _emu = RunningEmulator::start(plant, EmulatorOptions::default(), link.master);
        // a long watchdog (keepalive 1.25 s) and command hold (4 s), so that only the
        // e-stop's STOP zeroes the pump fast
        let options = SerialOptions {
            watchdog_ms: 5000,
            link_timeout_periods: 1000,
            ..SerialOptions::default()
        };
        let mut sp = open(&link.path, 1, options);
        let control = sp.link().unwrap();
        assert_eq!(control.port_name(), link.path);
        sp.write(&[1.0], 0.004);
        assert!(wait_until(Duration::from_secs(1), || probe.flow_ml_s(0) == 1.0).is_some());
        control.estop();
        let stopped = wait_until(Duration::from_secs(1), || probe.flow_ml_s(0) == 0.0);
        let stopped = stopped.expect("the e-stop never stopped the pump");
        println!("estop: pump zero after {stopped:?}");
        // STOP within one I/O iteration (1 ms read timeout), applied at the next device tick
        // (4 ms); 500 ms for a loaded VM, still far below the keepalive (1.25 s, which would
        // re-send the flow anyway) and the hold (4 s)
        assert!(stopped < Duration::from_millis(500), "{stopped:?}");
        // while e-stopped, a loop writing 1 ml/s every tick for 200 ms never moves the pump
        let run = run_loop(&mut sp, Duration::from_millis(200), &[1.0], |_| {
            assert_eq!(probe.flow_ml_s(0), 0.0, "a flow got through the e-stop");
        });
        assert!(run.fresh > 0, "samples keep coming: {run:?}");
        assert_eq!(probe.flow_ml_s(0), 0.0);
        assert_eq!(
            sp.link_fault(),
            None,
            "an e-stop is the loop's fault, not the link's"
        );
        // released: the loop's next command is honoured
        control.release_estop();
        let resumed = tick_until(&mut sp, 0.5, Duration::from_secs(1), |_, _| {
            probe.flow_ml_s(0) == 0.5
        });
        assert!(resumed.is_some(), "flow never resumed after release_estop");
        // from another thread, the same
        let other = Arc::clone(&control);
        std::thread::spawn(move || other.estop()).join().unwrap();
        let stopped = wait_until(Duration::from_secs(1), || probe.flow_ml_s(0) == 0.0);
        assert!(stopped.expect("pump never stopped") < Duration::from_millis(500));
    }

    #[test]
    fn reconnect_fails_naming_the_port_when_nobody_answers_and_works_when_a_device_does() {
        let _lock = pty_lock();
        let link = pty();
        // a clone of the master keeps the line open: the emulator can be replaced on it
        let master_clone = link.master.try_clone_native().unwrap();
        let (plant, _) = test_plant(1);
        let mut emu = RunningEmulator::start(plant, EmulatorOptions::default(), link.master);
        // (a patient device watchdog: this test is not about a starved host tripping it)
        let options = SerialOptions {
            hello_timeout_ms: 500,
            watchdog_ms: 1000,
            ..tolerant()
        };
        let mut sp = open(&link.path, 1, options);
        let control = sp.link().unwrap();
        // long enough that the next device's clock is behind this one's at reconnect
        let run = run_loop(&mut sp, Duration::from_millis(600), &[0.0], |_| {});
        let old_time_s = run.last.time_s;
        emu.stop();

        // nobody answers: a Serial error naming the port once HELLO timed out (500 ms),
        // within the call's bound (2 x 500 ms + 1 s)
        let t = Instant::now();
        let err = control.reconnect().unwrap_err();
        let took = t.elapsed();
        println!("reconnect with nobody serving: {err} after {took:?}");
        assert!(
            matches!(&err, CoreError::Serial { port, .. } if *port == link.path),
            "{err}"
        );
        assert!(err.to_string().contains("HELLO"), "{err}");
        assert!(took >= Duration::from_millis(500), "{took:?}");
        assert!(took < Duration::from_millis(2000), "{took:?}");
        assert_eq!(sp.link_fault(), Some(Fault::LinkLost), "a failed reconnect");
        assert!(sp.port_error().is_none(), "the port itself is fine");
        // two threads at once: each gets an answer within the call's bound
        let t = Instant::now();
        let callers: Vec<_> = (0..2)
            .map(|_| {
                let c = Arc::clone(&control);
                std::thread::spawn(move || c.reconnect())
            })
            .collect();
        for caller in callers {
            assert!(caller.join().unwrap().is_err());
        }
        assert!(
            t.elapsed() < Duration::from_millis(2000),
            "{:?}",
            t.elapsed()
        );

        // a device on the line again (its clock restarted): the link is back and clean
        let (plant, probe) = test_plant(1);
        let _emu = RunningEmulator::start(plant, EmulatorOptions::default(), master_clone);
        let t = Instant::now();
        control.reconnect().expect("reconnect");
        println!("reconnect to a new device took {:?}", t.elapsed());
        assert_eq!(sp.link_fault(), None);
        assert_eq!(sp.serial_stats().reconnects, 1);
        let mut s = Sample::default();
        sp.read(&mut s);
        assert!(s.fresh, "the sample that confirmed the watchdog");
        assert!(s.time_s < old_time_s, "{} s vs {old_time_s} s", s.time_s);
        let flowing = tick_until(&mut sp, 0.5, Duration::from_secs(1), |_, _| {
            probe.flow_ml_s(0) == 0.5
        });
        assert!(flowing.is_some(), "flow commands are forwarded again");
        let run = run_loop(&mut sp, Duration::from_millis(100), &[0.5], |_| {});
        assert!(run.fresh > 0, "{run:?}");
        assert!(
            (run.last.flow_ml_s[0] - 0.5).abs() < 0.01,
            "{:?}",
            run.last.flow_ml_s
        );
        assert_eq!(
            sp.link_fault(),
            None,
            "the new clock is this session's timeline"
        );
    }

    #[test]
    fn reconnect_refuses_a_device_with_other_limits() {
        let _lock = pty_lock();
        let link = pty();
        let master_clone = link.master.try_clone_native().unwrap();
        let (plant, _) = test_plant(1);
        let mut emu = RunningEmulator::start(plant, EmulatorOptions::default(), link.master);
        let mut sp = open(&link.path, 1, tolerant());
        let control = sp.link().unwrap();
        emu.stop();
        // another device on the line: the config was checked against the first one's limits
        let (plant, probe) = test_plant(1);
        let options = EmulatorOptions {
            volume_max_ml: 10.0,
            ..EmulatorOptions::default()
        };
        let _emu = RunningEmulator::start(plant, options, master_clone);
        let err = control.reconnect().unwrap_err();
        println!("{err}");
        assert!(err.to_string().contains("a different device"), "{err}");
        assert_eq!(sp.link_fault(), Some(Fault::LinkLost));
        // and it gets no flow: only STOP goes out while the fault is latched
        let run = run_loop(&mut sp, Duration::from_millis(100), &[0.5], |_| {});
        assert_eq!(probe.flow_ml_s(0), 0.0, "{run:?}");
    }

    #[test]
    fn reconnect_reopens_a_failed_port_that_comes_back_under_the_same_path() {
        let _lock = pty_lock();
        // a stable name for a changing device, as udev's /dev/serial/by-id/... links are
        let dir = std::env::temp_dir().join(format!("sfa-serial-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let alias = dir.join("pump");
        let alias_name = alias.to_str().unwrap().to_string();
        let _ = std::fs::remove_file(&alias);
        let Pty {
            master,
            slave,
            path,
            ..
        } = pty();
        drop(slave);
        std::os::unix::fs::symlink(&path, &alias).unwrap();
        let (plant, _) = test_plant(1);
        let mut emu = RunningEmulator::start(plant, EmulatorOptions::default(), master);
        let mut sp = open(&alias_name, 1, tolerant());
        let control = sp.link().unwrap();
        run_loop(&mut sp, Duration::from_millis(50), &[0.0], |_| {});
        emu.stop(); // the cable is pulled
        let lost = wait_until(Duration::from_secs(1), || {
            sp.link_fault() == Some(Fault::LinkLost)
        });
        assert!(lost.is_some(), "the failed port latched link_lost");
        assert!(sp.port_error().is_some());

        // plugged back in: a device under the same name
        let link2 = pty();
        std::fs::remove_file(&alias).unwrap();
        std::os::unix::fs::symlink(&link2.path, &alias).unwrap();
        let (plant, probe) = test_plant(1);
        let _emu2 = RunningEmulator::start(plant, EmulatorOptions::default(), link2.master);
        control.reconnect().expect("reconnect reopens the port");
        assert_eq!(sp.link_fault(), None);
        assert!(sp.port_error().is_none(), "cleared by the reconnect");
        let flowing = tick_until(&mut sp, 0.25, Duration::from_secs(1), |_, s| {
            s.fresh && probe.flow_ml_s(0) == 0.25
        });
        assert!(flowing.is_some(), "samples and flow on the reopened port");
        drop(sp);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn open_reports_what_mismatched() {
        let _lock = pty_lock();
        let link = pty();
        let (plant, _) = test_plant(2);
        let _emu = RunningEmulator::start(plant, EmulatorOptions::default(), link.master);
        let err = SerialPlant::open(&link.path, BAUD, 3, SerialOptions::default())
            .err()
            .unwrap();
        let msg = err.to_string();
        println!("{msg}");
        assert!(
            msg.contains("2 channels") && msg.contains("3 were configured"),
            "{msg}"
        );
        assert!(msg.contains(&link.path), "{msg}");
    }

    #[test]
    fn open_times_out_without_a_device() {
        let _lock = pty_lock();
        let link = pty(); // nobody serves the master
        let options = SerialOptions {
            hello_timeout_ms: 200,
            ..SerialOptions::default()
        };
        let t = Instant::now();
        let err = SerialPlant::open(&link.path, BAUD, 1, options)
            .err()
            .unwrap();
        assert!(
            matches!(
                err,
                CoreError::Timeout {
                    timeout_ms: 200,
                    ..
                }
            ),
            "{err}"
        );
        assert!(t.elapsed() < Duration::from_millis(600));
    }

    // -----------------------------------------------------------------------------------------
    // Over a pty: the scripted device (watchdog, reset, e-stop on the wire, priority, config)
    // -----------------------------------------------------------------------------------------

    #[test]
    fn a_tripped_watchdog_flag_latches_blocks_set_flow_and_reconnect_rearms() {
        let _lock = pty_lock();
        let (fake, mut sp, _pty) = fake_link(1, tolerant());
        let flowing = tick_until(&mut sp, 0.5, Duration::from_secs(1), |_, _| {
            fake.flow_ul_s() == 500
        });
        assert!(flowing.is_some(), "SET_FLOW reaches the device");
        fake.trip(true);
        // the next SAMPLE (4 ms) carries the flag; 500 ms for a loaded VM
        let latched = tick_until(&mut sp, 0.5, Duration::from_secs(1), |sp, _| {
            sp.link_fault() == Some(Fault::DeviceWatchdog)
        });
        let latched = latched.expect("the WATCHDOG flag was not noticed");
        assert!(latched < Duration::from_millis(500), "{latched:?}");
        // from now on only STOP goes out, whatever the loop writes: while the loop writes a
        // flow every tick, the keepalive (every 25 ms) is STOP, and at most the one or two
        // SET_FLOWs in flight at the latch still arrive
        let flows0 = fake.count(frame_type::SET_FLOW);
        let stops0 = fake.count(frame_type::STOP);
        let run = run_loop(&mut sp, Duration::from_millis(200), &[0.5], |_| {});
        let keepalives = tick_until(&mut sp, 0.5, Duration::from_secs(2), |_, _| {
            fake.count(frame_type::STOP) >= stops0 + 4
        });
        let flows = fake.count(frame_type::SET_FLOW) - flows0;
        println!("tripped: {flows} SET_FLOW in {} ticks", run.ticks);
        assert!(keepalives.is_some(), "STOP keepalives");
        assert!(flows <= 2, "{flows} SET_FLOW reached a tripped device");
        assert_eq!(sp.link_fault(), Some(Fault::DeviceWatchdog), "latched");
        // SET_WATCHDOG re-arms it: the fault clears and flow is forwarded again
        sp.link().unwrap().reconnect().expect("reconnect");
        assert_eq!(sp.link_fault(), None);
        let flowing = tick_until(&mut sp, 0.5, Duration::from_secs(1), |_, _| {
            fake.flow_ul_s() == 500
        });
        assert!(flowing.is_some(), "SET_FLOW reaches the re-armed device");
    }

    #[test]
    fn a_watchdog_tripped_error_alone_latches_device_watchdog() {
        let _lock = pty_lock();
        let (fake, mut sp, _pty) = fake_link(1, tolerant());
        fake.trip(false); // no flag: the device only refuses SET_FLOW with ERROR 7
        let latched = tick_until(&mut sp, 0.5, Duration::from_secs(1), |sp, _| {
            sp.link_fault() == Some(Fault::DeviceWatchdog)
        });
        // the loop's next SET_FLOW (4 ms) is refused; 500 ms for a loaded VM
        assert!(latched.expect("ERROR WATCHDOG_TRIPPED unnoticed") < Duration::from_millis(500));
        assert!(sp.serial_stats().device_errors >= 1);
    }

    #[test]
    fn a_rebooted_device_is_a_device_reset_until_reconnect() {
        let _lock = pty_lock();
        let (fake, mut sp, _pty) = fake_link(1, tolerant());
        // run until the device clock is well past where a restarted one will be
        let mut before_s = 0.0;
        let running = tick_until(&mut sp, 0.5, Duration::from_secs(2), |_, s| {
            before_s = s.time_s;
            before_s > 0.25 && fake.flow_ul_s() == 500
        });
        assert!(running.is_some(), "{before_s} s");
        // power cycle: silent until HELLO, not armed, its clock restarting at 0
        fake.reboot();
        // the loop's next SET_FLOW (4 ms) gets ERROR NOT_ARMED; 500 ms for a loaded VM
        let latched = tick_until(&mut sp, 0.5, Duration::from_secs(1), |sp, _| {
            sp.link_fault() == Some(Fault::DeviceReset)
        });
        assert!(latched.expect("the reboot went unnoticed") < Duration::from_millis(500));
        let run = run_loop(&mut sp, Duration::from_millis(50), &[0.5], |_| {});
        assert_eq!(
            run.fresh, 0,
            "a rebooted device streams nothing before HELLO"
        );
        assert_eq!(fake.flow_ul_s(), 0, "refused flow");
        // reconnect: HELLO restarts the stream, SET_WATCHDOG arms it; the new clock is the
        // session's timeline (no reset seen in it), and flow is forwarded again
        sp.link().unwrap().reconnect().expect("reconnect");
        assert_eq!(sp.link_fault(), None);
        let flowing = tick_until(&mut sp, 0.5, Duration::from_secs(1), |_, _| {
            fake.flow_ul_s() == 500
        });
        assert!(flowing.is_some(), "flow after reconnect");
        let run = run_loop(&mut sp, Duration::from_millis(50), &[0.5], |_| {});
        assert!(run.fresh > 0 && run.last.time_s < before_s, "{run:?}");
        assert_eq!(sp.link_fault(), None);
    }

    #[test]
    fn a_device_clock_that_goes_back_is_a_device_reset() {
        let _lock = pty_lock();
        let (fake, mut sp, _pty) = fake_link(1, tolerant());
        let run = run_loop(&mut sp, Duration::from_millis(100), &[0.0], |_| {});
        assert!(run.fresh > 0);
        // the device restarted but kept streaming (v1 firmware): its clock jumps back 1 s
        fake.state
            .clock_zero_us
            .fetch_add(1_000_000, Ordering::AcqRel);
        // the next SAMPLE (4 ms); 500 ms for a loaded VM
        let latched = tick_until(&mut sp, 0.0, Duration::from_secs(1), |sp, _| {
            sp.link_fault() == Some(Fault::DeviceReset)
        });
        assert!(latched.expect("the clock jump went unnoticed") < Duration::from_millis(500));
        // its samples are not published: after the one in hand, nothing is fresh
        let mut s = Sample::default();
        sp.read(&mut s);
        let run = run_loop(&mut sp, Duration::from_millis(100), &[0.0], |_| {});
        assert_eq!(run.fresh, 0, "{run:?}");
        assert!(sp.serial_stats().samples > 0);
    }

    #[test]
    fn an_unsolicited_hello_reply_is_a_device_reset() {
        let _lock = pty_lock();
        let (fake, mut sp, _pty) = fake_link(1, tolerant());
        run_loop(&mut sp, Duration::from_millis(50), &[0.0], |_| {});
        assert_eq!(
            sp.link_fault(),
            None,
            "the handshake's own replies are not a reset"
        );
        fake.state.announce.store(true, Ordering::Release);
        let latched = tick_until(&mut sp, 0.0, Duration::from_secs(1), |sp, _| {
            sp.link_fault() == Some(Fault::DeviceReset)
        });
        // within one device period and one I/O iteration; 500 ms for a loaded VM
        assert!(latched.expect("unnoticed") < Duration::from_millis(500));
    }

    #[test]
    fn every_estop_puts_a_stop_on_the_wire_even_if_released_at_once() {
        let _lock = pty_lock();
        // keepalive 1.25 s: any STOP within the bound below is the e-stop's
        let options = SerialOptions {
            watchdog_ms: 5000,
            ..tolerant()
        };
        let (fake, sp, _pty) = fake_link(1, options);
        let control = sp.link().unwrap();
        for _ in 0..3 {
            let stops0 = fake.count(frame_type::STOP);
            control.estop();
            control.release_estop();
            // one I/O iteration (1 ms) plus the pty; 500 ms for a loaded VM, below the
            // keepalive (1.25 s)
            let sent = wait_until(Duration::from_secs(1), || {
                fake.count(frame_type::STOP) > stops0
            });
            assert!(sent.expect("no STOP for an e-stop") < Duration::from_millis(500));
        }
    }

    /// (rt_priority, policy) of the I/O thread, from /proc (fields 40 and 41 of `stat`).
    fn io_thread_stat() -> Option<(i64, i64)> {
        for task in std::fs::read_dir("/proc/self/task").ok()? {
            let dir = task.ok()?.path();
            let comm = std::fs::read_to_string(dir.join("comm")).unwrap_or_default();
            if comm.trim() != IO_THREAD_NAME {
                continue;
            }
            let stat = std::fs::read_to_string(dir.join("stat")).ok()?;
            let after_comm = &stat[stat.rfind(')')? + 2..];
            let fields: Vec<&str> = after_comm.split_whitespace().collect(); // field 3 first
            return Some((fields[40 - 3].parse().ok()?, fields[41 - 3].parse().ok()?));
        }
        None
    }

    #[test]
    fn io_priority_is_granted_or_refused_with_the_reason() {
        let _lock = pty_lock();
        let (_fake, sp, _pty) = fake_link(1, tolerant());
        let control = sp.link().unwrap();
        assert!(wait_until(Duration::from_secs(1), || io_thread_stat().is_some()).is_some());
        match control.set_io_priority(1) {
            Ok(()) => assert_eq!(
                io_thread_stat(),
                Some((1, i64::from(libc::SCHED_FIFO))),
                "SCHED_FIFO 1 granted"
            ),
            Err(reason) => {
                println!("SCHED_FIFO refused here: {reason}");
                assert!(reason.contains("SCHED_FIFO priority 1"), "{reason}");
            }
        }
        let reason = control.set_io_priority(1000).unwrap_err();
        assert!(
            reason.contains("1000") && reason.contains("Invalid"),
            "{reason}"
        );
        drop(sp);
        // the handle outlives the plant, and says so
        let reason = control.set_io_priority(1).unwrap_err();
        assert!(reason.contains("exited"), "{reason}");
        let err = control.reconnect().unwrap_err();
        assert!(err.to_string().contains("closed"), "{err}");
        control.estop(); // and never blocks nor panics
    }

    #[test]
    fn check_config_uses_the_devices_hello_reply() {
        let _lock = pty_lock();
        let (_fake, sp, pty) = fake_link(1, tolerant());
        let mut cfg = ControllerConfig::sfa_paper();
        assert_eq!(sp.check_config(&cfg), Ok(()));
        cfg.volume_max_ml = 6.0;
        let err = sp.check_config(&cfg).unwrap_err();
        assert_eq!(err.field, "volume_max_ml");
        assert_eq!(
            err.rule,
            format!(
                "6 ml is beyond the device's volume_max 5 ml (HELLO_REPLY on {})",
                pty.path
            )
        );
    }
}
