//! Device time: unwrapping the device's u32 microsecond clock and mapping it to the host's
//! CLOCK_MONOTONIC (pure).

use super::OFFSET_CREEP_PPM;

/// Signed difference `now - before` of two readings of a u32 clock that wraps at 2^32: the
/// shorter way round, so readings less than 2^31 µs (35.8 min) apart compare correctly across
/// a wrap.
pub(super) fn wrapping_diff_us(now_us: u32, before_us: u32) -> i32 {
    now_us.wrapping_sub(before_us) as i32
}

/// Unwraps the device's u32 microsecond clock into a u64 timeline that starts at the first
/// reading.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(super) struct DeviceClock {
    pub(super) last_raw_us: Option<u32>,
    pub(super) unwrapped_us: u64,
}

impl DeviceClock {
    /// The unwrapped time (µs) of `raw_us`, or None when it is earlier than the previous
    /// reading (a device that restarted its clock); the clock then stays where it was.
    pub(super) fn unwrap(&mut self, raw_us: u32) -> Option<u64> {
        match self.last_raw_us {
            None => self.unwrapped_us = u64::from(raw_us),
            Some(last_us) => {
                let step_us = wrapping_diff_us(raw_us, last_us);
                if step_us < 0 {
                    return None;
                }
                self.unwrapped_us += step_us as u64;
            }
        }
        self.last_raw_us = Some(raw_us);
        Some(self.unwrapped_us)
    }
}

/// Maps device time to the host's CLOCK_MONOTONIC.
///
/// The offset estimate is the smallest `host receive - device time` seen: the transit delay of
/// the quickest sample. A sample that waited (in the port, behind a stalled host) has a larger
/// difference and never raises the estimate, so it is stamped with when it was measured, not
/// when it was read. The estimate creeps up by `OFFSET_CREEP_PPM` of the elapsed host time so
/// a device clock slower than the host's is followed; a faster one lowers the minimum by itself.
/// Invariant: the mapped time of a sample is never later than its receive time.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(super) struct HostClockMap {
    /// (offset estimate in ns, host receive time of the last sample in ns)
    pub(super) state: Option<(i64, u64)>,
}

impl HostClockMap {
    /// Take a sample measured at `device_ns` (unwrapped device time) and received at
    /// `host_rx_ns`; returns the instant it was measured on the host clock (ns).
    pub(super) fn observe(&mut self, device_ns: u64, host_rx_ns: u64) -> u64 {
        let transit_ns = host_rx_ns as i64 - device_ns as i64;
        let offset_ns = match self.state {
            None => transit_ns,
            Some((offset_ns, last_rx_ns)) => {
                let elapsed_ns = host_rx_ns.saturating_sub(last_rx_ns);
                let creep_ns = (elapsed_ns.saturating_mul(OFFSET_CREEP_PPM) / 1_000_000) as i64;
                offset_ns.saturating_add(creep_ns).min(transit_ns)
            }
        };
        self.state = Some((offset_ns, host_rx_ns));
        device_ns.saturating_add_signed(offset_ns)
    }
}
