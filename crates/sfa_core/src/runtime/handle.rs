//! `LoopHandle`: starts the loop thread, talks to it from any thread, and joins it on drop.

use std::collections::VecDeque;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::thread::{self, JoinHandle, Thread};
use std::time::{Duration, Instant};

use super::drain::{spawn_drainer, Pending};
use super::latest::{Latest, LatestFeed};
use super::play::PlayQueue;
use super::sched::{RealtimeOptions, RealtimeReport};
use super::stats::{LoopShared, Stats};
use super::tap::{Queued, Tap, TapConsumer};
use super::telemetry::Layout;
use super::worker::Worker;
use super::{lock, ClockKind, Command};
use super::{CLEAR_FAULT_WAIT, COMMAND_QUEUE_CAPACITY, KEEP_GOING_INTERVAL};
use crate::control::trajectory::Trajectory;
use crate::control::{ControlStep, ControllerConfig, Fault, Mode};
use crate::environment::{SimChannel, SimCommand, SimRobot, SimSender, SIM_QUEUE_CAPACITY};
use crate::error::CoreError;
use crate::plant::{LinkControl, LinkStats, Plant, MAX_CHANNELS};

/// Validate `cfg` for a plant with `channels` pump channels. The plant fixes n, so K_V is
/// checked against it first: the error then names the field that disagrees with the robot
/// rather than the first field that disagrees with K_V.
pub fn check_config(cfg: &ControllerConfig, channels: usize) -> Result<(), crate::ConfigError> {
    if cfg.law.k_v.shape() != (channels, channels) {
        return Err(crate::ConfigError::new(
            "k_v",
            format!(
                "must have shape ({channels}, {channels}) for a plant with {channels} channels; \
                 got {:?}",
                cfg.law.k_v.shape()
            ),
        ));
    }
    cfg.validate()
}

/// The loop thread and, on the real-time clock, the drain thread.
type Threads = (JoinHandle<()>, Option<JoinHandle<()>>);

/// Owns the loop thread. Dropping it sends Shutdown and joins.
///
/// ```text
///  handle (any thread)                 loop thread "sfa-loop"
///   estop() ── atomic flag ─────────────► latched at the next tick (+ LinkControl::estop: STOP now)
///   send(Command) ── SPSC queue ────────► drain commands at the tick boundary
///                                          plant.read → supervise → ControlStep::step → plant.write
///   take_telemetry() ◄── pending ◄─ drain ◄── SPSC telemetry ring (full: drop and count)
///                    (real-time: thread "sfa-telemetry" drains; virtual: the waiting caller)
///   take_tap() ──► recorder thread ◄───────── SPSC tap ring, while a recording is attached
///   latest_feed() ──► live view ◄─────────── seqlock slot of the newest record, while a feed exists
///   stats(), fault() ◄── atomics ─────── counters, histograms, the fault
/// ```
///
/// One code path for both clocks. Real-time: ticks on an absolute CLOCK_MONOTONIC grid; a tick
/// that ends past the next deadline is an overrun and the missed slots are skipped and
/// counted, never replayed, so `slots == ticks + skipped` always (the simulator runs the
/// physics of the skipped slots, as a real robot keeps moving). Virtual: no sleeping; the loop
/// runs exactly the ticks the handle grants (`run_ticks`), `t_s = slot / rate_hz`, and waits
/// for ring space instead of dropping (virtual time stands still while it waits), so a seed
/// gives the same telemetry bit for bit.
///
/// Invariants:
/// - inside a tick: no allocation, no lock, no syscall but the clock;
/// - the handle is `Sync`: every method takes `&self`, and no lock it holds is held across a
///   wait, a join or a call back into the caller (`keep_going`), so a caller that holds the GIL
///   while another thread waits in `run_for` is never blocked for longer than a record copy;
/// - real-time: the records held for the caller (ring + drained) never exceed
///   `telemetry_capacity`; past that the oldest drained ones are dropped and counted. Virtual:
///   nothing is ever dropped;
/// - a loop thread that panics latches `internal_error`, stops the plant and marks itself
///   finished: every waiting call then returns an error instead of spinning.
pub struct LoopHandle {
    shared: Arc<LoopShared>,
    commands: Mutex<rtrb::Producer<Command>>,
    pending: Arc<Mutex<Pending>>,
    loop_thread: Thread,
    threads: Mutex<Option<Threads>>,
    cfg: Mutex<ControllerConfig>,
    rate_hz: f64,
    layout: Layout,
    clock: ClockKind,
    /// The environment queue of a simulated robot (`start_simulated`); None for real pumps.
    sim: Option<Mutex<SimSender>>,
    link: Option<Arc<dyn LinkControl>>,
    has_link_stats: bool,
    /// The tap ring's consumer while no recording holds it, and the command copy while one
    /// does (`tap`).
    tap: Tap,
    /// The play ring's producer and the trash ring's consumer (`play`).
    play: PlayQueue,
    /// The newest record, kept current while a live view reads it (`latest`).
    latest: Latest,
}

impl LoopHandle {
    /// Validate `cfg`, check it fits the plant, and start the loop thread (idle, zero flow).
    /// On the real-time clock the loop starts ticking at once; on the virtual clock it waits
    /// for `run_ticks`.
    pub fn start(
        cfg: ControllerConfig,
        plant: Box<dyn Plant>,
        clock: ClockKind,
        realtime: RealtimeOptions,
    ) -> Result<Self, CoreError> {
        Self::start_with(cfg, plant, None, clock, realtime)
    }

    /// As `start`, for a simulated robot: `sim` then changes its environment at a tick
    /// boundary.
    pub fn start_simulated(
        cfg: ControllerConfig,
        robot: Box<dyn SimRobot>,
        clock: ClockKind,
        realtime: RealtimeOptions,
    ) -> Result<Self, CoreError> {
        let (plant, sender) = SimChannel::new(robot);
        Self::start_with(cfg, Box::new(plant), Some(sender), clock, realtime)
    }

    fn start_with(
        cfg: ControllerConfig,
        plant: Box<dyn Plant>,
        sim: Option<SimSender>,
        clock: ClockKind,
        realtime: RealtimeOptions,
    ) -> Result<Self, CoreError> {
        check_config(&cfg, plant.channels())?;
        plant.check_config(&cfg)?;
        let layout = Layout::new(cfg.n(), cfg.m());
        let width = layout.width();
        let link = plant.link();
        let has_link_stats = plant.link_stats().is_some();
        // Real-time: the ring holds up to a second of records (at most half the capacity), the
        // drained buffer the rest, so both together never exceed `telemetry_capacity`.
        let (ring_records, limit_records) = match clock {
            ClockKind::Virtual => (cfg.runtime.telemetry_capacity, None),
            ClockKind::Realtime => {
                let ring =
                    (cfg.law.rate_hz.ceil() as usize).clamp(1, cfg.runtime.telemetry_capacity / 2);
                (ring, Some(cfg.runtime.telemetry_capacity - ring))
            }
        };
        let (cmd_tx, cmd_rx) = rtrb::RingBuffer::new(COMMAND_QUEUE_CAPACITY);
        let (tel_tx, tel_rx) = rtrb::RingBuffer::new(ring_records * width);
        let shared = Arc::new(LoopShared::default());
        let (tap, tap_tx) = Tap::new(shared.clone(), width, cfg.law.rate_hz, clock);
        let (play, player) = super::play::ports(shared.clone());
        let latest = Latest::new(shared.clone(), width, cfg.law.rate_hz, clock);
        let (step_cfg, runtime) = cfg.clone().split();
        let worker = Worker {
            shared: shared.clone(),
            plant,
            step: ControlStep::new(step_cfg),
            runtime,
            commands: cmd_rx,
            ring: tel_tx,
            tap: tap_tx,
            player,
            clock,
            realtime: realtime.clone(),
            latest: latest.slot(),
        };
        let loop_thread = thread::Builder::new()
            .name("sfa-loop".into())
            .spawn(move || worker.run())
            .map_err(|e| CoreError::Thread(e.to_string()))?;
        let pending = Arc::new(Mutex::new(Pending {
            ring: tel_rx,
            records: VecDeque::new(),
            limit_records,
        }));
        let drainer = match clock {
            ClockKind::Virtual => None,
            ClockKind::Realtime => Some(spawn_drainer(shared.clone(), pending.clone(), width)?),
        };
        let handle = Self {
            shared,
            commands: Mutex::new(cmd_tx),
            pending,
            loop_thread: loop_thread.thread().clone(),
            threads: Mutex::new(Some((loop_thread, drainer))),
            rate_hz: cfg.law.rate_hz,
            cfg: Mutex::new(cfg),
            layout,
            clock,
            sim: sim.map(Mutex::new),
            link,
            has_link_stats,
            tap,
            play,
            latest,
        };
        if clock == ClockKind::Realtime {
            let report = handle.wait_for_realtime_report()?;
            if realtime.require && !report.refused.is_empty() {
                handle.stop();
                return Err(CoreError::RealtimeDenied(report.refused.join("; ")));
            }
        }
        Ok(handle)
    }

    fn wait_for_realtime_report(&self) -> Result<RealtimeReport, CoreError> {
        let deadline = Instant::now() + Duration::from_secs(2);
        loop {
            if let Some(r) = self.shared.realtime.get() {
                return Ok(r.clone());
            }
            if Instant::now() > deadline {
                return Err(CoreError::Timeout {
                    what: "the loop thread to start".into(),
                    timeout_ms: 2000,
                });
            }
            thread::sleep(Duration::from_micros(200));
        }
    }

    /// The configuration the loop runs with (gains as last set).
    pub fn config(&self) -> ControllerConfig {
        lock(&self.cfg).clone()
    }
    pub fn layout(&self) -> Layout {
        self.layout
    }
    pub fn clock(&self) -> ClockKind {
        self.clock
    }
    pub fn is_simulated(&self) -> bool {
        self.sim.is_some()
    }
    pub fn is_running(&self) -> bool {
        !self.shared.shutdown.load(Ordering::Acquire)
            && !self.shared.finished.load(Ordering::Acquire)
    }

    /// The panic message, when the loop thread died of one (fault `internal_error`).
    pub fn panic_message(&self) -> Option<&str> {
        self.shared.panic_message.get().map(String::as_str)
    }

    /// Why the loop is not running: stopped, or died.
    fn not_running(&self) -> CoreError {
        match self.panic_message() {
            Some(message) => CoreError::LoopDied {
                message: message.to_string(),
            },
            None => CoreError::NotRunning,
        }
    }

    /// Queue a command for the next tick boundary.
    pub fn send(&self, command: Command) -> Result<(), CoreError> {
        if !self.is_running() {
            return Err(self.not_running());
        }
        lock(&self.commands)
            .push(command)
            .map_err(|_| CoreError::CommandQueueFull {
                capacity: COMMAND_QUEUE_CAPACITY,
            })?;
        self.loop_thread.unpark();
        self.tap.copy_command(Queued::Command(command));
        Ok(())
    }

    pub fn set_volume(&self, volume_ml: &[f64]) -> Result<(), CoreError> {
        let mode = Mode::volume_hold(volume_ml, &lock(&self.cfg))?;
        self.check_volumes_trusted("set_volume")?;
        self.send(Command::SetMode(mode))
    }

    pub fn set_force(&self, force_n: &[f64]) -> Result<(), CoreError> {
        let mode = Mode::force(force_n, &lock(&self.cfg))?;
        self.check_volumes_trusted("set_force")?;
        self.send(Command::SetMode(mode))
    }

    /// Volume hold and force control aim at absolute volumes (the force estimate is a
    /// function of them): refused while the link says the device's counters are untrusted
    /// (it rebooted). Flow, idle and hold-where-it-is do not depend on the counter's zero.
    fn check_volumes_trusted(&self, what: &'static str) -> Result<(), CoreError> {
        match self.link.as_ref().and_then(|l| l.volumes_untrusted()) {
            Some(reason) => Err(CoreError::VolumesUntrusted { what, reason }),
            None => Ok(()),
        }
    }

    /// ZERO the serial device's volume counters where the pumps are, confirmed by the device;
    /// volume hold and force control are allowed again from then on. Only with no fault
    /// latched and the loop idle (zero flow), so no hold is aimed across the jump of the
    /// counters. Blocks up to 1 s for the device's answer.
    pub fn zero_volumes(&self) -> Result<(), CoreError> {
        if !self.is_running() {
            return Err(self.not_running());
        }
        let Some(link) = &self.link else {
            return Err(CoreError::ZeroRefused(
                "the plant has no serial device (its volumes need no zeroing)".into(),
            ));
        };
        if let Some(fault) = self.fault() {
            return Err(CoreError::ZeroRefused(format!(
                "fault {} is latched; clear_fault() first",
                fault.name()
            )));
        }
        self.wait_for_queued_commands()?;
        let mode = self.shared.mode.load(Ordering::Acquire);
        if mode != Mode::Idle.code() {
            return Err(CoreError::ZeroRefused(format!(
                "the loop is in mode {}; zero only in idle (ctl.idle()), with the pumps at rest",
                Mode::name_of(mode).unwrap_or("?")
            )));
        }
        link.zero_volumes()
    }

    /// Real-time: return once the loop has run a whole tick after this call, so every command
    /// queued before it is applied and its mode published (a `set_flow` just sent is seen).
    /// Virtual: the loop ticks only in `run_ticks`, so there is nothing to wait for.
    fn wait_for_queued_commands(&self) -> Result<(), CoreError> {
        if self.clock != ClockKind::Realtime {
            return Ok(());
        }
        let ticks_before = self.shared.ticks.load(Ordering::Acquire);
        let deadline = Instant::now() + CLEAR_FAULT_WAIT;
        while self.shared.ticks.load(Ordering::Acquire) < ticks_before + 2 {
            self.check_still_running()?;
            if Instant::now() > deadline {
                return Err(CoreError::Timeout {
                    what: "the loop to apply the commands queued before zero_volumes".into(),
                    timeout_ms: CLEAR_FAULT_WAIT.as_millis() as u64,
                });
            }
            thread::sleep(Duration::from_micros(200));
        }
        Ok(())
    }

    pub fn set_flow(&self, flow_ml_s: &[f64]) -> Result<(), CoreError> {
        let mode = Mode::flow(flow_ml_s, &lock(&self.cfg))?;
        self.send(Command::SetMode(mode))
    }

    pub fn idle(&self) -> Result<(), CoreError> {
        self.send(Command::SetMode(Mode::Idle))
    }

    pub fn hold(&self) -> Result<(), CoreError> {
        self.send(Command::HoldCurrent)
    }

    /// Declare whether the tip may be in contact; out of contact the online re-calibration
    /// (`online_update = rls`) runs on settled samples.
    pub fn set_contact(&self, in_contact: bool) -> Result<(), CoreError> {
        self.send(Command::SetContact(in_contact))
    }

    /// E-stop from any thread or a signal handler: never blocks, never allocates. The loop
    /// latches `estop` at its next tick (zero flow); a serial link sends STOP at once, without
    /// waiting for that tick. Works whether or not the loop is running. The generation is
    /// bumped before the flag is set (SeqCst, as `clear_fault` reads them), so a clear that
    /// finds the generation unchanged cleared the flag before this call set it.
    pub fn estop(&self) {
        self.shared.estop_generation.fetch_add(1, Ordering::SeqCst);
        self.shared.estop.store(true, Ordering::SeqCst);
        if let Some(link) = &self.link {
            link.estop();
        }
        self.loop_thread.unpark();
    }

    /// Leave a latched fault; the loop resumes in idle at its next tick. After a link fault
    /// (`link_lost`, `device_watchdog`, `device_reset`) a serial link first reconnects: HELLO,
    /// limits, watchdog re-armed. Blocks for that (up to the handshake timeout); errors name
    /// the port, and the fault stays latched. Real-time: returns once a whole tick has run after
    /// the clear (so `fault()` then says what holds now: None, or a fault that latched again);
    /// virtual: the clear takes effect at the next tick `run_ticks` runs.
    ///
    /// An `estop()` from any thread while this runs (during the reconnect, or before the loop
    /// applied the clear) is never erased: the e-stop generations of the loop and of the link
    /// are noted on entry, and when either moved the e-stop stays latched (the link keeps
    /// sending only STOP) and this returns `EstopDuringClear`.
    pub fn clear_fault(&self) -> Result<(), CoreError> {
        if !self.is_running() {
            return Err(self.not_running());
        }
        let estops_at_entry = self.shared.estop_generation.load(Ordering::SeqCst);
        let link_estops_at_entry = self.link.as_ref().map(|l| l.estop_generation());
        if let (Some(link), Some(fault)) = (&self.link, self.fault()) {
            if fault.needs_reconnect() {
                link.reconnect()?;
            }
        }
        self.release_estop_unless_newer(estops_at_entry, link_estops_at_entry)?;
        let ticks_before = self.shared.ticks.load(Ordering::Acquire);
        self.send(Command::ClearFault)?;
        if self.clock == ClockKind::Realtime {
            // Applied at the next tick's start, published at its end: two ticks on.
            let deadline = Instant::now() + CLEAR_FAULT_WAIT;
            while self.shared.ticks.load(Ordering::Acquire) < ticks_before + 2 {
                self.check_still_running()?;
                if Instant::now() > deadline {
                    return Err(CoreError::Timeout {
                        what: "the loop to apply clear_fault".into(),
                        timeout_ms: CLEAR_FAULT_WAIT.as_millis() as u64,
                    });
                }
                thread::sleep(Duration::from_micros(200));
            }
        }
        // An e-stop after the release above set the flag again: the loop latches it at its
        // next tick (or did already). Say so rather than report a clear that did not hold.
        if self.shared.estop_generation.load(Ordering::SeqCst) != estops_at_entry {
            return Err(CoreError::EstopDuringClear);
        }
        Ok(())
    }

    /// Clear the loop's and the link's e-stop flags, unless `estop()` was called since the
    /// generations given: then both stay (or are set again) and the error says why.
    fn release_estop_unless_newer(
        &self,
        estops_at_entry: u64,
        link_estops_at_entry: Option<u64>,
    ) -> Result<(), CoreError> {
        self.shared.estop.store(false, Ordering::SeqCst);
        if self.shared.estop_generation.load(Ordering::SeqCst) != estops_at_entry {
            self.shared.estop.store(true, Ordering::SeqCst);
            return Err(CoreError::EstopDuringClear);
        }
        if let (Some(link), Some(generation)) = (&self.link, link_estops_at_entry) {
            if !link.release_estop(generation) {
                self.shared.estop.store(true, Ordering::SeqCst);
                return Err(CoreError::EstopDuringClear);
            }
        }
        Ok(())
    }

    /// Change a simulated robot's environment at the next tick boundary (before that tick's
    /// sample). `NotSimulated` for real pumps.
    pub fn sim(&self, command: SimCommand) -> Result<(), CoreError> {
        let Some(sim) = &self.sim else {
            return Err(CoreError::NotSimulated);
        };
        if !self.is_running() {
            return Err(self.not_running());
        }
        if !lock(sim).push(command) {
            return Err(CoreError::CommandQueueFull {
                capacity: SIM_QUEUE_CAPACITY,
            });
        }
        self.loop_thread.unpark();
        self.tap.copy_command(Queued::Sim(command));
        Ok(())
    }

    /// Hand the loop a trajectory (validated by `Trajectory::new` against this loop's config):
    /// it starts at the tick boundary where this call's command is applied and plays at tick
    /// resolution, ending whatever was playing. Any later mode command ends it (`play`).
    pub fn play(&self, trajectory: Trajectory) -> Result<(), CoreError> {
        if !self.is_running() {
            return Err(self.not_running());
        }
        self.check_volumes_trusted("play")?; // a trajectory is force control
        self.play.play(trajectory, |command| self.send(command))
    }

    /// A trajectory is being played, or was handed over and will start at the next tick.
    pub fn is_playing(&self) -> bool {
        self.play.is_playing()
    }

    /// Attach the one tap consumer: from the next tick on, every record is also pushed to it
    /// (`tap`). Errors when the loop is not running or a consumer is already attached.
    pub fn take_tap(&self) -> Result<TapConsumer, CoreError> {
        if !self.is_running() {
            return Err(self.not_running());
        }
        self.tap.take()
    }

    /// A reader of the latest record: from the next tick on the loop keeps the slot current
    /// (`latest`). Errors when the loop is not running. Feeds do not exclude each other or a
    /// recording.
    pub fn latest_feed(&self) -> Result<LatestFeed, CoreError> {
        if !self.is_running() {
            return Err(self.not_running());
        }
        Ok(self.latest.feed())
    }

    /// Replace the PID gains (n each; finite, >= 0).
    pub fn set_gains(&self, g_p: &[f64], g_i: &[f64], g_d: &[f64]) -> Result<(), CoreError> {
        let mut cfg = lock(&self.cfg);
        let n = cfg.n();
        let mut arrays = [[0.0; MAX_CHANNELS]; 3];
        for ((name, g), out) in [("g_p", g_p), ("g_i", g_i), ("g_d", g_d)]
            .into_iter()
            .zip(arrays.iter_mut())
        {
            if g.len() != n || g.iter().any(|x| !x.is_finite() || *x < 0.0) {
                return Err(crate::ConfigError::new(
                    name,
                    format!("needs n = {n} finite gains >= 0; got {g:?}"),
                )
                .into());
            }
            out[..n].copy_from_slice(g);
        }
        let [a_p, a_i, a_d] = arrays;
        self.send(Command::SetGains {
            g_p: a_p,
            g_i: a_i,
            g_d: a_d,
        })?;
        cfg.law.g_p.copy_from_slice(g_p);
        cfg.law.g_i.copy_from_slice(g_i);
        cfg.law.g_d.copy_from_slice(g_d);
        Ok(())
    }

    /// Virtual clock: run exactly `ticks` more ticks and return when they are done, draining
    /// telemetry meanwhile. `keep_going` is polled about every 20 ms (e.g. to check for
    /// Ctrl-C); when it returns false the rest of the run is cancelled. A `stop()` from another
    /// thread ends the wait with `CoreError::Stopped`.
    pub fn run_ticks(
        &self,
        ticks: u64,
        mut keep_going: impl FnMut() -> bool,
    ) -> Result<(), CoreError> {
        assert_eq!(
            self.clock,
            ClockKind::Virtual,
            "run_ticks needs the virtual clock"
        );
        if !self.is_running() {
            return Err(self.not_running());
        }
        let target = self.shared.ticks_granted.fetch_add(ticks, Ordering::AcqRel) + ticks;
        self.loop_thread.unpark();
        let mut last_poll = Instant::now();
        while self.shared.ticks.load(Ordering::Acquire) < target {
            self.drain();
            self.check_still_running()?;
            if last_poll.elapsed() > KEEP_GOING_INTERVAL {
                last_poll = Instant::now();
                if !keep_going() {
                    // Cancel what is left: the loop stops at ticks >= granted.
                    let done = self.shared.ticks.load(Ordering::Acquire);
                    self.shared.ticks_granted.store(done, Ordering::Release);
                    break;
                }
            }
            thread::park_timeout(Duration::from_micros(500));
        }
        self.drain();
        Ok(())
    }

    /// Real-time clock: wait `duration` of wall time while the loop runs. `keep_going` as for
    /// `run_ticks`. Wakes at least once per loop period, so a `stop()` from another thread ends
    /// it within one period (`CoreError::Stopped`), and a dead loop thread at once
    /// (`CoreError::LoopDied`).
    pub fn wait(
        &self,
        duration: Duration,
        mut keep_going: impl FnMut() -> bool,
    ) -> Result<(), CoreError> {
        let period = Duration::from_secs_f64(1.0 / self.rate_hz);
        let end = Instant::now() + duration;
        let mut last_poll = Instant::now();
        loop {
            self.check_still_running()?;
            let now = Instant::now();
            if now >= end {
                return Ok(());
            }
            if now.duration_since(last_poll) >= KEEP_GOING_INTERVAL {
                last_poll = now;
                if !keep_going() {
                    return Ok(());
                }
            }
            thread::sleep((end - now).min(period));
        }
    }

    /// For a caller already waiting: the loop died (`LoopDied`), or was stopped (`Stopped`).
    fn check_still_running(&self) -> Result<(), CoreError> {
        if self.panic_message().is_some() {
            Err(self.not_running())
        } else if !self.is_running() {
            Err(CoreError::Stopped)
        } else {
            Ok(())
        }
    }

    /// Run for `seconds`: on the virtual clock that many ticks now, on the real-time clock a
    /// wall-clock wait.
    pub fn run_for(&self, seconds: f64, keep_going: impl FnMut() -> bool) -> Result<(), CoreError> {
        if !(seconds.is_finite() && seconds >= 0.0) {
            return Err(crate::ConfigError::new(
                "seconds",
                format!("must be finite and >= 0; got {seconds}"),
            )
            .into());
        }
        match self.clock {
            ClockKind::Virtual => {
                let ticks = (seconds * self.rate_hz).round() as u64;
                self.run_ticks(ticks, keep_going)
            }
            ClockKind::Realtime => {
                if !self.is_running() {
                    return Err(self.not_running());
                }
                self.wait(Duration::from_secs_f64(seconds), keep_going)
            }
        }
    }

    /// Move every complete record from the ring into the pending buffer (a short lock).
    fn drain(&self) {
        lock(&self.pending).drain(self.layout.width(), &self.shared.telemetry_dropped);
    }

    /// Every record since the last call, flat (`layout().width()` f64 per record).
    pub fn take_telemetry(&self) -> Vec<f64> {
        let mut pending = lock(&self.pending);
        pending.drain(self.layout.width(), &self.shared.telemetry_dropped);
        Vec::from(std::mem::take(&mut pending.records))
    }

    /// The latched fault. An `estop()` shows at once, before the loop's next tick latches it.
    pub fn fault(&self) -> Option<Fault> {
        Fault::from_code(self.shared.fault.load(Ordering::Acquire)).or_else(|| {
            self.shared
                .estop
                .load(Ordering::Acquire)
                .then_some(Fault::Estop)
        })
    }

    pub fn stats(&self) -> Stats {
        let s = &self.shared;
        let ticks = s.ticks.load(Ordering::Acquire);
        let skipped = s.skipped.load(Ordering::Acquire);
        let link = self.has_link_stats.then(|| LinkStats {
            frames_ok: s.link_frames_ok.load(Ordering::Relaxed),
            frames_bad: s.link_frames_bad.load(Ordering::Relaxed),
            rtt_median_us: f64::from_bits(s.link_rtt_median_us.load(Ordering::Relaxed)),
            rtt_p99_us: f64::from_bits(s.link_rtt_p99_us.load(Ordering::Relaxed)),
        });
        Stats {
            ticks,
            overruns: s.overruns.load(Ordering::Acquire),
            skipped,
            stale: s.stale.load(Ordering::Acquire),
            telemetry_dropped: s.telemetry_dropped.load(Ordering::Acquire),
            commands: s.commands.load(Ordering::Acquire),
            link_timeouts: s.link_timeouts.load(Ordering::Acquire),
            elapsed_s: (ticks + skipped) as f64 / self.rate_hz,
            lateness: s.lateness.summary(),
            compute: s.compute.summary(),
            fault: self.fault(),
            mode: s.mode.load(Ordering::Acquire),
            realtime: s.realtime.get().cloned(),
            link,
            online_updates: s.online_updates.load(Ordering::Relaxed),
            online_k_v_diag: s.online_k_v[..self.layout.n]
                .iter()
                .map(|a| f64::from_bits(a.load(Ordering::Relaxed)))
                .collect(),
            online_p0: s.online_p0[..self.layout.n]
                .iter()
                .map(|a| f64::from_bits(a.load(Ordering::Relaxed)))
                .collect(),
        }
    }

    /// Stop the loop (pumps to zero flow) and join its threads, from any thread; a `run_for`
    /// waiting in another thread returns `CoreError::Stopped` within one period. Idempotent.
    pub fn stop(&self) {
        self.shared.shutdown.store(true, Ordering::Release);
        let _ = lock(&self.commands).push(Command::Shutdown);
        self.loop_thread.unpark();
        // Taken out under the lock, joined outside it: a second caller returns at once.
        let threads = lock(&self.threads).take();
        if let Some((loop_thread, drainer)) = threads {
            let _ = loop_thread.join();
            if let Some(drainer) = drainer {
                let _ = drainer.join();
            }
        }
        self.drain();
        self.play.empty_trash();
    }
}

impl Drop for LoopHandle {
    fn drop(&mut self) {
        self.stop();
    }
}
