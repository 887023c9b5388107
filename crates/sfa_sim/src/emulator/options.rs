//! The emulated device's parameters (`EmulatorOptions`) and their checks.

use std::time::Duration;

use sfa_core::control::ControllerConfig;
use sfa_core::error::ConfigError;
use sfa_proto::{SERIAL_NUMBER_LEN, WATCHDOG_MIN_MS};

use super::bringup::BringupOptions;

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
    /// Whether the device has the HOST_CLOCKED capability (protocol v2 revision 1): it
    /// advertises it in the reply to an extended HELLO and, when the host asks for it, answers
    /// every accepted command with a SAMPLE instead of streaming on its own clock. False: a
    /// device that can only free-run (it still speaks revision 1 and advertises nothing).
    pub host_clocking: bool,
    /// Revision of protocol v2 the device speaks: 1 (capability negotiation, the default) or
    /// 0 (an older firmware: an extended HELLO is refused with BAD_LENGTH, as its decoder
    /// knows only the empty HELLO). A test aid for a host's fallback.
    pub protocol_revision: u8,
    /// The bring-up hardware (revision 2): reservoir valves, home switches, the entrapped air
    /// and its washout, a transducer offset (`bringup.rs`). Default: none of it, the device as
    /// before revision 2.
    pub bringup: BringupOptions,
    /// Protocol version the device speaks: 3 (the default: its HELLO reply carries its serial
    /// number and boot ID) or 2 (an older firmware without identity, for a host's
    /// compatibility path; then `protocol_revision` says which revision of version 2).
    pub protocol_version: u8,
    /// The board's serial number (protocol v3): on hardware the MCU's 96-bit unique ID.
    /// Default [`DEFAULT_SERIAL`]; give each emulated board of one robot its own.
    pub serial: [u8; SERIAL_NUMBER_LEN],
}

/// The emulator's default serial number: the ASCII bytes of "SOFTFORCEEMU"
/// (534F4654464F524345454D55), so it is recognisable in a port listing. Every emulator started
/// with it is the same board: a new one on the same port is that board rebooted.
pub const DEFAULT_SERIAL: [u8; SERIAL_NUMBER_LEN] = *b"SOFTFORCEEMU";

/// A device that fits the paper's configurations: its limits are the paper config's own
/// (`ControllerConfig::sfa_paper`: 250 Hz, 5 ml/s, 0..5 ml, 800 kPa), read from there so
/// the two cannot drift apart.
impl Default for EmulatorOptions {
    fn default() -> Self {
        let paper = ControllerConfig::sfa_paper();
        Self {
            sample_rate_hz: paper.law.rate_hz as u16,
            watchdog_ms: 100,
            flow_max_ml_s: paper.limits.flow_limit_ml_s,
            pressure_max_kpa: paper.limits.pressure_max_kpa,
            volume_min_ml: paper.limits.volume_min_ml,
            volume_max_ml: paper.limits.volume_max_ml,
            volume_target_tau_s: 0.1,
            corrupt_every_n_frames: 0,
            fifo_priority: 70,
            host_clocking: true,
            protocol_revision: sfa_proto::PROTOCOL_REVISION,
            bringup: BringupOptions::default(),
            protocol_version: sfa_proto::PROTOCOL_VERSION,
            serial: DEFAULT_SERIAL,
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
        if !(sfa_proto::MIN_PROTOCOL_VERSION..=sfa_proto::PROTOCOL_VERSION)
            .contains(&self.protocol_version)
        {
            return Err(ConfigError::new("protocol_version", "must be 2 or 3"));
        }
        if self.protocol_version >= 3 && self.protocol_revision != sfa_proto::PROTOCOL_REVISION {
            return Err(ConfigError::new(
                "protocol_revision",
                "revisions 0 and 1 are of protocol version 2 (version 3 has every feature of \
                 version 2 revision 2): use protocol_version 2 with them",
            ));
        }
        if self.protocol_revision > sfa_proto::PROTOCOL_REVISION {
            return Err(ConfigError::new(
                "protocol_revision",
                "must be 0, 1 or 2 (the revisions of protocol v2)",
            ));
        }
        let b = &self.bringup;
        if (b.reservoir_valve || b.home_switch) && self.protocol_revision < 2 {
            return Err(ConfigError::new(
                if b.reservoir_valve {
                    "reservoir_valve"
                } else {
                    "home_switch"
                },
                "needs protocol_revision 2 (earlier revisions cannot advertise it)",
            ));
        }
        b.validate()?;
        if self.host_clocking && self.protocol_revision == 0 {
            return Err(ConfigError::new(
                "host_clocking",
                "needs protocol_revision 1 (revision 0 cannot negotiate it)",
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

    pub(super) fn period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / f64::from(self.sample_rate_hz))
    }
}
