//! The configuration's rules, one function per section; each refusal names the field and the
//! rule broken.

use nalgebra::{DMatrix, DVector};

use super::{
    CompensatedConfig, ControllerConfig, LawConfig, LimitsConfig, OnlineConfig, RuntimeConfig,
};
use crate::control::plausibility;
use crate::error::ConfigError;
use crate::sample::{MAX_AXES, MAX_CHANNELS};

impl ControllerConfig {
    /// Check every rule; the first broken one is returned, naming the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.law.validate()?;
        self.limits.validate()?;
        self.compensated.validate(&self.law)?;
        self.online.validate()?;
        self.runtime.validate(&self.law)?;
        self.validate_estimate_range()
    }

    /// The rule across the sections: the most the force estimate can be within the limits
    /// (`plausibility::estimate_bound`, for either estimator) is finite and a force
    /// (`plausibility::ESTIMATE_FORCE_MAX_N`), the same rule the loop applies to each tick's
    /// estimate (`estimate_invalid`). Each section's own bounds come first, so this refuses
    /// only a combination of in-range values; it names the field with the largest part.
    fn validate_estimate_range(&self) -> Result<(), ConfigError> {
        let b =
            plausibility::estimate_bound(&self.law, &self.limits, &self.compensated, &self.online);
        if plausibility::force_is_physical(b.force_n) {
            return Ok(());
        }
        Err(ConfigError::new(
            b.field,
            format!(
                "the force estimate within the limits (|P| <= {} kPa, V <= {} ml, |q| <= {} \
                 ml/s) must stay finite and within +/- {:e} N; it can reach {:.3e} N on axis \
                 {}, {:.3e} N of it through {}",
                self.limits
                    .pressure_max_kpa
                    .max(self.limits.pressure_min_kpa.abs()),
                self.limits.volume_max_ml,
                self.limits.flow_limit_ml_s,
                plausibility::ESTIMATE_FORCE_MAX_N,
                b.force_n,
                b.axis,
                b.part_n,
                b.field
            ),
        ))
    }
}

impl LawConfig {
    /// Shapes, finiteness and physical ranges of the calibration, the gains and the tare; n and
    /// m are checked here, and the other sections are checked against them.
    fn validate(&self) -> Result<(), ConfigError> {
        let n = self.n();
        let m = self.m();
        positive("rate_hz", self.rate_hz)?;
        if self.rate_hz > 20_000.0 {
            return Err(ConfigError::new("rate_hz", "must be <= 20000 Hz"));
        }
        positive("ema_cutoff_hz", self.ema_cutoff_hz)?;
        if self.ema_cutoff_hz < EMA_CUTOFF_MIN_HZ {
            return Err(ConfigError::new(
                "ema_cutoff_hz",
                format!(
                    "must be >= {EMA_CUTOFF_MIN_HZ} Hz (a slower filter delays the force estimate \
                     by more than 0.16 s); got {}",
                    self.ema_cutoff_hz
                ),
            ));
        }
        if n == 0 || n > MAX_CHANNELS {
            return Err(ConfigError::new(
                "k_v",
                format!("must be n x n with 1 <= n <= {MAX_CHANNELS}; got {n} rows"),
            ));
        }
        shape("k_v", &self.k_v, n, n)?;
        finite_all("k_v", self.k_v.iter())?;
        length("p0", &self.p0, n)?;
        finite_all("p0", self.p0.iter())?;
        shape("d_v", &self.d_v, n, n)?;
        finite_all("d_v", self.d_v.iter())?;
        positive("a", self.a)?;
        if m == 0 || m > MAX_AXES {
            return Err(ConfigError::new(
                "h",
                format!("must be m x n with 1 <= m <= {MAX_AXES}; got {m} rows"),
            ));
        }
        shape("h", &self.h, m, n)?;
        finite_all("h", self.h.iter())?;
        full_rank("h", &self.h)?;
        self.validate_calibration()?;
        for (name, g) in [("g_p", &self.g_p), ("g_i", &self.g_i), ("g_d", &self.g_d)] {
            length(name, g, n)?;
            finite_all(name, g.iter())?;
            if g.iter().any(|&x| x < 0.0) {
                return Err(ConfigError::new(name, "gains must be >= 0"));
            }
        }
        positive("derivative_cutoff_hz", self.derivative_cutoff_hz)?;
        positive("volume_gain_per_s", self.volume_gain_per_s)?;
        let offsets = &self.pressure_offset_kpa;
        n_or_one("pressure_offset_kpa", offsets, n)?;
        finite_all("pressure_offset_kpa", offsets.iter())?;
        if offsets.iter().any(|x| x.abs() > 100.0) {
            return Err(ConfigError::new(
                "pressure_offset_kpa",
                "must be within +-100 kPa (a larger zero error is a broken transducer)",
            ));
        }
        Ok(())
    }

    /// The calibration's physical ranges (shapes and finiteness are checked before): a
    /// calibration that passes cannot overflow the estimate or turn the force loop's feedback
    /// positive through a sign. Each refusal names the field and the rule.
    /// Every value here is finite (checked before), so `<= 0.0` is the negation of `> 0.0`.
    fn validate_calibration(&self) -> Result<(), ConfigError> {
        let bounded = |name: &str, x: &DMatrix<f64>, max: f64, unit: &str| match x
            .iter()
            .find(|v| v.abs() > max)
        {
            Some(v) => Err(ConfigError::new(
                name,
                format!("every entry must lie within +/- {max:e} {unit}; found {v:e}"),
            )),
            None => Ok(()),
        };
        bounded("k_v", &self.k_v, K_V_MAX_KPA_ML, "kPa/ml")?;
        // A stiffness that is not positive definite lets some volume change lower the
        // pressure it explains: the estimate then rises as the pumps withdraw and the force
        // loop's feedback turns positive along that direction.
        let eig = symmetric_part_eigenvalues(&self.k_v);
        if eig.iter().any(|&l| l <= 0.0) {
            return Err(ConfigError::new(
                "k_v",
                format!(
                    "must be positive definite (its symmetric part's eigenvalues > 0); \
                     eigenvalues {:?} kPa/ml",
                    eig.as_slice()
                ),
            ));
        }
        bounded("d_v", &self.d_v, D_V_MAX_KPA_PER_ML_S, "kPa/(ml/s)")?;
        if let Some(d) = self.d_v.diagonal().iter().find(|d| **d < 0.0) {
            return Err(ConfigError::new(
                "d_v",
                format!("its diagonal must be >= 0 (a line's damping dissipates); found {d}"),
            ));
        }
        if let Some(p) = self.p0.iter().find(|p| p.abs() > P0_MAX_KPA) {
            return Err(ConfigError::new(
                "p0",
                format!("every entry must lie within +/- {P0_MAX_KPA} kPa; found {p}"),
            ));
        }
        let (a_min, a_max) = A_RANGE_N_PER_KPA;
        if !(a_min..=a_max).contains(&self.a) {
            return Err(ConfigError::new(
                "a",
                format!(
                    "must lie in [{a_min:e}, {a_max}] N/kPa (an effective area of 0.1 to \
                     10^4 mm2); got {:e}",
                    self.a
                ),
            ));
        }
        bounded("h", &self.h, H_ENTRY_MAX, "")?;
        let cond = condition_number(&self.h);
        if cond > H_CONDITION_MAX {
            return Err(ConfigError::new(
                "h",
                format!("must have a condition number <= {H_CONDITION_MAX:e}; got {cond:.3e}"),
            ));
        }
        // Every actuator this project knows extends along an axis inclined less than 90
        // degrees from z (`geometry`: the SFA along z, the SEE's three at ~30-45 degrees), so
        // each pushes the tip up: a column whose z entry is not > 0 is a flipped sign.
        if let Some(z) = z_row(self.m()) {
            if let Some(j) = (0..self.n()).find(|&j| self.h[(z, j)] <= 0.0) {
                return Err(ConfigError::new(
                    "h",
                    format!(
                        "column {j} (actuator {j}) must have a z component > 0 (row {z}): every \
                         actuator extends along +z; got {} (a flipped sign?)",
                        self.h[(z, j)]
                    ),
                ));
            }
        }
        Ok(())
    }
}

impl LimitsConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        positive("flow_limit_ml_s", self.flow_limit_ml_s)?;
        at_most(
            "flow_limit_ml_s",
            self.flow_limit_ml_s,
            FLOW_LIMIT_MAX_ML_S,
            "ml/s",
        )?;
        non_negative("volume_min_ml", self.volume_min_ml)?;
        positive("volume_max_ml", self.volume_max_ml)?;
        at_most("volume_max_ml", self.volume_max_ml, VOLUME_MAX_ML, "ml")?;
        if self.volume_max_ml <= self.volume_min_ml {
            return Err(ConfigError::new(
                "volume_max_ml",
                "must be greater than volume_min_ml",
            ));
        }
        positive("pressure_max_kpa", self.pressure_max_kpa)?;
        at_most(
            "pressure_max_kpa",
            self.pressure_max_kpa,
            PRESSURE_MAX_KPA,
            "kPa",
        )?;
        if !(self.pressure_min_kpa.is_finite()
            && self.pressure_min_kpa < self.pressure_max_kpa
            && self.pressure_min_kpa > -101.325)
        {
            return Err(ConfigError::new(
                "pressure_min_kpa",
                format!(
                    "must be finite, above vacuum (-101.325 kPa gauge) and below \
                     pressure_max_kpa; got {}",
                    self.pressure_min_kpa
                ),
            ));
        }
        let guard = self.pressure_guard_kpa;
        let span = self.pressure_max_kpa - self.pressure_min_kpa;
        if !(guard.is_finite() && guard >= 0.0 && 2.0 * guard < span) {
            return Err(ConfigError::new(
                "pressure_guard_kpa",
                format!(
                    "must be >= 0 and leave its band and taper (2 x {guard} kPa) inside                      pressure_min_kpa..pressure_max_kpa ({span} kPa); got {guard}"
                ),
            ));
        }
        let horizon = self.pressure_guard_horizon_s;
        if !(horizon.is_finite() && (0.0..=1.0).contains(&horizon)) {
            return Err(ConfigError::new(
                "pressure_guard_horizon_s",
                format!("must be in [0, 1] s (about the pumps' response time); got {horizon}"),
            ));
        }
        positive("force_max_n", self.force_max_n)?;
        positive("stuck_band_kpa", self.stuck_band_kpa)?;
        if self.stuck_band_kpa > STUCK_BAND_MAX_KPA {
            return Err(ConfigError::new(
                "stuck_band_kpa",
                format!(
                    "must be <= {STUCK_BAND_MAX_KPA} kPa (a band that wide hides a dead reading \
                     behind a live one's change); got {}",
                    self.stuck_band_kpa
                ),
            ));
        }
        positive("stuck_volume_ml", self.stuck_volume_ml)?;
        let range_ml = self.volume_max_ml - self.volume_min_ml;
        if self.stuck_volume_ml > 0.5 * range_ml {
            return Err(ConfigError::new(
                "stuck_volume_ml",
                format!(
                    "must be <= half the pumps' range (volume_max_ml - volume_min_ml = \
                     {range_ml} ml): a dead transducer must stop the pumps before the range \
                     runs out; got {}",
                    self.stuck_volume_ml
                ),
            ));
        }
        if self.stale_limit_ticks == 0 {
            return Err(ConfigError::new("stale_limit_ticks", "must be >= 1"));
        }
        Ok(())
    }
}

impl RuntimeConfig {
    fn validate(&self, law: &LawConfig) -> Result<(), ConfigError> {
        if self.telemetry_capacity < 16 {
            return Err(ConfigError::new(
                "telemetry_capacity",
                "must be >= 16 records",
            ));
        }
        let period_us = 1e6 / law.rate_hz;
        if f64::from(self.spin_us) >= period_us {
            return Err(ConfigError::new(
                "spin_us",
                format!("must be shorter than the period ({period_us:.0} us)"),
            ));
        }
        Ok(())
    }
}

impl CompensatedConfig {
    /// The compensated estimator's rules (checked whichever estimator runs, so a configuration
    /// can be switched to it later without surprises), against the law's n, m and K_V.
    fn validate(&self, law: &LawConfig) -> Result<(), ConfigError> {
        self.validate_shapes(law)?;
        self.validate_tables(law)
    }

    /// Shapes, finiteness and signs of the tables and vectors.
    fn validate_shapes(&self, law: &LawConfig) -> Result<(), ConfigError> {
        let (n, m) = (law.n(), law.m());
        finite_all("comp_knot0_ml", [self.comp_knot0_ml].iter())?;
        positive("comp_knot_step_ml", self.comp_knot_step_ml)?;
        let knots = self.pv_residual_kpa.ncols();
        for (name, t) in [
            ("pv_residual_kpa", &self.pv_residual_kpa),
            ("a_scale", &self.a_scale),
        ] {
            if t.nrows() != n && t.nrows() != 1 {
                return Err(ConfigError::new(
                    name,
                    format!("must have n = {n} rows or 1 for all; got {}", t.nrows()),
                ));
            }
            if t.ncols() < 2 || t.ncols() != knots {
                return Err(ConfigError::new(
                    name,
                    format!(
                        "must have 2 or more knot columns, as many as pv_residual_kpa ({knots}); \
                         got {}",
                        t.ncols()
                    ),
                ));
            }
            finite_all(name, t.iter())?;
        }
        let rows = self.ha_table.nrows();
        if rows != 0 && (rows != m * n || self.ha_table.ncols() != knots) {
            return Err(ConfigError::new(
                "ha_table",
                format!(
                    "must have m n = {} rows (or none) and as many knot columns as \
                     pv_residual_kpa ({knots}); got {rows} x {}",
                    m * n,
                    self.ha_table.ncols()
                ),
            ));
        }
        finite_all("ha_table", self.ha_table.iter())?;
        if self.a_scale.iter().any(|&x| x <= 0.0) {
            return Err(ConfigError::new(
                "a_scale",
                "every entry must be > 0 (a transmission that vanishes or flips is not a force)",
            ));
        }
        n_or_one("hysteresis_kpa", &self.hysteresis_kpa, n)?;
        finite_all("hysteresis_kpa", self.hysteresis_kpa.iter())?;
        positive("hysteresis_width_ml", self.hysteresis_width_ml)?;
        finite_all(
            "hysteresis_coupling_ml_kpa",
            std::iter::once(&self.hysteresis_coupling_ml_kpa),
        )?;
        for (name, v) in [
            (
                "hysteresis_compliance_ml_kpa",
                &self.hysteresis_compliance_ml_kpa,
            ),
            ("relaxation_kpa_per_ml", &self.relaxation_kpa_per_ml),
            ("damping_offset_in_kpa", &self.damping_offset_in_kpa),
            ("damping_slope_in", &self.damping_slope_in),
            ("damping_offset_out_kpa", &self.damping_offset_out_kpa),
            ("damping_slope_out", &self.damping_slope_out),
        ] {
            n_or_one(name, v, n)?;
            for &x in v.iter() {
                non_negative(name, x)?;
            }
        }
        positive("relaxation_tau_s", self.relaxation_tau_s)?;
        positive("damping_deadband_ml_s", self.damping_deadband_ml_s)?;
        self.validate_magnitudes()
    }

    /// Every table and term within the bound of the law's field it refines, so none can
    /// overflow the estimate (finiteness is checked before): kPa as P_0, kPa/ml as K_V,
    /// kPa/(ml/s) as D_V, force per kPa as a H.
    fn validate_magnitudes(&self) -> Result<(), ConfigError> {
        let kpa = (P0_MAX_KPA, "kPa");
        let per_ml = (K_V_MAX_KPA_ML, "kPa/ml");
        let per_flow = (D_V_MAX_KPA_PER_ML_S, "kPa/(ml/s)");
        let coupling = [self.hysteresis_coupling_ml_kpa];
        let checks: [(&str, &[f64], (f64, &str)); 11] = [
            ("pv_residual_kpa", self.pv_residual_kpa.as_slice(), kpa),
            ("hysteresis_kpa", self.hysteresis_kpa.as_slice(), kpa),
            (
                "damping_offset_in_kpa",
                self.damping_offset_in_kpa.as_slice(),
                kpa,
            ),
            (
                "damping_offset_out_kpa",
                self.damping_offset_out_kpa.as_slice(),
                kpa,
            ),
            (
                "damping_slope_in",
                self.damping_slope_in.as_slice(),
                per_flow,
            ),
            (
                "damping_slope_out",
                self.damping_slope_out.as_slice(),
                per_flow,
            ),
            (
                "relaxation_kpa_per_ml",
                self.relaxation_kpa_per_ml.as_slice(),
                per_ml,
            ),
            ("a_scale", self.a_scale.as_slice(), (A_SCALE_MAX, "")),
            (
                "ha_table",
                self.ha_table.as_slice(),
                (HA_ENTRY_MAX_N_PER_KPA, "N/kPa"),
            ),
            (
                "hysteresis_compliance_ml_kpa",
                self.hysteresis_compliance_ml_kpa.as_slice(),
                (COMPLIANCE_MAX_ML_KPA, "ml/kPa"),
            ),
            (
                "hysteresis_coupling_ml_kpa",
                &coupling,
                (COMPLIANCE_MAX_ML_KPA, "ml/kPa"),
            ),
        ];
        for (name, values, (max, unit)) in checks {
            if let Some(v) = values.iter().find(|v| v.abs() > max) {
                return Err(ConfigError::new(
                    name,
                    format!("every entry must lie within +/- {max:e} {unit}; found {v:e}"),
                ));
            }
        }
        Ok(())
    }

    /// The tables' physics, beyond their shapes: each actuator's free P(V),
    /// K_V,ii V + P_0,i + R_i(V), rises with its volume across every knot interval (a free
    /// chamber whose pressure fell as it filled would snap through, and the estimate would
    /// rise as the pumps withdraw); and each actuator's force per kPa in `ha_table` pushes
    /// the tip up (z > 0) at every knot, as H's columns must.
    fn validate_tables(&self, law: &LawConfig) -> Result<(), ConfigError> {
        let (n, m) = (law.n(), law.m());
        let r = &self.pv_residual_kpa;
        let step = self.comp_knot_step_ml;
        for i in 0..n {
            let row = if r.nrows() == 1 { 0 } else { i };
            for k in 0..r.ncols().saturating_sub(1) {
                let rise_kpa = law.k_v[(i, i)] * step + r[(row, k + 1)] - r[(row, k)];
                if rise_kpa <= 0.0 {
                    return Err(ConfigError::new(
                        "pv_residual_kpa",
                        format!(
                            "actuator {i}'s free P(V) = K_V V + P_0 + residual must rise with \
                             V; between knots {k} and {} it changes by {rise_kpa:.3} kPa",
                            k + 1
                        ),
                    ));
                }
            }
        }
        if let (Some(z), true) = (z_row(m), self.ha_table.nrows() == m * n) {
            for i in 0..n {
                let row = i * m + z;
                if let Some(k) =
                    (0..self.ha_table.ncols()).find(|&k| self.ha_table[(row, k)] <= 0.0)
                {
                    return Err(ConfigError::new(
                        "ha_table",
                        format!(
                            "actuator {i}'s z force per kPa (row {row}) must be > 0 at every \
                             knot: every actuator extends along +z; knot {k} has {}",
                            self.ha_table[(row, k)]
                        ),
                    ));
                }
            }
        }
        Ok(())
    }
}

impl OnlineConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        if !(self.online_forgetting > 0.0 && self.online_forgetting <= 1.0) {
            return Err(ConfigError::new(
                "online_forgetting",
                format!("must be in (0, 1]; got {}", self.online_forgetting),
            ));
        }
        non_negative("online_trust_k_fraction", self.online_trust_k_fraction)?;
        if self.online_trust_k_fraction >= 1.0 {
            return Err(ConfigError::new(
                "online_trust_k_fraction",
                "must be < 1 (K_V must stay positive)",
            ));
        }
        non_negative("online_trust_p0_kpa", self.online_trust_p0_kpa)?;
        positive("online_flow_max_ml_s", self.online_flow_max_ml_s)?;
        Ok(())
    }
}

/// The widest band of the stuck-transducer check (kPa): 0.2 ml moves a free line by ~9 kPa.
pub const STUCK_BAND_MAX_KPA: f64 = 5.0;
/// The slowest pressure filter the loop accepts (Hz): time constant 1 / (2 pi f_c) = 0.16 s.
pub const EMA_CUTOFF_MIN_HZ: f64 = 1.0;
/// Bound on every entry of K_V (kPa/ml). The paper's diagonal is 43..49 and its off-diagonal
/// under 2; 10 MPa per ml is a rigid cylinder, not a soft actuator, and keeps K_V V finite by
/// a wide margin for any volume a syringe holds.
pub const K_V_MAX_KPA_ML: f64 = 1e4;
/// Bound on every entry of D_V (kPa/(ml/s)). The paper's is 4.46, the simulated line's 6.8;
/// 1000 would make a 1 ml/s flow read as 10 bar.
pub const D_V_MAX_KPA_PER_ML_S: f64 = 1e3;
/// Bound on |P_0| (kPa): 10 bar, beyond any transducer range this project meets (the
/// pressure limit is 800 kPa by default; the simulated SFA's preload gives -24).
pub const P0_MAX_KPA: f64 = 1e3;
/// The range of the transmission a (N/kPa). a is the effective area (1 kPa on 1 mm2 is 1e-3
/// N): 0.1 mm2 .. 10^4 mm2 (a chamber 11 cm across). The paper's SFA: 1/48.5 = 0.0206.
pub const A_RANGE_N_PER_KPA: (f64, f64) = (1e-4, 10.0);
/// Largest condition number of H (largest over smallest singular value). The default SEE's
/// (3 axes at 30 degrees) is 2.45 and the simulated SEE's (~40 degrees) under 2; at 1e3 a
/// 0.1 % error in one actuator's force is a 100 % error in some Cartesian direction, and
/// H^+ f_d demands forces no actuator can give.
pub const H_CONDITION_MAX: f64 = 1e3;
/// Bound on every entry of H: its columns are the actuators' unit axes (a calibration that
/// fits them may fold a transmission error in, a few tens of per cent).
pub const H_ENTRY_MAX: f64 = 10.0;

/// Bound on `pressure_max_kpa` (kPa): 100 bar, beyond any soft actuator's line (the default
/// is 800 kPa); the estimate's bound at load takes the reading up to it.
pub const PRESSURE_MAX_KPA: f64 = 1e4;
/// Bound on `volume_max_ml` (ml): a litre, beyond any syringe pump's stroke (the default 5).
pub const VOLUME_MAX_ML: f64 = 1e3;
/// Bound on `flow_limit_ml_s` (ml/s): a litre a second (the default 5).
pub const FLOW_LIMIT_MAX_ML_S: f64 = 1e3;
/// Bound on `a_scale`, the transmission relative to a (calibrated ones are near 1).
pub const A_SCALE_MAX: f64 = 100.0;
/// Bound on every entry of `ha_table` (N/kPa): the largest a times the largest H entry.
pub const HA_ENTRY_MAX_N_PER_KPA: f64 = A_RANGE_N_PER_KPA.1 * H_ENTRY_MAX;
/// Bound on the hysteresis's compliances (ml/kPa): 1 ml per kPa would swell a line by a
/// litre at 10 bar (calibrated ones are ~0.01).
pub const COMPLIANCE_MAX_ML_KPA: f64 = 1.0;

/// The row of H (and of each actuator's block of `ha_table`) that is the z axis, where the
/// axes are known: m = 1 is the SFA's z alone, m >= 3 is x, y, z (then torques), the order
/// `geometry::h_from_geometry` and the force sensor use. None for m = 2 (which two is not
/// written down anywhere).
pub fn z_row(m: usize) -> Option<usize> {
    match m {
        1 => Some(0),
        2 => None,
        _ => Some(2),
    }
}

/// The eigenvalues of the symmetric part (K + K^T) / 2 of a square matrix: K is positive
/// definite (x^T K x > 0 for every x != 0) exactly when they all are > 0.
pub fn symmetric_part_eigenvalues(k: &DMatrix<f64>) -> DVector<f64> {
    let sym = (k + k.transpose()) * 0.5;
    sym.symmetric_eigenvalues()
}

/// Largest over smallest singular value (infinite for a singular matrix).
pub fn condition_number(x: &DMatrix<f64>) -> f64 {
    let sv = x.clone().svd(false, false).singular_values;
    let min = sv.min();
    if min > 0.0 {
        sv.max() / min
    } else {
        f64::INFINITY
    }
}

fn positive(field: &str, x: f64) -> Result<(), ConfigError> {
    if x.is_finite() && x > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            format!("must be finite and > 0; got {x}"),
        ))
    }
}

/// A finite value at most `max` (its lower bound is checked apart).
fn at_most(field: &str, x: f64, max: f64, unit: &str) -> Result<(), ConfigError> {
    if x <= max {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            format!("must be <= {max:e} {unit}; got {x:e}"),
        ))
    }
}

fn non_negative(field: &str, x: f64) -> Result<(), ConfigError> {
    if x.is_finite() && x >= 0.0 {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            format!("must be finite and >= 0; got {x}"),
        ))
    }
}

/// A per-actuator vector: n values, or 1 for all.
fn n_or_one(field: &str, v: &DVector<f64>, n: usize) -> Result<(), ConfigError> {
    if v.len() == n || v.len() == 1 {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            format!("must hold n = {n} values or 1 for all; got {}", v.len()),
        ))
    }
}

fn finite_all<'a>(field: &str, xs: impl Iterator<Item = &'a f64>) -> Result<(), ConfigError> {
    for x in xs {
        if !x.is_finite() {
            return Err(ConfigError::new(
                field,
                format!("every element must be finite; found {x}"),
            ));
        }
    }
    Ok(())
}

fn shape(field: &str, x: &DMatrix<f64>, rows: usize, cols: usize) -> Result<(), ConfigError> {
    if x.shape() == (rows, cols) {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            format!("must have shape ({rows}, {cols}); got {:?}", x.shape()),
        ))
    }
}

fn length(field: &str, x: &DVector<f64>, len: usize) -> Result<(), ConfigError> {
    if x.len() == len {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            format!("must have length n = {len}; got {}", x.len()),
        ))
    }
}

/// H must have full rank, min(m, n). With n <= m (the SFA, the SEE) that is full column rank:
/// actuator forces map to Cartesian ones one-to-one, so H^+ f_d is the actuator force that
/// produces f_d. With n > m (redundant actuation, e.g. 12 pumps on a 6-axis wrench) it is full
/// row rank: every Cartesian demand is reachable, and H^+ f_d is the least-norm actuator force
/// that produces it (the loop drives the null-space part of f_act to zero).
fn full_rank(field: &str, h: &DMatrix<f64>) -> Result<(), ConfigError> {
    let sv = h.clone().svd(false, false).singular_values;
    let max = sv.max();
    let min = sv.min();
    if max <= 0.0 || min / max < 1e-9 {
        return Err(ConfigError::new(
            field,
            format!(
                "must have full rank min(m, n) = {} (not singular); singular values {:?}",
                h.nrows().min(h.ncols()),
                sv.as_slice()
            ),
        ));
    }
    Ok(())
}

/// Moore-Penrose pseudo-inverse H^+ (n x m) of a validated H.
pub fn pseudo_inverse(h: &DMatrix<f64>) -> DMatrix<f64> {
    h.clone()
        .pseudo_inverse(1e-12)
        .expect("validated H has a pseudo-inverse")
}
