//! The loop thread and the handle that owns it.
//!
//! ```text
//!  handle (any thread)                 loop thread "sfa-loop"
//!   estop() ── atomic flag ─────────────► latched at the next tick (+ LinkControl::estop: STOP now)
//!   send(Command) ── SPSC queue ────────► drain commands at the tick boundary
//!                                          plant.read → supervise → ControlStep::step → plant.write
//!   take_telemetry() ◄── pending ◄─ drain ◄── SPSC telemetry ring (full: drop and count)
//!                    (real-time: thread "sfa-telemetry" drains; virtual: the waiting caller)
//!   stats(), fault() ◄── atomics ─────── counters, histograms, the fault
//! ```
//!
//! One code path for both clocks. Real-time: ticks on an absolute CLOCK_MONOTONIC grid; a tick
//! that ends past the next deadline is an overrun and the missed slots are skipped and
//! counted, never replayed, so `slots == ticks + skipped` always (the simulator runs the
//! physics of the skipped slots, as a real robot keeps moving). Virtual: no sleeping; the loop
//! runs exactly the ticks the handle grants (`run_ticks`), `t_s = slot / rate_hz`, and waits
//! for ring space instead of dropping (virtual time stands still while it waits), so a seed
//! gives the same telemetry bit for bit.
//!
//! Invariants:
//! - inside a tick: no allocation, no lock, no syscall but the clock;
//! - the handle is `Sync`: every method takes `&self`, and no lock it holds is held across a
//!   wait, a join or a call back into the caller (`keep_going`), so a caller that holds the GIL
//!   while another thread waits in `run_for` is never blocked for longer than a record copy;
//! - real-time: the records held for the caller (ring + drained) never exceed
//!   `telemetry_capacity`; past that the oldest drained ones are dropped and counted. Virtual:
//!   nothing is ever dropped;
//! - a loop thread that panics latches `internal_error`, stops the plant and marks itself
//!   finished: every waiting call then returns an error instead of spinning.

use std::collections::VecDeque;
use std::panic::{self, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};
use std::thread::{self, JoinHandle, Thread};
use std::time::{Duration, Instant};

use crate::control::{ControlStep, ControllerConfig, Fault, Mode};
use crate::error::CoreError;
use crate::plant::{LinkControl, LinkStats, Plant, Sample, SimCommand, MAX_CHANNELS};

pub mod histogram;
pub mod sched;
pub mod telemetry;

use histogram::{Histogram, Summary};
use sched::{RealtimeOptions, RealtimeReport};
use telemetry::{flags, Layout};

/// Which clock drives the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClockKind {
    /// Advances exactly one period per tick, without sleeping: faster than real time.
    Virtual,
    /// Wall time on CLOCK_MONOTONIC.
    Realtime,
}

impl ClockKind {
    /// As Python names it: "virtual" | "realtime".
    pub fn name(&self) -> &'static str {
        match self {
            ClockKind::Virtual => "virtual",
            ClockKind::Realtime => "realtime",
        }
    }

    /// The clock called `name`; the error names the field `clock`.
    pub fn from_name(name: &str) -> Result<Self, crate::ConfigError> {
        [ClockKind::Virtual, ClockKind::Realtime]
            .into_iter()
            .find(|c| c.name() == name)
            .ok_or_else(|| {
                crate::ConfigError::new(
                    "clock",
                    format!("must be 'virtual' or 'realtime'; got {name:?}"),
                )
            })
    }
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
    /// Test hook: the loop thread panics at this tick boundary.
    InjectPanic,
    /// Test hook: this tick overruns by `periods` whole periods, as if the thread had been
    /// descheduled. Real-time: the tick busy-waits that long. Virtual: that many slots are
    /// skipped (counted, and their physics run), deterministically.
    InjectStall {
        periods: u32,
    },
}

const COMMAND_QUEUE_CAPACITY: usize = 256;
/// How often the real-time drain thread empties the ring.
const DRAIN_INTERVAL: Duration = Duration::from_millis(10);
/// Longest `clear_fault` waits for the loop to apply it (real-time; about 250 ticks).
const CLEAR_FAULT_WAIT: Duration = Duration::from_secs(1);
/// How often a waiting caller runs `keep_going` (e.g. Python's signal check, which takes the GIL).
const KEEP_GOING_INTERVAL: Duration = Duration::from_millis(20);

/// Counters shared between the loop thread (sole writer, but for the flags the handle sets) and
/// the handle (reader).
#[derive(Default)]
struct Shared {
    ticks: AtomicU64,
    overruns: AtomicU64,
    skipped: AtomicU64,
    stale: AtomicU64,
    telemetry_dropped: AtomicU64,
    commands: AtomicU64,
    link_timeouts: AtomicU64,
    /// Virtual clock: the loop may run while `ticks < ticks_granted`.
    ticks_granted: AtomicU64,
    /// Set by the handle: the loop ends at its next wake.
    shutdown: AtomicBool,
    /// Set by the handle (`estop`), cleared by `clear_fault`: the loop latches `estop`.
    estop: AtomicBool,
    /// Set by the loop thread as its last act (normal end or panic).
    finished: AtomicBool,
    fault: AtomicU8,
    mode: AtomicU8,
    lateness: Histogram,
    compute: Histogram,
    link_frames_ok: AtomicU64,
    link_frames_bad: AtomicU64,
    link_rtt_median_us: AtomicU64,
    link_rtt_p99_us: AtomicU64,
    realtime: OnceLock<RealtimeReport>,
    panic_message: OnceLock<String>,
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
    /// Times the loop latched `link_lost` because the newest sample was too old.
    pub link_timeouts: u64,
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

/// Records drained from the ring and not yet taken, flat (`width` f64 per record).
struct Pending {
    ring: rtrb::Consumer<f64>,
    records: VecDeque<f64>,
    /// Most records kept (real-time); None keeps everything (virtual clock).
    limit_records: Option<usize>,
}

impl Pending {
    /// Move every complete record from the ring; past the limit drop the oldest, adding them
    /// to `dropped`.
    fn drain(&mut self, width: usize, dropped: &AtomicU64) {
        let available = self.ring.slots() / width * width;
        if available > 0 {
            let chunk = self
                .ring
                .read_chunk(available)
                .expect("slots() said these are readable");
            let (a, b) = chunk.as_slices();
            self.records.extend(a);
            self.records.extend(b);
            chunk.commit_all();
        }
        let Some(limit) = self.limit_records else {
            return;
        };
        let excess = (self.records.len() / width).saturating_sub(limit);
        self.records.drain(..excess * width);
        dropped.fetch_add(excess as u64, Ordering::Relaxed);
    }
}

/// The loop thread and, on the real-time clock, the drain thread.
type Threads = (JoinHandle<()>, Option<JoinHandle<()>>);

/// Owns the loop thread. Dropping it sends Shutdown and joins.
pub struct LoopHandle {
    shared: Arc<Shared>,
    commands: Mutex<rtrb::Producer<Command>>,
    pending: Arc<Mutex<Pending>>,
    loop_thread: Thread,
    threads: Mutex<Option<Threads>>,
    cfg: Mutex<ControllerConfig>,
    rate_hz: f64,
    layout: Layout,
    clock: ClockKind,
    simulated: bool,
    link: Option<Arc<dyn LinkControl>>,
    has_link_stats: bool,
}

/// Lock a mutex of the handle. No code path panics while holding one, but a poisoned lock
/// still holds consistent data (each critical section is a copy), so take it.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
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
        plant.check_config(&cfg)?;
        let layout = Layout::new(cfg.n(), cfg.m());
        let width = layout.width();
        let simulated = plant.is_simulated();
        let link = plant.link();
        let has_link_stats = plant.link_stats().is_some();
        // Real-time: the ring holds up to a second of records (at most half the capacity), the
        // drained buffer the rest, so both together never exceed `telemetry_capacity`.
        let (ring_records, limit_records) = match clock {
            ClockKind::Virtual => (cfg.telemetry_capacity, None),
            ClockKind::Realtime => {
                let ring = (cfg.rate_hz.ceil() as usize).clamp(1, cfg.telemetry_capacity / 2);
                (ring, Some(cfg.telemetry_capacity - ring))
            }
        };
        let (cmd_tx, cmd_rx) = rtrb::RingBuffer::new(COMMAND_QUEUE_CAPACITY);
        let (tel_tx, tel_rx) = rtrb::RingBuffer::new(ring_records * width);
        let shared = Arc::new(Shared::default());
        let worker = Worker {
            shared: shared.clone(),
            plant,
            step: ControlStep::new(cfg.clone()),
            commands: cmd_rx,
            ring: tel_tx,
            clock,
            realtime: realtime.clone(),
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
            rate_hz: cfg.rate_hz,
            cfg: Mutex::new(cfg),
            layout,
            clock,
            simulated,
            link,
            has_link_stats,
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
        self.simulated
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
        Ok(())
    }

    pub fn set_volume(&self, volume_ml: &[f64]) -> Result<(), CoreError> {
        let mode = Mode::volume_hold(volume_ml, &lock(&self.cfg))?;
        self.send(Command::SetMode(mode))
    }

    pub fn set_force(&self, force_n: &[f64]) -> Result<(), CoreError> {
        let mode = Mode::force(force_n, &lock(&self.cfg))?;
        self.send(Command::SetMode(mode))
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

    /// E-stop from any thread or a signal handler: never blocks, never allocates. The loop
    /// latches `estop` at its next tick (zero flow); a serial link sends STOP at once, without
    /// waiting for that tick. Works whether or not the loop is running.
    pub fn estop(&self) {
        self.shared.estop.store(true, Ordering::Release);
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
    pub fn clear_fault(&self) -> Result<(), CoreError> {
        if !self.is_running() {
            return Err(self.not_running());
        }
        if let (Some(link), Some(fault)) = (&self.link, self.fault()) {
            if fault.needs_reconnect() {
                link.reconnect()?;
            }
        }
        self.shared.estop.store(false, Ordering::Release);
        if let Some(link) = &self.link {
            link.release_estop();
        }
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
        Ok(())
    }

    pub fn sim(&self, command: SimCommand) -> Result<(), CoreError> {
        if !self.simulated {
            return Err(CoreError::NotSimulated);
        }
        self.send(Command::Sim(command))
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
        cfg.g_p.copy_from_slice(g_p);
        cfg.g_i.copy_from_slice(g_i);
        cfg.g_d.copy_from_slice(g_d);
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
    }
}

impl Drop for LoopHandle {
    fn drop(&mut self) {
        self.stop();
    }
}

/// The real-time drain thread: empties the ring every `DRAIN_INTERVAL` into the bounded
/// pending buffer, so the newest records are kept however rarely the caller takes them. Ends
/// when the loop has finished.
fn spawn_drainer(
    shared: Arc<Shared>,
    pending: Arc<Mutex<Pending>>,
    width: usize,
) -> Result<JoinHandle<()>, CoreError> {
    thread::Builder::new()
        .name("sfa-telemetry".into())
        .spawn(move || loop {
            let finished = shared.finished.load(Ordering::Acquire);
            lock(&pending).drain(width, &shared.telemetry_dropped);
            if finished {
                return;
            }
            thread::park_timeout(DRAIN_INTERVAL);
        })
        .map_err(|e| CoreError::Thread(format!("sfa-telemetry: {e}")))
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

/// The text of a panic payload.
fn panic_text(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic without a message".to_string())
}

impl Worker {
    /// The thread's body: the ticks, guarded. Whatever ends them (shutdown, or a panic), the
    /// plant is driven to a safe stop and the loop is marked finished, in that order.
    fn run(mut self) {
        let ticks = panic::catch_unwind(AssertUnwindSafe(|| self.ticks()));
        if let Err(payload) = ticks {
            let _ = self.shared.panic_message.set(panic_text(payload.as_ref()));
            self.shared
                .fault
                .store(Fault::InternalError as u8, Ordering::Release);
            if self.shared.realtime.get().is_none() {
                let _ = self.shared.realtime.set(RealtimeReport::default());
            }
        }
        if let Some(link) = self.plant.link() {
            link.estop(); // STOP on the wire at once, whatever state the tick left
        }
        let _ = panic::catch_unwind(AssertUnwindSafe(|| self.plant.safe_stop()));
        self.shared.mode.store(0, Ordering::Release);
        self.shared.finished.store(true, Ordering::Release);
    }

    fn ticks(&mut self) {
        if self.clock == ClockKind::Realtime {
            let mut report = sched::apply(&self.realtime);
            self.raise_io_priority(&mut report);
            let _ = self.shared.realtime.set(report);
        }
        let width = self.step.layout().width();
        let rate_hz = self.step.config().rate_hz;
        let period_s = 1.0 / rate_hz;
        let period_ns = (1e9 / rate_hz).round() as u64;
        let spin_ns = u64::from(self.step.config().spin_us) * 1000;
        let overrun_fault_streak = self.step.config().overrun_fault_streak;
        let link_timeout_ns = self
            .plant
            .link_timeout_periods()
            .map(|periods| u64::from(periods) * period_ns);
        // Allocated here, once: the tick reuses them.
        let mut record = vec![0.0; width];
        let mut sample = Sample::default();

        let origin_ns = sched::now_ns() + period_ns;
        let mut slot: u64 = 0; // index of the grid slot of the next tick
        let mut tick: u64 = 0;
        let mut overrun_streak: u32 = 0;
        let mut overrun_flag = 0u32;
        // The link's age is judged from here on: a sample older than the loop's first tick
        // (or the last clear_fault) counts as of that instant, so start-up is not a timeout.
        let mut link_clock_from_ns = origin_ns;
        let mut stall_periods: u32 = 0;

        'ticks: loop {
            // 1. Wait for the tick's slot.
            let deadline_ns = origin_ns + slot * period_ns;
            let (lateness_ns, wake_ns) = match self.clock {
                ClockKind::Virtual => {
                    if !self.wait_for_grant(tick) {
                        break 'ticks;
                    }
                    (0, 0)
                }
                ClockKind::Realtime => {
                    sched::sleep_until(deadline_ns, spin_ns);
                    let now = sched::now_ns();
                    (now.saturating_sub(deadline_ns), now)
                }
            };
            if self.shared.shutdown.load(Ordering::Acquire) {
                break 'ticks;
            }
            // 2. Commands, at the tick boundary; then the e-stop flag, which wins over them.
            while let Ok(command) = self.commands.pop() {
                match command {
                    Command::Shutdown => break 'ticks,
                    Command::InjectPanic => panic!("injected by a test (Command::InjectPanic)"),
                    Command::InjectStall { periods } => stall_periods = periods,
                    Command::ClearFault => {
                        self.step.clear_fault();
                        link_clock_from_ns = deadline_ns;
                    }
                    other => self.apply(other),
                }
                self.shared.commands.fetch_add(1, Ordering::Relaxed);
            }
            if self.shared.estop.load(Ordering::Acquire) {
                self.step.latch(Fault::Estop);
            }
            // 3. The tick. Link faults are latched before the step, so this very tick commands
            // zero flow.
            self.plant.read(&mut sample);
            if let Some(fault) = self.plant.link_fault() {
                self.step.latch(fault);
            }
            if let (Some(sampled_ns), Some(limit_ns)) = (sample.host_time_ns, link_timeout_ns) {
                // Age at the tick's deadline, not at its wake: when the whole host stalled, the
                // loop and the I/O thread woke late together, and the samples waiting in the
                // port are not yet read. A frozen host still faults: the device's watchdog flag
                // latches on resume, and the next tick, on time again, judges the link anew.
                let age_ns = deadline_ns.saturating_sub(sampled_ns.max(link_clock_from_ns));
                if age_ns > limit_ns {
                    sample.fresh = false; // a late backlog is not new information
                    if self.step.fault().is_none() {
                        self.shared.link_timeouts.fetch_add(1, Ordering::Relaxed);
                    }
                    self.step.latch(Fault::LinkLost);
                }
            }
            self.step.step(&sample, &mut record);
            self.plant.write(self.step.flow_cmd(), period_s);
            if stall_periods > 0 && self.clock == ClockKind::Realtime {
                let until = sched::now_ns() + u64::from(stall_periods) * period_ns;
                while sched::now_ns() < until {
                    std::hint::spin_loop();
                }
            }
            let compute_ns = match self.clock {
                ClockKind::Virtual => 0,
                ClockKind::Realtime => sched::now_ns().saturating_sub(wake_ns),
            };
            record[telemetry::T_S] = slot as f64 / rate_hz;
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

            // 4. The next slot; skip (never replay) the ones already missed. Virtual: only an
            // injected stall misses slots.
            slot += 1;
            let missed = match self.clock {
                ClockKind::Virtual => u64::from(stall_periods),
                ClockKind::Realtime => {
                    let now = sched::now_ns();
                    let next_deadline = origin_ns + slot * period_ns;
                    if now > next_deadline {
                        (now - next_deadline) / period_ns + 1
                    } else {
                        0
                    }
                }
            };
            stall_periods = 0;
            if missed > 0 {
                slot += missed;
                self.plant.elapse(missed as f64 * period_s);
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

    /// A serial plant's I/O thread gets SCHED_FIFO one below the loop's, where the loop got it.
    fn raise_io_priority(&self, report: &mut RealtimeReport) {
        let (Some(link), Some(priority)) = (self.plant.link(), report.fifo_priority) else {
            return;
        };
        let io_priority = (priority - 1).max(1);
        match link.set_io_priority(io_priority) {
            Ok(()) => report.io_fifo_priority = Some(io_priority),
            Err(why) => report.refused.push(format!(
                "I/O thread SCHED_FIFO priority {io_priority}: {why}"
            )),
        }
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
            // Handled in the tick itself.
            Command::ClearFault
            | Command::Shutdown
            | Command::InjectPanic
            | Command::InjectStall { .. } => {}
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
            s.link_rtt_median_us
                .store(link.rtt_median_us.to_bits(), Ordering::Relaxed);
            s.link_rtt_p99_us
                .store(link.rtt_p99_us.to_bits(), Ordering::Relaxed);
        }
    }
}
