//! The controller configuration against the device's limits from its HELLO reply (pure).

use sfa_proto::HelloReply;

use super::error::serial_error;
use crate::control::ControllerConfig;
use crate::error::{ConfigError, CoreError};

/// A device's limits from its HELLO reply, in the loop's units. Each wire integer is divided by
/// an exact power of ten, so each value is the double nearest the wire's decimal value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeviceLimits {
    pub pressure_max_kpa: f64,
    pub volume_min_ml: f64,
    pub volume_max_ml: f64,
    pub flow_max_ml_s: f64,
}

impl DeviceLimits {
    pub fn from_hello(hello: &HelloReply) -> Self {
        Self {
            pressure_max_kpa: f64::from(hello.pressure_max_hpa) / 10.0,
            volume_min_ml: f64::from(hello.volume_min_nl) / 1e6,
            volume_max_ml: f64::from(hello.volume_max_nl) / 1e6,
            flow_max_ml_s: f64::from(hello.flow_max_ul_s) / 1e3,
        }
    }
}

/// Check `cfg` against the limits `hello` reported on `port`. A value may exceed a device limit
/// by less than half the wire unit (the limit was rounded to it). The error names the config
/// field, both values and their units.
pub fn check_config_against_device(
    cfg: &ControllerConfig,
    hello: &HelloReply,
    port: &str,
) -> Result<(), ConfigError> {
    let source = format!("HELLO_REPLY on {port}");
    let device_channels = usize::from(hello.channels);
    if cfg.n() != device_channels {
        return Err(ConfigError::new(
            "k_v",
            format!(
                "is {n} x {n} (n = {n} actuators) but the device has {device_channels} \
                 channels ({source})",
                n = cfg.n()
            ),
        ));
    }
    let rate_hz = f64::from(hello.sample_rate_hz);
    if cfg.law.rate_hz > rate_hz {
        return Err(ConfigError::new(
            "rate_hz",
            format!(
                "{} Hz is faster than the device's sample_rate {rate_hz} Hz ({source})",
                cfg.law.rate_hz
            ),
        ));
    }
    let DeviceLimits {
        pressure_max_kpa,
        volume_min_ml,
        volume_max_ml,
        flow_max_ml_s,
    } = DeviceLimits::from_hello(hello);
    let beyond = |value: f64, limit: f64, lsb: f64| value > limit + lsb / 2.0;
    if beyond(volume_min_ml, cfg.limits.volume_min_ml, 1e-6) {
        return Err(ConfigError::new(
            "volume_min_ml",
            format!(
                "{} ml is below the device's volume_min {volume_min_ml} ml ({source})",
                cfg.limits.volume_min_ml
            ),
        ));
    }
    if beyond(cfg.limits.volume_max_ml, volume_max_ml, 1e-6) {
        return Err(ConfigError::new(
            "volume_max_ml",
            format!(
                "{} ml is beyond the device's volume_max {volume_max_ml} ml ({source})",
                cfg.limits.volume_max_ml
            ),
        ));
    }
    if beyond(cfg.limits.pressure_max_kpa, pressure_max_kpa, 0.1) {
        return Err(ConfigError::new(
            "pressure_max_kpa",
            format!(
                "{} kPa is beyond the device's pressure_max {pressure_max_kpa} kPa ({source})",
                cfg.limits.pressure_max_kpa
            ),
        ));
    }
    if beyond(cfg.limits.flow_limit_ml_s, flow_max_ml_s, 1e-3) {
        return Err(ConfigError::new(
            "flow_limit_ml_s",
            format!(
                "{} ml/s is beyond the device's flow_max {flow_max_ml_s} ml/s ({source})",
                cfg.limits.flow_limit_ml_s
            ),
        ));
    }
    Ok(())
}

/// True when two HELLO replies describe the same device limits (the watchdog in force and the
/// identity aside: `identity::judge_rejoin` judges that first).
pub(super) fn same_device(a: &HelloReply, b: &HelloReply) -> bool {
    HelloReply {
        watchdog_ms: b.watchdog_ms,
        identity: b.identity,
        ..*a
    } == *b
}

/// A reconnect must find the device `open` checked the configuration against.
pub(super) fn check_same_device(
    at_open: &HelloReply,
    now: &HelloReply,
    port: &str,
) -> Result<(), CoreError> {
    if same_device(at_open, now) {
        Ok(())
    } else {
        Err(serial_error(
            port,
            format!("a different device answered: {now:?}; at open it was {at_open:?}"),
        ))
    }
}
