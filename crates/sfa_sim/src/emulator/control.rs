//! What other threads see of a serving emulator (`EmulatorStats`) and ask of it
//! (`EmulatorControl`: stop, reboot, cut the cable).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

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
    /// The device's boot ID now (a gauge, not a counter; the lab's view of the device).
    pub boot_id: AtomicU64,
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
    pub boot_id: u64,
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
            boot_id: get(&self.boot_id),
        }
    }
}

pub(super) fn bump(counter: &AtomicU64) {
    counter.fetch_add(1, Ordering::Relaxed);
}

/// Requests to a serving [`Emulator`](super::Emulator) from any thread: stop serving, reboot the device, cut the
/// cable for a while. `serve` looks at them at every turn of its loop (at least once per device
/// period); the cut also at every read and every write, so it takes effect at once.
#[derive(Debug)]
pub struct EmulatorControl {
    pub(super) stop: AtomicBool,
    pub(super) reset: AtomicBool,
    /// End of the cable cut, ns since `epoch`; the cable is cut while now < this (0: never).
    pub(super) cut_until_ns: AtomicU64,
    pub(super) epoch: Instant,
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
    /// [`Emulator::serve`](super::Emulator::serve)); [`EmulatorStats::resets`] counts the reboots done. Requests made
    /// before `serve` gets to them merge into one reboot.
    pub fn reset(&self) {
        self.reset.store(true, Ordering::Release);
    }

    /// Ask for a device reboot and wait until the serving thread has done it (`stats` of the
    /// same emulator counts it, within one device period). False if not within `timeout`.
    pub fn reset_and_wait(&self, stats: &EmulatorStats, timeout: Duration) -> bool {
        let before = stats.snapshot().resets;
        self.reset();
        let deadline = Instant::now() + timeout;
        while stats.snapshot().resets == before {
            if Instant::now() > deadline {
                return false;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        true
    }

    /// Take a pending reset request (true once per request).
    pub(super) fn take_reset(&self) -> bool {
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

    pub(super) fn now_ns(&self) -> u64 {
        u64::try_from(self.epoch.elapsed().as_nanos()).unwrap_or(u64::MAX)
    }
}
