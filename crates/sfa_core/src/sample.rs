//! One measurement of a plant (`Sample`) and the sizes that bound it: below `control`, `plant`
//! and `runtime`, which all read it.

/// Most pump channels (actuators) a plant may have: as many as a protocol frame carries.
pub use sfa_proto::MAX_CHANNELS;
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
    /// True torque from the same sensor (N m, about x, y, z); NaN where there is none.
    pub torque_true_nm: [f64; 3],
    /// True extension of each actuator from a reference position sensor (mm; the paper's
    /// linear potentiometer on the rail); NaN where there is none.
    pub extension_true_mm: [f64; MAX_CHANNELS],
    /// Device status and fault bits (see `device_flags`); 0 when all is well.
    pub device_flags: u32,
    /// False when no new sample has arrived since the last `read` (the value is the old one).
    pub fresh: bool,
    /// When it was measured, on the plant's own clock (s): the device clock on a serial link
    /// (unwrapped), the physics time in the simulator. Differences of it are the honest time
    /// step for flow and the PID derivative, whatever the loop's ticks did.
    pub time_s: f64,
    /// The same instant on the host's CLOCK_MONOTONIC (ns), for a plant that is a separate
    /// device (serial: the device time mapped through the smallest transit delay seen, so a
    /// backlog delivered late is seen as old). The loop judges link loss from it. None for
    /// in-process plants (the simulator), where a stale streak decides instead.
    pub host_time_ns: Option<u64>,
    /// Pump flow as the device measured it (ml/s); NaN where the plant does not report it.
    /// Used instead of differentiating the volume where present.
    pub flow_ml_s: [f64; MAX_CHANNELS],
}

impl Default for Sample {
    fn default() -> Self {
        Self {
            pressure_kpa: [0.0; MAX_CHANNELS],
            volume_ml: [0.0; MAX_CHANNELS],
            force_true_n: [f64::NAN; MAX_AXES],
            torque_true_nm: [f64::NAN; 3],
            extension_true_mm: [f64::NAN; MAX_CHANNELS],
            device_flags: 0,
            fresh: false,
            time_s: 0.0,
            host_time_ns: None,
            flow_ml_s: [f64::NAN; MAX_CHANNELS],
        }
    }
}

/// Device status bits carried in `Sample::device_flags`: the protocol's own.
pub use sfa_proto::device_flags;
