//! The loop thread and the handle that owns it.
//!
//! ```text
//!  handle (any thread)            loop thread "sfa-loop"
//!   send(Command) ── SPSC queue ──►  drain commands at the tick boundary
//!                                    plant.read → ControlStep::step → plant.write
//!   drain() ◄── SPSC telemetry ring ─ push one record per tick (full: drop and count)
//!   stats() ◄── atomics ──────────── counters, histograms
//! ```
//!
//! One code path for both clocks. Real-time: ticks on an absolute CLOCK_MONOTONIC grid; a tick
//! that ends past the next deadline is an overrun and the missed slots are skipped and
//! counted, never replayed, so `slots == ticks + skipped` always. Virtual: no sleeping; the
//! loop runs exactly the ticks the handle grants (`run_ticks`), `t_s = tick / rate_hz`, and
//! waits for ring space instead of dropping (virtual time stands still while it waits), so a
//! seed gives the same telemetry bit for bit.
//!
//! Invariant inside a tick: no allocation, no lock, no syscall but the clock.

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::{Arc, OnceLock};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use crate::config::ControllerConfig;
use crate::control::{ControlStep, Fault, Mode};
use crate::error::CoreError;
use crate::histogram::{Histogram, Summary};
use crate::plant::{LinkStats, Plant, Sample, SimCommand, MAX_CHANNELS};
use crate::rt::{self, RealtimeOptions, RealtimeReport};
use crate::telemetry::{self, flags, Layout};

/// Which clock drives the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClockKind {
    /// Advances exactly one period per tick, without sleeping: faster than real time.
    Virtual,
    /// Wall time on CLOCK_MONOTONIC.
    Realtime,
}

/// What the handle can ask of the loop. `Copy` with fixed arrays: nothing to free in a tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    SetMode(Mode),
    /// Volume hold at whatever volume each pump has now.
    HoldCurrent,
    SetGains {
        g_p: [f64; MAX_CHANNELS],
        g_i: [f64; MAX_CHANNELS],
        g_d: [f64; MAX_CHANNELS],
    },
    Sim(SimCommand),
    ClearFault,
    Shutdown,
}

const COMMAND_QUEUE_CAPACITY: usize = 256;

/// Counters shared between the loop thread (sole writer) and the handle (reader).
#[derive(Default)]
struct Shared {
    ticks: AtomicU64,
    overruns: AtomicU64,
    skipped: AtomicU64,
    stale: AtomicU64,
    telemetry_dropped: AtomicU64,
    commands: AtomicU64,
    /// Virtual clock: the loop may run while `ticks < ticks_granted`.
    ticks_granted: AtomicU64,
    shutdown: AtomicBool,
    finished: AtomicBool,
    fault: AtomicU8,
    mode: AtomicU8,
    lateness: Histogram,
    compute: Histogram,
    link_frames_ok: AtomicU64,
    link_frames_bad: AtomicU64,
    link_timeouts: AtomicU64,
    link_rtt_median_us: AtomicU64,
    link_rtt_p99_us: AtomicU64,
    realtime: OnceLock<RealtimeReport>,
}

/// A snapshot of the loop's counters.
#[derive(Debug, Clone, PartialEq)]
pub struct Stats {
    pub ticks: u64,
    pub overruns: u64,
    pub skipped: u64,
    pub stale: u64,
    pub telemetry_dropped: u64,
    pub commands: u64,
    /// Scheduled time covered so far: (ticks + skipped) periods.
    pub elapsed_s: f64,
    pub lateness: Summary,
    pub compute: Summary,
    pub fault: Option<Fault>,
    pub mode: u8,
    pub realtime: Option<RealtimeReport>,
    pub link: Option<LinkStats>,
}

/// Validate `cfg` for a plant with `channels` pump channels. The plant fixes n, so K_V is
/// checked against it first: the error then names the field that disagrees with the robot
/// rather than the first field that disagrees with K_V.
pub fn check_config(cfg: &ControllerConfig, channels: usize) -> Result<(), crate::ConfigError> {
    if cfg.k_v.shape() != (channels, channels) {
        return Err(crate::ConfigError::new(
            "k_v",
            format!(
                "must have shape ({channels}, {channels}) for a plant with {channels} channels; \
                 got {:?}",
                cfg.k_v.shape()
            ),
        ));
    }
    cfg.validate()
}

/// Owns the loop thread. Dropping it sends Shutdown and joins.
pub struct LoopHandle {
    shared: Arc<Shared>,
    commands: rtrb::Producer<Command>,
    ring: rtrb::Consumer<f64>,
    thread: Option<JoinHandle<()>>,
    cfg: ControllerConfig,
    layout: Layout,
    clock: ClockKind,
    simulated: bool,
    /// The plant is a serial link: `stats()` then reports the link counters.
    serial: bool,
    /// Records drained from the ring, not yet taken (flat, `layout.width()` per record).
    pending: Vec<f64>,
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
        check_config(&cfg, plant.channels())?;
        let layout = Layout::new(cfg.n(), cfg.m());
        let simulated = plant.is_simulated();
        let serial = plant.link_stats().is_some();
        let (cmd_tx, cmd_rx) = rtrb::RingBuffer::new(COMMAND_QUEUE_CAPACITY);
        let (tel_tx, tel_rx) = rtrb::RingBuffer::new(cfg.telemetry_capacity * layout.width());
        let shared = Arc::new(Shared::default());
        let worker = Worker {
            shared: shared.clone(),
            plant,
            step: ControlStep::new(cfg.clone(), serial),
            commands: cmd_rx,
            ring: tel_tx,
            clock,
            realtime: realtime.clone(),
        };
        let thread = thread::Builder::new()
            .name("sfa-loop".into())
            .spawn(move || worker.run())
            .map_err(|e| CoreError::Thread(e.to_string()))?;
        let mut handle = Self {
            shared,
            commands: cmd_tx,
            ring: tel_rx,
            thread: Some(thread),
            cfg,
            layout,
            clock,
            simulated,
            serial,
            pending: Vec::new(),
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

    pub fn config(&self) -> &ControllerConfig {
        &self.cfg
    }
    pub fn layout(&self) -> Layout {
        self.layout
    }
    pub fn clock(&self) -> ClockKind {
        self.clock
    }
    pub fn is_simulated(&self) -> bool {
        self.simulated
    }
    pub fn is_running(&self) -> bool {
        self.thread.is_some() && !self.shared.finished.load(Ordering::Acquire)
    }

    /// Queue a command for the next tick boundary.
    pub fn send(&mut self, command: Command) -> Result<(), CoreError> {
        if !self.is_running() {
            return Err(CoreError::NotRunning);
        }
        self.commands
            .push(command)
            .map_err(|_| CoreError::CommandQueueFull {
                capacity: COMMAND_QUEUE_CAPACITY,
            })?;
        if let Some(t) = &self.thread {
            t.thread().unpark();
        }
        Ok(())
    }

    pub fn set_volume(&mut self, volume_ml: &[f64]) -> Result<(), CoreError> {
        let mode = Mode::volume_hold(volume_ml, &self.cfg)?;
        self.send(Command::SetMode(mode))
    }

    pub fn set_force(&mut self, force_n: &[f64]) -> Result<(), CoreError> {
        let mode = Mode::force(force_n, &self.cfg)?;
        self.send(Command::SetMode(mode))
    }

    pub fn set_flow(&mut self, flow_ml_s: &[f64]) -> Result<(), CoreError> {
        let mode = Mode::flow(flow_ml_s, &self.cfg)?;
        self.send(Command::SetMode(mode))
    }

    pub fn idle(&mut self) -> Result<(), CoreError> {
        self.send(Command::SetMode(Mode::Idle))
    }

    pub fn hold(&mut self) -> Result<(), CoreError> {
        self.send(Command::HoldCurrent)
    }

    pub fn clear_fault(&mut self) -> Result<(), CoreError> {
        self.send(Command::ClearFault)
    }

    pub fn sim(&mut self, command: SimCommand) -> Result<(), CoreError> {
        if !self.simulated {
            return Err(CoreError::NotSimulated);
        }
        self.send(Command::Sim(command))
    }

    /// Replace the PID gains (n each; finite, >= 0).
    pub fn set_gains(&mut self, g_p: &[f64], g_i: &[f64], g_d: &[f64]) -> Result<(), CoreError> {
        let n = self.cfg.n();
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
        self.cfg.g_p.copy_from_slice(g_p);
        self.cfg.g_i.copy_from_slice(g_i);
        self.cfg.g_d.copy_from_slice(g_d);
        let [g_p, g_i, g_d] = arrays;
        self.send(Command::SetGains { g_p, g_i, g_d })
    }

    /// Virtual clock: run exactly `ticks` more ticks and return when they are done, draining
    /// telemetry meanwhile. `keep_going` is polled about every 20 ms (e.g. to check for
    /// Ctrl-C); when it returns false the rest of the run is cancelled.
    pub fn run_ticks(
        &mut self,
        ticks: u64,
        mut keep_going: impl FnMut() -> bool,
    ) -> Result<(), CoreError> {
        assert_eq!(
            self.clock,
            ClockKind::Virtual,
            "run_ticks needs the virtual clock"
        );
        if !self.is_running() {
            return Err(CoreError::NotRunning);
        }
        let target = self.shared.ticks_granted.fetch_add(ticks, Ordering::AcqRel) + ticks;
        if let Some(t) = &self.thread {
            t.thread().unpark();
        }
        let mut last_poll = Instant::now();
        while self.shared.ticks.load(Ordering::Acquire) < target {
            self.drain();
            if !self.is_running() {
                return Err(CoreError::NotRunning);
            }
            if last_poll.elapsed() > Duration::from_millis(20) {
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

    /// Real-time clock: wait `duration` of wall time while the loop runs, draining telemetry.
    /// `keep_going` as for `run_ticks`.
    pub fn wait(&mut self, duration: Duration, mut keep_going: impl FnMut() -> bool) {
        let end = Instant::now() + duration;
        loop {
            self.drain();
            let now = Instant::now();
            if now >= end || !keep_going() || !self.is_running() {
                break;
            }
            thread::sleep((end - now).min(Duration::from_millis(20)));
        }
        self.drain();
    }

    /// Run for `seconds`: on the virtual clock that many ticks now, on the real-time clock a
    /// wall-clock wait.
    pub fn run_for(
        &mut self,
        seconds: f64,
        keep_going: impl FnMut() -> bool,
    ) -> Result<(), CoreError> {
        if !(seconds.is_finite() && seconds >= 0.0) {
            return Err(crate::ConfigError::new(
                "seconds",
                format!("must be finite and >= 0; got {seconds}"),
            )
            .into());
        }
        match self.clock {
            ClockKind::Virtual => {
                let ticks = (seconds * self.cfg.rate_hz).round() as u64;
                self.run_ticks(ticks, keep_going)
            }
            ClockKind::Realtime => {
                if !self.is_running() {
                    return Err(CoreError::NotRunning);
                }
                self.wait(Duration::from_secs_f64(seconds), keep_going);
                Ok(())
            }
        }
    }

    /// Move every complete record from the ring into the pending buffer.
    pub fn drain(&mut self) {
        let width = self.layout.width();
        let available = self.ring.slots() / width * width;
        if available == 0 {
            return;
        }
        let chunk = self
            .ring
            .read_chunk(available)
            .expect("slots() said these are readable");
        let (a, b) = chunk.as_slices();
        self.pending.extend_from_slice(a);
        self.pending.extend_from_slice(b);
        chunk.commit_all();
    }

    /// Every record since the last call, flat (`layout().width()` f64 per record).
    pub fn take_telemetry(&mut self) -> Vec<f64> {
        self.drain();
        std::mem::take(&mut self.pending)
    }

    pub fn fault(&self) -> Option<Fault> {
        Fault::from_code(self.shared.fault.load(Ordering::Acquire))
    }

    pub fn stats(&self) -> Stats {
        let s = &self.shared;
        let ticks = s.ticks.load(Ordering::Acquire);
        let skipped = s.skipped.load(Ordering::Acquire);
        let link = self.serial.then(|| LinkStats {
            frames_ok: s.link_frames_ok.load(Ordering::Relaxed),
            frames_bad: s.link_frames_bad.load(Ordering::Relaxed),
            link_timeouts: s.link_timeouts.load(Ordering::Relaxed),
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
            elapsed_s: (ticks + skipped) as f64 / self.cfg.rate_hz,
            lateness: s.lateness.summary(),
            compute: s.compute.summary(),
            fault: self.fault(),
            mode: s.mode.load(Ordering::Acquire),
            realtime: s.realtime.get().cloned(),
            link,
        }
    }

    /// Stop the loop (pumps to zero flow) and join its thread. Idempotent.
    pub fn stop(&mut self) {
        if let Some(thread) = self.thread.take() {
            self.shared.shutdown.store(true, Ordering::Release);
            let _ = self.commands.push(Command::Shutdown);
            thread.thread().unpark();
            let _ = thread.join();
            self.drain();
        }
    }
}

impl Drop for LoopHandle {
    fn drop(&mut self) {
        self.stop();
    }
}

/// Everything the loop thread owns.
struct Worker {
    shared: Arc<Shared>,
    plant: Box<dyn Plant>,
    step: ControlStep,
    commands: rtrb::Consumer<Command>,
    ring: rtrb::Producer<f64>,
    clock: ClockKind,
    realtime: RealtimeOptions,
}

impl Worker {
    fn run(mut self) {
        if self.clock == ClockKind::Realtime {
            let report = rt::apply(&self.realtime);
            let _ = self.shared.realtime.set(report);
        }
        let width = self.step.layout().width();
        let rate_hz = self.step.config().rate_hz;
        let period_s = 1.0 / rate_hz;
        let period_ns = (1e9 / rate_hz).round() as u64;
        let spin_ns = u64::from(self.step.config().spin_us) * 1000;
        let overrun_fault_streak = self.step.config().overrun_fault_streak;
        // Allocated here, once: the tick reuses them.
        let mut record = vec![0.0; width];
        let mut sample = Sample::default();

        let origin_ns = rt::now_ns() + period_ns;
        let mut slot: u64 = 0; // real-time: index of the grid slot of the next tick
        let mut tick: u64 = 0;
        let mut overrun_streak: u32 = 0;
        let mut overrun_flag = 0u32;

        'ticks: loop {
            // 1. Wait for the tick's slot.
            let (lateness_ns, wake_ns) = match self.clock {
                ClockKind::Virtual => {
                    if !self.wait_for_grant(tick) {
                        break 'ticks;
                    }
                    (0, 0)
                }
                ClockKind::Realtime => {
                    let deadline = origin_ns + slot * period_ns;
                    rt::sleep_until(deadline, spin_ns);
                    let now = rt::now_ns();
                    (now.saturating_sub(deadline), now)
                }
            };
            if self.shared.shutdown.load(Ordering::Acquire) {
                break 'ticks;
            }
            // 2. Commands, at the tick boundary.
            while let Ok(command) = self.commands.pop() {
                if command == Command::Shutdown {
                    break 'ticks;
                }
                self.apply(command);
                self.shared.commands.fetch_add(1, Ordering::Relaxed);
            }
            // 3. The tick.
            self.plant.read(&mut sample);
            if let Some(fault) = self.plant.link_fault() {
                // Latched before the step, so this very tick commands zero flow.
                self.step.latch(fault);
            }
            self.step.step(&sample, &mut record);
            self.plant.write(self.step.flow_cmd(), period_s);
            let compute_ns = match self.clock {
                ClockKind::Virtual => 0,
                ClockKind::Realtime => rt::now_ns().saturating_sub(wake_ns),
            };
            let scheduled_s = match self.clock {
                ClockKind::Virtual => tick as f64 / rate_hz,
                ClockKind::Realtime => slot as f64 / rate_hz,
            };
            record[telemetry::T_S] = scheduled_s;
            record[telemetry::TICK] = tick as f64;
            record[telemetry::LATENESS_NS] = lateness_ns as f64;
            record[telemetry::COMPUTE_NS] = compute_ns as f64;
            record[telemetry::FLAGS] = f64::from(record[telemetry::FLAGS] as u32 | overrun_flag);
            overrun_flag = 0;
            if !self.push(&record) {
                break 'ticks;
            }
            self.publish(&sample, lateness_ns, compute_ns);
            tick += 1;
            self.shared.ticks.store(tick, Ordering::Release);

            // 4. Real-time: the next slot; skip (never replay) the ones already missed.
            if self.clock == ClockKind::Realtime {
                slot += 1;
                let now = rt::now_ns();
                let next_deadline = origin_ns + slot * period_ns;
                if now > next_deadline {
                    let missed = (now - next_deadline) / period_ns + 1;
                    slot += missed;
                    self.shared.skipped.fetch_add(missed, Ordering::Relaxed);
                    self.shared.overruns.fetch_add(1, Ordering::Relaxed);
                    overrun_flag = flags::OVERRUN;
                    overrun_streak += 1;
                    if overrun_fault_streak > 0 && overrun_streak >= overrun_fault_streak {
                        self.step.latch(Fault::Overrun);
                    }
                } else {
                    overrun_streak = 0;
                }
            }
        }
        self.plant.safe_stop();
        self.shared.mode.store(0, Ordering::Release);
        self.shared.finished.store(true, Ordering::Release);
    }

    /// Virtual clock: block (outside any tick) until tick `tick` is granted. False on shutdown.
    fn wait_for_grant(&self, tick: u64) -> bool {
        loop {
            if self.shared.shutdown.load(Ordering::Acquire) {
                return false;
            }
            if tick < self.shared.ticks_granted.load(Ordering::Acquire) {
                return true;
            }
            thread::park_timeout(Duration::from_millis(50));
        }
    }

    fn apply(&mut self, command: Command) {
        let n = self.step.config().n();
        match command {
            Command::SetMode(mode) => self.step.set_mode(mode),
            Command::HoldCurrent => self.step.hold_current(),
            Command::SetGains { g_p, g_i, g_d } => {
                self.step.set_gains(&g_p[..n], &g_i[..n], &g_d[..n]);
            }
            Command::Sim(sim) => {
                self.plant.sim_command(&sim);
            }
            Command::ClearFault => self.step.clear_fault(),
            Command::Shutdown => {}
        }
    }

    /// Push one record. Real-time: drop and count when full. Virtual: wait for room (virtual
    /// time does not pass meanwhile). False only on shutdown while waiting.
    fn push(&mut self, record: &[f64]) -> bool {
        loop {
            if let Ok(mut chunk) = self.ring.write_chunk(record.len()) {
                let (a, b) = chunk.as_mut_slices();
                a.copy_from_slice(&record[..a.len()]);
                b.copy_from_slice(&record[a.len()..]);
                chunk.commit_all();
                return true;
            }
            match self.clock {
                ClockKind::Realtime => {
                    self.shared
                        .telemetry_dropped
                        .fetch_add(1, Ordering::Relaxed);
                    return true;
                }
                ClockKind::Virtual => {
                    if self.shared.shutdown.load(Ordering::Acquire) {
                        return false;
                    }
                    thread::park_timeout(Duration::from_micros(200));
                }
            }
        }
    }

    /// Counters for the handle: relaxed atomics, no allocation.
    fn publish(&self, sample: &Sample, lateness_ns: u64, compute_ns: u64) {
        let s = &self.shared;
        if !sample.fresh {
            s.stale.fetch_add(1, Ordering::Relaxed);
        }
        if self.clock == ClockKind::Realtime {
            s.lateness.record(lateness_ns);
            s.compute.record(compute_ns);
        }
        s.fault
            .store(self.step.fault().map_or(0, |f| f as u8), Ordering::Release);
        s.mode.store(self.step.mode().code(), Ordering::Release);
        if let Some(link) = self.plant.link_stats() {
            s.link_frames_ok.store(link.frames_ok, Ordering::Relaxed);
            s.link_frames_bad.store(link.frames_bad, Ordering::Relaxed);
            s.link_timeouts.store(link.link_timeouts, Ordering::Relaxed);
            s.link_rtt_median_us
                .store(link.rtt_median_us.to_bits(), Ordering::Relaxed);
            s.link_rtt_p99_us
                .store(link.rtt_p99_us.to_bits(), Ordering::Relaxed);
        }
    }
}
