//! `Mode`: what the loop is doing (idle, volume hold, force, flow), each checked against the
//! configuration when it is built.

use crate::control::config::ControllerConfig;
use crate::error::ConfigError;
use crate::sample::{MAX_AXES, MAX_CHANNELS};

/// What the loop is doing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mode {
    /// Zero flow.
    Idle,
    /// Drive each pump to a target volume (ml), e.g. the initial inflation.
    VolumeHold { volume_ml: [f64; MAX_CHANNELS] },
    /// Force control to a Cartesian setpoint (N, m axes).
    Force { force_n: [f64; MAX_AXES] },
    /// Constant flow per pump (ml/s), e.g. the damping calibration's runs; stops at the
    /// volume limits.
    Flow { flow_ml_s: [f64; MAX_CHANNELS] },
}

impl Mode {
    /// Every mode's name, indexed by its code: the one list (Python reads it as `_core.MODES`).
    pub const NAMES: [&'static str; 4] = ["idle", "volume", "force", "flow"];

    /// The code in the telemetry's `mode` field and in `Stats::mode`.
    pub fn code(&self) -> u8 {
        match self {
            Mode::Idle => 0,
            Mode::VolumeHold { .. } => 1,
            Mode::Force { .. } => 2,
            Mode::Flow { .. } => 3,
        }
    }

    pub fn name(&self) -> &'static str {
        Self::NAMES[usize::from(self.code())]
    }

    /// The name of a mode code (as in `Stats::mode`); None for a code no mode has.
    pub fn name_of(code: u8) -> Option<&'static str> {
        Self::NAMES.get(usize::from(code)).copied()
    }

    /// A volume hold, checked against the config's volume limits.
    pub fn volume_hold(volume_ml: &[f64], cfg: &ControllerConfig) -> Result<Mode, ConfigError> {
        let (lo, hi) = (cfg.limits.volume_min_ml, cfg.limits.volume_max_ml);
        let volume_ml = checked(
            "volume_ml",
            volume_ml,
            cfg.n(),
            "target per actuator",
            |v| {
                (v >= lo && v <= hi).then_some(()).ok_or_else(|| {
                    format!("must lie in [volume_min_ml, volume_max_ml] = [{lo}, {hi}]")
                })
            },
        )?;
        Ok(Mode::VolumeHold { volume_ml })
    }

    /// A constant flow, checked against the flow limit.
    pub fn flow(flow_ml_s: &[f64], cfg: &ControllerConfig) -> Result<Mode, ConfigError> {
        let limit = cfg.limits.flow_limit_ml_s;
        let flow_ml_s = checked("flow_ml_s", flow_ml_s, cfg.n(), "flow per actuator", |q| {
            (q.abs() <= limit)
                .then_some(())
                .ok_or_else(|| format!("must lie within +/- flow_limit_ml_s = {limit}"))
        })?;
        Ok(Mode::Flow { flow_ml_s })
    }

    /// A force setpoint, checked for shape, finiteness and the force limit.
    pub fn force(force_n: &[f64], cfg: &ControllerConfig) -> Result<Mode, ConfigError> {
        let limit = cfg.limits.force_max_n;
        let full: [f64; MAX_CHANNELS] = checked(
            "force_n",
            force_n,
            cfg.m(),
            "value per Cartesian axis",
            |f| {
                (f.abs() <= limit)
                    .then_some(())
                    .ok_or_else(|| format!("must lie within +/- force_max_n = {limit} N"))
            },
        )?;
        let mut force_n = [0.0; MAX_AXES];
        force_n.copy_from_slice(&full[..MAX_AXES]);
        Ok(Mode::Force { force_n })
    }
}

/// `values` copied into a fixed array after checking its length (`len`, one `what` each) and
/// that every value is finite and passes `rule`; errors name `field` and the offending index.
fn checked(
    field: &str,
    values: &[f64],
    len: usize,
    what: &str,
    rule: impl Fn(f64) -> Result<(), String>,
) -> Result<[f64; MAX_CHANNELS], ConfigError> {
    if values.len() != len {
        return Err(ConfigError::new(
            field,
            format!("needs one {what} ({len}); got {}", values.len()),
        ));
    }
    let mut out = [0.0; MAX_CHANNELS];
    for (i, &x) in values.iter().enumerate() {
        let verdict = if x.is_finite() {
            rule(x)
        } else {
            Err("must be finite".to_string())
        };
        verdict.map_err(|rule| ConfigError::new(field, format!("{rule}; entry {i} is {x}")))?;
        out[i] = x;
    }
    Ok(out)
}
