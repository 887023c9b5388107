//! A fixed-bucket histogram of nanosecond durations that the loop thread records into without
//! allocating or locking (relaxed atomic increments) and any thread reads.

use std::sync::atomic::{AtomicU64, Ordering};

const FINE_NS: u64 = 100;
const FINE_BUCKETS: usize = 1000; // 0 .. 100 us
const COARSE_NS: u64 = 10_000;
const COARSE_BUCKETS: usize = 990; // 100 us .. 10 ms
const BUCKETS: usize = FINE_BUCKETS + COARSE_BUCKETS + 1;
const FINE_END_NS: u64 = FINE_NS * FINE_BUCKETS as u64;

/// Durations in ns, counted per bucket.
///
/// Buckets: 100 ns wide up to 100 us, then 10 us wide up to 10 ms, then one overflow bucket.
/// Percentiles are reported as the upper edge of their bucket (a conservative figure).
pub struct Histogram {
    counts: Box<[AtomicU64]>,
    max_ns: AtomicU64,
    sum_ns: AtomicU64,
}

/// What `Histogram::summary` reports (ns).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Summary {
    pub count: u64,
    pub mean_ns: f64,
    pub p50_ns: u64,
    pub p99_ns: u64,
    pub p999_ns: u64,
    pub max_ns: u64,
}

impl std::fmt::Debug for Histogram {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Histogram")
            .field(
                "count",
                &self
                    .counts
                    .iter()
                    .map(|c| c.load(Ordering::Relaxed))
                    .sum::<u64>(),
            )
            .finish_non_exhaustive()
    }
}

impl Default for Histogram {
    fn default() -> Self {
        Self::new()
    }
}

impl Histogram {
    pub fn new() -> Self {
        Self {
            counts: (0..BUCKETS).map(|_| AtomicU64::new(0)).collect(),
            max_ns: AtomicU64::new(0),
            sum_ns: AtomicU64::new(0),
        }
    }

    fn bucket(ns: u64) -> usize {
        if ns < FINE_END_NS {
            (ns / FINE_NS) as usize
        } else {
            (FINE_BUCKETS + ((ns - FINE_END_NS) / COARSE_NS) as usize).min(BUCKETS - 1)
        }
    }

    fn upper_edge_ns(bucket: usize) -> u64 {
        if bucket < FINE_BUCKETS {
            (bucket as u64 + 1) * FINE_NS
        } else {
            FINE_END_NS + (bucket - FINE_BUCKETS + 1) as u64 * COARSE_NS
        }
    }

    /// Record one duration. Only one thread may record (the loop thread, or a serial link's I/O
    /// thread for its round trips); any may read.
    pub fn record(&self, ns: u64) {
        self.counts[Self::bucket(ns)].fetch_add(1, Ordering::Relaxed);
        self.sum_ns.fetch_add(ns, Ordering::Relaxed);
        if ns > self.max_ns.load(Ordering::Relaxed) {
            self.max_ns.store(ns, Ordering::Relaxed);
        }
    }

    /// The non-empty buckets as (upper edge ns, count), in order: for merging histograms of
    /// several runs exactly (a benchmark's turns). Allocates: not for the loop thread.
    pub fn buckets(&self) -> Vec<(u64, u64)> {
        self.counts
            .iter()
            .enumerate()
            .filter_map(|(b, c)| {
                let n = c.load(Ordering::Relaxed);
                (n > 0).then(|| (Self::upper_edge_ns(b), n))
            })
            .collect()
    }

    pub fn summary(&self) -> Summary {
        let counts: Vec<u64> = self
            .counts
            .iter()
            .map(|c| c.load(Ordering::Relaxed))
            .collect();
        let count: u64 = counts.iter().sum();
        if count == 0 {
            return Summary::default();
        }
        let max_ns = self.max_ns.load(Ordering::Relaxed);
        let quantile = |q: f64| -> u64 {
            let rank = ((q * count as f64).ceil() as u64).max(1);
            let mut seen = 0;
            for (b, c) in counts.iter().enumerate() {
                seen += c;
                if seen >= rank {
                    return Self::upper_edge_ns(b).min(max_ns);
                }
            }
            max_ns
        };
        Summary {
            count,
            mean_ns: self.sum_ns.load(Ordering::Relaxed) as f64 / count as f64,
            p50_ns: quantile(0.5),
            p99_ns: quantile(0.99),
            p999_ns: quantile(0.999),
            max_ns,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_of_a_known_spread() {
        let h = Histogram::new();
        for i in 0..1000u64 {
            h.record(i * 1000); // 0 .. 999 us
        }
        let s = h.summary();
        assert_eq!(s.count, 1000);
        assert_eq!(s.max_ns, 999_000);
        // p50 is 499 us, reported as its 10 us bucket's upper edge
        assert!((499_000..=510_000).contains(&s.p50_ns), "{s:?}");
        assert!((989_000..=999_000).contains(&s.p99_ns), "{s:?}");
        assert!((s.mean_ns - 499_500.0).abs() < 1e-6);
    }

    #[test]
    fn overflow_lands_in_the_last_bucket() {
        let h = Histogram::new();
        h.record(u64::MAX / 4);
        assert_eq!(Histogram::bucket(u64::MAX / 4), BUCKETS - 1);
        assert_eq!(h.summary().max_ns, u64::MAX / 4);
    }
}
