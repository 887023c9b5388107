//! Telemetry between the ring and the caller: `Pending` (records drained, bounded on the
//! real-time clock) and the drain thread `sfa-telemetry`.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread;
use std::thread::JoinHandle;

use super::stats::LoopShared;
use super::{lock, DRAIN_INTERVAL};
use crate::error::CoreError;

/// Records drained from the ring and not yet taken, flat (`width` f64 per record).
pub(super) struct Pending {
    pub(super) ring: rtrb::Consumer<f64>,
    pub(super) records: VecDeque<f64>,
    /// Most records kept (real-time); None keeps everything (virtual clock).
    pub(super) limit_records: Option<usize>,
}

impl Pending {
    /// Move every complete record from the ring; past the limit drop the oldest, adding them
    /// to `dropped`.
    pub(super) fn drain(&mut self, width: usize, dropped: &AtomicU64) {
        let available = self.ring.slots() / width * width;
        if available > 0 {
            let chunk = self
                .ring
                .read_chunk(available)
                .expect("slots() said these are readable");
            let (a, b) = chunk.as_slices();
            self.records.extend(a);
            self.records.extend(b);
            chunk.commit_all();
        }
        let Some(limit) = self.limit_records else {
            return;
        };
        let excess = (self.records.len() / width).saturating_sub(limit);
        self.records.drain(..excess * width);
        dropped.fetch_add(excess as u64, Ordering::Relaxed);
    }
}

/// The real-time drain thread: empties the ring every `DRAIN_INTERVAL` into the bounded
/// pending buffer, so the newest records are kept however rarely the caller takes them. Ends
/// when the loop has finished.
pub(super) fn spawn_drainer(
    shared: Arc<LoopShared>,
    pending: Arc<Mutex<Pending>>,
    width: usize,
) -> Result<JoinHandle<()>, CoreError> {
    thread::Builder::new()
        .name("sfa-telemetry".into())
        .spawn(move || loop {
            let finished = shared.finished.load(Ordering::Acquire);
            lock(&pending).drain(width, &shared.telemetry_dropped);
            if finished {
                return;
            }
            thread::park_timeout(DRAIN_INTERVAL);
        })
        .map_err(|e| CoreError::Thread(format!("sfa-telemetry: {e}")))
}
