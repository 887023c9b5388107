//! The simulated plant: pumps, fluid lines, soft fluidic actuators (SFAs), the tip plate, the
//! environment, and a force/torque sensor that reports the true contact force.

// Units throughout: pressure kPa (gauge), volume ml, length mm, force N, time s.
//
// Real-time invariants: `read`, `write` and `sim_command` never allocate: all state is in fixed
// arrays sized `MAX_CHANNELS` and nalgebra fixed-size 3-vectors/matrices; matrices that do not
// change are precomputed at construction. Every random number comes from the plant's own `Rng` (per
// channel per `write`: one normal draw for the noise, one more for the drift where it is on), so a
// seed gives the same samples bit for bit.

// Numeric code indexes several parallel per-actuator arrays with the same index; iterator
// chains over five zipped arrays would be harder to read than the loop.
#![allow(clippy::needless_range_loop)]

use sfa_core::plant::MAX_CHANNELS;

mod cholesky;
mod linearise;
mod model;
mod params;
mod plant;
mod solver;
#[cfg(test)]
mod tests;

pub use linearise::Linearised;
pub use params::SimParams;
pub use plant::{SimPlant, Truth};

pub(super) const N: usize = MAX_CHANNELS;
/// One value per channel; only the first n are meaningful.
pub(super) type Arr = [f64; N];
/// An n x n matrix in the leading block of a fixed array.
pub(super) type Mat = [[f64; N]; N];

/// Operating volume of `SimPlant::linearised` (ml per actuator, 60 % of 5 ml).
pub const DEFAULT_OPERATING_VOLUME_ML: f64 = 3.0;
/// Volume step of the finite differences for k_v (ml).
pub(super) const FD_VOLUME_ML: f64 = 1e-3;
/// Load step of the finite differences for a (N).
pub(super) const FD_FORCE_N: f64 = 1e-2;
/// The air law is evaluated no lower than this fraction of vacuum (keeps Patm + P > 0).
pub(super) const MIN_ABSOLUTE_FRACTION: f64 = 0.1;
/// At that floor the line cavitates: a vapour cavity opens and takes up whatever liquid the
/// pumps withdraw (ml per kPa below the floor: so large that the pressure stays at the floor),
/// and closes again as liquid returns. Without it the linearised air law let a hard pull drive
/// the chamber below vacuum, which no liquid line reaches.
pub(super) const CAVITY_COMPLIANCE_ML_PER_KPA: f64 = 10.0;
