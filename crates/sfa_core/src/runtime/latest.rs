//! The latest record: a seqlock slot the loop thread overwrites each tick while a live view
//! reads it (`LoopHandle::latest_feed`), for readers that want the newest state at their own
//! rate rather than every record (a Foxglove live view at 50 Hz; `sfa_live`).

use std::sync::atomic::{fence, AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;

use super::stats::LoopShared;
use super::ClockKind;

/// The slot. `seq` is odd while the loop writes, and counts writes (seq / 2).
///
/// ```text
///  loop thread ── write (seq odd, width relaxed stores, seq even) ──► slot ◄── read (retry if torn)
/// ```
///
/// Invariants:
/// - the slot is allocated once, at the loop's start (`width` atomics);
/// - the loop writes only while at least one `LatestFeed` exists (`readers > 0`), and then
///   does a constant amount of work per tick: two sequence stores and `width` relaxed atomic
///   stores. It never waits for, locks against or allocates for a reader: a slow reader only
///   sees fewer ticks, and a read torn by a concurrent write is detected and retried by the
///   reader;
/// - any number of feeds may read at once, beside a recording (the tap) and `take_telemetry`:
///   none of them takes anything from the others.
pub(super) struct LatestSlot {
    seq: AtomicU64,
    slots: Box<[AtomicU64]>,
    /// How many `LatestFeed`s exist: the loop writes only while this is above zero.
    readers: AtomicUsize,
}

impl LatestSlot {
    fn new(width: usize) -> Self {
        Self {
            seq: AtomicU64::new(0),
            slots: (0..width).map(|_| AtomicU64::new(0)).collect(),
            readers: AtomicUsize::new(0),
        }
    }

    /// Loop thread: overwrite the slot with `record` if anyone reads it. Never blocks.
    pub(super) fn write(&self, record: &[f64]) {
        if self.readers.load(Ordering::Relaxed) == 0 {
            return;
        }
        // Sole writer: nobody else changes seq.
        let seq = self.seq.load(Ordering::Relaxed);
        self.seq.store(seq.wrapping_add(1), Ordering::Relaxed);
        fence(Ordering::Release);
        for (slot, x) in self.slots.iter().zip(record) {
            slot.store(x.to_bits(), Ordering::Relaxed);
        }
        self.seq.store(seq.wrapping_add(2), Ordering::Release);
    }

    /// Copy the newest whole record into `out` (`width` long). Retries a read torn by a write,
    /// up to `attempts` times; returns the write count of the copy, or None if every attempt
    /// was torn or nothing was written yet.
    fn read(&self, out: &mut [f64], attempts: u32) -> Option<u64> {
        for _ in 0..attempts {
            let before = self.seq.load(Ordering::Acquire);
            if before % 2 == 1 {
                std::hint::spin_loop();
                continue;
            }
            for (x, slot) in out.iter_mut().zip(self.slots.iter()) {
                *x = f64::from_bits(slot.load(Ordering::Relaxed));
            }
            fence(Ordering::Acquire);
            if self.seq.load(Ordering::Relaxed) == before {
                return (before > 0).then_some(before / 2);
            }
        }
        None
    }
}

/// A reader of the loop's latest record. While one exists the loop keeps the slot current;
/// dropping the last one stops the writes.
pub struct LatestFeed {
    slot: Arc<LatestSlot>,
    shared: Arc<LoopShared>,
    width: usize,
    rate_hz: f64,
    clock: ClockKind,
}

/// How many times a read is retried when a write tears it. A write takes well under a
/// microsecond, so on the virtual clock (a write every few microseconds) a read lands between
/// two writes within a few attempts.
const READ_ATTEMPTS: u32 = 1000;

impl LatestFeed {
    /// Record width in f64 slots.
    pub fn width(&self) -> usize {
        self.width
    }
    pub fn rate_hz(&self) -> f64 {
        self.rate_hz
    }
    pub fn clock(&self) -> ClockKind {
        self.clock
    }

    /// Copy the newest record into `out` (`width()` long). Returns how many records the loop
    /// had written to the slot when it was copied (so a reader sees whether it is new), or
    /// None when none was written yet or every attempt was torn by a write.
    pub fn read(&self, out: &mut [f64]) -> Option<u64> {
        assert_eq!(out.len(), self.width, "out must be one record long");
        self.slot.read(out, READ_ATTEMPTS)
    }

    /// The loop thread has ended: after this returns true, the slot holds its last record.
    pub fn loop_finished(&self) -> bool {
        self.shared.finished.load(Ordering::Acquire)
    }
}

impl Drop for LatestFeed {
    fn drop(&mut self) {
        self.slot.readers.fetch_sub(1, Ordering::AcqRel);
    }
}

/// The handle's part: the slot, and what a feed is told.
pub(super) struct Latest {
    slot: Arc<LatestSlot>,
    shared: Arc<LoopShared>,
    width: usize,
    rate_hz: f64,
    clock: ClockKind,
}

impl Latest {
    /// The slot of a loop with records `width` long.
    pub(super) fn new(
        shared: Arc<LoopShared>,
        width: usize,
        rate_hz: f64,
        clock: ClockKind,
    ) -> Self {
        Self {
            slot: Arc::new(LatestSlot::new(width)),
            shared,
            width,
            rate_hz,
            clock,
        }
    }

    /// The slot, for the loop thread to write.
    pub(super) fn slot(&self) -> Arc<LatestSlot> {
        self.slot.clone()
    }

    /// A new reader: from the next tick on the loop keeps the slot current.
    pub(super) fn feed(&self) -> LatestFeed {
        self.slot.readers.fetch_add(1, Ordering::AcqRel);
        LatestFeed {
            slot: self.slot.clone(),
            shared: self.shared.clone(),
            width: self.width,
            rate_hz: self.rate_hz,
            clock: self.clock,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nothing_is_written_without_a_reader() {
        let slot = LatestSlot::new(3);
        slot.write(&[1.0, 2.0, 3.0]);
        let mut out = [0.0; 3];
        assert_eq!(slot.read(&mut out, 10), None);
        slot.readers.fetch_add(1, Ordering::AcqRel);
        slot.write(&[1.0, 2.0, 3.0]);
        assert_eq!(slot.read(&mut out, 10), Some(1));
        assert_eq!(out, [1.0, 2.0, 3.0]);
    }

    /// A writer thread writes records whose slots all hold the same value; every read the
    /// reader gets back must be one whole record, never a mix of two.
    #[test]
    fn a_read_is_never_torn() {
        let width = 64;
        let slot = Arc::new(LatestSlot::new(width));
        slot.readers.fetch_add(1, Ordering::AcqRel);
        let writes = 200_000u64;
        let writer = {
            let slot = slot.clone();
            std::thread::spawn(move || {
                let mut record = vec![0.0; width];
                for i in 1..=writes {
                    record.fill(i as f64);
                    slot.write(&record);
                }
            })
        };
        let mut out = vec![0.0; width];
        let (mut reads, mut last) = (0u64, 0u64);
        while !writer.is_finished() || reads == 0 {
            if let Some(count) = slot.read(&mut out, 1000) {
                assert!(out.iter().all(|&x| x == out[0]), "torn: {out:?}");
                assert_eq!(out[0] as u64, count, "the count is the record's");
                assert!(count >= last, "went back from {last} to {count}");
                last = count;
                reads += 1;
            }
        }
        writer.join().unwrap();
        assert_eq!(slot.read(&mut out, 10), Some(writes));
        assert!(reads > 0);
    }
}
