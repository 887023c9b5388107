//! sfa_sim: the simulated robot and the pump-controller emulator.
//! Depends on `sfa_core` and `sfa_proto`, never the reverse.

/// A pump controller that speaks `sfa_proto` over a serial port with any
/// `Plant` behind it (in practice the `SimPlant`): the device side of the protocol, for the
/// serial host's tests and for running the whole stack without pumps.
pub mod emulator;
/// The seeded SplitMix64 every random number of the simulation comes from.
pub mod rng;
/// `SimPlant`, a mechanistic model of the paper's SFA and SEE (pumps, lines with
/// entrapped air and damping, hysteresis, stress relaxation, a tip plate against a fixture or
/// a load, a reference force/torque sensor) behind `sfa_core::Plant`. It is the one
/// sanctioned stand-in for a robot, and never the estimator run backwards: it knows nothing
/// of K_V, P_0, a or H, and `SimPlant::linearised` derives them from its own physics.
pub mod robot;
