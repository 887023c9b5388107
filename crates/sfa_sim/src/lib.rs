//! sfa_sim: the simulated robot and the device emulator.
pub mod emulator;
pub mod rng;
pub mod robot;
