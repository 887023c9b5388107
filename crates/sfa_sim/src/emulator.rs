//! The device side of the serial pump protocol: a pump controller emulator.
//!
//! [`Emulator`] runs any [`Plant`] (in production the simulated robot, `SimPlant`) on its own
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

use serialport::SerialPort;
use sfa_core::error::{ConfigError, CoreError};
use sfa_core::plant::serial::write_all_within;
use sfa_core::plant::{device_flags, Plant, Sample, SimCommand, MAX_AXES, MAX_CHANNELS};
use sfa_proto::{
    DecodeError, ErrorCode, ErrorReply, Frame, FrameDecoder, HelloReply, Message, SampleFrame,
    MAX_WIRE_LEN, PROTOCOL_VERSION, WATCHDOG_MIN_MS,
};
use std::io;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Parameters of the emulated pump controller.
#[derive(Debug, Clone, PartialEq)]
pub struct EmulatorOptions {
    /// SAMPLE rate and physics step of the device (Hz).
    pub sample_rate_hz: u16,
    /// Device watchdog timeout at power-up (ms, >= 10); a host usually sets its own.
    pub watchdog_ms: u16,
    /// Largest |flow| a SET_FLOW may ask for (ml/s); also the SET_VOLUME slew limit.
    pub flow_max_ml_s: f64,
    /// Above this pressure (kPa) the device refuses to inflate and sets OVER_PRESSURE.
    pub pressure_max_kpa: f64,
    /// Volume counter range (ml) the pumps stay inside (VOLUME_LIMIT when a flow is blocked).
    pub volume_min_ml: f64,
    pub volume_max_ml: f64,
    /// Time constant of the SET_VOLUME position loop (s): flow = (target - volume) / tau.
    pub volume_target_tau_s: f64,
    /// Test aid: flip one bit in every n-th frame the device sends (0 = never).
    pub corrupt_every_n_frames: u32,
    /// SCHED_FIFO priority asked for the serving thread (0 = none), best effort. Pump firmware
    /// is hard real-time; an emulator sharing a machine with its host must not be the one that
    /// stalls. Default 70: below the host's loop (80) and its I/O thread (79).
    pub fifo_priority: i32,
}

impl Default for EmulatorOptions {
    fn default() -> Self {
        Self {
            sample_rate_hz: 250,
            watchdog_ms: 100,
            flow_max_ml_s: 5.0,
            pressure_max_kpa: 300.0,
            volume_min_ml: 0.0,
            volume_max_ml: 25.0,
            volume_target_tau_s: 0.1,
            corrupt_every_n_frames: 0,
            fifo_priority: 70,
        }
    }
}

impl EmulatorOptions {
    /// Check every field against the rule the wire format or the physics imposes.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(0..=99).contains(&self.fifo_priority) {
            return Err(ConfigError::new(
                "fifo_priority",
                "must be in 0..=99 (0: no real-time priority)",
            ));
        }
        let fits_i16 = |x: f64, scale: f64| (x * scale).abs() <= i16::MAX as f64;
        let fits_i32 = |x: f64| (x * 1e6).abs() <= i32::MAX as f64;
        if !(1..=2000).contains(&self.sample_rate_hz) {
            return Err(ConfigError::new("sample_rate_hz", "must be in 1..=2000"));
        }
        if self.watchdog_ms < WATCHDOG_MIN_MS {
            return Err(ConfigError::new("watchdog_ms", "must be >= 10"));
        }
        if !(self.flow_max_ml_s > 0.0 && fits_i16(self.flow_max_ml_s, 1e3)) {
            return Err(ConfigError::new("flow_max_ml_s", "must be in (0, 32.767]"));
        }
        if !(self.pressure_max_kpa > 0.0 && fits_i16(self.pressure_max_kpa, 10.0)) {
            return Err(ConfigError::new(
                "pressure_max_kpa",
                "must be in (0, 3276.7]",
            ));
        }
        if !(fits_i32(self.volume_min_ml)
            && fits_i32(self.volume_max_ml)
            && self.volume_min_ml < self.volume_max_ml)
        {
            return Err(ConfigError::new(
                "volume_min_ml",
                "must be below volume_max_ml, both within +-2147 ml",
            ));
        }
        if !(self.volume_target_tau_s > 0.0 && self.volume_target_tau_s.is_finite()) {
            return Err(ConfigError::new(
                "volume_target_tau_s",
                "must be > 0 and finite",
            ));
        }
        Ok(())
    }

    fn period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / f64::from(self.sample_rate_hz))
    }
}

/// Counters of a running emulator, readable from any thread while it serves.
#[derive(Debug, Default)]
pub struct EmulatorStats {
    /// Chunks that decoded into a frame (CRC and format fine).
    pub frames_ok: AtomicU64,
    /// Chunks that did not (bad CRC, framing, length, value); each got an ERROR reply.
    pub frames_bad: AtomicU64,
    /// Host frames accepted and applied (HELLO included).
    pub commands_applied: AtomicU64,
    /// Decoded host frames refused (wrong direction, channel count, range); ERROR replied.
    pub commands_refused: AtomicU64,
    /// Times the device watchdog fired.
    pub watchdog_trips: AtomicU64,
    /// SAMPLE frames sent (not counting those lost in a cable cut).
    pub samples_sent: AtomicU64,
    /// Frames deliberately corrupted (`corrupt_every_n_frames`).
    pub frames_corrupted: AtomicU64,
    /// Frames that could not be written in time (peer not reading, port gone).
    pub write_errors: AtomicU64,
    /// Reads that failed (not timeouts), e.g. no peer on a pseudo-terminal.
    pub read_errors: AtomicU64,
    /// Device periods without a SAMPLE because the emulator fell behind its clock (the
    /// physics still ran them, up to 25 at a time).
    pub skipped_periods: AtomicU64,
    /// Periods the physics did not run either (fell behind by more than 25 periods).
    pub lost_periods: AtomicU64,
    /// Device reboots done ([`EmulatorControl::reset`]).
    pub resets: AtomicU64,
    /// Bytes from the host lost in a cable cut ([`EmulatorControl::cut`]).
    pub cut_bytes_dropped: AtomicU64,
    /// Frames the device sent into a cut cable (lost; its sequence counter ran on).
    pub cut_frames_dropped: AtomicU64,
    /// SCHED_FIFO priority the serving thread got (0: none granted or asked).
    pub fifo_priority: AtomicU64,
}

/// A plain copy of [`EmulatorStats`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EmulatorStatsSnapshot {
    pub frames_ok: u64,
    pub frames_bad: u64,
    pub commands_applied: u64,
    pub commands_refused: u64,
    pub watchdog_trips: u64,
    pub samples_sent: u64,
    pub frames_corrupted: u64,
    pub write_errors: u64,
    pub read_errors: u64,
    pub skipped_periods: u64,
    pub lost_periods: u64,
    pub resets: u64,
    pub cut_bytes_dropped: u64,
    pub cut_frames_dropped: u64,
    pub fifo_priority: u64,
}

impl EmulatorStats {
    pub fn snapshot(&self) -> EmulatorStatsSnapshot {
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        EmulatorStatsSnapshot {
            frames_ok: get(&self.frames_ok),
            frames_bad: get(&self.frames_bad),
            commands_applied: get(&self.commands_applied),
            commands_refused: get(&self.commands_refused),
            watchdog_trips: get(&self.watchdog_trips),
            samples_sent: get(&self.samples_sent),
            frames_corrupted: get(&self.frames_corrupted),
            write_errors: get(&self.write_errors),
            read_errors: get(&self.read_errors),
            skipped_periods: get(&self.skipped_periods),
            lost_periods: get(&self.lost_periods),
            resets: get(&self.resets),
            cut_bytes_dropped: get(&self.cut_bytes_dropped),
            cut_frames_dropped: get(&self.cut_frames_dropped),
            fifo_priority: get(&self.fifo_priority),
        }
    }
}

fn bump(counter: &AtomicU64) {
    counter.fetch_add(1, Ordering::Relaxed);
}

/// Requests to a serving [`Emulator`] from any thread: stop serving, reboot the device, cut the
/// cable for a while. `serve` looks at them at every turn of its loop (at least once per device
/// period); the cut also at every read and every write, so it takes effect at once.
#[derive(Debug)]
pub struct EmulatorControl {
    stop: AtomicBool,
    reset: AtomicBool,
    /// End of the cable cut, ns since `epoch`; the cable is cut while now < this (0: never).
    cut_until_ns: AtomicU64,
    epoch: Instant,
}

impl Default for EmulatorControl {
    fn default() -> Self {
        Self::new()
    }
}

impl EmulatorControl {
    pub fn new() -> Self {
        Self {
            stop: AtomicBool::new(false),
            reset: AtomicBool::new(false),
            cut_until_ns: AtomicU64::new(0),
            epoch: Instant::now(),
        }
    }

    /// Ask `serve` to return (within one device period).
    pub fn stop(&self) {
        self.stop.store(true, Ordering::Release);
    }

    pub fn stop_requested(&self) -> bool {
        self.stop.load(Ordering::Acquire)
    }

    /// Ask for a device reboot, done by `serve` within one device period (see
    /// [`Emulator::serve`]); [`EmulatorStats::resets`] counts the reboots done. Requests made
    /// before `serve` gets to them merge into one reboot.
    pub fn reset(&self) {
        self.reset.store(true, Ordering::Release);
    }

    /// Take a pending reset request (true once per request).
    fn take_reset(&self) -> bool {
        self.reset.swap(false, Ordering::AcqRel)
    }

    /// Behave as if the cable were cut for `duration` from now: every byte the device receives
    /// is discarded and nothing it sends reaches the wire. The device does not know: its
    /// physics, its watchdog (an armed one trips) and its sequence counter run on. A request
    /// that overlaps a cut extends it, never shortens it.
    pub fn cut(&self, duration: Duration) {
        let until_ns = self
            .now_ns()
            .saturating_add(u64::try_from(duration.as_nanos()).unwrap_or(u64::MAX));
        self.cut_until_ns.fetch_max(until_ns, Ordering::AcqRel);
    }

    /// True while the cable is cut.
    pub fn cable_cut(&self) -> bool {
        self.now_ns() < self.cut_until_ns.load(Ordering::Acquire)
    }

    fn now_ns(&self) -> u64 {
        u64::try_from(self.epoch.elapsed().as_nanos()).unwrap_or(u64::MAX)
    }
}

/// What a channel's pump is doing.
#[derive(Debug, Clone, Copy, PartialEq)]
enum PumpMode {
    /// Constant flow (ml/s).
    Flow(f64),
    /// Move the volume counter to a target (ml).
    VolumeTarget(f64),
}

/// The lab around the emulated device, outside the protocol as a real bench is: what a test or
/// a user does to the simulated robot (clamp it, hang a load), faults injected into the pumps
/// (a stalled motor), and what the lab's reference force sensor and the pumps show. The
/// emulator is not real-time, so plain mutexes do.
#[derive(Debug)]
pub struct Bench {
    channels: usize,
    pending: Mutex<Vec<SimCommand>>,
    /// Pumps whose motor is stalled (entries past `channels` stay false).
    stalled: Mutex<[bool; MAX_CHANNELS]>,
    readings: Mutex<BenchReadings>,
}

/// What the bench shows after the latest device tick.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BenchReadings {
    /// Pumps of the robot (the meaningful entries of `pump_flow_ml_s`).
    pub channels: usize,
    /// The simulated force/torque sensor (N; NaN where the plant has none).
    pub force_true_n: [f64; MAX_AXES],
    /// The flow each pump is actually driven at (ml/s): zero unless the watchdog is armed,
    /// and zero for a stalled pump. Zero past `channels`.
    pub pump_flow_ml_s: [f64; MAX_CHANNELS],
}

impl BenchReadings {
    /// The flow of the robot's pumps (ml/s), one per channel.
    pub fn pump_flows_ml_s(&self) -> &[f64] {
        &self.pump_flow_ml_s[..self.channels.min(MAX_CHANNELS)]
    }
}

impl Bench {
    /// The bench of a robot with `channels` pumps.
    pub fn new(channels: usize) -> Self {
        Self {
            channels,
            pending: Mutex::new(Vec::new()),
            stalled: Mutex::new([false; MAX_CHANNELS]),
            readings: Mutex::new(BenchReadings {
                channels,
                ..BenchReadings::default()
            }),
        }
    }

    /// Queue an environment change; applied at the next device tick.
    pub fn send(&self, command: SimCommand) {
        lock(&self.pending).push(command);
    }

    /// Stall (`on`) or free the motor of pump `channel` (0-based), from the next device tick:
    /// while stalled that pump does not move (flow zero) and the device sets the STALL flag in
    /// its SAMPLEs. A device fault a host must react to, without touching any limit.
    pub fn stall(&self, channel: usize, on: bool) -> Result<(), ConfigError> {
        if channel >= self.channels {
            return Err(ConfigError::new(
                "channel",
                format!("must be in 0..{} (the robot's pumps)", self.channels),
            ));
        }
        lock(&self.stalled)[channel] = on;
        Ok(())
    }

    /// Which pumps are stalled now.
    pub fn stalled(&self) -> [bool; MAX_CHANNELS] {
        *lock(&self.stalled)
    }

    pub fn readings(&self) -> BenchReadings {
        *lock(&self.readings)
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// The device watchdog (`docs/protocol.md` section 8).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WatchdogState {
    /// Power-up and after a reset: no host armed it. It cannot trip, and SET_FLOW /
    /// SET_VOLUME are refused with NOT_ARMED.
    Unarmed,
    /// Armed by SET_WATCHDOG; `fed_at` is when the last accepted host frame arrived. Trips at
    /// `fed_at + watchdog_ms`.
    Armed { fed_at: Instant },
    /// Fired: pumps at zero, WATCHDOG flag in every SAMPLE, SET_FLOW / SET_VOLUME refused with
    /// WATCHDOG_TRIPPED. Only SET_WATCHDOG leaves this state.
    Tripped,
}

/// The pump controller's protocol state machine and physics step, without I/O.
pub struct Device {
    plant: Box<dyn Plant>,
    options: EmulatorOptions,
    stats: Arc<EmulatorStats>,
    bench: Arc<Bench>,
    channels: usize,
    modes: [PumpMode; MAX_CHANNELS],
    /// Plant volume at the last ZERO (ml): counter = plant volume - offset.
    volume_offset_ml: [f64; MAX_CHANNELS],
    /// Plant volume at the previous tick (ml), for the measured flow.
    last_volume_ml: [f64; MAX_CHANNELS],
    sample: Sample,
    /// Watchdog timeout in force: the power-up default until a SET_WATCHDOG.
    watchdog_ms: u16,
    watchdog: WatchdogState,
    /// SAMPLE streaming starts with the first HELLO.
    streaming: bool,
    /// Sequence number of the last host frame accepted.
    ack_seq: u8,
}

impl Device {
    pub fn new(mut plant: Box<dyn Plant>, options: EmulatorOptions) -> Result<Self, CoreError> {
        options.validate()?;
        let channels = plant.channels();
        if !(1..=MAX_CHANNELS).contains(&channels) {
            return Err(ConfigError::new("channels", "the plant must have 1..=12 channels").into());
        }
        let mut sample = Sample::default();
        plant.read(&mut sample);
        Ok(Self {
            plant,
            watchdog_ms: options.watchdog_ms,
            options,
            stats: Arc::new(EmulatorStats::default()),
            bench: Arc::new(Bench::new(channels)),
            channels,
            modes: [PumpMode::Flow(0.0); MAX_CHANNELS],
            volume_offset_ml: [0.0; MAX_CHANNELS],
            last_volume_ml: sample.volume_ml,
            sample,
            watchdog: WatchdogState::Unarmed,
            streaming: false,
            ack_seq: 0,
        })
    }

    pub fn stats(&self) -> Arc<EmulatorStats> {
        Arc::clone(&self.stats)
    }

    pub fn bench(&self) -> Arc<Bench> {
        Arc::clone(&self.bench)
    }

    /// The HELLO reply this device gives.
    pub fn hello_reply(&self) -> HelloReply {
        let o = &self.options;
        HelloReply {
            protocol_version: PROTOCOL_VERSION,
            channels: self.channels as u8,
            sample_rate_hz: o.sample_rate_hz,
            watchdog_ms: self.watchdog_ms,
            time_exp: sfa_proto::unit_exp::TIME,
            pressure_exp: sfa_proto::unit_exp::PRESSURE,
            volume_exp: sfa_proto::unit_exp::VOLUME,
            flow_exp: sfa_proto::unit_exp::FLOW,
            pressure_max_hpa: sfa_proto::kpa_to_hpa(o.pressure_max_kpa),
            volume_min_nl: sfa_proto::ml_to_nl(o.volume_min_ml),
            volume_max_nl: sfa_proto::ml_to_nl(o.volume_max_ml),
            flow_max_ul_s: sfa_proto::ml_s_to_ul_s(o.flow_max_ml_s),
        }
    }

    pub fn watchdog_state(&self) -> WatchdogState {
        self.watchdog
    }

    pub fn watchdog_tripped(&self) -> bool {
        self.watchdog == WatchdogState::Tripped
    }

    /// The watchdog timeout now in force (ms).
    pub fn watchdog_ms(&self) -> u16 {
        self.watchdog_ms
    }

    /// True while SAMPLEs stream (from a HELLO until a reset).
    pub fn streaming(&self) -> bool {
        self.streaming
    }

    fn counter_ml(&self, i: usize) -> f64 {
        self.sample.volume_ml[i] - self.volume_offset_ml[i]
    }

    fn stop_all(&mut self) {
        self.modes = [PumpMode::Flow(0.0); MAX_CHANNELS];
    }

    /// Simulate a reboot of the pump controller: what it held in memory is gone, the robot is
    /// not (it stays inflated, the pumps stay where they are). Afterwards, as at power-up:
    /// every pump at zero flow (volume targets cancelled), volume counters 0 at the current
    /// pump positions, watchdog unarmed with the power-up timeout, no SAMPLE until the next
    /// HELLO, `ack_seq` 0. (The emulator also restarts the device clock and the sequence
    /// counter of what the device sends: [`EmulatorControl::reset`].)
    pub fn reset(&mut self) {
        self.stop_all();
        self.volume_offset_ml = self.sample.volume_ml;
        self.watchdog = WatchdogState::Unarmed;
        self.watchdog_ms = self.options.watchdog_ms;
        self.streaming = false;
        self.ack_seq = 0;
        bump(&self.stats.resets);
    }

    /// Handle one decoder result at time `now`; returns the reply to send, if any.
    pub fn on_frame(
        &mut self,
        result: Result<Frame, DecodeError>,
        now: Instant,
    ) -> Option<Message> {
        let frame = match result {
            Ok(frame) => frame,
            Err(e) => {
                bump(&self.stats.frames_bad);
                return Some(Message::Error(e.to_reply()));
            }
        };
        bump(&self.stats.frames_ok);
        match self.apply(&frame, now) {
            Ok(reply) => {
                bump(&self.stats.commands_applied);
                self.ack_seq = frame.seq;
                self.feed_watchdog(now);
                reply
            }
            Err(code) => {
                bump(&self.stats.commands_refused);
                Some(Message::Error(ErrorReply {
                    code,
                    offending_seq: frame.seq,
                    offending_type: frame.message.frame_type(),
                }))
            }
        }
    }

    /// An accepted host frame restarts an armed watchdog; it never arms nor clears a trip.
    fn feed_watchdog(&mut self, now: Instant) {
        if let WatchdogState::Armed { .. } = self.watchdog {
            self.watchdog = WatchdogState::Armed { fed_at: now };
        }
    }

    /// Whether the pumps may be commanded (SET_FLOW / SET_VOLUME): only while armed. Asked
    /// after the frame's own fields passed their checks, so a bad value is BAD_VALUE whatever
    /// the watchdog does.
    fn may_command_pumps(&self) -> Result<(), ErrorCode> {
        match self.watchdog {
            WatchdogState::Armed { .. } => Ok(()),
            WatchdogState::Unarmed => Err(ErrorCode::NotArmed),
            WatchdogState::Tripped => Err(ErrorCode::WatchdogTripped),
        }
    }

    /// Set the timeout and arm (or re-arm after a trip) from `now`.
    fn arm_watchdog(&mut self, timeout_ms: u16, now: Instant) {
        self.watchdog_ms = timeout_ms;
        self.watchdog = WatchdogState::Armed { fed_at: now };
    }

    /// Apply an accepted host frame received at `now`, or say why it is refused.
    fn apply(&mut self, frame: &Frame, now: Instant) -> Result<Option<Message>, ErrorCode> {
        let n = self.channels;
        match frame.message {
            Message::Hello => {
                self.streaming = true;
                return Ok(Some(Message::HelloReply(self.hello_reply())));
            }
            Message::SetFlow { flow_ul_s } => {
                let limit = sfa_proto::ml_s_to_ul_s(self.options.flow_max_ml_s);
                let values = flow_ul_s.as_slice();
                if values.len() != n || values.iter().any(|q| q.unsigned_abs() > limit as u16) {
                    return Err(ErrorCode::BadValue);
                }
                self.may_command_pumps()?;
                for (mode, &q) in self.modes.iter_mut().zip(values) {
                    *mode = PumpMode::Flow(sfa_proto::ul_s_to_ml_s(q));
                }
            }
            Message::SetVolume { volume_nl } => {
                let lo = sfa_proto::ml_to_nl(self.options.volume_min_ml);
                let hi = sfa_proto::ml_to_nl(self.options.volume_max_ml);
                let values = volume_nl.as_slice();
                if values.len() != n || values.iter().any(|v| !(lo..=hi).contains(v)) {
                    return Err(ErrorCode::BadValue);
                }
                self.may_command_pumps()?;
                for (mode, &v) in self.modes.iter_mut().zip(values) {
                    *mode = PumpMode::VolumeTarget(sfa_proto::nl_to_ml(v));
                }
            }
            Message::Stop => self.stop_all(),
            Message::Zero => {
                for i in 0..n {
                    self.volume_offset_ml[i] = self.sample.volume_ml[i];
                    if let PumpMode::VolumeTarget(_) = self.modes[i] {
                        self.modes[i] = PumpMode::Flow(0.0);
                    }
                }
            }
            Message::SetWatchdog { timeout_ms } => self.arm_watchdog(timeout_ms, now),
            Message::HelloReply(_) | Message::Sample(_) | Message::Error(_) => {
                return Err(ErrorCode::UnknownType)
            }
        }
        Ok(None)
    }

    /// Fire the watchdog if it is armed and the host has been quiet for the timeout: all pumps
    /// to zero flow, volume targets cancelled. Returns true if it fired (once per trip).
    pub fn check_watchdog(&mut self, now: Instant) -> bool {
        match self.watchdog_deadline() {
            Some(deadline) if now >= deadline => {
                self.watchdog = WatchdogState::Tripped;
                self.stop_all();
                bump(&self.stats.watchdog_trips);
                true
            }
            _ => false,
        }
    }

    /// When the watchdog would fire if nothing arrives (None while unarmed or tripped).
    pub fn watchdog_deadline(&self) -> Option<Instant> {
        match self.watchdog {
            WatchdogState::Armed { fed_at } => {
                Some(fed_at + Duration::from_millis(u64::from(self.watchdog_ms)))
            }
            WatchdogState::Unarmed | WatchdogState::Tripped => None,
        }
    }

    /// The flow each pump gets this period after modes, the watchdog, stalls and limits; and
    /// the status flags those produced.
    fn flows_this_period(&self, stalled: &[bool; MAX_CHANNELS]) -> ([f64; MAX_CHANNELS], u16) {
        let o = &self.options;
        let mut flows = [0.0; MAX_CHANNELS];
        let mut flags = 0u32;
        let over_pressure = self.sample.pressure_kpa[..self.channels]
            .iter()
            .any(|&p| p > o.pressure_max_kpa);
        for (i, flow) in flows.iter_mut().enumerate().take(self.channels) {
            let v = self.counter_ml(i);
            let mut q = match self.modes[i] {
                PumpMode::Flow(q) => q,
                PumpMode::VolumeTarget(t) => {
                    ((t - v) / o.volume_target_tau_s).clamp(-o.flow_max_ml_s, o.flow_max_ml_s)
                }
            };
            if !matches!(self.watchdog, WatchdogState::Armed { .. }) {
                q = 0.0; // already zero by the modes (module invariant); kept explicit
            }
            if stalled[i] {
                q = 0.0; // the motor does not turn, whatever it is told
                flags |= device_flags::STALL;
            }
            if (q > 0.0 && v >= o.volume_max_ml) || (q < 0.0 && v <= o.volume_min_ml) {
                q = 0.0;
                flags |= device_flags::VOLUME_LIMIT;
            }
            if q > 0.0 && over_pressure {
                q = 0.0;
            }
            *flow = q;
        }
        if over_pressure {
            flags |= device_flags::OVER_PRESSURE;
        }
        if self.watchdog_tripped() {
            flags |= device_flags::WATCHDOG;
        }
        (flows, flags as u16)
    }

    /// One device tick: run the pumps for `steps` periods of `period_s` (more than one when
    /// the emulator fell behind its clock: the physics keeps wall time, only SAMPLEs are
    /// skipped), measure, and return the SAMPLE to stream (None before the first HELLO).
    pub fn tick(&mut self, period_s: f64, steps: u32, device_time_us: u32) -> Option<SampleFrame> {
        for command in lock(&self.bench.pending).drain(..) {
            self.plant.sim_command(&command);
        }
        let stalled = self.bench.stalled();
        let mut flags = 0u16;
        let mut flows = [0.0; MAX_CHANNELS];
        for _ in 0..steps.max(1) {
            let step_flags;
            (flows, step_flags) = self.flows_this_period(&stalled);
            self.plant.write(&flows[..self.channels], period_s);
            self.plant.read(&mut self.sample);
            flags |= step_flags;
        }
        *lock(&self.bench.readings) = BenchReadings {
            channels: self.channels,
            force_true_n: self.sample.force_true_n,
            pump_flow_ml_s: flows,
        };
        let elapsed_s = period_s * f64::from(steps.max(1));
        let mut s = SampleFrame {
            device_time_us,
            flags: flags | (self.sample.device_flags & 0xFFFF) as u16,
            ack_seq: self.ack_seq,
            channels: self.channels as u8,
            pressure_hpa: [0; MAX_CHANNELS],
            volume_nl: [0; MAX_CHANNELS],
            flow_ul_s: [0; MAX_CHANNELS],
        };
        for i in 0..self.channels {
            let measured_flow_ml_s =
                (self.sample.volume_ml[i] - self.last_volume_ml[i]) / elapsed_s;
            s.pressure_hpa[i] = sfa_proto::kpa_to_hpa(self.sample.pressure_kpa[i]);
            s.volume_nl[i] = sfa_proto::ml_to_nl(self.counter_ml(i));
            s.flow_ul_s[i] = sfa_proto::ml_s_to_ul_s(measured_flow_ml_s);
        }
        self.last_volume_ml = self.sample.volume_ml;
        self.streaming.then_some(s)
    }

    pub fn into_plant(self) -> Box<dyn Plant> {
        self.plant
    }
}

/// The pump controller emulator: a [`Device`] served over a serial port on its own clock.
pub struct Emulator {
    device: Device,
    control: Arc<EmulatorControl>,
    tx_seq: u8,
    frames_sent: u64,
}

/// The device's clock: when it started serving or last rebooted (device time 0) and the
/// next period on its grid.
struct DeviceClock {
    start: Instant,
    next_tick: Instant,
    period: Duration,
}

impl DeviceClock {
    fn start_at(now: Instant, period: Duration) -> Self {
        Self {
            start: now,
            next_tick: now + period,
            period,
        }
    }

    /// Device time at `now`, microseconds, wrapping at 2^32 as on the wire.
    fn device_time_us(&self, now: Instant) -> u32 {
        now.duration_since(self.start).as_micros() as u32
    }
}

impl Emulator {
    /// Check the options and the plant's channel count (1..=12).
    pub fn new(plant: Box<dyn Plant>, options: EmulatorOptions) -> Result<Self, CoreError> {
        Self::with_control(plant, options, Arc::new(EmulatorControl::new()))
    }

    /// As [`Emulator::new`], driven by an existing `control` (e.g. one made before the
    /// emulator, to stop it from another thread).
    pub fn with_control(
        plant: Box<dyn Plant>,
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

    pub fn into_plant(self) -> Box<dyn Plant> {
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
                self.receive_waiting(port.as_mut(), &mut decoder, &mut rx);
            }
            self.device.check_watchdog(Instant::now());
            if now >= clock.next_tick {
                self.tick_due(port.as_mut(), &mut clock, now);
                continue;
            }
            let wake = self
                .device
                .watchdog_deadline()
                .map_or(clock.next_tick, |w| w.min(clock.next_tick));
            let wait = wake.saturating_duration_since(now);
            match read_some(port.as_mut(), &mut rx, wait) {
                Ok(n) => self.receive(port.as_mut(), &mut decoder, &rx[..n]),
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
    fn ask_for_realtime(&self) {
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
    fn reboot(&mut self, clock: &mut DeviceClock, decoder: &mut FrameDecoder, now: Instant) {
        self.device.reset();
        self.tx_seq = 0;
        *clock = DeviceClock::start_at(now, clock.period);
        decoder.reset();
    }

    /// Every byte already waiting in the port (bounded: a host cannot keep it reading).
    fn receive_waiting(
        &mut self,
        port: &mut dyn SerialPort,
        decoder: &mut FrameDecoder,
        rx: &mut [u8],
    ) {
        for _ in 0..MAX_WAITING_READS {
            match read_some(port, rx, Duration::ZERO) {
                Ok(n) if n > 0 => self.receive(port, decoder, &rx[..n]),
                _ => return,
            }
        }
    }

    /// Bytes read from the port: decoded and answered, unless the cable is cut.
    fn receive(&mut self, port: &mut dyn SerialPort, decoder: &mut FrameDecoder, bytes: &[u8]) {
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
                if let Some(reply) = self.device.on_frame(result, Instant::now()) {
                    self.send(port, reply);
                }
            }
        }
    }

    /// Run the tick that is due at `now` (with the physics of any periods missed since
    /// `clock.next_tick`: the emulator is not real-time), send its SAMPLE, and move the clock
    /// to the next deadline on its grid. Missed periods are counted; their SAMPLEs are not
    /// sent late in a burst.
    fn tick_due(&mut self, port: &mut dyn SerialPort, clock: &mut DeviceClock, now: Instant) {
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
    }

    /// Encode and write one frame (corrupting it if the option says so). Errors are counted.
    /// Returns false when the frame went into a cut cable (it still took a sequence number:
    /// the device does not know the cable is cut).
    fn send(&mut self, port: &mut dyn SerialPort, message: Message) -> bool {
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

/// Most reads of already-waiting bytes before the watchdog is judged (512 bytes each: far
/// more than a watchdog timeout of host frames).
const MAX_WAITING_READS: usize = 64;

/// Most periods the physics catches up in one tick after the emulator fell behind.
const MAX_CATCH_UP_STEPS: u32 = 25;

/// How long one frame write may wait for the port before it is dropped and counted.
const WRITE_TIMEOUT: Duration = Duration::from_millis(2);

/// Flip one bit of one byte of an encoded frame (never producing a 0x00 delimiter).
fn corrupt_one_bit(encoded: &mut [u8], salt: u64) {
    if encoded.is_empty() {
        return;
    }
    let i = (salt.wrapping_mul(7) as usize) % encoded.len();
    let mask = if encoded[i] == 0x01 { 0x02 } else { 0x01 };
    encoded[i] ^= mask;
}

/// Read what is available, waiting at most `wait`; a timeout is `Ok(0)`.
fn read_some(port: &mut dyn SerialPort, buf: &mut [u8], wait: Duration) -> io::Result<usize> {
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
    plant: Box<dyn Plant>,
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

/// Shared by the tests of this module and of `serial`: a tiny plant, a pty link, a raw host.
/// Test rigs shared by this crate's tests and the serial-link tests (`tests/serial_link.rs`):
/// a linear test plant with a probe, pseudo-terminal pairs, a raw protocol host, polling waits.
/// Not used by the product.
pub mod testing {
    use super::*;
    use serialport::TTYPort;
    use sfa_core::plant::Sample;
    use std::sync::Mutex;
    use std::thread::JoinHandle;

    /// Pty tests take this lock so their real-time bounds are not skewed by each other.
    pub static PTY_LOCK: Mutex<()> = Mutex::new(());

    pub fn pty_lock() -> std::sync::MutexGuard<'static, ()> {
        PTY_LOCK.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Stiffness of the test plant (kPa/ml), close to the paper's K_V diagonal.
    pub const K_KPA_PER_ML: f64 = 44.0;
    /// Volume the test plant starts at (ml).
    pub const V0_ML: f64 = 1.0;

    /// What the test plant was last told and where it is, readable from the test thread.
    #[derive(Debug, Default)]
    pub struct Probe {
        flow_bits: [AtomicU64; MAX_CHANNELS],
        volume_bits: [AtomicU64; MAX_CHANNELS],
        pub writes: AtomicU64,
    }

    impl Probe {
        pub fn flow_ml_s(&self, i: usize) -> f64 {
            f64::from_bits(self.flow_bits[i].load(Ordering::Acquire))
        }
        pub fn volume_ml(&self, i: usize) -> f64 {
            f64::from_bits(self.volume_bits[i].load(Ordering::Acquire))
        }
    }

    /// pressure = 44 kPa/ml * volume; pumps integrate flow exactly.
    pub struct TestPlant {
        channels: usize,
        volume_ml: [f64; MAX_CHANNELS],
        probe: Arc<Probe>,
    }

    pub fn test_plant(channels: usize) -> (Box<dyn Plant>, Arc<Probe>) {
        let probe = Arc::new(Probe::default());
        for i in 0..MAX_CHANNELS {
            probe.volume_bits[i].store(V0_ML.to_bits(), Ordering::Release);
        }
        let plant = TestPlant {
            channels,
            volume_ml: [V0_ML; MAX_CHANNELS],
            probe: Arc::clone(&probe),
        };
        (Box::new(plant), probe)
    }

    impl Plant for TestPlant {
        fn channels(&self) -> usize {
            self.channels
        }
        fn axes(&self) -> usize {
            0
        }
        fn read(&mut self, out: &mut Sample) {
            for i in 0..self.channels {
                out.volume_ml[i] = self.volume_ml[i];
                out.pressure_kpa[i] = K_KPA_PER_ML * self.volume_ml[i];
            }
            out.fresh = true;
        }
        fn write(&mut self, flow_cmd_ml_s: &[f64], period_s: f64) {
            for (i, &q) in flow_cmd_ml_s.iter().enumerate().take(self.channels) {
                self.volume_ml[i] += q * period_s;
                self.probe.flow_bits[i].store(q.to_bits(), Ordering::Release);
                self.probe.volume_bits[i].store(self.volume_ml[i].to_bits(), Ordering::Release);
            }
            self.probe.writes.fetch_add(1, Ordering::Release);
        }
    }

    /// Poll `cond` every millisecond until it holds (returns the time it took) or `limit`
    /// passes (None).
    pub fn wait_until(limit: Duration, mut cond: impl FnMut() -> bool) -> Option<Duration> {
        let t0 = Instant::now();
        loop {
            if cond() {
                return Some(t0.elapsed());
            }
            if t0.elapsed() > limit {
                return None;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// A pseudo-terminal pair. The emulator serves `master`; hosts open `path` (the slave
    /// device). `slave` keeps the slave side open (and is a third handle to inject bytes
    /// into the host -> device direction).
    pub struct Pty {
        pub master: TTYPort,
        pub slave: TTYPort,
        pub path: String,
    }

    pub fn pty() -> Pty {
        let (master, slave) = TTYPort::pair().expect("pseudo-terminal pair");
        let path = slave.name().expect("slave has a path");
        Pty {
            master,
            slave,
            path,
        }
    }

    /// An emulator running on its own thread.
    pub struct RunningEmulator {
        /// Stop, reset, cut.
        pub control: Arc<EmulatorControl>,
        pub stats: Arc<EmulatorStats>,
        pub bench: Arc<Bench>,
        thread: Option<JoinHandle<Emulator>>,
    }

    impl RunningEmulator {
        pub fn start(plant: Box<dyn Plant>, options: EmulatorOptions, port: TTYPort) -> Self {
            let mut emulator = Emulator::new(plant, options).expect("valid emulator");
            let (control, stats, bench) = (emulator.control(), emulator.stats(), emulator.bench());
            let thread = std::thread::Builder::new()
                .name("test-emulator".into())
                .spawn(move || {
                    emulator.serve(Box::new(port)).expect("serve");
                    emulator
                })
                .expect("spawn emulator");
            Self {
                control,
                stats,
                bench,
                thread: Some(thread),
            }
        }

        /// Stop serving and wait for the thread; the port is closed when this returns.
        pub fn stop(&mut self) -> Option<Emulator> {
            self.control.stop();
            self.thread
                .take()
                .map(|t| t.join().expect("emulator thread"))
        }
    }

    impl Drop for RunningEmulator {
        fn drop(&mut self) {
            self.stop();
        }
    }

    /// A host written directly against the protocol module, as a third-party client would be.
    pub struct RawHost {
        pub port: Box<dyn SerialPort>,
        decoder: FrameDecoder,
        seq: u8,
    }

    impl RawHost {
        pub fn open(path: &str) -> Self {
            let port = serialport::new(path, 115_200)
                .timeout(Duration::from_millis(2))
                .open()
                .expect("open pty slave");
            Self {
                port,
                decoder: FrameDecoder::new(),
                seq: 0,
            }
        }

        /// Send a message; returns its sequence number.
        pub fn send(&mut self, message: Message) -> u8 {
            let seq = self.seq;
            self.seq = self.seq.wrapping_add(1);
            let mut buf = [0u8; MAX_WIRE_LEN];
            let n = sfa_proto::encode(&Frame::new(seq, message), &mut buf).expect("encode");
            self.port.write_all(&buf[..n]).expect("write");
            seq
        }

        pub fn send_raw(&mut self, bytes: &[u8]) {
            self.port.write_all(bytes).expect("write");
        }

        /// Read frames until `pred` accepts one or `limit` passes.
        pub fn recv_until(
            &mut self,
            limit: Duration,
            mut pred: impl FnMut(&Frame) -> bool,
        ) -> Option<Frame> {
            let t0 = Instant::now();
            let mut buf = [0u8; 256];
            while t0.elapsed() < limit {
                let n = match self.port.read(&mut buf) {
                    Ok(n) => n,
                    Err(e) if e.kind() == io::ErrorKind::TimedOut => 0,
                    Err(e) => panic!("read: {e}"),
                };
                for &b in &buf[..n] {
                    if let Some(Ok(frame)) = self.decoder.push(b) {
                        if pred(&frame) {
                            return Some(frame);
                        }
                    }
                }
            }
            None
        }

        /// Every frame that arrives within `limit`, with its arrival time.
        pub fn recv_all(&mut self, limit: Duration) -> Vec<(Instant, Frame)> {
            let mut frames = Vec::new();
            self.recv_until(limit, |f| {
                frames.push((Instant::now(), *f));
                false
            });
            frames
        }

        pub fn recv_sample(&mut self, limit: Duration) -> Option<SampleFrame> {
            match self
                .recv_until(limit, |f| matches!(f.message, Message::Sample(_)))?
                .message
            {
                Message::Sample(s) => Some(s),
                _ => None,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::testing::*;
    use super::*;
    use sfa_proto::{frame_type, PerChannel};

    fn flows(values: &[i16]) -> Message {
        Message::SetFlow {
            flow_ul_s: PerChannel::from_slice(values).unwrap(),
        }
    }

    fn device(channels: usize) -> (Device, Arc<Probe>) {
        let (plant, probe) = test_plant(channels);
        (
            Device::new(plant, EmulatorOptions::default()).unwrap(),
            probe,
        )
    }

    /// Say HELLO (seq 0) and arm the watchdog (seq 1) at `now`, as a host's handshake does.
    fn arm(d: &mut Device, timeout_ms: u16, now: Instant) {
        assert!(matches!(
            d.on_frame(Ok(Frame::new(0, Message::Hello)), now),
            Some(Message::HelloReply(_))
        ));
        assert!(d
            .on_frame(Ok(Frame::new(1, Message::SetWatchdog { timeout_ms })), now)
            .is_none());
    }

    /// The code of an ERROR reply (panics on anything else).
    fn refused(reply: Option<Message>) -> ErrorCode {
        match reply {
            Some(Message::Error(e)) => e.code,
            other => panic!("expected an ERROR reply, got {other:?}"),
        }
    }

    fn watchdog_flag(s: &SampleFrame) -> bool {
        u32::from(s.flags) & device_flags::WATCHDOG != 0
    }

    // ---- Device: protocol logic without a port ----

    #[test]
    fn options_are_validated() {
        let bad = |f: fn(&mut EmulatorOptions)| {
            let mut o = EmulatorOptions::default();
            f(&mut o);
            o.validate().unwrap_err().field
        };
        assert_eq!(bad(|o| o.sample_rate_hz = 0), "sample_rate_hz");
        assert_eq!(bad(|o| o.watchdog_ms = 5), "watchdog_ms");
        assert_eq!(bad(|o| o.flow_max_ml_s = 40.0), "flow_max_ml_s");
        assert_eq!(bad(|o| o.pressure_max_kpa = f64::NAN), "pressure_max_kpa");
        assert_eq!(bad(|o| o.volume_max_ml = -1.0), "volume_min_ml");
        assert_eq!(bad(|o| o.volume_target_tau_s = 0.0), "volume_target_tau_s");
        let (plant, _) = test_plant(0);
        assert!(Emulator::new(plant, EmulatorOptions::default()).is_err());
    }

    #[test]
    fn no_samples_before_hello_then_one_per_tick() {
        let (mut d, _) = device(3);
        assert!(d.tick(0.004, 1, 0).is_none());
        let now = Instant::now();
        let reply = d.on_frame(Ok(Frame::new(5, Message::Hello)), now);
        assert!(
            matches!(reply, Some(Message::HelloReply(h)) if h.channels == 3 && h.has_standard_units())
        );
        let s = d.tick(0.004, 1, 4000).expect("streaming");
        assert_eq!(s.ack_seq, 5);
        assert_eq!(s.channels, 3);
        assert_eq!(
            s.pressure_hpa[0],
            sfa_proto::kpa_to_hpa(K_KPA_PER_ML * V0_ML)
        );
        assert_eq!(s.volume_nl[0], sfa_proto::ml_to_nl(V0_ML));
    }

    #[test]
    fn set_flow_integrates_and_is_reported_as_measured_flow() {
        let (mut d, probe) = device(2);
        let now = Instant::now();
        arm(&mut d, 100, now);
        d.on_frame(Ok(Frame::new(2, flows(&[1000, -500]))), now);
        let mut last = None;
        for k in 0..250 {
            last = d.tick(0.004, 1, k * 4000);
        }
        let s = last.unwrap();
        assert!((probe.volume_ml(0) - (V0_ML + 1.0)).abs() < 1e-9);
        assert!((probe.volume_ml(1) - (V0_ML - 0.5)).abs() < 1e-9);
        assert_eq!(s.flow_ul_s[0], 1000);
        assert_eq!(s.flow_ul_s[1], -500);
        assert_eq!(s.ack_seq, 2);
        // a late tick catches the physics up and still reports the true flow
        let s = d.tick(0.004, 5, 0).unwrap();
        assert!((probe.volume_ml(0) - (V0_ML + 1.0 + 0.02)).abs() < 1e-9);
        assert_eq!(s.flow_ul_s[0], 1000);
    }

    #[test]
    fn refuses_wrong_channel_count_and_out_of_range_values() {
        // (unarmed: the field checks come before the watchdog state)
        let (mut d, _) = device(3);
        let now = Instant::now();
        assert_eq!(
            refused(d.on_frame(Ok(Frame::new(1, flows(&[1, 2]))), now)),
            ErrorCode::BadValue
        );
        assert_eq!(
            refused(d.on_frame(Ok(Frame::new(2, flows(&[1, 2, 5001]))), now)),
            ErrorCode::BadValue
        );
        let vol = Message::SetVolume {
            volume_nl: PerChannel::from_slice(&[1, 2, 30_000_000]).unwrap(),
        };
        assert_eq!(
            refused(d.on_frame(Ok(Frame::new(3, vol)), now)),
            ErrorCode::BadValue
        );
        let wrong_way = Message::Error(ErrorReply {
            code: ErrorCode::BadCrc,
            offending_seq: 0,
            offending_type: 0,
        });
        assert_eq!(
            refused(d.on_frame(Ok(Frame::new(4, wrong_way)), now)),
            ErrorCode::UnknownType
        );
        assert_eq!(
            refused(d.on_frame(Err(DecodeError::Cobs), now)),
            ErrorCode::BadFraming
        );
        let st = d.stats().snapshot();
        assert_eq!(
            (
                st.frames_ok,
                st.frames_bad,
                st.commands_refused,
                st.commands_applied
            ),
            (4, 1, 4, 0)
        );
        // a refused frame does not arm or feed the watchdog
        assert!(d.watchdog_deadline().is_none());
    }

    #[test]
    fn power_up_is_unarmed_and_pump_commands_are_refused_with_not_armed() {
        let (mut d, probe) = device(1);
        let t0 = Instant::now();
        assert_eq!(d.watchdog_state(), WatchdogState::Unarmed);
        assert_eq!(d.watchdog_ms(), EmulatorOptions::default().watchdog_ms);
        d.on_frame(Ok(Frame::new(7, Message::Hello)), t0);
        // HELLO, STOP and ZERO are accepted (acknowledged) without arming
        for (seq, m) in [(8, Message::Stop), (9, Message::Zero), (10, Message::Hello)] {
            assert!(!matches!(
                d.on_frame(Ok(Frame::new(seq, m)), t0),
                Some(Message::Error(_))
            ));
        }
        let reply = d.on_frame(Ok(Frame::new(11, flows(&[1000]))), t0);
        assert_eq!(
            reply,
            Some(Message::Error(ErrorReply {
                code: ErrorCode::NotArmed,
                offending_seq: 11,
                offending_type: frame_type::SET_FLOW
            }))
        );
        let target = Message::SetVolume {
            volume_nl: PerChannel::from_slice(&[2_000_000]).unwrap(),
        };
        assert_eq!(
            refused(d.on_frame(Ok(Frame::new(12, target)), t0)),
            ErrorCode::NotArmed
        );
        // a bad value is still a bad value: the field checks come first
        assert_eq!(
            refused(d.on_frame(Ok(Frame::new(13, flows(&[9999]))), t0)),
            ErrorCode::BadValue
        );
        let s = d.tick(0.004, 1, 0).unwrap();
        assert_eq!(s.ack_seq, 10, "refused frames are not acknowledged");
        assert_eq!(probe.flow_ml_s(0), 0.0);
        assert!(!watchdog_flag(&s));
        // unarmed, it never trips, however long the host is silent
        assert!(!d.check_watchdog(t0 + Duration::from_secs(3600)));
        assert!(d.watchdog_deadline().is_none());
        assert_eq!(d.stats().snapshot().watchdog_trips, 0);
    }

    #[test]
    fn set_watchdog_arms_from_its_frame_and_accepted_frames_feed_it() {
        let ms = Duration::from_millis;
        let (mut d, _) = device(1);
        let t0 = Instant::now();
        arm(&mut d, 20, t0);
        assert_eq!(d.watchdog_state(), WatchdogState::Armed { fed_at: t0 });
        assert_eq!(d.watchdog_deadline(), Some(t0 + ms(20)));
        assert_eq!(d.hello_reply().watchdog_ms, 20, "the timeout now in force");
        // an accepted frame (any type) feeds it ...
        d.on_frame(Ok(Frame::new(2, Message::Stop)), t0 + ms(15));
        assert!(!d.check_watchdog(t0 + ms(34)));
        // ... a refused one does not
        let refused_at = t0 + ms(30);
        assert_eq!(
            refused(d.on_frame(Ok(Frame::new(3, flows(&[9999]))), refused_at)),
            ErrorCode::BadValue
        );
        assert_eq!(d.watchdog_deadline(), Some(t0 + ms(35)));
        assert!(d.check_watchdog(t0 + ms(35)), "trips 20 ms after the STOP");
        assert!(d.watchdog_tripped());
        assert!(!d.check_watchdog(t0 + ms(100)), "fires once per trip");
        assert_eq!(d.stats().snapshot().watchdog_trips, 1);
    }

    #[test]
    fn a_tripped_watchdog_stays_tripped_until_set_watchdog_re_arms() {
        let ms = Duration::from_millis;
        let (mut d, probe) = device(1);
        let t0 = Instant::now();
        arm(&mut d, 20, t0);
        let target = Message::SetVolume {
            volume_nl: PerChannel::from_slice(&[3_000_000]).unwrap(),
        };
        d.on_frame(Ok(Frame::new(2, target)), t0);
        d.tick(0.004, 1, 0);
        assert!(probe.flow_ml_s(0) > 0.0, "moving to the volume target");
        assert!(d.check_watchdog(t0 + ms(20)));
        let s = d.tick(0.004, 1, 0).unwrap();
        assert_eq!(probe.flow_ml_s(0), 0.0);
        assert!(watchdog_flag(&s));
        // HELLO, STOP and ZERO are accepted but do not clear it
        let mut t = t0 + ms(30);
        for (seq, m) in [(3, Message::Hello), (4, Message::Stop), (5, Message::Zero)] {
            assert!(!matches!(
                d.on_frame(Ok(Frame::new(seq, m)), t),
                Some(Message::Error(_))
            ));
            let s = d.tick(0.004, 1, 0).unwrap();
            assert_eq!(s.ack_seq, seq);
            assert!(watchdog_flag(&s), "still tripped after {m:?}");
            t += ms(5);
        }
        // pump commands are refused and not acknowledged
        assert_eq!(
            refused(d.on_frame(Ok(Frame::new(6, flows(&[1000]))), t)),
            ErrorCode::WatchdogTripped
        );
        assert_eq!(
            refused(d.on_frame(Ok(Frame::new(7, target)), t)),
            ErrorCode::WatchdogTripped
        );
        for _ in 0..25 {
            let s = d.tick(0.004, 1, 0).unwrap();
            assert!(watchdog_flag(&s));
            assert_eq!(s.ack_seq, 5);
            assert_eq!(probe.flow_ml_s(0), 0.0);
        }
        assert_eq!(d.watchdog_state(), WatchdogState::Tripped);
        // SET_WATCHDOG re-arms and clears the flag; the pumps stay at zero (the volume target
        // was cancelled by the trip) until a new command
        d.on_frame(
            Ok(Frame::new(8, Message::SetWatchdog { timeout_ms: 50 })),
            t,
        );
        assert_eq!(d.watchdog_state(), WatchdogState::Armed { fed_at: t });
        let s = d.tick(0.004, 1, 0).unwrap();
        assert!(!watchdog_flag(&s));
        assert_eq!(s.ack_seq, 8);
        assert_eq!(probe.flow_ml_s(0), 0.0);
        d.on_frame(Ok(Frame::new(9, flows(&[1000]))), t);
        d.tick(0.004, 1, 0);
        assert_eq!(probe.flow_ml_s(0), 1.0);
        // and it trips again on the new timeout
        assert!(!d.check_watchdog(t + ms(49)));
        assert!(d.check_watchdog(t + ms(50)));
        assert_eq!(d.stats().snapshot().watchdog_trips, 2);
    }

    #[test]
    fn volume_limits_and_over_pressure_block_flows() {
        let (plant, probe) = test_plant(1);
        let options = EmulatorOptions {
            volume_max_ml: 1.1,
            pressure_max_kpa: 1000.0,
            ..EmulatorOptions::default()
        };
        let mut d = Device::new(plant, options).unwrap();
        let t0 = Instant::now();
        arm(&mut d, 100, t0);
        d.on_frame(Ok(Frame::new(2, flows(&[5000]))), t0);
        let mut flags = 0;
        for _ in 0..20 {
            flags = d.tick(0.004, 1, 0).unwrap().flags;
        }
        assert!(probe.volume_ml(0) <= 1.1 + 5.0 * 0.004 + 1e-9);
        assert_ne!(u32::from(flags) & device_flags::VOLUME_LIMIT, 0);
        assert_eq!(probe.flow_ml_s(0), 0.0);
        // deflating is allowed
        d.on_frame(Ok(Frame::new(3, flows(&[-1000]))), t0);
        d.tick(0.004, 1, 0);
        assert_eq!(probe.flow_ml_s(0), -1.0);

        let (plant, probe) = test_plant(1);
        let options = EmulatorOptions {
            pressure_max_kpa: 40.0, // below 44 kPa/ml * 1 ml
            ..EmulatorOptions::default()
        };
        let mut d = Device::new(plant, options).unwrap();
        arm(&mut d, 100, t0);
        d.on_frame(Ok(Frame::new(2, flows(&[1000]))), t0);
        let s = d.tick(0.004, 1, 0).unwrap();
        assert_eq!(probe.flow_ml_s(0), 0.0);
        assert_ne!(u32::from(s.flags) & device_flags::OVER_PRESSURE, 0);
    }

    #[test]
    fn set_volume_zero_and_stop() {
        let (mut d, probe) = device(1);
        let t0 = Instant::now();
        arm(&mut d, 100, t0);
        let target = Message::SetVolume {
            volume_nl: PerChannel::from_slice(&[2_000_000]).unwrap(),
        };
        d.on_frame(Ok(Frame::new(2, target)), t0);
        for _ in 0..500 {
            d.tick(0.004, 1, 0);
        }
        assert!(
            (probe.volume_ml(0) - 2.0).abs() < 1e-3,
            "{}",
            probe.volume_ml(0)
        );
        d.on_frame(Ok(Frame::new(3, Message::Zero)), t0);
        let s = d.tick(0.004, 1, 0).unwrap();
        assert!(
            s.volume_nl[0].abs() < 1_000,
            "counter near zero: {}",
            s.volume_nl[0]
        );
        assert_eq!(probe.flow_ml_s(0), 0.0, "ZERO cancels the target");
        d.on_frame(Ok(Frame::new(4, flows(&[100]))), t0);
        d.tick(0.004, 1, 0);
        d.on_frame(Ok(Frame::new(5, Message::Stop)), t0);
        d.tick(0.004, 1, 0);
        assert_eq!(probe.flow_ml_s(0), 0.0);
    }

    #[test]
    fn reset_reboots_the_device_but_not_the_robot() {
        let ms = Duration::from_millis;
        let (mut d, probe) = device(1);
        let t0 = Instant::now();
        arm(&mut d, 20, t0);
        d.on_frame(Ok(Frame::new(2, flows(&[1000]))), t0);
        for _ in 0..100 {
            d.tick(0.004, 1, 0);
        }
        let inflated_ml = probe.volume_ml(0);
        assert!((inflated_ml - (V0_ML + 0.4)).abs() < 1e-9);
        assert!(d.check_watchdog(t0 + ms(20)), "tripped before the reboot");

        d.reset();
        assert_eq!(
            d.watchdog_state(),
            WatchdogState::Unarmed,
            "not tripped either"
        );
        assert_eq!(d.watchdog_ms(), EmulatorOptions::default().watchdog_ms);
        assert!(!d.streaming());
        assert!(d.tick(0.004, 1, 0).is_none(), "silent until HELLO");
        assert_eq!(probe.flow_ml_s(0), 0.0);
        assert_eq!(
            probe.volume_ml(0),
            inflated_ml,
            "the robot keeps its volume"
        );
        assert_eq!(d.stats().snapshot().resets, 1);

        let reply = d.on_frame(Ok(Frame::new(40, Message::Hello)), t0 + ms(30));
        assert!(matches!(reply, Some(Message::HelloReply(h))
            if h.watchdog_ms == EmulatorOptions::default().watchdog_ms));
        let s = d.tick(0.004, 1, 0).expect("streaming after HELLO");
        assert_eq!(s.ack_seq, 40);
        assert_eq!(
            s.volume_nl[0], 0,
            "counters restart at 0 where the pumps are"
        );
        assert!(!watchdog_flag(&s));
        assert_eq!(
            refused(d.on_frame(Ok(Frame::new(41, flows(&[1000]))), t0 + ms(30))),
            ErrorCode::NotArmed
        );
        assert!(!d.check_watchdog(t0 + ms(1000)), "unarmed: no trip");
    }

    #[test]
    fn control_requests_stop_reset_and_cut() {
        let c = EmulatorControl::new();
        assert!(!c.stop_requested() && !c.cable_cut() && !c.take_reset());
        c.reset();
        c.reset();
        assert!(c.take_reset(), "requests merge into one reboot");
        assert!(!c.take_reset());
        let t0 = Instant::now();
        c.cut(Duration::from_millis(50));
        c.cut(Duration::from_millis(1)); // overlapping: does not shorten the cut
        assert!(c.cable_cut());
        let healed = wait_until(Duration::from_secs(2), || !c.cable_cut()).expect("heals");
        assert!(t0.elapsed() >= Duration::from_millis(50), "{healed:?}");
        c.cut(Duration::MAX); // saturates instead of overflowing
        assert!(c.cable_cut());
        c.stop();
        assert!(c.stop_requested());
    }

    #[test]
    fn a_stalled_pump_stops_and_sets_the_stall_flag_until_freed() {
        let (mut d, probe) = device(2);
        let t0 = Instant::now();
        arm(&mut d, 100, t0);
        d.on_frame(Ok(Frame::new(2, flows(&[1000, 500]))), t0);
        let stall = |s: &SampleFrame| u32::from(s.flags) & device_flags::STALL != 0;
        let s = d.tick(0.004, 1, 0).unwrap();
        assert!(!stall(&s));
        let bench = d.bench();
        assert_eq!(bench.readings().pump_flows_ml_s(), &[1.0, 0.5]);
        bench.stall(1, true).unwrap();
        let s = d.tick(0.004, 1, 0).unwrap();
        assert!(stall(&s), "STALL in the SAMPLE");
        assert_eq!((probe.flow_ml_s(0), probe.flow_ml_s(1)), (1.0, 0.0));
        assert_eq!(bench.readings().pump_flows_ml_s(), &[1.0, 0.0]);
        // the flag is a status of the pump, not of a command: it stays while stalled
        d.on_frame(Ok(Frame::new(3, Message::Stop)), t0);
        assert!(stall(&d.tick(0.004, 1, 0).unwrap()));
        bench.stall(1, false).unwrap();
        d.on_frame(Ok(Frame::new(4, flows(&[0, 500]))), t0);
        let s = d.tick(0.004, 1, 0).unwrap();
        assert!(!stall(&s));
        assert_eq!(
            probe.flow_ml_s(1),
            0.5,
            "a freed pump follows its command again"
        );
        // only the robot's pumps can stall
        let err = bench.stall(2, true).unwrap_err();
        assert_eq!(err.field, "channel");
        assert!(err.rule.contains("0..2"), "{}", err.rule);
        assert_eq!(bench.readings().pump_flows_ml_s().len(), 2);
    }

    #[test]
    fn corruption_never_makes_a_delimiter() {
        for b in 1..=255u8 {
            let mut x = [b];
            corrupt_one_bit(&mut x, 0);
            assert_ne!(x[0], 0);
            assert_ne!(x[0], b);
        }
    }

    // ---- over a real pseudo-terminal ----

    #[test]
    fn raw_host_handshake_and_flow_over_pty() {
        let _lock = pty_lock();
        let link = pty();
        let (plant, probe) = test_plant(3);
        let mut emu = RunningEmulator::start(plant, EmulatorOptions::default(), link.master);
        let mut host = RawHost::open(&link.path);
        host.send_raw(&[0]);
        let seq = host.send(Message::Hello);
        let reply = host
            .recv_until(Duration::from_secs(1), |f| {
                matches!(f.message, Message::HelloReply(_))
            })
            .expect("HELLO reply");
        let Message::HelloReply(h) = reply.message else {
            unreachable!()
        };
        assert_eq!(
            (h.protocol_version, h.channels, h.sample_rate_hz),
            (PROTOCOL_VERSION, 3, 250)
        );
        let s = host
            .recv_sample(Duration::from_secs(1))
            .expect("samples stream after HELLO");
        assert_eq!(s.ack_seq, seq);
        // a pump command before SET_WATCHDOG is refused: the device is not armed
        let early = host.send(flows(&[500, 0, -250]));
        let e = host
            .recv_until(
                Duration::from_secs(1),
                |f| matches!(f.message, Message::Error(e) if e.offending_seq == early),
            )
            .expect("ERROR for SET_FLOW before SET_WATCHDOG");
        assert!(matches!(e.message, Message::Error(e) if e.code == ErrorCode::NotArmed));
        assert_eq!(probe.flow_ml_s(0), 0.0);
        host.send(Message::SetWatchdog { timeout_ms: 500 });
        let seq = host.send(flows(&[500, 0, -250]));
        let s = host
            .recv_until(
                Duration::from_secs(1),
                |f| matches!(f.message, Message::Sample(s) if s.ack_seq == seq),
            )
            .expect("command acknowledged");
        assert!(matches!(s.message, Message::Sample(_)));
        assert!(wait_until(Duration::from_secs(1), || probe.flow_ml_s(0) == 0.5).is_some());
        assert_eq!(probe.flow_ml_s(2), -0.25);
        let st = emu.stop().unwrap().stats().snapshot();
        assert_eq!(st.frames_bad, 0);
        assert!(st.commands_applied >= 3);
        assert_eq!(st.commands_refused, 1);
    }

    #[test]
    fn watchdog_stops_pumps_when_the_host_goes_quiet() {
        let _lock = pty_lock();
        let link = pty();
        let (plant, probe) = test_plant(1);
        let emu = RunningEmulator::start(plant, EmulatorOptions::default(), link.master);
        let mut host = RawHost::open(&link.path);
        let timeout_ms = 50u16;
        host.send(Message::Hello);
        host.send(Message::SetWatchdog { timeout_ms });
        let sent_at = Instant::now(); // before the last host frame reaches the device
        host.send(flows(&[1000]));
        // the host now says nothing
        let tripped = wait_until(Duration::from_secs(1), || {
            emu.stats.watchdog_trips.load(Ordering::Acquire) == 1
        });
        assert!(tripped.is_some(), "watchdog never fired");
        let trip_after = sent_at.elapsed();
        assert!(wait_until(Duration::from_millis(100), || probe.flow_ml_s(0) == 0.0).is_some());
        let zero_after = sent_at.elapsed();
        println!(
            "watchdog {timeout_ms} ms: tripped {trip_after:?}, pumps zero {zero_after:?} \
             after the last command was sent"
        );
        assert_eq!(
            emu.stats.snapshot().commands_applied,
            3,
            "the flow was applied"
        );
        assert!(probe.volume_ml(0) > V0_ML, "and pumped until the trip");
        // not before the timeout; within the timeout plus the link and scheduling delays
        // (slack 50 ms) and, for the pump, one device period
        let timeout = Duration::from_millis(u64::from(timeout_ms));
        assert!(trip_after >= timeout, "{trip_after:?}");
        assert!(
            trip_after <= timeout + Duration::from_millis(50),
            "{trip_after:?}"
        );
        assert!(
            zero_after <= timeout + Duration::from_millis(4 + 50),
            "{zero_after:?}"
        );
        // (samples queued before the trip come first)
        let flagged = host.recv_until(Duration::from_secs(1), |f| {
            matches!(f.message, Message::Sample(s) if u32::from(s.flags) & device_flags::WATCHDOG != 0)
        });
        assert!(flagged.is_some(), "samples carry the WATCHDOG flag");
        let acked = |host: &mut RawHost, seq: u8| -> SampleFrame {
            let f = host
                .recv_until(
                    Duration::from_secs(1),
                    |f| matches!(f.message, Message::Sample(s) if s.ack_seq == seq),
                )
                .expect("acknowledged");
            let Message::Sample(s) = f.message else {
                unreachable!()
            };
            s
        };
        // STOP is accepted but the watchdog stays tripped; SET_FLOW is refused
        let seq = host.send(Message::Stop);
        assert_ne!(
            u32::from(acked(&mut host, seq).flags) & device_flags::WATCHDOG,
            0
        );
        let refused = host.send(flows(&[1000]));
        let e = host
            .recv_until(
                Duration::from_secs(1),
                |f| matches!(f.message, Message::Error(e) if e.offending_seq == refused),
            )
            .expect("ERROR for SET_FLOW while tripped");
        assert!(matches!(e.message, Message::Error(e) if e.code == ErrorCode::WatchdogTripped));
        assert_eq!(probe.flow_ml_s(0), 0.0);
        // SET_WATCHDOG re-arms and clears the flag
        let seq = host.send(Message::SetWatchdog { timeout_ms: 500 });
        assert_eq!(
            u32::from(acked(&mut host, seq).flags) & device_flags::WATCHDOG,
            0
        );
        assert_eq!(emu.stats.snapshot().watchdog_trips, 1);
    }

    #[test]
    fn bad_frames_get_error_replies_over_pty() {
        let _lock = pty_lock();
        let mut link = pty();
        let (plant, _) = test_plant(3);
        let emu = RunningEmulator::start(plant, EmulatorOptions::default(), link.master);
        let mut host = RawHost::open(&link.path);
        host.send(Message::Hello);
        // a corrupted SET_FLOW, injected through the third handle on the slave side
        let mut buf = [0u8; MAX_WIRE_LEN];
        let n = sfa_proto::encode_set_flow(77, &[1, 2, 3], &mut buf).unwrap();
        buf[4] ^= 0x10;
        use std::io::Write;
        link.slave.write_all(&buf[..n]).unwrap();
        let e = host
            .recv_until(Duration::from_secs(1), |f| {
                matches!(f.message, Message::Error(_))
            })
            .expect("ERROR reply");
        let Message::Error(e) = e.message else {
            unreachable!()
        };
        assert!(
            matches!(e.code, ErrorCode::BadCrc | ErrorCode::BadFraming),
            "{e:?}"
        );
        // a valid frame the device refuses: wrong channel count
        let seq = host.send(flows(&[1, 2]));
        let e = host
            .recv_until(
                Duration::from_secs(1),
                |f| matches!(f.message, Message::Error(e) if e.offending_seq == seq),
            )
            .expect("ERROR reply");
        let Message::Error(e) = e.message else {
            unreachable!()
        };
        assert_eq!(
            (e.code, e.offending_type),
            (ErrorCode::BadValue, frame_type::SET_FLOW)
        );
        // garbage (two bad chunks, one empty), then the device still serves
        host.send_raw(&[0x13, 0x37, 0xFF, 0x00, 0x00, 0x42, 0x00]);
        assert!(host.recv_sample(Duration::from_secs(1)).is_some());
        let counted = wait_until(Duration::from_secs(1), || {
            emu.stats.snapshot().frames_bad >= 3
        });
        let st = emu.stats.snapshot();
        assert!(counted.is_some(), "{st:?}");
        assert_eq!(st.commands_refused, 1);
    }

    /// HELLO, SET_WATCHDOG `timeout_ms`, SET_FLOW `flow_ul_s`: a host that arms and pumps.
    fn arm_and_flow(host: &mut RawHost, timeout_ms: u16, flow_ul_s: &[i16]) -> u8 {
        host.send_raw(&[0]);
        host.send(Message::Hello);
        host.send(Message::SetWatchdog { timeout_ms });
        let seq = host.send(flows(flow_ul_s));
        host.recv_until(
            Duration::from_secs(1),
            |f| matches!(f.message, Message::Sample(s) if s.ack_seq == seq),
        )
        .expect("SET_FLOW acknowledged");
        seq
    }

    #[test]
    fn reset_over_pty_silences_the_device_and_restarts_its_clock_and_counters() {
        let _lock = pty_lock();
        let link = pty();
        let (plant, probe) = test_plant(1);
        let options = EmulatorOptions::default();
        let mut emu = RunningEmulator::start(plant, options.clone(), link.master);
        let mut host = RawHost::open(&link.path);
        arm_and_flow(&mut host, 5000, &[1000]); // the host says nothing more before the reboot
                                                // pump until the device clock and the counter are well away from 0
        let away = host.recv_until(Duration::from_secs(3), |f| {
            matches!(f.message, Message::Sample(s)
                if s.device_time_us > 1_000_000 && s.volume_nl[0] > 200_000)
        });
        let Some(Frame {
            message: Message::Sample(away),
            ..
        }) = away
        else {
            panic!("no SAMPLE after 1 s of device time and 0.2 ml pumped");
        };
        let inflated_ml = probe.volume_ml(0);

        let reset_at = Instant::now();
        emu.control.reset();
        let done = wait_until(Duration::from_secs(1), || {
            emu.stats.resets.load(Ordering::Acquire) == 1
        });
        assert!(done.is_some(), "the reboot was not done within 1 s");
        // silent until HELLO: in a look of 150 ms (a streaming device sends a SAMPLE every
        // 4 ms) only SAMPLEs sent before the reboot arrive, stamped on the old clock, which
        // was past `away` (1 s); the new clock reads at most the time since the request
        for (_, f) in host.recv_all(Duration::from_millis(150)) {
            assert!(
                matches!(f.message, Message::Sample(s) if s.device_time_us >= away.device_time_us),
                "the rebooted device sent {f:?}"
            );
        }
        assert!(wait_until(Duration::from_secs(1), || probe.flow_ml_s(0) == 0.0).is_some());
        assert!(emu.bench.readings().pump_flow_ml_s[0] == 0.0);
        let kept_ml = probe.volume_ml(0);
        assert!(kept_ml >= inflated_ml, "the robot stays inflated");

        // a pump command before the new session: NOT_ARMED, the host knows it rebooted
        let early = host.send(flows(&[1000]));
        let e = host.recv_until(
            Duration::from_secs(1),
            |f| matches!(f.message, Message::Error(e) if e.offending_seq == early),
        );
        let e = e.expect("ERROR for SET_FLOW after the reboot");
        assert!(matches!(e.message, Message::Error(e) if e.code == ErrorCode::NotArmed));
        assert_eq!(
            e.seq, 0,
            "the device's first frame after the reboot has seq 0"
        );

        let hello = host.send(Message::Hello);
        let reply = host
            .recv_until(Duration::from_secs(1), |f| {
                matches!(f.message, Message::HelloReply(_))
            })
            .expect("HELLO reply");
        let Message::HelloReply(h) = reply.message else {
            unreachable!()
        };
        assert_eq!((reply.seq, h.watchdog_ms), (1, options.watchdog_ms));
        let s = host.recv_sample(Duration::from_secs(1)).expect("streaming");
        let since_reset_us = reset_at.elapsed().as_micros() as u32;
        println!(
            "after the reboot: device time {} us, {since_reset_us} us since the request",
            s.device_time_us
        );
        assert!(
            s.device_time_us <= since_reset_us,
            "the device clock restarted at 0"
        );
        assert_eq!(s.ack_seq, hello);
        assert_eq!(
            s.volume_nl[0], 0,
            "the counter restarted at 0 where the pump stood"
        );
        assert_eq!(u32::from(s.flags) & device_flags::WATCHDOG, 0);
        let st = emu.stop().unwrap().stats().snapshot();
        assert_eq!((st.resets, st.watchdog_trips), (1, 0));
    }

    #[test]
    fn cut_over_pty_drops_all_bytes_and_the_armed_watchdog_trips() {
        let _lock = pty_lock();
        let link = pty();
        let (plant, probe) = test_plant(1);
        let emu = RunningEmulator::start(plant, EmulatorOptions::default(), link.master);
        let mut host = RawHost::open(&link.path);
        let timeout_ms = 50u16;
        arm_and_flow(&mut host, timeout_ms, &[1000]);
        let cut = Duration::from_millis(300);
        // the host keeps feeding the watchdog every 10 ms, before, during and after the cut
        let mut received = host.recv_all(Duration::from_millis(50));
        let cut_at = Instant::now();
        emu.control.cut(cut);
        while cut_at.elapsed() < cut + Duration::from_millis(200) {
            host.send(flows(&[1000]));
            received.extend(host.recv_all(Duration::from_millis(10)));
        }
        let samples: Vec<(Instant, SampleFrame, u8)> = received
            .iter()
            .filter_map(|(t, f)| match f.message {
                Message::Sample(s) => Some((*t, s, f.seq)),
                _ => None,
            })
            .collect();
        // by the device's clock, no SAMPLE went out for the length of the cut
        let (gap_at, gap_us) = samples
            .windows(2)
            .map(|w| w[1].1.device_time_us.wrapping_sub(w[0].1.device_time_us))
            .enumerate()
            .max_by_key(|&(_, gap)| gap)
            .expect("samples on both sides of the cut");
        let (before, after) = (&samples[gap_at], &samples[gap_at + 1]);
        println!(
            "cut {cut:?}: no SAMPLE for {gap_us} us of device time; first one after arrived \
             {:?} after the request; seq {} -> {}",
            after.0 - cut_at,
            before.2,
            after.2
        );
        // nothing arrived during the cut: the device sends nothing until it ends
        assert!(after.0 >= cut_at + cut, "a frame arrived during the cut");
        // and by the device's clock the gap spans the cut, less one period before it; a SAMPLE
        // is stamped when its tick starts, so a descheduled emulator thread may stamp one
        // measured in the cut but sent after it: 50 ms of slack for a loaded machine, and as
        // much for the first SAMPLE after the cut to go out
        let (period, slack) = (Duration::from_millis(4), Duration::from_millis(50));
        assert!(
            gap_us >= (cut - period - slack).as_micros() as u32,
            "{gap_us} us"
        );
        assert!(
            gap_us <= (cut + period + slack).as_micros() as u32,
            "{gap_us} us"
        );
        // the device did not know: its sequence counter ran on through the cut
        assert!(after.2.wrapping_sub(before.2) > 1, "no seq gap");
        // the watchdog tripped during the cut (the feeds never arrived) and stays tripped
        assert_ne!(u32::from(after.1.flags) & device_flags::WATCHDOG, 0);
        assert!(samples[gap_at + 1..]
            .iter()
            .all(|(_, s, _)| u32::from(s.flags) & device_flags::WATCHDOG != 0));
        let refused = received.iter().any(
            |(_, f)| matches!(f.message, Message::Error(e) if e.code == ErrorCode::WatchdogTripped),
        );
        assert!(
            refused,
            "SET_FLOW after the cut is refused with WATCHDOG_TRIPPED"
        );
        assert_eq!(probe.flow_ml_s(0), 0.0);
        let st = emu.stats.snapshot();
        assert_eq!(st.watchdog_trips, 1);
        assert!(
            st.cut_bytes_dropped > 0 && st.cut_frames_dropped > 0,
            "{st:?}"
        );
    }

    #[test]
    fn stall_over_pty_raises_the_stall_flag_in_samples() {
        let _lock = pty_lock();
        let link = pty();
        let (plant, probe) = test_plant(1);
        let emu = RunningEmulator::start(plant, EmulatorOptions::default(), link.master);
        let mut host = RawHost::open(&link.path);
        arm_and_flow(&mut host, 1000, &[1000]);
        assert!(wait_until(Duration::from_secs(1), || probe.flow_ml_s(0) == 1.0).is_some());
        emu.bench.stall(0, true).unwrap();
        let stalled = host.recv_until(Duration::from_secs(1), |f| {
            matches!(f.message, Message::Sample(s) if u32::from(s.flags) & device_flags::STALL != 0)
        });
        assert!(stalled.is_some(), "no SAMPLE with STALL within 1 s");
        assert_eq!(probe.flow_ml_s(0), 0.0);
        assert_eq!(emu.bench.readings().pump_flows_ml_s(), &[0.0]);
    }

    #[test]
    fn serve_path_serves_a_device_path_until_stopped() {
        let _lock = pty_lock();
        // here the emulator opens the slave by path and the test talks through the master
        let Pty {
            mut master,
            path,
            slave,
        } = pty();
        let control = Arc::new(EmulatorControl::new());
        let control2 = Arc::clone(&control);
        let (plant, _) = test_plant(2);
        let server = std::thread::spawn(move || {
            serve_path(&path, 115_200, plant, EmulatorOptions::default(), control2)
        });
        let mut buf = [0u8; MAX_WIRE_LEN];
        let n = sfa_proto::encode_hello(9, &mut buf).unwrap();
        let mut decoder = FrameDecoder::new();
        let mut hello = None;
        // the emulator may open the path after our first HELLO: retry until it answers
        let answered = wait_until(Duration::from_secs(2), || {
            use std::io::{Read, Write};
            master.write_all(&buf[..n]).unwrap();
            let mut rx = [0u8; 256];
            master.set_timeout(Duration::from_millis(20)).unwrap();
            if let Ok(k) = master.read(&mut rx) {
                decoder.push_bytes(&rx[..k], |r| {
                    if let Ok(Frame {
                        message: Message::HelloReply(h),
                        ..
                    }) = r
                    {
                        hello = Some(h);
                    }
                });
            }
            hello.is_some()
        });
        assert!(answered.is_some(), "no HELLO reply");
        assert_eq!(hello.unwrap().channels, 2);
        control.stop();
        let stats = server.join().unwrap().expect("serve_path");
        assert!(stats.commands_applied >= 1);
        drop(slave);
        let err = serve_path(
            "/nonexistent/tty",
            115_200,
            test_plant(1).0,
            EmulatorOptions::default(),
            control,
        );
        assert!(matches!(err, Err(CoreError::Serial { .. })));
    }
}
