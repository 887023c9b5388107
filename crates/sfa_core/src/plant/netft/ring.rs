//! `SampleRing`: the newest sensor samples, published by the sensor thread and read by the
//! loop thread without a lock.

use std::sync::atomic::{fence, AtomicU32, AtomicU64, Ordering};

/// Slots kept: at 1 kHz the last 64 ms, more than any loop tick looks back.
pub const RING_LEN: usize = 64;

/// One sensor sample with its host receive time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorSample {
    /// CLOCK_MONOTONIC (ns) when the datagram was read off the socket.
    pub host_ns: u64,
    /// Fx, Fy, Fz (N), Tx, Ty, Tz (N m).
    pub ft: [f64; 6],
    pub status: u32,
    pub rdt_sequence: u32,
    pub ft_sequence: u32,
}

#[derive(Debug, Default)]
struct Slot {
    version: AtomicU64,
    host_ns: AtomicU64,
    ft: [AtomicU64; 6],
    status: AtomicU32,
    rdt_sequence: AtomicU32,
    ft_sequence: AtomicU32,
}

/// The ring of the newest sensor samples, one writer (the sensor thread), lock-free readers.
///
/// A ring of `RING_LEN` seqlock slots. Every field is an atomic word, so a torn read is
/// impossible to act on and no `unsafe` is needed: the writer makes a slot's version odd,
/// stores the fields, then makes it even (Release); a reader loads the version (Acquire),
/// the fields, then the version again, and keeps the slot only if both were the same even
/// number. The one writer never waits; a reader that meets a slot being written skips it
/// (it is the oldest slot, about to be the newest), so the loop thread never blocks.
#[derive(Debug)]
pub struct SampleRing {
    slots: [Slot; RING_LEN],
    /// Samples published so far; the newest is in slot `(published - 1) % RING_LEN`.
    published: AtomicU64,
}

impl Default for SampleRing {
    fn default() -> Self {
        Self {
            slots: std::array::from_fn(|_| Slot::default()),
            published: AtomicU64::new(0),
        }
    }
}

impl SampleRing {
    /// Publish `s` as the newest sample. One writer only (the sensor thread).
    pub fn publish(&self, s: &SensorSample) {
        let n = self.published.load(Ordering::Relaxed);
        let slot = &self.slots[(n % RING_LEN as u64) as usize];
        let v = slot.version.load(Ordering::Relaxed);
        slot.version.store(v.wrapping_add(1), Ordering::Relaxed); // odd: being written
        fence(Ordering::Release);
        slot.host_ns.store(s.host_ns, Ordering::Relaxed);
        for (a, x) in slot.ft.iter().zip(s.ft) {
            a.store(x.to_bits(), Ordering::Relaxed);
        }
        slot.status.store(s.status, Ordering::Relaxed);
        slot.rdt_sequence.store(s.rdt_sequence, Ordering::Relaxed);
        slot.ft_sequence.store(s.ft_sequence, Ordering::Relaxed);
        slot.version.store(v.wrapping_add(2), Ordering::Release); // even: whole
        self.published.store(n + 1, Ordering::Release);
    }

    /// Samples published so far.
    pub fn published(&self) -> u64 {
        self.published.load(Ordering::Acquire)
    }

    /// The sample `back` places behind the newest (0 = the newest), if it is still in the
    /// ring and was not being overwritten while read.
    pub fn get(&self, back: usize) -> Option<SensorSample> {
        let n = self.published();
        if back >= RING_LEN || (back as u64) >= n {
            return None;
        }
        let slot = &self.slots[((n - 1 - back as u64) % RING_LEN as u64) as usize];
        let v1 = slot.version.load(Ordering::Acquire);
        if v1 % 2 == 1 {
            return None;
        }
        let s = SensorSample {
            host_ns: slot.host_ns.load(Ordering::Relaxed),
            ft: std::array::from_fn(|i| f64::from_bits(slot.ft[i].load(Ordering::Relaxed))),
            status: slot.status.load(Ordering::Relaxed),
            rdt_sequence: slot.rdt_sequence.load(Ordering::Relaxed),
            ft_sequence: slot.ft_sequence.load(Ordering::Relaxed),
        };
        fence(Ordering::Acquire);
        let v2 = slot.version.load(Ordering::Relaxed);
        // a slot overwritten meanwhile (the writer lapped us) is dropped, not returned torn
        (v1 == v2 && self.published() - n < (RING_LEN - back) as u64).then_some(s)
    }

    /// The newest sample.
    pub fn latest(&self) -> Option<SensorSample> {
        self.get(0)
    }

    /// The sample whose receive time is nearest `target_ns`, among those in the ring. Scans
    /// from the newest back and stops once the samples only get farther away (receive times
    /// increase with the ring order). Never blocks, never allocates.
    pub fn nearest(&self, target_ns: u64) -> Option<SensorSample> {
        let mut best: Option<(u64, SensorSample)> = None;
        for back in 0..RING_LEN {
            let Some(s) = self.get(back) else {
                if back as u64 >= self.published() {
                    break;
                }
                continue; // being written: skip it
            };
            let d = s.host_ns.abs_diff(target_ns);
            match best {
                Some((bd, _)) if d > bd && s.host_ns < target_ns => break,
                Some((bd, _)) if d >= bd => {}
                _ => best = Some((d, s)),
            }
        }
        best.map(|(_, s)| s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(host_ns: u64, fz: f64) -> SensorSample {
        SensorSample {
            host_ns,
            ft: [0.0, 0.0, fz, 0.0, 0.0, 0.0],
            status: 0,
            rdt_sequence: host_ns as u32,
            ft_sequence: 0,
        }
    }

    #[test]
    fn the_newest_is_first_and_the_oldest_fall_out() {
        let ring = SampleRing::default();
        assert_eq!(ring.latest(), None);
        for k in 0..100u64 {
            ring.publish(&sample(k * 1000, k as f64));
        }
        assert_eq!(ring.latest().unwrap().ft[2], 99.0);
        assert_eq!(
            ring.get(RING_LEN - 1).unwrap().ft[2],
            (100 - RING_LEN) as f64
        );
        assert_eq!(ring.get(RING_LEN), None);
    }

    #[test]
    fn nearest_picks_the_closest_receive_time() {
        let ring = SampleRing::default();
        for k in 0..10u64 {
            ring.publish(&sample(k * 1000, k as f64));
        }
        assert_eq!(ring.nearest(4400).unwrap().ft[2], 4.0);
        assert_eq!(ring.nearest(4600).unwrap().ft[2], 5.0);
        assert_eq!(ring.nearest(50_000).unwrap().ft[2], 9.0); // newer than all: the newest
        assert_eq!(ring.nearest(0).unwrap().ft[2], 0.0);
    }

    #[test]
    fn a_reader_racing_the_writer_never_sees_a_torn_sample() {
        let ring = std::sync::Arc::new(SampleRing::default());
        let writer = {
            let ring = ring.clone();
            std::thread::spawn(move || {
                for k in 1..200_000u64 {
                    // every field derived from k: a torn read mixes two k's
                    let x = k as f64;
                    ring.publish(&SensorSample {
                        host_ns: k,
                        ft: [x; 6],
                        status: k as u32,
                        rdt_sequence: k as u32,
                        ft_sequence: k as u32,
                    });
                }
            })
        };
        let mut seen = 0u64;
        while !writer.is_finished() {
            for back in [0, 1, RING_LEN - 1] {
                if let Some(s) = ring.get(back) {
                    assert!(s.ft.iter().all(|&f| f == s.host_ns as f64), "{s:?}");
                    assert_eq!(s.rdt_sequence, s.host_ns as u32);
                    seen += 1;
                }
            }
        }
        writer.join().unwrap();
        assert!(seen > 0);
    }
}
