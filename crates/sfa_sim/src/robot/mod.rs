//! The simulated plant: pumps, fluid lines, soft fluidic actuators (SFAs), the tip plate, the
//! environment, and a force/torque sensor that reports the true contact force.
//!
//! # Why it is built this way
//!
//! A linear lumped plant would make the paper's estimator (P_ext = P - K_V V - D_V q - P_0,
//! f = H a P_ext) exact after calibration. This one is mechanistic instead: its *linearisation*
//! at 60 % inflation gives the paper's numbers (K_V ~ 44 kPa/ml, a ~ 1/48.5 N/kPa), and the
//! estimator's errors come from named effects, each with a parameter and a paper-sized default:
//! hysteresis, stress relaxation, entrapped air, the nonlinear transmission below 2.5 ml and its
//! swelling above, strain-stiffening, the mount's preload, axes that are not where the paper's H
//! assumes and tilt with inflation, the discontinuous line damping, pump lag and quantisation,
//! and sensor noise and drift. With the paper's configuration and procedures the defaults land
//! within 0.67x..1.5x of the paper's headline errors (`softforce.experiments.fidelity`).
//!
//! Units throughout: pressure kPa (gauge), volume ml, length mm, force N, time s.
//!
//! # The model (lumped, quasi-static, n actuators on a rigid, massless 3D tip plate)
//!
//! * **Geometry.** Actuator i has a unit axis `u_i` (azimuth `azimuth_deg`, inclined
//!   `inclination_deg` from z when deflated, changing by `tilt_deg_per_ml` per ml in its
//!   chamber: the SEE's actuators stand up as they fill, evaluated at the previous substep's
//!   volume). Its extension is `x_i = u_i . p`, with `p` the plate position
//!   (mm, p = 0 deflated). `U` is the 3 x n matrix of the axes. The SFA (n = 1) stands on a
//!   linear guide (`backbone_stiffness_n_mm` = 1000, 1000, 0: stiff laterally, free in z) and
//!   reports one force axis (z). The SEE (n = 3) is built a few degrees off the geometry the
//!   paper's H assumes (0/120/240 deg, 30 deg): azimuths 4/122/235 deg, 43.5/47/44.5 deg
//!   deflated, standing up 2 deg/ml (37.5..41 deg at 3 ml, 35.5..39 at 4 ml: its errors shrink
//!   with inflation, as the paper's do), and reports x, y, z; its backbone (the elastic core and skin joining the three
//!   actuators, 0.0035 N/mm in z only) is one of the two sources of coupling between actuators.
//! * **Pumps** (per channel). The command is clipped to +/- `flow_limit_ml_s` (5); the actual
//!   flow follows it through a first-order lag `pump_lag_s` (0.015 s, integrated exactly); the
//!   pump position integrates the flow and is held in [0, `volume_max_ml` = 5]: at a limit the
//!   pump stops in that direction and, while commanded into it, `VOLUME_LIMIT` is set. The
//!   delivered volume is the position rounded to whole steps of `pump_step_ml` (1e-4 ml: 0.004
//!   kPa free, 0.14 kPa against a clamp).
//! * **Entrapped air** (per line, ideal gas, isothermal). `air_volume_ml` (0.02 ml at
//!   `atmospheric_kpa` = 101.325) compresses to `V_air0 Patm / (Patm + P)`, so the liquid
//!   reaching the chamber is `V_act = V_pump - (V_air0 - V_air(P))`. It softens the line, most
//!   visibly against a clamp: the default lowers K_V by ~0.2 % and the clamped force per ml by
//!   ~3 %; 0.2 ml lowers them by ~2 % and ~25 %. `SimCommand::AirVolume` changes it during a
//!   run. Linearised about the previous substep's pressure, so the solve is implicit to first
//!   order and stays stable with much air against a clamp (where an explicit law oscillates).
//!   At 10 % of atmospheric (absolute) the line cavitates: a vapour cavity takes up whatever the
//!   pumps withdraw, so a hard pull holds the chamber there instead of below vacuum.
//! * **Chamber.** Effective area
//!   `A_i(V) = area_mm2 (1 - area_beta exp(-V_act / area_volume_scale_ml)) (1 + area_growth_per_ml V_act)`
//!   (16.7 mm2, 0.6, 0.75 ml, 0.05/ml): the folds make the transmission strongly nonlinear below
//!   2.5 ml (1/a = 64 kPa/N at 1 ml, 41 % off its value at 5 ml) and the swelling walls keep it
//!   changing above (52 kPa/N at 2.5 ml to 45.5 at 5 ml: the paper's 48.5 +/- 3.25). `A * 1e-3` is both
//!   N/kPa (force per pressure) and ml/mm (volume per extension). Radial compliance `C`
//!   (ml/kPa): `compliance_ml_kpa` (~7e-4) on the diagonal and `compliance_coupling_ml_kpa`
//!   (-1.0e-4) off it: the actuators share silicone, so inflating one squeezes the others
//!   (with the backbone this gives K_V's off-diagonals of ~1.4 kPa/ml). Fluid balance:
//!   `V_act = A x + C P`. Clamped, a pumped ml gives ~A/c = 28 N; free, an actuator extends
//!   ~48 mm per ml (145 mm at 3 ml: lumped, not a drawing of the real SFA).
//! * **Body.** Elastic force `F_e = preload_n + k (x + stiffening_per_mm x^2 / 2)` for x > 0
//!   (linear below), `k = stiffness_n_mm` (~0.009 N/mm): the silicone strain-stiffens
//!   (0.01/mm), and the SFA is mounted pre-stretched (-0.41 N), which puts its pressure ~24 kPa
//!   below the paper's K_V V, which has no intercept; linearised about the previous substep's
//!   extension, like the air. Stress relaxation
//!   as a Maxwell element in parallel, `k_r = relaxation_fraction k` (0.08) whose rest length
//!   `x_r` relaxes to `x` with `relaxation_tau_s` (20 s): after a fast inflation to 3 ml and a
//!   clamp, the contact force creeps up by ~0.1 N (~5 kPa of estimate) while the pressure
//!   stays put, the drift the paper saw under force control; hysteresis as a Prandtl
//!   elastic-perfectly-plastic element `F_h`: `dF_h = hysteresis_stiffness_n_mm dx` (0.06 N/mm,
//!   i.e. it yields after ~1 mm, ~0.02 ml), clipped to +/- `hysteresis_force_n` (0.065 N, about
//!   +/- 3 kPa: the paper's sigma(P) of 0.88..4.02 kPa). The axial force an actuator puts on the
//!   plate is `g_i = A_i P_i - (k_i + k_r_i) x_i + k_r_i x_r_i - F_h_i`.
//! * **Plate equilibrium** (massless): `U g - K_s p + f_env(p) = 0`, with the environment's
//!   force `f_env = -k_env p + b_env`: free 0; `Load{F}` -F (a constant load; for the SFA only
//!   z) plus the friction of the pulley its cable runs over, an elastic-perfectly-plastic
//!   element along F (sticking with the cable's stretch, 1 N/mm, sliding at
//!   `pulley_friction_fraction` |F|, reset when the environment changes): the actuator feels up
//!   to 1.25 % less than the weight, on the side the last motion left it; `Clamp` -k_fix (p - anchor), anchor = p at the moment of clamping,
//!   k_fix = `fixture_stiffness_n_mm` (20 N/mm); `Displace{d}` the same fixture with anchor =
//!   (clamp anchor if the fixture already holds the tip, else the current p) + d (for the SFA
//!   only d_z). `Free` and `Load` release the fixture.
//! * **Solve.** Each substep (at most `max_substep_s`, 1 ms) eliminates p from the plate
//!   equation, `p = S^-1 (U A P + U b + b_env)` with `S = U K U^T + K_s + k_env I` (3 x 3), and
//!   solves the n x n SPD system `(C + C_air + A U^T S^-1 U A) P = V_pump - V_air terms - A U^T S^-1 (U b + b_env)`
//!   by Cholesky. Implicit in every linear term (including the hysteresis element's tangent while
//!   it is elastic and the linearised air), explicit in the relaxation state, the yield of the
//!   hysteresis element and `A(V)` (evaluated at the previous substep's chamber volume). The
//!   pulley's friction is a return mapping within the substep: solved sticking; if that takes
//!   more than the limit, solved again sliding at the limit. (Deciding stick or slide from the
//!   previous substep, as the hysteresis element does, let the plate, which only the liquid
//!   holds along the cable, overshoot the cable's narrow stick range and the friction flip
//!   sign every substep; on some drawn SEEs the pressures a tick samples then showed up to
//!   0.45 N the weight never had. The hysteresis element's stick range, ~2 mm, is wide enough.)
//! * **True contact force** (the F/T sensor, `Sample::force_true_n`): the force the tip exerts
//!   on the environment, `-f_env(p)`; positive z pushes against a clamp or bears a compressive
//!   load. SFA reports `[f_z]`, SEE `[f_x, f_y, f_z]`. Exact: it is the reference.
//! * **Line** between pump and chamber: it swells with its pressure (`line_compliance_ml_kpa`,
//!   2e-4 ml/kPa, taken out of the fitted chamber compliance so the statics are unchanged), so
//!   the liquid past it is `V_in = V_pump - c_L P_line` and the chamber's flow `q` lags the
//!   pump's by `c_L dP_d/dq` (~12 ms near zero flow, under 1 ms at 2 ml/s): the damping has
//!   dynamics, and the loop a finite oscillation gain (below). Solved implicitly per substep.
//! * **Line damping**: the transducer, at the pump's end, reads
//!   `P_sensor = P_line = P + P_d(q)` with q the flow out of the line (the pump's own flow
//!   when `line_compliance_ml_kpa` is 0) and the paper's piecewise law smoothed at zero flow (a true step is unphysical for a fluid and makes a loop chatter):
//!   `q >= 0: 13.10 tanh(q/w) + 1.66 q`, `q < 0: -16.82 tanh(-q/w) + 3.00 q`, `w = 0.3 ml/s`
//!   (`damping_offset_in_kpa`, `damping_slope_in`, `damping_offset_out_kpa`,
//!   `damping_slope_out`, `damping_smoothing_ml_s`): 16.4 kPa at +2 ml/s, -22.8 kPa at
//!   -2 ml/s. The chamber itself does not see P_d.
//! * **Sensors.** Gaussian pressure noise `pressure_noise_kpa` (0.3 kPa), a zero that drifts
//!   (an Ornstein-Uhlenbeck process of std `pressure_drift_kpa` 1.5 kPa and correlation time
//!   `pressure_drift_tau_s` 300 s: what makes repeated steps differ) and quantisation
//!   `pressure_resolution_kpa` (0.05 kPa) on the transducer; volume from the pump's step count;
//!   `VOLUME_LIMIT` in the device flags. A new sample is taken at the end of every `write`.
//!
//! # Parameters (`SimParams`, by name; "per actuator" accepts n values or 1 to broadcast)
//!
//! | name | default SFA / SEE | stands for |
//! |---|---|---|
//! | `n`, `axes` | 1, 1 / 3, 3 | actuators and reported force axes (read-only: pick the preset) |
//! | `azimuth_deg` | 0 / 4, 122, 235 | direction of each actuator's axis about z (not varied) |
//! | `inclination_deg` | 0 / 43.5, 47, 44.5 | tilt of each actuator's axis from z, deflated |
//! | `tilt_deg_per_ml` | 0 / -2 | change of the inclination per ml in the chamber |
//! | `area_mm2` | 16.8099 / 16.8005, 16.8121, 16.8024 | effective area scale of each chamber (fitted) |
//! | `area_beta` | 0.6 | fraction of the area missing when deflated (the folds) |
//! | `area_volume_scale_ml` | 0.75 | volume over which the folds open |
//! | `area_growth_per_ml` | 0.05 | growth of the area per ml as the walls swell |
//! | `compliance_ml_kpa` | 5.076e-4 / 5.267e-4, 4.477e-4, 5.125e-4 | radial compliance of each chamber (fitted, less the line's) |
//! | `compliance_coupling_ml_kpa` | -1.0e-4 | off-diagonal of C (shared silicone; SEE only) |
//! | `stiffness_n_mm` | 0.00909 / 0.00901, 0.01024, 0.00922 | elastic stiffness of each actuator at rest (fitted) |
//! | `stiffening_per_mm` | 0.01 | growth of the elastic tangent stiffness per mm of extension |
//! | `preload_n` | -0.41 / 0 | the mount's axial force at zero extension (negative: pre-stretched) |
//! | `backbone_stiffness_n_mm` | 1000, 1000, 0 / 0, 0, 0.0035 | plate restraint (x, y, z) |
//! | `relaxation_fraction` | 0.08 | Maxwell stiffness as a fraction of the elastic one |
//! | `relaxation_tau_s` | 20 | stress relaxation time constant |
//! | `hysteresis_force_n` | 0.065 | yield force of the hysteresis element |
//! | `hysteresis_stiffness_n_mm` | 0.06 | stiffness of the hysteresis element before it yields |
//! | `air_volume_ml` | 0.02 | air entrapped in each line (at atmospheric pressure) |
//! | `atmospheric_kpa` | 101.325 | absolute pressure of the atmosphere (not varied) |
//! | `flow_limit_ml_s` | 5 | pump flow limit (not varied) |
//! | `pump_lag_s` | 0.015 | pump first-order lag |
//! | `pump_step_ml` | 1e-4 | syringe step: delivered and reported volume quantum (not varied) |
//! | `volume_max_ml` | 5 | syringe capacity (not varied) |
//! | `initial_volume_ml` | 0 | volume at construction, at rest (relaxed, hysteresis virgin) (not varied) |
//! | `damping_offset_in_kpa`, `damping_slope_in` | 13.10, 1.66 | damping law while inflating |
//! | `damping_offset_out_kpa`, `damping_slope_out` | 16.82, 3.00 | damping law while deflating |
//! | `damping_smoothing_ml_s` | 0.3 | flow over which the damping offset builds up |
//! | `line_compliance_ml_kpa` | 2e-4 | compliance of the line between pump and chamber |
//! | `pressure_noise_kpa` | 0.3 | transducer noise (standard deviation) |
//! | `pressure_drift_kpa` | 1.5 | stationary standard deviation of the transducer's zero drift |
//! | `pressure_drift_tau_s` | 300 | correlation time of the drift |
//! | `pressure_resolution_kpa` | 0.05 | transducer quantum (not varied) |
//! | `fixture_stiffness_n_mm` | 20 | stiffness of the clamp / displacement fixture (not varied) |
//! | `pulley_friction_fraction` | 0.0125 | friction of the pulley the load's cable runs over, as a fraction of the load |
//! | `max_substep_s` | 0.001 | longest physics substep inside one `write` (not varied) |
//!
//! `SimParams::vary` multiplies every parameter not marked "not varied" (and not `n`, `axes`,
//! `azimuth_deg`) by its own uniform factor in [1 - fraction, 1 + fraction]; the inclination is
//! varied too (30 deg +/- 3 deg at 10 %: a plausible build error), the azimuth is not (a factor on
//! an angle of 0 or 240 deg makes no sense).
//!
//! # The linear model it implies (`SimPlant::linearised`)
//!
//! Computed numerically from the plant's own equilibrium solver by central differences at an
//! operating volume (3.0 ml = 60 % by default), in the free environment, hysteresis and noise
//! off, stress relaxation *fully relaxed* (the Maxwell element carries no force: the long-time
//! stiffness a patient experimenter measures; a sweep faster than `relaxation_tau_s` sees up to
//! `relaxation_fraction` more), with the line's current air. `k_v = dP/dV`, `p0 = P - k_v V`,
//! `a_i = dF/dP_i` under a small load along actuator i's axis, `h` the axes restricted to the
//! reported ones, `d_v` the least-squares slope through the origin of `P_d(q)` over q uniform on
//! [-flow_limit, flow_limit]. Defaults give, at 3.0 ml: SFA k_v = 44.00, p0 = -24 kPa (the
//! preload), 1/a = 50.2 kPa/N (48.5 averaged over 2.5..5 ml); SEE k_v diagonal 43.31, 48.64,
//! 44.18, 1/a 48.5 averaged over 2.5..5 ml per actuator, h the tilted axes at 3 ml;
//! d_v = 6.80 kPa/(ml/s) (the paper's 4.46 is its own fit over 0..5 ml/s). The fitted values
//! come from `scripts/fit_sim_presets.py`.
//!
//! # Closed loop
//!
//! With the paper's SFA gains (G_P 1.97 ml/(s N), G_D 0.2) a clamped 4 N step at 60 % settles
//! to within 0.2 N in 0.54 s (to 5 % of 4 N in 0.55 s) and rests with 0.014 N peak-to-peak.
//! The loop starts to oscillate at about 4-5x the paper's G_P (8-10 ml/(s N)): the
//! flow command swings to the pump's limit at ~40 Hz and the contact force rings (0.09 N
//! peak-to-peak at 5x, 0.23 N at 10x, 0.30 N at 20x). The line's compliance is what sets it:
//! with a rigid line the pump lag filters the command's tick-to-tick chatter and the force
//! stays still at any gain (`tests/test_closed_loop.py`). The plate is massless: a probe mass
//! would add a resonance against the fixture near 100 Hz, above the loop's bandwidth.
//!
//! # Real-time invariants
//!
//! `read`, `write` and `sim_command` never allocate: all state is in fixed arrays sized
//! `MAX_CHANNELS` and nalgebra fixed-size 3-vectors/matrices; matrices that do not change are
//! precomputed at construction. Every random number comes from the plant's own `Rng` (per
//! channel per `write`: one normal draw for the noise, one more for the drift where it is on),
//! so a seed gives the same samples bit for bit.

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
