//! `Emulator`: a `Device` served over a serial port on its own clock.

use std::io;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serialport::SerialPort;
use sfa_core::environment::SimRobot;
use sfa_core::error::CoreError;
use sfa_core::plant::serial::write_all_within;
use sfa_proto::{Frame, FrameDecoder, Message, MAX_WIRE_LEN};

use super::bench::Bench;
use super::control::{bump, EmulatorControl, EmulatorStats, EmulatorStatsSnapshot};
use super::device::Device;
use super::options::EmulatorOptions;

/// The pump controller emulator: a [`Device`] served over a serial port on its own clock.
///
/// It runs any [`Plant`] (in production the simulated robot, `SimPlant`) on its own clock at
/// the device sample rate and serves it over a serial port exactly as pump firmware
/// would (see `docs/protocol.md`): it answers HELLO, applies SET_FLOW / SET_VOLUME / STOP / ZERO
/// / SET_WATCHDOG as they arrive, streams one SAMPLE per period once a host said HELLO, replies
/// ERROR to bad frames, and zeroes its pumps when the host goes quiet (device watchdog).
///
/// The protocol logic is in [`Device`] (no I/O, testable without a port); this adds the port
/// and the clock. Another thread drives a serving emulator through its [`EmulatorControl`]
/// (stop, reboot the device, cut the cable for a while) and the lab around it through its
/// [`Bench`] (the simulated environment, a stalled pump). This is a simulator, so its timing
/// is plain `std::thread::sleep` / read timeouts on an absolute-deadline grid, not real-time.
pub struct Emulator {
    pub(super) device: Device,
    pub(super) control: Arc<EmulatorControl>,
    pub(super) tx_seq: u8,
    pub(super) frames_sent: u64,
}

/// The device's clock: when it started serving or last rebooted (device time 0), when it
/// next wakes on its own (free-running: the next period on its grid; host-clocked: when the
/// physics must run although no command came), and up to when the physics has run.
pub(super) struct DeviceClock {
    pub(super) start: Instant,
    pub(super) next_tick: Instant,
    pub(super) period: Duration,
    pub(super) last_physics: Instant,
}

impl DeviceClock {
    pub(super) fn start_at(now: Instant, period: Duration) -> Self {
        Self {
            start: now,
            next_tick: now + period,
            period,
            last_physics: now,
        }
    }

    /// Host-clocked: the physics runs at each command; without commands, at the latest this
    /// long after it last ran (two periods, so that commands arriving every period with jitter
    /// are what drives it, and a silent host does not freeze the robot).
    pub(super) fn idle_physics_span(&self) -> Duration {
        2 * self.period
    }

    /// Device time at `now`, microseconds, wrapping at 2^32 as on the wire.
    pub(super) fn device_time_us(&self, now: Instant) -> u32 {
        now.duration_since(self.start).as_micros() as u32
    }
}

impl Emulator {
    /// Check the options and the plant's channel count (1..=12).
    pub fn new(plant: Box<dyn SimRobot>, options: EmulatorOptions) -> Result<Self, CoreError> {
        Self::with_control(plant, options, Arc::new(EmulatorControl::new()))
    }

    /// As [`Emulator::new`], driven by an existing `control` (e.g. one made before the
    /// emulator, to stop it from another thread).
    pub fn with_control(
        plant: Box<dyn SimRobot>,
        options: EmulatorOptions,
        control: Arc<EmulatorControl>,
    ) -> Result<Self, CoreError> {
        Ok(Self {
            device: Device::new(plant, options)?,
            control,
            tx_seq: 0,
            frames_sent: 0,
        })
    }

    /// Live counters (share them with another thread before calling `serve`).
    pub fn stats(&self) -> Arc<EmulatorStats> {
        self.device.stats()
    }

    /// Stop, reset and cut requests (share them with another thread before calling `serve`).
    pub fn control(&self) -> Arc<EmulatorControl> {
        Arc::clone(&self.control)
    }

    /// The lab bench of the emulated robot (share it before calling `serve`).
    pub fn bench(&self) -> Arc<Bench> {
        self.device.bench()
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn into_plant(self) -> Box<dyn SimRobot> {
        self.device.into_plant()
    }

    /// Serve `port` until [`EmulatorControl::stop`] (checked at least once per device period).
    /// A reset request reboots the device ([`Device::reset`]), restarts the device clock
    /// (`device_time_us` from 0) and the sequence counter of what it sends (from 0), and drops
    /// any partial frame it was receiving. I/O errors are counted, never fatal: a host may
    /// come and go.
    pub fn serve(&mut self, mut port: Box<dyn SerialPort>) -> Result<(), CoreError> {
        self.ask_for_realtime();
        let mut clock = DeviceClock::start_at(Instant::now(), self.device.options.period());
        let mut decoder = FrameDecoder::new();
        let mut rx = [0u8; 512];
        while !self.control.stop_requested() {
            let now = Instant::now();
            if self.control.take_reset() {
                self.reboot(&mut clock, &mut decoder, now);
            }
            if self.device.watchdog_deadline().is_some_and(|w| now >= w) {
                // A device's UART takes bytes as they arrive; this emulator is an ordinary
                // process that may have been descheduled past the deadline with the host's
                // frames waiting in the port. Read them before judging the host silent.
                self.receive_waiting(port.as_mut(), &mut clock, &mut decoder, &mut rx);
            }
            self.device.check_watchdog(Instant::now());
            if now >= clock.next_tick {
                if self.device.host_clocked() {
                    self.idle_physics(&mut clock, now);
                } else {
                    self.tick_due(port.as_mut(), &mut clock, now);
                }
                continue;
            }
            let wake = self
                .device
                .watchdog_deadline()
                .map_or(clock.next_tick, |w| w.min(clock.next_tick));
            let wait = wake.saturating_duration_since(now);
            match read_some(port.as_mut(), &mut rx, wait) {
                Ok(n) => self.receive(port.as_mut(), &mut clock, &mut decoder, &rx[..n]),
                Err(_) => {
                    // No peer (pty slave closed) or a vanished port: do not spin.
                    bump(&self.device.stats.read_errors);
                    std::thread::sleep(wait);
                }
            }
        }
        Ok(())
    }

    /// SCHED_FIFO for the serving thread where granted (see `EmulatorOptions::fifo_priority`).
    pub(super) fn ask_for_realtime(&self) {
        let priority = self.device.options.fifo_priority;
        if priority <= 0 {
            return;
        }
        let report = sfa_core::runtime::sched::apply(&sfa_core::runtime::sched::RealtimeOptions {
            fifo_priority: priority,
            ..sfa_core::runtime::sched::RealtimeOptions::none()
        });
        let granted = report.fifo_priority.map_or(0, |p| p as u64);
        self.device
            .stats
            .fifo_priority
            .store(granted, Ordering::Relaxed);
    }

    /// The device reboots: its state as at power-up, its clock and its send counter from 0,
    /// its receive buffer empty. The robot (the plant) is untouched.
    pub(super) fn reboot(
        &mut self,
        clock: &mut DeviceClock,
        decoder: &mut FrameDecoder,
        now: Instant,
    ) {
        self.device.reset();
        self.tx_seq = 0;
        *clock = DeviceClock::start_at(now, clock.period);
        decoder.reset();
    }

    /// Every byte already waiting in the port (bounded: a host cannot keep it reading).
    pub(super) fn receive_waiting(
        &mut self,
        port: &mut dyn SerialPort,
        clock: &mut DeviceClock,
        decoder: &mut FrameDecoder,
        rx: &mut [u8],
    ) {
        for _ in 0..MAX_WAITING_READS {
            match read_some(port, rx, Duration::ZERO) {
                Ok(n) if n > 0 => self.receive(port, clock, decoder, &rx[..n]),
                _ => return,
            }
        }
    }

    /// Bytes read from the port: decoded and answered, unless the cable is cut.
    pub(super) fn receive(
        &mut self,
        port: &mut dyn SerialPort,
        clock: &mut DeviceClock,
        decoder: &mut FrameDecoder,
        bytes: &[u8],
    ) {
        if self.control.cable_cut() {
            // They never reached the device; neither does the rest of a frame it was receiving.
            decoder.reset();
            let stats = &self.device.stats;
            stats
                .cut_bytes_dropped
                .fetch_add(bytes.len() as u64, Ordering::Relaxed);
            return;
        }
        for &b in bytes {
            if let Some(result) = decoder.push(b) {
                let now = Instant::now();
                if self.device.host_clocked() && is_command(&result) {
                    self.answer_command(port, clock, result, now);
                } else if let Some(reply) = self.device.on_frame(result, now) {
                    self.send(port, reply);
                }
            }
        }
    }

    /// Host-clocked: a command arrived at `now`. The device runs the physics up to now under
    /// the modes in force before it, applies it, and answers it: a SAMPLE measured now that
    /// acknowledges it (`ack_seq` = its seq) when it was accepted, the ERROR otherwise. So the
    /// SAMPLE's values are what the pumps did until the command arrived, and the command acts
    /// from there on.
    pub(super) fn answer_command(
        &mut self,
        port: &mut dyn SerialPort,
        clock: &mut DeviceClock,
        result: Result<Frame, sfa_proto::DecodeError>,
        now: Instant,
    ) {
        let elapsed = now.saturating_duration_since(clock.last_physics);
        let flags = if elapsed.as_secs_f64() >= super::device::MIN_FLOW_SPAN_S {
            clock.last_physics = now;
            clock.next_tick = now + clock.idle_physics_span();
            self.device.advance(elapsed.as_secs_f64(), 1)
        } else {
            // too soon after the last measurement to run the physics: the same state
            self.device.last_flags
        };
        match self.device.on_frame(result, now) {
            None => {
                let sample = self.device.measurement(
                    elapsed.as_secs_f64(),
                    flags,
                    clock.device_time_us(now),
                );
                if self.send(port, Message::Sample(sample)) {
                    bump(&self.device.stats.samples_sent);
                }
            }
            Some(reply) => {
                self.send(port, reply);
            }
        }
    }

    /// Host-clocked and no command for `idle_physics_span`: the robot does not wait for the
    /// host. Run the physics up to `now` (at most `MAX_CATCH_UP_STEPS` periods of it), send
    /// nothing.
    pub(super) fn idle_physics(&mut self, clock: &mut DeviceClock, now: Instant) {
        let elapsed = now.saturating_duration_since(clock.last_physics);
        let span = elapsed.min(clock.period * MAX_CATCH_UP_STEPS);
        self.device.advance(span.as_secs_f64(), 1);
        clock.last_physics = now;
        clock.next_tick = now + clock.idle_physics_span();
    }

    /// Run the tick that is due at `now` (with the physics of any periods missed since
    /// `clock.next_tick`: the emulator is not real-time), send its SAMPLE, and move the clock
    /// to the next deadline on its grid. Missed periods are counted; their SAMPLEs are not
    /// sent late in a burst.
    pub(super) fn tick_due(
        &mut self,
        port: &mut dyn SerialPort,
        clock: &mut DeviceClock,
        now: Instant,
    ) {
        let (next_tick, period) = (clock.next_tick, clock.period);
        let behind = now.duration_since(next_tick).as_nanos() / period.as_nanos();
        let due = 1 + behind.min(u128::from(u32::MAX - 1)) as u32;
        let steps = due.min(MAX_CATCH_UP_STEPS);
        let stats = &self.device.stats;
        stats
            .skipped_periods
            .fetch_add(u64::from(due - 1), Ordering::Relaxed);
        stats
            .lost_periods
            .fetch_add(u64::from(due - steps), Ordering::Relaxed);
        let device_time_us = clock.device_time_us(now);
        if let Some(sample) = self
            .device
            .tick(period.as_secs_f64(), steps, device_time_us)
        {
            if self.send(port, Message::Sample(sample)) {
                bump(&self.device.stats.samples_sent);
            }
        }
        clock.next_tick = next_tick + period * due;
        clock.last_physics = now;
    }

    /// Encode and write one frame (corrupting it if the option says so). Errors are counted.
    /// Returns false when the frame went into a cut cable (it still took a sequence number:
    /// the device does not know the cable is cut).
    pub(super) fn send(&mut self, port: &mut dyn SerialPort, message: Message) -> bool {
        let mut buf = [0u8; MAX_WIRE_LEN];
        let frame = Frame::new(self.tx_seq, message);
        self.tx_seq = self.tx_seq.wrapping_add(1);
        if self.control.cable_cut() {
            bump(&self.device.stats.cut_frames_dropped);
            return false;
        }
        let Ok(len) = sfa_proto::encode(&frame, &mut buf) else {
            bump(&self.device.stats.write_errors);
            return true;
        };
        self.frames_sent += 1;
        let n = u64::from(self.device.options.corrupt_every_n_frames);
        if n > 0 && self.frames_sent % n == 0 {
            corrupt_one_bit(&mut buf[..len - 1], self.frames_sent);
            bump(&self.device.stats.frames_corrupted);
        }
        let _ = port.set_timeout(WRITE_TIMEOUT);
        if write_all_within(port, &buf[..len], WRITE_TIMEOUT).is_err() {
            bump(&self.device.stats.write_errors);
        }
        true
    }
}

/// A decoded host command other than HELLO: what a host-clocked device answers with a SAMPLE.
/// (HELLO gets its reply; bad chunks and device-type frames get an ERROR, as in every mode.)
pub(super) fn is_command(result: &Result<Frame, sfa_proto::DecodeError>) -> bool {
    matches!(result, Ok(f) if f.message.is_host_to_device()
        && !matches!(f.message, Message::Hello | Message::HelloExt { .. }))
}

/// Most reads of already-waiting bytes before the watchdog is judged (512 bytes each: far
/// more than a watchdog timeout of host frames).
pub(super) const MAX_WAITING_READS: usize = 64;

/// Most periods the physics catches up in one tick after the emulator fell behind.
pub(super) const MAX_CATCH_UP_STEPS: u32 = 25;

/// How long one frame write may wait for the port before it is dropped and counted.
pub(super) const WRITE_TIMEOUT: Duration = Duration::from_millis(2);

/// Flip one bit of one byte of an encoded frame (never producing a 0x00 delimiter).
pub(super) fn corrupt_one_bit(encoded: &mut [u8], salt: u64) {
    if encoded.is_empty() {
        return;
    }
    let i = (salt.wrapping_mul(7) as usize) % encoded.len();
    let mask = if encoded[i] == 0x01 { 0x02 } else { 0x01 };
    encoded[i] ^= mask;
}

/// Read what is available, waiting at most `wait`; a timeout is `Ok(0)`.
pub(super) fn read_some(
    port: &mut dyn SerialPort,
    buf: &mut [u8],
    wait: Duration,
) -> io::Result<usize> {
    port.set_timeout(wait.max(Duration::from_micros(100)))
        .map_err(io::Error::other)?;
    match port.read(buf) {
        Ok(0) => Err(io::Error::new(io::ErrorKind::UnexpectedEof, "end of file")),
        Ok(n) => Ok(n),
        Err(e)
            if matches!(
                e.kind(),
                io::ErrorKind::TimedOut | io::ErrorKind::Interrupted
            ) =>
        {
            Ok(0)
        }
        Err(e) => Err(e),
    }
}

/// Open `path` at `baudrate` and serve `plant` on it until `control` says stop; returns the
/// final counters. For live counters use [`Emulator::new`], [`Emulator::stats`],
/// [`Emulator::serve`].
pub fn serve_path(
    path: &str,
    baudrate: u32,
    plant: Box<dyn SimRobot>,
    options: EmulatorOptions,
    control: Arc<EmulatorControl>,
) -> Result<EmulatorStatsSnapshot, CoreError> {
    let mut emulator = Emulator::with_control(plant, options, control)?;
    let port = serialport::new(path, baudrate)
        .timeout(Duration::from_millis(1))
        .open()
        .map_err(|e| CoreError::Serial {
            port: path.to_string(),
            reason: e.to_string(),
        })?;
    emulator.serve(port)?;
    Ok(emulator.stats().snapshot())
}
