//! `Bench`: the lab around the emulated device (the simulated environment, stalled pumps,
//! the reference force sensor), outside the protocol.

use std::sync::Mutex;

use sfa_core::environment::SimCommand;
use sfa_core::error::ConfigError;
use sfa_core::plant::{MAX_AXES, MAX_CHANNELS};

/// The lab around the emulated device, outside the protocol as a real bench is: what a test or
/// a user does to the simulated robot (clamp it, hang a load), faults injected into the pumps
/// (a stalled motor), and what the lab's reference force sensor and the pumps show. The
/// emulator is not real-time, so plain mutexes do.
#[derive(Debug)]
pub struct Bench {
    pub(super) channels: usize,
    pub(super) pending: Mutex<Vec<SimCommand>>,
    /// Pumps whose motor is stalled (entries past `channels` stay false).
    pub(super) stalled: Mutex<[bool; MAX_CHANNELS]>,
    pub(super) readings: Mutex<BenchReadings>,
    /// The true air in each line (ml) while the washout model runs (`bringup.rs`); None
    /// otherwise. The lab's knowledge, never the host's.
    pub(super) air_ml: Mutex<Option<f64>>,
}

/// What the bench shows after the latest device tick.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BenchReadings {
    /// Pumps of the robot (the meaningful entries of `pump_flow_ml_s`).
    pub channels: usize,
    /// Axes of the simulated force sensor (the meaningful entries of `force_true_n`; 1: z).
    pub axes: usize,
    /// The simulated force/torque sensor (N; NaN where the plant has none).
    pub force_true_n: [f64; MAX_AXES],
    /// The flow each pump is actually driven at (ml/s): zero unless the watchdog is armed,
    /// and zero for a stalled pump. Zero past `channels`.
    pub pump_flow_ml_s: [f64; MAX_CHANNELS],
    /// Each plunger's true distance from its home end stop (ml), whatever the counter says.
    pub plunger_ml: [f64; MAX_CHANNELS],
    /// The volume each pump has delivered to its line (ml): the plunger less what went to the
    /// reservoir. The actuator side's truth, which the valve leaves alone.
    pub line_volume_ml: [f64; MAX_CHANNELS],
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
            air_ml: Mutex::new(None),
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

    /// The true air in each line (ml) while the emulator's washout model runs (`air_ml` set
    /// in its options), None otherwise.
    pub fn air_ml(&self) -> Option<f64> {
        *lock(&self.air_ml)
    }

    pub fn readings(&self) -> BenchReadings {
        *lock(&self.readings)
    }
}

pub(super) fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}
