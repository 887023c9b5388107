//! The I/O thread `sfa-serial-io`: owns the port, publishes samples, sends commands and
//! keepalives, and reconnects on request.

use std::io;
use std::sync::atomic::Ordering;
use std::sync::{mpsc, Arc};
use std::time::Duration;

use sfa_proto::{
    DecodeError, ErrorCode, ErrorReply, Frame, HelloReply, Message, PerChannel, SampleFrame,
};
use triple_buffer::{Input, Output};

use super::clock::{DeviceClock, HostClockMap};
use super::error::{reason_of, serial_error};
use super::identity::{identity_text, judge_rejoin, Rejoin};
use super::link::{is_transient, write_all_within, Link};
use super::rtt::RttRing;
use super::shared::{bump, lock, plant_sample, HostCommand, LinkShared, ReconnectRequest};
use super::{SerialOptions, FINAL_STOP_WRITE_LIMIT, PORT_DOWN_POLL};
use crate::control::Fault;
use crate::error::CoreError;
use crate::plant::{device_flags, Sample};
use crate::runtime::sched;

/// Host-clocked: how long before the loop's next command is due the I/O thread wakes for it.
/// Above a loop tick's usual wake lateness and compute (tens of us here), so the command is
/// usually there at the first look.
pub(super) const COMMAND_LEAD_NS: u64 = 150_000;
/// Host-clocked: the read timeout while the thread waits for a due command.
pub(super) const COMMAND_POLL_NS: u64 = 50_000;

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

/// The I/O thread: owns the port (None while it is closed after a failure).
pub(super) struct IoThread {
    pub(super) link: Option<Link>,
    pub(super) rx: RxState,
    pub(super) commands: Output<HostCommand>,
    pub(super) reconnect_requests: mpsc::Receiver<ReconnectRequest>,
    /// A request asked after the last reconnect finished: the next one to serve.
    pub(super) next_request: Option<ReconnectRequest>,
    /// ZERO / SET_VALVE asked by bring-up (`bringup.rs`), one on the wire at a time.
    pub(super) device_requests: mpsc::Receiver<DeviceRequest>,
    /// The device as `open` found it; a reconnect must find the same board (serial number)
    /// with the same limits. Its boot ID is the session's: `open`'s, or that of the last
    /// reboot a reconnect accepted.
    pub(super) hello: HelloReply,
    /// The session is host-clocked (from `hello`, so a reconnect keeps it): every accepted
    /// command is answered by one SAMPLE and nothing else brings one.
    pub(super) host_clocked: bool,
    /// Where `reconnect` reopens a failed port, and at what rate.
    pub(super) port_name: String,
    pub(super) baudrate: u32,
    pub(super) channels: usize,
    pub(super) options: SerialOptions,
    pub(super) write_limit: Duration,
    /// The command re-sent as keepalive, and when the loop gave it (host ns).
    pub(super) held: HostCommand,
    pub(super) held_since_ns: u64,
    pub(super) last_send_ns: u64,
    /// `LinkShared::estop_calls` already answered with a STOP.
    pub(super) estop_calls_seen: u64,
    /// Host-clocked: when the loop's last new command was taken (host ns), to wake for the
    /// next one just before it is due instead of up to a whole read timeout after it.
    pub(super) last_command_ns: Option<u64>,
}

/// The receiving half of the I/O thread's state (separate so the decoder callback can borrow
/// it while the link is borrowed).
pub(super) struct RxState {
    pub(super) channels: usize,
    pub(super) shared: Arc<LinkShared>,
    pub(super) samples: Input<Sample>,
    pub(super) clock: DeviceClock,
    pub(super) host_clock: HostClockMap,
    /// When each sequence number was last sent (host ns), until a SAMPLE acknowledges it.
    pub(super) sent_at_ns: [Option<u64>; 256],
    pub(super) last_rx_seq: Option<u8>,
    pub(super) rtt: RttRing,
    /// The device request on the wire, until the device answers it.
    pub(super) pending_request: Option<PendingRequest>,
}

impl IoThread {
    pub(super) fn shared(&self) -> &LinkShared {
        &self.rx.shared
    }

    pub(super) fn run(mut self) {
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
    pub(super) fn exchange(&mut self) {
        let wait = self.read_wait(sched::now_ns());
        let Some(link) = self.link.as_mut() else {
            return;
        };
        // TTYPort keeps the timeout for its next poll(2): no syscall here
        let _ = link.port.set_timeout(wait);
        let rx = &mut self.rx;
        if let Err(e) = link.receive(|r, rx_ns| rx.on_result(r, rx_ns)) {
            return self.port_failed("read", e);
        }
        if let Err(e) = self.serve_device_request() {
            return self.port_failed("write", e);
        }
        if let Some(command) = self.due_command(sched::now_ns()) {
            if let Err(e) = self.send(command, sched::now_ns()) {
                self.port_failed("write", e);
            }
        }
    }

    /// How long the next read may wait. Free-running: `read_timeout_ms` (a new command waits at
    /// most that long in the slot). Host-clocked, the device answers only what it is sent, so
    /// that wait is in every tick's sample: when the loop is ticking, the thread wakes
    /// `COMMAND_LEAD_NS` before the next command is due (one loop period after the last one
    /// was taken) and then polls every `COMMAND_POLL_NS` until it comes. Anchored on the take
    /// time minus the lead, the wake never creeps later than the loop's own grid. After two
    /// periods without a command (the loop stopped) it falls back to `read_timeout_ms`.
    pub(super) fn read_wait(&self, now_ns: u64) -> Duration {
        let normal = self.options.read_timeout();
        let Some(last_ns) = self.last_command_ns.filter(|_| self.host_clocked) else {
            return normal;
        };
        let period_ns = self.shared().period_ns.load(Ordering::Relaxed);
        let poll_from_ns = (last_ns + period_ns).saturating_sub(COMMAND_LEAD_NS);
        if now_ns < poll_from_ns {
            Duration::from_nanos(poll_from_ns - now_ns).min(normal)
        } else if now_ns < last_ns + 2 * period_ns {
            Duration::from_nanos(COMMAND_POLL_NS).min(normal)
        } else {
            normal
        }
    }

    /// Send the next device request (ZERO, SET_VALVE) when none is waiting for its answer.
    /// Not while flow is blocked (an e-stop, a link fault): the request is refused then.
    pub(super) fn serve_device_request(&mut self) -> io::Result<()> {
        if self.rx.pending_request.is_some() {
            return Ok(());
        }
        let Ok(request) = self.device_requests.try_recv() else {
            return Ok(());
        };
        if self.shared().flow_blocked() {
            let _ = request.reply.try_send(Err(
                "refused: the link has a fault or an e-stop is on".to_string()
            ));
            return Ok(());
        }
        let Some(link) = self.link.as_mut() else {
            let _ = request
                .reply
                .try_send(Err("the port is closed".to_string()));
            return Ok(());
        };
        match link.send(request.message, self.write_limit) {
            Ok(seq) => {
                self.rx.sent_at_ns[usize::from(seq)] = Some(sched::now_ns());
                bump(&self.rx.shared.frames_sent);
                self.rx.pending_request = Some(PendingRequest {
                    seq,
                    reply: request.reply,
                });
                Ok(())
            }
            Err(e) => {
                let _ = request
                    .reply
                    .try_send(Err(format!("writing it failed: {e}")));
                if is_transient(&e) {
                    Ok(())
                } else {
                    Err(e)
                }
            }
        }
    }

    /// Close the port and latch `LinkLost`; the thread stays, for a reconnect.
    pub(super) fn port_failed(&mut self, what: &str, e: io::Error) {
        if let Some(pending) = self.rx.pending_request.take() {
            let _ = pending
                .reply
                .try_send(Err(format!("the port failed ({what}: {e})")));
        }
        self.link = None;
        self.held = HostCommand::Stop;
        let reason = format!("{} {what} failed: {e}", self.port_name);
        *lock(&self.shared().port_error) = Some(reason);
        self.shared().latch(Fault::LinkLost);
    }

    /// Consume the loop's pending command without forwarding it.
    pub(super) fn discard_commands(&mut self) {
        self.commands.update();
    }

    /// The loop's command hold span: `link_timeout_periods` loop periods (ns).
    pub(super) fn hold_span_ns(&self) -> u64 {
        let period_ns = self.shared().period_ns.load(Ordering::Relaxed);
        period_ns.saturating_mul(u64::from(self.options.link_timeout_periods))
    }

    /// What must go on the wire now, if anything: the loop's new command at once; STOP at
    /// once for a new e-stop or when flow became blocked, and at once when the held flow is
    /// older than the link timeout (the loop stopped renewing it); otherwise the keepalive,
    /// which re-sends the held command.
    pub(super) fn due_command(&mut self, now_ns: u64) -> Option<HostCommand> {
        let estop_calls = self.shared().estop_calls.load(Ordering::Acquire);
        let new_estop = estop_calls != self.estop_calls_seen;
        self.estop_calls_seen = estop_calls;
        let new_command = self
            .commands
            .update()
            .then(|| *self.commands.output_buffer());
        let keepalive_ns = self
            .options
            .keepalive_ns(self.host_clocked, self.hold_span_ns());
        let keepalive_due = now_ns.saturating_sub(self.last_send_ns) >= keepalive_ns;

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
            self.last_command_ns = Some(now_ns);
            return Some(command);
        }
        if matches!(self.held, HostCommand::Flow(_))
            && now_ns.saturating_sub(self.held_since_ns) > self.hold_span_ns()
        {
            // The loop stopped renewing its command (stalled, or gone): STOP now, on the first
            // iteration past the link timeout, not at the next keepalive (up to a quarter of
            // the watchdog later). The device's watchdog would not trip meanwhile: frames keep
            // arriving.
            self.held = HostCommand::Stop;
            self.held_since_ns = now_ns;
            return Some(HostCommand::Stop);
        }
        keepalive_due.then_some(self.held)
    }

    /// Write one command; a timeout is counted, any other error means the port is gone.
    pub(super) fn send(&mut self, command: HostCommand, now_ns: u64) -> io::Result<()> {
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
    pub(super) fn serve_reconnect_requests(&mut self) {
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

    /// Reopen the port if it failed, STOP, HELLO (same checks as `open`, same board),
    /// SET_WATCHDOG confirmed (re-arms a tripped device), then reset the timing and the
    /// latched fault. No flow command is forwarded during it, and one the loop wrote during
    /// it is dropped. On failure a working port stays open and `LinkLost` is latched (unless
    /// another fault is). The device's identity decides (`identity::judge_rejoin`): another
    /// board is refused unarmed; a rebooted one (or any version-2 device) distrusts the
    /// volumes and, unless the fault being cleared is already `DeviceReset`, turns the fault
    /// into `DeviceReset` and fails, so a person learns of the reboot before anything moves.
    pub(super) fn reconnect(&mut self) -> Result<(), CoreError> {
        self.held = HostCommand::Stop;
        let clearing = self.shared().link_fault();
        let result = self.handshake_again(clearing);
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

    pub(super) fn handshake_again(
        &mut self,
        clearing: Option<Fault>,
    ) -> Result<(SampleFrame, u64), CoreError> {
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
            .and_then(|hello| {
                let rejoin = judge_rejoin(&self.hello, &hello, &self.port_name)?;
                self.accept_rejoin(rejoin, hello, clearing)
            })
            .and_then(|()| link.confirm_watchdog(&self.options));
        self.link = Some(link); // a port error shows at the next read and closes it then
        outcome
    }

    /// The session's board answered: the same boot resumes; a rebooted one becomes the
    /// session's boot (so the reconnect that clears its `device_reset` resumes), distrusts
    /// the volumes, and fails unless that fault is the one being cleared.
    pub(super) fn accept_rejoin(
        &mut self,
        rejoin: Rejoin,
        hello: HelloReply,
        clearing: Option<Fault>,
    ) -> Result<(), CoreError> {
        let Some(reason) = rejoin.untrusted_reason() else {
            return Ok(());
        };
        let was = identity_text(&self.hello);
        self.hello = hello;
        self.shared().set_boot_id(hello.identity.map(|i| i.boot_id));
        self.shared().distrust_volumes(reason.clone());
        if clearing == Some(Fault::DeviceReset) {
            return Ok(()); // a person cleared device_reset: resume in idle, volumes untrusted
        }
        self.shared().set_fault(Fault::DeviceReset);
        Err(serial_error(
            &self.port_name,
            format!(
                "{reason} (at the last handshake: {was}; now: {}). The fault is now \
                 device_reset; clearing it again resumes in idle, where volume hold and force \
                 control stay refused until the pumps are homed or zeroed \
                 (Controller.zero_volumes())",
                identity_text(&hello)
            ),
        ))
    }
}

impl RxState {
    pub(super) fn new(channels: usize, shared: Arc<LinkShared>, samples: Input<Sample>) -> Self {
        Self {
            channels,
            shared,
            samples,
            clock: DeviceClock::default(),
            host_clock: HostClockMap::default(),
            sent_at_ns: [None; 256],
            last_rx_seq: None,
            rtt: RttRing::new(),
            pending_request: None,
        }
    }

    /// Forget the device's clock, its sequence numbers and our pending sends: a reconnect
    /// starts a new session (a rebooted device's clock restarts at 0).
    pub(super) fn reset_timing(&mut self) {
        self.clock = DeviceClock::default();
        self.host_clock = HostClockMap::default();
        self.sent_at_ns = [None; 256];
        self.last_rx_seq = None;
    }

    pub(super) fn on_result(&mut self, result: Result<Frame, DecodeError>, rx_ns: u64) {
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
                if let Some(pending) = self.pending_request.take_if(|p| p.refused_by(&e)) {
                    let _ = pending
                        .reply
                        .try_send(Err(format!("the device refused it: {:?}", e.code)));
                }
                self.on_error(e.code);
            }
            Message::HelloReply(_) => {
                bump(&self.shared.frames_ok);
                // Every HELLO we sent was answered before the handshake ended (the device
                // answers in order): a device that announces itself has restarted.
                self.shared
                    .latch_device_reset("it sent a HELLO_REPLY no HELLO asked for");
            }
            _ => bump(&self.shared.frames_bad), // a host frame, or a sample of the wrong size
        }
    }

    pub(super) fn on_error(&self, code: ErrorCode) {
        match code {
            ErrorCode::WatchdogTripped => self.shared.latch(Fault::DeviceWatchdog),
            // The handshake armed it, so a device that says it was never armed restarted.
            ErrorCode::NotArmed => self
                .shared
                .latch_device_reset("it refused a pump command with NOT_ARMED"),
            _ => {}
        }
    }

    pub(super) fn on_sample(&mut self, s: &SampleFrame, rx_ns: u64) {
        let Some(device_us) = self.clock.unwrap(s.device_time_us) else {
            // The device clock went back: it restarted. Its samples are on a timeline this
            // session does not share (and its volume counters restarted): not published.
            return self.shared.latch_device_reset("its clock went back");
        };
        if u32::from(s.flags) & device_flags::WATCHDOG != 0 {
            self.shared.latch(Fault::DeviceWatchdog);
        }
        let host_time_ns = self.host_clock.observe(device_us * 1000, rx_ns);
        self.samples
            .write(plant_sample(s, device_us as f64 * 1e-6, host_time_ns));
        // Published before the request's reply: when ZERO or SET_VALVE returns, the newest
        // sample is the acknowledging one, taken after the device acted, never one from before.
        if let Some(pending) = self
            .pending_request
            .take_if(|p| p.acknowledged_by(s.ack_seq))
        {
            let _ = pending.reply.try_send(Ok(()));
        }
        if let Some(sent_ns) = self.sent_at_ns[usize::from(s.ack_seq)].take() {
            let rtt_ns = rx_ns.saturating_sub(sent_ns);
            self.shared.rtt_hist.record(rtt_ns);
            let rtt_us = (rtt_ns / 1000).min(u64::from(u32::MAX)) as u32;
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
