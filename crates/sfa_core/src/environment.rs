//! The simulated robot's environment: what a script or a test changes around a simulated robot
//! (a load, a clamp, air in the lines, a transducer fault), and the channel that applies it.

// Real pumps have no environment to change, so none of this is in the `Plant` trait or in the
// loop's `Command` queue. A simulated robot implements `SimRobot`; `LoopHandle::start_simulated`
// wraps it in a `SimChannel`, which applies the queued changes at the top of `read`: on the
// tick boundary, the same tick the loop's own commands are applied in.

use std::sync::Arc;

use crate::control::{ControllerConfig, Fault};
use crate::error::ConfigError;
use crate::plant::{LinkControl, LinkStats, Plant, Sample, MAX_CHANNELS};

/// A change to the simulated robot's environment. Sent through the loop's `SimChannel`, it
/// takes effect at a tick boundary, before that tick's sample (deterministic on the virtual
/// clock).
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

/// A plant that is a simulated robot: the environment around it can be changed.
pub trait SimRobot: Plant {
    /// Apply a change to the environment (never blocks, never allocates: it runs on the loop
    /// thread). False, changing nothing, when the robot cannot take it (non-finite values, a
    /// channel it does not have, a displacement without a fixture...).
    fn sim_command(&mut self, command: &SimCommand) -> bool;
}

/// How many environment changes may wait for the loop's next tick.
pub const SIM_QUEUE_CAPACITY: usize = 256;

/// The handle's end of a `SimChannel`: queue a change for the next tick boundary.
pub struct SimSender {
    producer: rtrb::Producer<SimCommand>,
}

impl SimSender {
    /// Queue `command`; false when `SIM_QUEUE_CAPACITY` changes already wait.
    pub fn push(&mut self, command: SimCommand) -> bool {
        self.producer.push(command).is_ok()
    }
}

/// A simulated robot as the loop drives it: a `Plant` that first applies the environment
/// changes queued since the last tick, then reads the robot.
///
/// Invariant: the changes are applied in the order they were queued, all of them before the
/// sample of the tick they arrive for, and never on any thread but the loop's.
pub struct SimChannel {
    robot: Box<dyn SimRobot>,
    changes: rtrb::Consumer<SimCommand>,
}

impl SimChannel {
    /// `robot` behind a change queue, and the queue's sending end.
    pub fn new(robot: Box<dyn SimRobot>) -> (Self, SimSender) {
        let (producer, changes) = rtrb::RingBuffer::new(SIM_QUEUE_CAPACITY);
        (Self { robot, changes }, SimSender { producer })
    }
}

// Every method of `Plant` is forwarded: a method added to the trait with a default needs a line
// here too, or a simulated robot would silently get the default.
impl Plant for SimChannel {
    fn channels(&self) -> usize {
        self.robot.channels()
    }
    fn axes(&self) -> usize {
        self.robot.axes()
    }
    fn read(&mut self, out: &mut Sample) {
        while let Ok(command) = self.changes.pop() {
            self.robot.sim_command(&command);
        }
        self.robot.read(out);
    }
    fn write(&mut self, flow_cmd_ml_s: &[f64], period_s: f64) {
        self.robot.write(flow_cmd_ml_s, period_s);
    }
    fn safe_stop(&mut self) {
        self.robot.safe_stop();
    }
    fn link_stats(&self) -> Option<LinkStats> {
        self.robot.link_stats()
    }
    fn link_fault(&self) -> Option<Fault> {
        self.robot.link_fault()
    }
    fn link_timeout_periods(&self) -> Option<u32> {
        self.robot.link_timeout_periods()
    }
    fn link(&self) -> Option<Arc<dyn LinkControl>> {
        self.robot.link()
    }
    fn check_config(&self, cfg: &ControllerConfig) -> Result<(), ConfigError> {
        self.robot.check_config(cfg)
    }
    fn elapse(&mut self, extra_s: f64) {
        self.robot.elapse(extra_s);
    }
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
