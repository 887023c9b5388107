//! `Worker`: everything the loop thread owns, and its ticks on either clock.

use std::panic::AssertUnwindSafe;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;
use std::{panic, thread};

use super::sched::{RealtimeOptions, RealtimeReport};
use super::stats::LoopShared;
use super::telemetry::flags;
use super::{sched, telemetry, ClockKind, Command};
use crate::control::config::RuntimeConfig;
use crate::control::{ControlStep, Fault};
use crate::plant::{Plant, Sample};

/// Everything the loop thread owns.
pub(super) struct Worker {
    pub(super) shared: Arc<LoopShared>,
    pub(super) plant: Box<dyn Plant>,
    pub(super) step: ControlStep,
    /// The configuration's runtime section (the step has the rest).
    pub(super) runtime: RuntimeConfig,
    pub(super) commands: rtrb::Consumer<Command>,
    pub(super) ring: rtrb::Producer<f64>,
    /// The recording tap (`tap`): pushed to only while `LoopShared::tap_active`.
    pub(super) tap: rtrb::Producer<f64>,
    /// Trajectories: taken at `Command::Play`, played before each step (`play`).
    pub(super) player: super::play::Player,
    pub(super) clock: ClockKind,
    pub(super) realtime: RealtimeOptions,
    /// The newest record for live views (`latest`): overwritten each tick while one reads.
    pub(super) latest: Arc<super::latest::LatestSlot>,
}

/// The text of a panic payload.
pub(super) fn panic_text(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic without a message".to_string())
}

impl Worker {
    /// The thread's body: the ticks, guarded. Whatever ends them (shutdown, or a panic), the
    /// plant is driven to a safe stop and the loop is marked finished, in that order.
    pub(super) fn run(mut self) {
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

    pub(super) fn ticks(&mut self) {
        if self.clock == ClockKind::Realtime {
            let mut report = sched::apply(&self.realtime);
            self.raise_io_priority(&mut report);
            let _ = self.shared.realtime.set(report);
        }
        let width = self.step.layout().width();
        let rate_hz = self.step.config().law.rate_hz;
        let period_s = 1.0 / rate_hz;
        let period_ns = (1e9 / rate_hz).round() as u64;
        let spin_ns = u64::from(self.runtime.spin_us) * 1000;
        let overrun_fault_streak = self.step.config().limits.overrun_fault_streak;
        let link_timeout_ns = self
            .plant
            .link_timeout_periods()
            .map(|periods| u64::from(periods) * period_ns);
        // Allocated here, once: the tick reuses them.
        let mut record = vec![0.0; width];
        let mut sample = Sample::default();

        let origin_ns = sched::now_ns() + period_ns;
        // The same instant (slot 0's deadline, t_s = 0) in wall-clock time, for recordings.
        let _ = self
            .shared
            .origin_unix_ns
            .set(sched::unix_now_ns() + period_ns);
        let mut slot: u64 = 0; // index of the grid slot of the next tick
        let mut tick: u64 = 0;
        let mut overrun_streak: u32 = 0;
        let mut overrun_flag = 0u32;
        // The link's age is judged from here on: a sample older than the loop's first tick
        // (or the last clear_fault) counts as of that instant, so start-up is not a timeout.
        let mut link_clock_from_ns = origin_ns;
        let mut stall_periods: u32 = 0;
        // Set when a shutdown arrives with an e-stop not yet latched: this tick latches it and
        // is the last (see `estop_unlatched`).
        let mut last_tick = false;

        'ticks: loop {
            // 1. Wait for the tick's slot.
            let deadline_ns = origin_ns + slot * period_ns;
            let (lateness_ns, wake_ns) = match self.clock {
                ClockKind::Virtual => {
                    if !self.wait_for_grant(tick) {
                        if !self.estop_unlatched() {
                            break 'ticks;
                        }
                        last_tick = true;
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
                if !self.estop_unlatched() {
                    break 'ticks;
                }
                last_tick = true;
            }
            // 2. Commands, at the tick boundary; then the e-stop flag, which wins over them.
            while let Ok(command) = self.commands.pop() {
                match command {
                    Command::Shutdown if !self.estop_unlatched() => break 'ticks,
                    Command::Shutdown => {
                        last_tick = true;
                        break; // the commands after it are not for this loop
                    }
                    #[cfg(feature = "test-hooks")]
                    Command::InjectPanic => panic!("injected by a test (Command::InjectPanic)"),
                    #[cfg(feature = "test-hooks")]
                    Command::InjectStall { periods } => stall_periods = periods,
                    Command::ClearFault => {
                        self.player.end(&self.shared);
                        self.step.clear_fault();
                        link_clock_from_ns = deadline_ns;
                    }
                    Command::Play { id } => self.player.start(id, slot, &self.shared),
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
                if supersedes(fault, self.step.fault()) {
                    self.step.clear_fault(); // idle and zero flow already; relatched at once
                }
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
            // A trajectory sets this tick's setpoint (or ends, on a fault latched above).
            let knot_flag = self.player.tick(slot, &mut self.step, &self.shared);
            self.step.step(&sample, &mut record);
            self.plant.write(self.step.flow_cmd(), period_s);
            if stall_periods > 0 && self.clock == ClockKind::Realtime {
                // Sleep, not spin: a descheduled thread holds no CPU, so the stall leaves the
                // I/O thread the core it would have (a spin took it from the I/O thread on a
                // loaded 2-core machine, which no real stall does).
                let stall_ns = u64::from(stall_periods) * period_ns;
                std::thread::sleep(std::time::Duration::from_nanos(stall_ns));
            }
            let compute_ns = match self.clock {
                ClockKind::Virtual => 0,
                ClockKind::Realtime => sched::now_ns().saturating_sub(wake_ns),
            };
            record[telemetry::T_S] = slot as f64 / rate_hz;
            record[telemetry::TICK] = telemetry::int_slot(tick as i64);
            record[telemetry::LATENESS_NS] = telemetry::int_slot(lateness_ns as i64);
            record[telemetry::COMPUTE_NS] = telemetry::int_slot(compute_ns as i64);
            let flags = telemetry::slot_int(record[telemetry::FLAGS])
                | i64::from(overrun_flag)
                | i64::from(knot_flag);
            record[telemetry::FLAGS] = telemetry::int_slot(flags);
            overrun_flag = 0;
            if !self.push(&record) || !self.push_tap(&record, last_tick) {
                break 'ticks;
            }
            self.latest.write(&record);
            self.publish(&sample, lateness_ns, compute_ns);
            tick += 1;
            self.shared.ticks.store(tick, Ordering::Release);
            if last_tick {
                break 'ticks;
            }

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
    pub(super) fn raise_io_priority(&self, report: &mut RealtimeReport) {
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

    /// An `estop()` arrived that no tick has latched yet. A shutdown then runs one more tick,
    /// which latches it, commands zero flow and records it, so the telemetry and every
    /// recording end with the e-stop that ended the run (Ctrl-C e-stops and stops at once,
    /// usually between two ticks). Only when no other fault is latched: a fault already
    /// latched has zeroed the pumps and its records say so.
    fn estop_unlatched(&self) -> bool {
        self.shared.estop.load(Ordering::Acquire) && self.step.fault().is_none()
    }

    /// Virtual clock: block (outside any tick) until tick `tick` is granted. False on shutdown.
    pub(super) fn wait_for_grant(&self, tick: u64) -> bool {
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

    pub(super) fn apply(&mut self, command: Command) {
        let n = self.step.config().n();
        match command {
            // A mode asked for ends the trajectory being played.
            Command::SetMode(mode) => {
                self.player.end(&self.shared);
                self.step.set_mode(mode);
            }
            Command::HoldCurrent => {
                self.player.end(&self.shared);
                self.step.hold_current();
            }
            Command::SetGains { g_p, g_i, g_d } => {
                self.step.set_gains(&g_p[..n], &g_i[..n], &g_d[..n]);
            }
            Command::SetContact(in_contact) => self.step.set_in_contact(in_contact),
            // Handled in the tick itself.
            Command::ClearFault | Command::Play { .. } | Command::Shutdown => {}
            #[cfg(feature = "test-hooks")]
            Command::InjectPanic | Command::InjectStall { .. } => {}
        }
    }

    /// Push one record. Real-time: drop and count when full. Virtual: wait for room (virtual
    /// time does not pass meanwhile). False only on shutdown while waiting.
    pub(super) fn push(&mut self, record: &[f64]) -> bool {
        loop {
            if try_write(&mut self.ring, record) {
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

    /// Push one record to the recording tap while a consumer is attached. Real-time: drop and
    /// count when full. Virtual: wait for room while the consumer stays attached. False only
    /// on shutdown while waiting, and not while an e-stop is still to be recorded
    /// (`estop_unlatched`, or `last_tick`, the tick that latched it): the recorder drains the
    /// tap until the loop has finished (and a consumer that goes deactivates it), so waiting
    /// ends, and the recording ends with the e-stop even when the recorder is the slower.
    pub(super) fn push_tap(&mut self, record: &[f64], last_tick: bool) -> bool {
        loop {
            if !self.shared.tap_active.load(Ordering::Acquire) {
                return true;
            }
            if try_write(&mut self.tap, record) {
                return true;
            }
            match self.clock {
                ClockKind::Realtime => {
                    self.shared.tap_dropped.fetch_add(1, Ordering::Relaxed);
                    return true;
                }
                ClockKind::Virtual => {
                    let estop_to_record = last_tick || self.estop_unlatched();
                    if self.shared.shutdown.load(Ordering::Acquire) && !estop_to_record {
                        return false;
                    }
                    thread::park_timeout(Duration::from_micros(200));
                }
            }
        }
    }

    /// Counters for the handle: relaxed atomics, no allocation.
    pub(super) fn publish(&self, sample: &Sample, lateness_ns: u64, compute_ns: u64) {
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
        s.online_updates
            .store(self.step.online_updates(), Ordering::Relaxed);
        let cfg = self.step.config();
        for i in 0..cfg.n() {
            s.online_k_v[i].store(cfg.law.k_v[(i, i)].to_bits(), Ordering::Relaxed);
            s.online_p0[i].store(cfg.law.p0[i].to_bits(), Ordering::Relaxed);
        }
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

/// Write one whole record into a ring if it has room for all of it (a record is never split
/// across a full ring); false when it has not.
fn try_write(ring: &mut rtrb::Producer<f64>, record: &[f64]) -> bool {
    match ring.write_chunk(record.len()) {
        Ok(mut chunk) => {
            let (a, b) = chunk.as_mut_slices();
            a.copy_from_slice(&record[..a.len()]);
            b.copy_from_slice(&record[a.len()..]);
            chunk.commit_all();
            true
        }
        Err(_) => false,
    }
}

/// True when the link's fault `link` replaces the loop's latched `latched`: a `device_reset`
/// found by the reconnect that was clearing a `link_lost` or `device_watchdog` says more (the
/// device rebooted, its volume counters restarted) and is what the next `clear_fault` must
/// answer. Any other latched fault (an e-stop, a pressure limit) stays first.
pub(super) fn supersedes(link: Fault, latched: Option<Fault>) -> bool {
    link == Fault::DeviceReset
        && matches!(latched, Some(Fault::LinkLost) | Some(Fault::DeviceWatchdog))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_reset_supersedes_only_the_link_faults_it_explains() {
        assert!(supersedes(Fault::DeviceReset, Some(Fault::LinkLost)));
        assert!(supersedes(Fault::DeviceReset, Some(Fault::DeviceWatchdog)));
        assert!(!supersedes(Fault::DeviceReset, Some(Fault::Estop)));
        assert!(!supersedes(Fault::DeviceReset, Some(Fault::OverPressure)));
        assert!(!supersedes(Fault::DeviceReset, None));
        assert!(!supersedes(Fault::LinkLost, Some(Fault::DeviceWatchdog)));
    }
}
