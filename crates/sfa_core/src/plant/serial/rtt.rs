//! Round-trip statistics (pure): a ring of recent round trips, median and p99.

use super::RTT_RING_LEN;

/// Fixed ring of recent round-trip times (us).
#[derive(Debug, Clone)]
pub(super) struct RttRing {
    pub(super) rtt_us: [u32; RTT_RING_LEN],
    pub(super) len: usize,
    pub(super) next: usize,
}

impl RttRing {
    pub(super) fn new() -> Self {
        Self {
            rtt_us: [0; RTT_RING_LEN],
            len: 0,
            next: 0,
        }
    }

    pub(super) fn push(&mut self, rtt_us: u32) {
        self.rtt_us[self.next] = rtt_us;
        self.next = (self.next + 1) % RTT_RING_LEN;
        self.len = (self.len + 1).min(RTT_RING_LEN);
    }

    /// (median, p99) in us; NaN when empty. Sorts a stack copy: no allocation.
    pub(super) fn median_p99_us(&self) -> (f64, f64) {
        let mut sorted = self.rtt_us;
        let sorted = &mut sorted[..self.len];
        sorted.sort_unstable();
        (median(sorted), percentile_nearest_rank(sorted, 99.0))
    }
}

/// Median of sorted values (mean of the middle two for an even count); NaN when empty.
pub(super) fn median(sorted: &[u32]) -> f64 {
    let n = sorted.len();
    match n {
        0 => f64::NAN,
        _ if n % 2 == 1 => f64::from(sorted[n / 2]),
        _ => (f64::from(sorted[n / 2 - 1]) + f64::from(sorted[n / 2])) / 2.0,
    }
}

/// Nearest-rank percentile of sorted values: the smallest value with at least `p` % of the
/// values at or below it; NaN when empty.
pub(super) fn percentile_nearest_rank(sorted: &[u32], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    f64::from(sorted[rank.clamp(1, sorted.len()) - 1])
}
