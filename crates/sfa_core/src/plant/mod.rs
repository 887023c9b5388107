//! The robot as the loop sees it: one trait for the simulated plant and the serial pumps.

use std::sync::Arc;

use crate::control::{ControllerConfig, Fault};

pub mod netft;
pub mod serial;
use crate::error::{ConfigError, CoreError};

pub use crate::sample::{device_flags, Sample, MAX_AXES, MAX_CHANNELS};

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
    /// A fault of channel `channel`'s pressure transducer (fault injection for tests): it
    /// changes only what the transducer reports, never the physics, the volumes or the true
    /// force. A channel the plant does not have is ignored.
    Transducer {
        channel: usize,
        fault: TransducerFault,
    },
}

/// What a simulated pressure transducer reports instead of the line's pressure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TransducerFault {
    /// The line's pressure, as built (clears the others).
    Healthy,
    /// A dead reading stuck at `kpa` (no noise, no drift: a frozen ADC or a broken diaphragm).
    StuckAt { kpa: f64 },
    /// The reading plus `kpa` for the samples taken within `duration_s` after the command
    /// (a spike when short; `f64::INFINITY`: until `Healthy`).
    Offset { kpa: f64, duration_s: f64 },
}

impl SimCommand {
    /// A change by name and values, as Python sends it: "free" | "clamp" | "load" (force_n,
    /// x y z) | "displace" (offset_mm, x y z) | "air" (air_volume_ml, one value >= 0) |
    /// "sensor_stuck" (channel, kpa) | "sensor_offset" (channel, kpa, duration_s > 0) |
    /// "sensor_healthy" (channel). The error names the field whose values are wrong, or `kind`.
    pub fn from_name(kind: &str, values: &[f64]) -> Result<Self, ConfigError> {
        let three = |field: &str| -> Result<[f64; 3], ConfigError> {
            match values {
                [x, y, z] if values.iter().all(|v| v.is_finite()) => Ok([*x, *y, *z]),
                _ => Err(ConfigError::new(field, "needs 3 finite values (x, y, z)")),
            }
        };
        let channel = |x: f64| -> Result<usize, ConfigError> {
            if x.fract() == 0.0 && (0.0..MAX_CHANNELS as f64).contains(&x) {
                Ok(x as usize)
            } else {
                Err(ConfigError::new(
                    "channel",
                    format!("must be a whole number in [0, {MAX_CHANNELS}); got {x}"),
                ))
            }
        };
        Ok(match kind {
            "free" => SimCommand::Free,
            "clamp" => SimCommand::Clamp,
            "load" => SimCommand::Load {
                force_n: three("force_n")?,
            },
            "displace" => SimCommand::Displace {
                offset_mm: three("offset_mm")?,
            },
            "air" => match values {
                [ml] if ml.is_finite() && *ml >= 0.0 => SimCommand::AirVolume { ml: *ml },
                _ => {
                    return Err(ConfigError::new(
                        "air_volume_ml",
                        "needs one finite value >= 0",
                    ))
                }
            },
            "sensor_stuck" => match values {
                [ch, kpa] if kpa.is_finite() => SimCommand::Transducer {
                    channel: channel(*ch)?,
                    fault: TransducerFault::StuckAt { kpa: *kpa },
                },
                _ => return Err(ConfigError::new("kpa", "needs channel and one finite kPa")),
            },
            "sensor_offset" => match values {
                [ch, kpa, duration_s] if kpa.is_finite() && *duration_s > 0.0 => {
                    SimCommand::Transducer {
                        channel: channel(*ch)?,
                        fault: TransducerFault::Offset {
                            kpa: *kpa,
                            duration_s: *duration_s,
                        },
                    }
                }
                _ => {
                    return Err(ConfigError::new(
                        "duration_s",
                        "needs channel, a finite kPa and a duration_s > 0 (inf: until healed)",
                    ))
                }
            },
            "sensor_healthy" => match values {
                [ch] => SimCommand::Transducer {
                    channel: channel(*ch)?,
                    fault: TransducerFault::Healthy,
                },
                _ => return Err(ConfigError::new("channel", "needs one channel")),
            },
            other => {
                return Err(ConfigError::new(
                    "kind",
                    format!("unknown sim command {other:?}"),
                ))
            }
        })
    }
}

/// A robot: simulated or real pumps behind one interface.
///
/// Invariant: `read`, `write`, `elapse`, `link_fault` and `safe_stop` never block and never
/// allocate. They are called on the loop thread: `read` before the control step and `write` after
/// it, once each per tick. Everything that may block (reconnecting a serial link) goes through
/// `LinkControl`, from a thread other than the loop's.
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
    /// A fault the link itself detected (port failed, device watchdog tripped, device reset);
    /// the loop latches it before the step. Cleared only by `LinkControl::reconnect`.
    fn link_fault(&self) -> Option<Fault> {
        None
    }
    /// Loop periods the newest sample may age (by `Sample::host_time_ns`) before the loop
    /// latches `link_lost`; None for in-process plants.
    fn link_timeout_periods(&self) -> Option<u32> {
        None
    }
    /// The link's handle for other threads (e-stop, reconnect, I/O thread priority); None for
    /// in-process plants.
    fn link(&self) -> Option<Arc<dyn LinkControl>> {
        None
    }
    /// Check the controller configuration against what the plant can do (a serial device's
    /// HELLO limits); the error names the field and both values.
    fn check_config(&self, _cfg: &ControllerConfig) -> Result<(), ConfigError> {
        Ok(())
    }
    /// `extra_s` more seconds passed before the next tick than the last `write` said (real-time
    /// slots skipped). The simulator runs that physics with the last command, as a real robot
    /// keeps moving; real hardware needs nothing.
    fn elapse(&mut self, _extra_s: f64) {}
}

/// What threads other than the loop's may do to a link. Every method is safe to call while the
/// loop runs; none takes a lock the loop thread uses.
pub trait LinkControl: Send + Sync {
    /// The port, for messages.
    fn port_name(&self) -> &str;
    /// E-stop: the I/O thread sends STOP at once and then refuses to forward flow commands
    /// until `release_estop`. Never blocks (atomics and an unpark). Bumps `estop_generation`
    /// before it sets the e-stop, so a release that checks the generation cannot miss it.
    fn estop(&self);
    /// `estop()` calls so far (monotonic): what `release_estop` compares against.
    fn estop_generation(&self) -> u64;
    /// Forward flow commands again (after the loop's fault was cleared), unless `estop()` was
    /// called since `estop_generation()` returned `generation`: then the e-stop stays on and
    /// this returns false. Never loses an e-stop, whatever the interleaving.
    fn release_estop(&self, generation: u64) -> bool;
    /// True while the e-stop is on (set by `estop`, cleared only by `release_estop`).
    fn estopped(&self) -> bool;
    /// Re-establish the link after `link_fault` or `link_lost`: reopen the port if it failed,
    /// HELLO, check the device again, set and arm its watchdog, and reset the link's timing.
    /// Blocks up to the handshake timeout; errors name the port.
    fn reconnect(&self) -> Result<(), CoreError>;
    /// Give the I/O thread SCHED_FIFO `priority`; Err carries the OS's reason.
    fn set_io_priority(&self, priority: i32) -> Result<(), String>;
    /// Why the device's volume counters are not to be trusted (it rebooted, or a reconnect
    /// could not rule that out), naming the port; None while they are. Volume hold and force
    /// control need trusted counters; homing (flow) and idle do not.
    fn volumes_untrusted(&self) -> Option<String>;
    /// ZERO the device's volume counters through the link, confirmed by the device; the
    /// counters are trusted from then on. Blocks up to the request timeout (1 s).
    fn zero_volumes(&self) -> Result<(), CoreError>;
}

/// Counters of a serial link, as reported in `stats()`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LinkStats {
    pub frames_ok: u64,
    pub frames_bad: u64,
    pub rtt_median_us: f64,
    pub rtt_p99_us: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sim_commands_by_name_check_their_values() {
        assert_eq!(
            SimCommand::from_name("free", &[]).unwrap(),
            SimCommand::Free
        );
        assert_eq!(
            SimCommand::from_name("load", &[0.0, 0.0, 2.0]).unwrap(),
            SimCommand::Load {
                force_n: [0.0, 0.0, 2.0]
            }
        );
        assert_eq!(
            SimCommand::from_name("air", &[0.1]).unwrap(),
            SimCommand::AirVolume { ml: 0.1 }
        );
        let field = |kind, values: &[f64]| SimCommand::from_name(kind, values).unwrap_err().field;
        assert_eq!(field("displace", &[1.0, f64::NAN, 0.0]), "offset_mm");
        assert_eq!(field("load", &[1.0]), "force_n");
        assert_eq!(field("air", &[-0.1]), "air_volume_ml");
        assert_eq!(field("push", &[]), "kind");
        assert_eq!(
            SimCommand::from_name("sensor_stuck", &[1.0, 0.0]).unwrap(),
            SimCommand::Transducer {
                channel: 1,
                fault: TransducerFault::StuckAt { kpa: 0.0 }
            }
        );
        assert_eq!(
            SimCommand::from_name("sensor_offset", &[0.0, 900.0, f64::INFINITY]).unwrap(),
            SimCommand::Transducer {
                channel: 0,
                fault: TransducerFault::Offset {
                    kpa: 900.0,
                    duration_s: f64::INFINITY
                }
            }
        );
        assert_eq!(field("sensor_stuck", &[0.5, 0.0]), "channel");
        assert_eq!(field("sensor_stuck", &[-1.0, 0.0]), "channel");
        assert_eq!(field("sensor_offset", &[0.0, 1.0, 0.0]), "duration_s");
        assert_eq!(field("sensor_healthy", &[]), "channel");
    }
}
