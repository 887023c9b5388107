//! `SerialPlant` (the `Plant` the loop drives) and `LinkHandle` (the `LinkControl` any other
//! thread uses).

use std::io;
use std::os::unix::thread::JoinHandleExt;
use std::sync::atomic::Ordering;
use std::sync::mpsc::RecvTimeoutError;
use std::sync::{mpsc, Arc, Mutex, OnceLock};
use std::thread::{JoinHandle, Thread};
use std::time::Duration;

use serialport::SerialPort;
use sfa_proto::{HelloReply, Message};
use triple_buffer::{triple_buffer, Input, Output};

use super::error::serial_error;
use super::io_thread::{DeviceRequest, IoThread, RxState};
use super::limits::check_config_against_device;
use super::link::{is_host_clocked, Link};
use super::shared::{lock, HostCommand, LinkShared, ReconnectRequest, SerialStats};
use super::{check_link_timeout, SerialOptions, IO_THREAD_NAME, SHUTDOWN_JOIN_LIMIT};
use crate::control::{ControllerConfig, Fault};
use crate::error::{ConfigError, CoreError};
use crate::plant::{LinkControl, LinkStats, Plant, Sample, MAX_CHANNELS};
use crate::runtime::sched;

/// Real pumps over a serial port: the host side of the protocol.
///
/// `open` does the handshake on the caller's thread (HELLO, version / channel / unit checks,
/// SET_WATCHDOG confirmed by a SAMPLE that acknowledges it), then hands the port to a named I/O
/// thread, `sfa-serial-io`, which owns it from then on, through port failures and reconnects:
///
/// ```text
///  loop thread                   sfa-serial-io                                  device
///  read() ◄── samples slot ◄──── SAMPLE: unwrap the device clock, map it    ◄── SAMPLE (250 Hz)
///                                to the host clock (host_time_ns)
///  link_fault() ◄── latch ◄───── port failed; WATCHDOG flag, ERROR 7;       ◄── ERROR,
///                                device reset: ERROR 6, clock back, HELLO_REPLY  HELLO_REPLY
///  write() ──► commands slot ──► SET_FLOW on every new command; keepalive   ──► SET_FLOW / STOP
///  safe_stop() ─► (Stop)         re-sends the last one (STOP once it is old)
///                                host-clocked: each accepted one is answered ◄── SAMPLE (ack)
///
///  any thread, through LinkControl (`Plant::link`):
///  estop() / release_estop() ──► atomics + unpark: STOP at once, then only STOP
///  reconnect() ── request ─────► reopen the port if it failed, STOP, HELLO, ──► HELLO,
///              ◄─ result ──────  SET_WATCHDOG (re-arms), reset timing, fault     SET_WATCHDOG
///  set_io_priority() ──────────► pthread_setschedparam(SCHED_FIFO) on the I/O thread
/// ```
///
/// The slots are wait-free triple buffers and everything else the loop touches is an atomic:
/// `write`, `link_fault`, `link_stats` never block, never allocate, make no syscall; nor does
/// `read`, but for one case: host-clocked, when the answer to the previous command is not in
/// yet and the read before had one, it sleeps (a bounded `clock_nanosleep` poll) up to
/// `ANSWER_WAIT_NS` for it (`plant.rs`).
///
/// Invariants:
/// - link loss by silence is judged on the loop thread, from `Sample::host_time_ns` (the
///   device's own timestamp mapped to CLOCK_MONOTONIC) against `link_timeout_periods()`; the I/O
///   thread has no timeout of its own, so neither a stall of this thread nor a backlog read late
///   can fake or hide it. `host_time_ns` is never later than the sample's host receive time;
/// - the I/O thread latches a link fault only for what it sees on the wire: the port failing
///   (`LinkLost`, reason in `port_error`), the device watchdog tripped (`DeviceWatchdog`), the
///   device having restarted (`DeviceReset`). The first one latched stays until a successful
///   `reconnect`. A fault is latched before the sample that shows it is published (the loop
///   sees both in the same tick); samples of a device whose clock went back are not published;
/// - only STOP goes out while an e-stop is on, a link fault is latched, or a reconnect runs
///   (which starts with one); while the port works, every `estop()` call puts at least one STOP
///   on the wire within one I/O iteration (`read_timeout_ms`). A flow command the loop stopped
///   renewing for `link_timeout_periods` periods is replaced by STOP; before the first `write`
///   the keepalive is STOP;
/// - the device watchdog is fed while the port works: a frame at least every `watchdog_ms / 4`;
/// - the I/O thread never exits on a port failure: it closes the port and waits for `reconnect`
///   (which reopens it by name) or shutdown;
/// - dropping the plant sends STOP (best effort) and joins the thread within 1 s; the
///   `LinkControl` handle may outlive it and then reports that the plant is closed.
pub struct SerialPlant {
    pub(super) channels: usize,
    pub(super) hello: HelloReply,
    pub(super) flow_max_ml_s: f64,
    pub(super) link_timeout_periods: u32,
    pub(super) shared: Arc<LinkShared>,
    pub(super) handle: Arc<LinkHandle>,
    pub(super) samples: Output<Sample>,
    pub(super) commands: Input<HostCommand>,
    pub(super) io_thread: Option<JoinHandle<()>>,
    pub(super) io_exited: mpsc::Receiver<()>,
    /// Host-clocked session (from `hello`): `read` may wait for a late answer.
    pub(super) host_clocked: bool,
    /// The last `read` had a new sample: the link was answering (see `ANSWER_WAIT_NS`).
    pub(super) last_read_fresh: bool,
}

/// Host-clocked: how long `read` waits for the answer to the loop's previous command when it
/// is not in yet but the read before had one. The device answers each command at once, so this
/// is a command sent late (the loop woke late on the tick before, or the I/O thread did) and
/// its answer is a round trip away (p99 about 0.1 ms on a pty): waiting for it costs this
/// tick that much compute and gives it the sample of its own clock instead of a stale one. A
/// lost answer costs one tick the whole wait, once: the next read, after a stale one, does not
/// wait. Never more than a quarter of the loop's period (1 ms at 250 Hz, 250 us at 1 kHz), so
/// a wait never costs the loop its next slot.
pub const ANSWER_WAIT_NS: u64 = 1_000_000;
/// The sleep between looks while `read` waits for an answer.
const ANSWER_POLL_NS: u64 = 20_000;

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
    pub(super) fn start(
        mut link: Link,
        baudrate: u32,
        channels: usize,
        options: SerialOptions,
    ) -> Result<Self, CoreError> {
        if options.lock_memory {
            // best effort, as the loop's own request: a refusal shows in the loop's report
            let _ = sched::lock_process_memory();
        }
        link.clear();
        let hello = link.handshake(channels, &options)?;
        // Bring-up's drives judge the link at the device's rate (before any loop sets its own)
        check_link_timeout(
            options.link_timeout_periods,
            f64::from(hello.sample_rate_hz.max(1)),
            "the device's sample rate",
        )?;
        let (first, first_rx_ns) = link.confirm_watchdog(&options)?;

        let device_period_ns = 1_000_000_000 / u64::from(hello.sample_rate_hz.max(1));
        let shared = Arc::new(LinkShared::new(device_period_ns));
        shared.set_boot_id(hello.identity.map(|i| i.boot_id));
        let (sample_in, sample_out) = triple_buffer(&Sample::default());
        let (command_in, command_out) = triple_buffer(&HostCommand::Stop);
        let (request_tx, request_rx) = mpsc::channel();
        let (device_tx, device_rx) = mpsc::channel();
        let handle = Arc::new(LinkHandle {
            port_name: link.port_name.clone(),
            shared: Arc::clone(&shared),
            reconnect_requests: request_tx,
            device_requests: device_tx,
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
            device_requests: device_rx,
            hello,
            host_clocked: is_host_clocked(&hello),
            baudrate,
            channels,
            options: options.clone(),
            write_limit: options.read_timeout(),
            held: HostCommand::Stop,
            held_since_ns: first_rx_ns,
            last_send_ns: first_rx_ns,
            estop_calls_seen: 0,
            last_command_ns: None,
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
            host_clocked: is_host_clocked(&hello),
            last_read_fresh: false,
        })
    }

    /// What the device said in its HELLO reply at `open` (a reconnect requires the same
    /// board with the same limits).
    pub fn hello(&self) -> &HelloReply {
        &self.hello
    }

    /// The board's serial number (protocol v3; None for a version-2 device).
    pub fn serial_number(&self) -> Option<[u8; sfa_proto::SERIAL_NUMBER_LEN]> {
        self.hello.identity.map(|i| i.serial)
    }

    /// The session's boot ID now: `open`'s, or that of the reboot a reconnect accepted
    /// (protocol v3; None for a version-2 device).
    pub fn boot_id(&self) -> Option<u32> {
        self.shared.boot_id()
    }

    /// Why the volume counters are untrusted (the device rebooted), or None.
    pub fn volumes_untrusted(&self) -> Option<String> {
        self.handle.volumes_untrusted()
    }

    /// True when the device is host-clocked: it answers each command with a SAMPLE (the
    /// session `open` negotiated; a reconnect negotiates the same or fails).
    pub fn host_clocked(&self) -> bool {
        is_host_clocked(&self.hello)
    }

    pub fn port_name(&self) -> &str {
        &self.handle.port_name
    }

    pub fn serial_stats(&self) -> SerialStats {
        self.shared.snapshot()
    }

    /// A handle on this link's counters that outlives the plant's move into a loop (for a
    /// binding or a benchmark that reads them while the loop runs). Reading takes no lock.
    pub fn stats_handle(&self) -> SerialStatsHandle {
        SerialStatsHandle(Arc::clone(&self.shared))
    }

    /// Why the port failed, if it did since `open` or the last successful reconnect.
    pub fn port_error(&self) -> Option<String> {
        lock(&self.shared.port_error).clone()
    }

    /// How long one `read` may wait for a late answer: `ANSWER_WAIT_NS`, at most a quarter of
    /// the loop's period.
    pub(super) fn answer_wait_ns(&self) -> u64 {
        ANSWER_WAIT_NS.min(self.shared.period_ns.load(Ordering::Relaxed) / 4)
    }

    /// `read`, waiting for a late host-clocked answer no later than `deadline_ns` (host ns):
    /// several boards share one deadline, so their waits add up to one bound per tick.
    pub(super) fn read_until(&mut self, out: &mut Sample, deadline_ns: u64) {
        let mut updated = self.samples.update();
        if !updated && self.host_clocked && self.last_read_fresh {
            while !updated {
                let now_ns = sched::now_ns();
                if now_ns >= deadline_ns {
                    break;
                }
                sched::sleep_until((now_ns + ANSWER_POLL_NS).min(deadline_ns), 0);
                updated = self.samples.update();
            }
        }
        self.last_read_fresh = updated;
        *out = *self.samples.output_buffer();
        out.fresh = updated;
    }
}

pub(super) fn check_channels(channels: usize) -> Result<(), CoreError> {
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
    /// Free-running, and whenever the previous read had none, it never blocks; host-clocked,
    /// it may sleep up to `ANSWER_WAIT_NS` (at most a quarter period) for an answer that is
    /// late.
    fn read(&mut self, out: &mut Sample) {
        let deadline_ns = sched::now_ns() + self.answer_wait_ns();
        self.read_until(out, deadline_ns);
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

    /// Four atomic loads: the loop calls this every tick (`runtime::worker`'s publish), so it
    /// must not build `snapshot`'s histogram summary, which allocates.
    fn link_stats(&self) -> Option<LinkStats> {
        Some(self.shared.link_stats())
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
        check_config_against_device(cfg, &self.hello, self.port_name())?;
        check_link_timeout(
            self.link_timeout_periods,
            cfg.law.rate_hz,
            "the loop's rate_hz",
        )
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

/// The counters of one serial link, readable from any thread (`SerialPlant::stats_handle`).
#[derive(Clone)]
pub struct SerialStatsHandle(Arc<LinkShared>);

impl SerialStatsHandle {
    pub fn snapshot(&self) -> SerialStats {
        self.0.snapshot()
    }

    /// Every round trip since open as (bucket upper edge ns, count), non-empty buckets only.
    pub fn rtt_buckets(&self) -> Vec<(u64, u64)> {
        self.0.rtt_hist.buckets()
    }

    /// The session's boot ID now (None for a version-2 device): it changes when a reconnect
    /// accepted a reboot.
    pub fn boot_id(&self) -> Option<u32> {
        self.0.boot_id()
    }
}

/// Tells `Drop` that the I/O thread is done, on return and on panic alike.
pub(super) struct ExitSignal(mpsc::SyncSender<()>);

impl Drop for ExitSignal {
    fn drop(&mut self) {
        let _ = self.0.try_send(());
    }
}

/// The link as other threads see it (`Plant::link`): e-stop, reconnect, I/O thread priority.
/// Shares only atomics and a request channel with the I/O thread; takes no lock of the loop's.
pub struct LinkHandle {
    pub(super) port_name: String,
    pub(super) shared: Arc<LinkShared>,
    pub(super) reconnect_requests: mpsc::Sender<ReconnectRequest>,
    pub(super) reconnect_limit: Duration,
    /// ZERO / SET_VALVE for the I/O thread to send (`bringup.rs`).
    pub(super) device_requests: mpsc::Sender<DeviceRequest>,
    /// The I/O thread, to wake it (set right after it is spawned).
    pub(super) io_thread: OnceLock<Thread>,
    /// Its pthread while it may be addressed: `SerialPlant::drop` takes it before joining.
    pub(super) io_pthread: Mutex<Option<libc::pthread_t>>,
}

impl LinkHandle {
    pub(super) fn unpark_io(&self) {
        if let Some(thread) = self.io_thread.get() {
            thread.unpark();
        }
    }

    /// Send `message` (ZERO, SET_VALVE) through the I/O thread and wait for the device to
    /// acknowledge it (`bringup.rs`, module invariants).
    pub(super) fn device_request(&self, message: Message) -> Result<(), CoreError> {
        let (reply, reply_rx) = mpsc::sync_channel(1);
        let port = &self.port_name;
        if self
            .device_requests
            .send(DeviceRequest { message, reply })
            .is_err()
        {
            return Err(serial_error(port, "the serial plant was closed"));
        }
        self.unpark_io();
        match reply_rx.recv_timeout(DEVICE_REQUEST_TIMEOUT) {
            Ok(Ok(())) => Ok(()),
            Ok(Err(reason)) => Err(serial_error(port, reason)),
            Err(_) => Err(serial_error(
                port,
                format!(
                    "the device did not acknowledge {message:?} within {} ms",
                    DEVICE_REQUEST_TIMEOUT.as_millis()
                ),
            )),
        }
    }
}

/// How long a device request (ZERO, SET_VALVE) waits for its answer.
const DEVICE_REQUEST_TIMEOUT: Duration = Duration::from_secs(1);

impl LinkControl for LinkHandle {
    fn port_name(&self) -> &str {
        &self.port_name
    }

    /// A counter bump, an atomic store and an unpark: never blocks. The I/O thread sends STOP
    /// within its next iteration (at most `read_timeout_ms` away while it reads), even if
    /// `release_estop` comes first, and then only STOP until `release_estop`. The count goes
    /// first (SeqCst, as in `release_estop`): a release that finds the count unchanged ran
    /// its store before this one's, so this e-stop stays on.
    fn estop(&self) {
        self.shared.estop_calls.fetch_add(1, Ordering::SeqCst);
        self.shared.estopped.store(true, Ordering::SeqCst);
        self.unpark_io();
    }

    fn estop_generation(&self) -> u64 {
        self.shared.estop_calls.load(Ordering::SeqCst)
    }

    fn estopped(&self) -> bool {
        self.shared.estopped.load(Ordering::SeqCst)
    }

    /// Flow commands are forwarded again from the I/O thread's next iteration on: the loop's
    /// next `write` (commands it wrote while the e-stop was seen were dropped, not queued).
    /// Clears the flag, then looks at the count: an `estop()` since `generation` puts it back.
    fn release_estop(&self, generation: u64) -> bool {
        self.shared.estopped.store(false, Ordering::SeqCst);
        let unchanged = self.shared.estop_calls.load(Ordering::SeqCst) == generation;
        if !unchanged {
            self.shared.estopped.store(true, Ordering::SeqCst);
        }
        self.unpark_io();
        unchanged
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

    fn volumes_untrusted(&self) -> Option<String> {
        self.shared
            .untrusted_reason()
            .map(|r| format!("{}: {r}", self.port_name))
    }

    /// ZERO, confirmed by the device. The counters are untrusted while it is on its way (a
    /// volume or force command from another thread meanwhile is refused, not aimed at the old
    /// zero) and trusted from the confirmation on; a ZERO that was not confirmed leaves them
    /// untrusted (the device may or may not have done it).
    fn zero_volumes(&self) -> Result<(), CoreError> {
        let before = self.shared.untrusted_reason();
        *lock(&self.shared.volumes_untrusted) = Some("a ZERO is on its way".to_string());
        match self.device_request(Message::Zero) {
            Ok(()) => {
                *lock(&self.shared.volumes_untrusted) = None;
                Ok(())
            }
            Err(e) => {
                let why = match before {
                    Some(b) => format!("{b}; a ZERO then failed ({e})"),
                    None => format!("a ZERO was not confirmed ({e})"),
                };
                *lock(&self.shared.volumes_untrusted) = Some(why);
                Err(e)
            }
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
