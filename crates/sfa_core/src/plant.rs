//! The robot as the loop sees it: one trait for the simulated plant and the serial pumps.
//!
//! Invariant: `read` and `write` never block and never allocate. They are called on the loop
//! thread inside a tick, once each per tick, `read` before the control step and `write` after it.

/// Most pump channels (actuators) a plant may have. Fixed so samples and commands are `Copy`
/// and cross threads without allocation.
pub const MAX_CHANNELS: usize = 12;
/// Most Cartesian force axes (the reference force sensor reports up to this many).
pub const MAX_AXES: usize = 6;

/// One measurement. Only the first `channels()` / `axes()` entries are meaningful.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Line pressure per channel (kPa), as the transducer reports it (unfiltered).
    pub pressure_kpa: [f64; MAX_CHANNELS],
    /// Pump volume per channel (ml), from the pump's step count.
    pub volume_ml: [f64; MAX_CHANNELS],
    /// True contact force from a reference force/torque sensor (N); NaN where there is none.
    pub force_true_n: [f64; MAX_AXES],
    /// True extension of each actuator from a reference position sensor (mm; the paper's
    /// linear potentiometer on the rail); NaN where there is none.
    pub extension_true_mm: [f64; MAX_CHANNELS],
    /// Device status and fault bits (see `device_flags`); 0 when all is well.
    pub device_flags: u32,
    /// False when no new sample has arrived since the last `read` (the value is the old one).
    pub fresh: bool,
}

impl Default for Sample {
    fn default() -> Self {
        Self {
            pressure_kpa: [0.0; MAX_CHANNELS],
            volume_ml: [0.0; MAX_CHANNELS],
            force_true_n: [f64::NAN; MAX_AXES],
            extension_true_mm: [f64::NAN; MAX_CHANNELS],
            device_flags: 0,
            fresh: false,
        }
    }
}

/// Device status bits carried in `Sample::device_flags` (the serial protocol uses the same bits).
pub mod device_flags {
    /// A pump reached its volume limit (empty or full syringe) and stopped there.
    pub const VOLUME_LIMIT: u32 = 1 << 0;
    /// A pump motor stalled.
    pub const STALL: u32 = 1 << 1;
    /// A limit switch tripped.
    pub const LIMIT_SWITCH: u32 = 1 << 2;
    /// The device measured a pressure over its own limit and stopped.
    pub const OVER_PRESSURE: u32 = 1 << 3;
    /// The device watchdog fired (no valid command in time) and stopped the pumps.
    pub const WATCHDOG: u32 = 1 << 4;
    /// Bits that are faults (latch a fault on the host); VOLUME_LIMIT is only status.
    pub const FAULT_MASK: u32 = STALL | LIMIT_SWITCH | OVER_PRESSURE | WATCHDOG;
}

/// A change to the simulated environment, sent through the loop's command queue so it takes
/// effect at a tick boundary (deterministic on the virtual clock).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SimCommand {
    /// Nothing touches the tip.
    Free,
    /// A constant external load on the tip (N, Cartesian; for the SFA only z counts), e.g.
    /// weights on a cable. Positive z opposes extension.
    Load { force_n: [f64; 3] },
    /// The tip is fixed where it is now, through a stiff fixture and the force sensor.
    Clamp,
    /// The tip is pushed to (clamp anchor or current position) + `offset_mm` through the same
    /// stiff fixture, as by a robot arm.
    Displace { offset_mm: [f64; 3] },
    /// Change the volume of air entrapped in every line (ml at atmospheric pressure).
    AirVolume { ml: f64 },
}

/// A robot: simulated or real pumps behind one interface.
pub trait Plant: Send {
    /// Number of pump channels (actuators), n.
    fn channels(&self) -> usize;
    /// Number of reference force axes reported in `Sample::force_true_n` (0 when none).
    fn axes(&self) -> usize;
    /// The latest measurement. Never blocks.
    fn read(&mut self, out: &mut Sample);
    /// Apply the flow command (ml/s per channel) until the next tick, `period_s` from now.
    /// The simulated plant advances its physics by `period_s` here. Never blocks.
    fn write(&mut self, flow_cmd_ml_s: &[f64], period_s: f64);
    /// Apply a change to the simulated environment. Returns false on real hardware.
    fn sim_command(&mut self, _cmd: &SimCommand) -> bool {
        false
    }
    /// True for the simulated plant (it accepts `sim_command`).
    fn is_simulated(&self) -> bool {
        false
    }
    /// Called once when the loop stops or faults: bring the pumps to zero flow.
    fn safe_stop(&mut self) {}
    /// Link statistics for a serial plant (frames, errors, round trip); None for the simulator.
    fn link_stats(&self) -> Option<LinkStats> {
        None
    }
}

/// Counters of a serial link, as reported in `stats()`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LinkStats {
    pub frames_ok: u64,
    pub frames_bad: u64,
    pub link_timeouts: u64,
    pub rtt_median_us: f64,
    pub rtt_p99_us: f64,
    pub link_lost: bool,
}
