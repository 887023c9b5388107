//! The loop thread and the handle that owns it.

use std::sync::{Mutex, MutexGuard};
use std::time::Duration;

use crate::control::Mode;
use crate::plant::MAX_CHANNELS;

pub mod histogram;
pub mod sched;
/// The telemetry record's layout (at the crate root, below `control`, which writes it).
pub use crate::telemetry;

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
/// Changes to a simulated robot's environment go beside it, through `environment::SimChannel`;
/// the two test hooks exist only with the `test-hooks` feature (sfa_py turns it on).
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
    /// Whether the tip may be in contact (out of contact the online update may run).
    SetContact(bool),
    /// Start the trajectory queued with this id in the play ring (`play`).
    Play {
        id: u64,
    },
    ClearFault,
    Shutdown,
    /// Test hook (feature `test-hooks`): the loop thread panics at this tick boundary.
    #[cfg(feature = "test-hooks")]
    InjectPanic,
    /// Test hook (feature `test-hooks`): this tick overruns by `periods` whole periods, as if
    /// the thread had been descheduled. Real-time: the tick sleeps that long. Virtual: that
    /// many slots are skipped (counted, and their physics run), deterministically.
    #[cfg(feature = "test-hooks")]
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

/// Lock a mutex of the handle or of one of its parts. No code path panics while holding one,
/// but a poisoned lock still holds consistent data (each critical section is a copy), so take
/// it.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

mod drain;
mod handle;
mod latest;
mod play;
mod stats;
mod tap;
mod worker;

pub use handle::{check_config, LoopHandle};
pub use latest::LatestFeed;
pub use stats::Stats;
pub use tap::{Queued, QueuedCommand, TapConsumer};
