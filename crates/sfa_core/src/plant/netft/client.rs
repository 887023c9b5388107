//! `NetFt`: the host side of RDT. A named thread owns the UDP socket, asks the sensor to
//! stream, checks every datagram and publishes the good records to a `SampleRing`.

use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use super::rdt::{self, command, RdtRequest, RECORD_LEN};
use super::ring::{SampleRing, SensorSample};
use crate::error::{ConfigError, CoreError};
use crate::runtime::sched::{self, now_ns};

/// Name of the sensor thread.
pub const THREAD_NAME: &str = "sfa-netft";

/// How to talk to the sensor.
#[derive(Debug, Clone, PartialEq)]
pub struct NetFtOptions {
    /// From the sensor's configuration (`cfgcpf`); > 0.
    pub counts_per_force: f64,
    /// From the sensor's configuration (`cfgcpt`); > 0.
    pub counts_per_torque: f64,
    /// The first record must arrive within this (ms) of the start request, else `open` fails.
    pub start_timeout_ms: u64,
    /// Longest block of the sensor thread in one receive (ms): the bound on how late it sees
    /// a shutdown.
    pub recv_timeout_ms: u64,
    /// Records to ask for (0 = stream until stopped).
    pub sample_count: u32,
    /// Ask for a software bias (RDT 0x0042) right after the first record: the load on the
    /// sensor at open reads as zero.
    pub bias_at_start: bool,
    /// SCHED_FIFO priority asked for the sensor thread (0 = none), best effort: its receive
    /// times are what the alignment uses. Default 60, below the loop (80), the serial I/O
    /// thread (79) and an emulator (70).
    pub fifo_priority: i32,
}

impl Default for NetFtOptions {
    fn default() -> Self {
        Self {
            counts_per_force: rdt::DEFAULT_COUNTS,
            counts_per_torque: rdt::DEFAULT_COUNTS,
            start_timeout_ms: 1000,
            recv_timeout_ms: 20,
            sample_count: 0,
            bias_at_start: false,
            fifo_priority: 60,
        }
    }
}

impl NetFtOptions {
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (field, v) in [
            ("counts_per_force", self.counts_per_force),
            ("counts_per_torque", self.counts_per_torque),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ConfigError::new(field, "must be a finite number > 0"));
            }
        }
        if !(1..=60_000).contains(&self.start_timeout_ms) {
            return Err(ConfigError::new("start_timeout_ms", "must be in 1..=60000"));
        }
        if !(0..=99).contains(&self.fifo_priority) {
            return Err(ConfigError::new(
                "fifo_priority",
                "must be in 0..=99 (0: none)",
            ));
        }
        if !(1..=1000).contains(&self.recv_timeout_ms) {
            return Err(ConfigError::new("recv_timeout_ms", "must be in 1..=1000"));
        }
        Ok(())
    }
}

/// Counters of the sensor link (see the module invariants).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct NetFtStats {
    /// Datagrams received.
    pub packets: u64,
    /// Records published.
    pub accepted: u64,
    /// Sequence numbers never received (gaps not filled by a late record).
    pub lost: u64,
    /// Records rejected as late or duplicate.
    pub reordered: u64,
    /// Datagrams that were not 36 bytes.
    pub bad_length: u64,
    /// Accepted records whose status word was not 0.
    pub status_errors: u64,
    /// The newest accepted record's status word.
    pub last_status: u32,
    /// The newest accepted record's `rdt_sequence`.
    pub last_rdt_sequence: u32,
    /// Receives that timed out while streaming (no datagram for `recv_timeout_ms`).
    pub timeouts: u64,
    /// Socket errors other than timeouts.
    pub socket_errors: u64,
    /// Loop reads that found no sample within the staleness bound (`WithForceSensor`).
    pub stale_reads: u64,
    /// Loop reads that found a sample with a nonzero status word (its reference is NaN).
    pub status_reads: u64,
    /// SCHED_FIFO priority the sensor thread got (0: none asked or granted).
    pub fifo_priority: u32,
    /// Loop reads that used a reference sample, and the mean and largest distance (us) between
    /// its receive time and the pump sample's time (the alignment's error, measured).
    pub aligned_reads: u64,
    pub align_mean_us: f64,
    pub align_max_us: f64,
}

/// What the sensor thread, the plant and the Python handle share.
#[derive(Debug, Default)]
pub struct NetFtShared {
    pub ring: SampleRing,
    shutdown: AtomicBool,
    packets: AtomicU64,
    accepted: AtomicU64,
    gaps: AtomicU64,
    filled: AtomicU64,
    reordered: AtomicU64,
    bad_length: AtomicU64,
    status_errors: AtomicU64,
    last_status: AtomicU32,
    last_rdt_sequence: AtomicU32,
    timeouts: AtomicU64,
    socket_errors: AtomicU64,
    pub(super) stale_reads: AtomicU64,
    pub(super) status_reads: AtomicU64,
    /// |pump sample time - reference sample's receive time| of every used reference (ns).
    pub(super) align_count: AtomicU64,
    pub(super) align_sum_ns: AtomicU64,
    pub(super) align_max_ns: AtomicU64,
    /// The thread has ended (it was shut down).
    stopped: AtomicBool,
    /// SCHED_FIFO priority the sensor thread got (0: none).
    fifo_priority: AtomicU32,
}

impl NetFtShared {
    /// Count a reference used `distance_ns` from the pump sample's time (loop thread: atomics).
    pub(super) fn aligned(&self, distance_ns: u64) {
        self.align_count.fetch_add(1, Ordering::Relaxed);
        self.align_sum_ns.fetch_add(distance_ns, Ordering::Relaxed);
        self.align_max_ns.fetch_max(distance_ns, Ordering::Relaxed);
    }

    pub fn stats(&self) -> NetFtStats {
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        NetFtStats {
            packets: get(&self.packets),
            accepted: get(&self.accepted),
            lost: get(&self.gaps).saturating_sub(get(&self.filled)),
            reordered: get(&self.reordered),
            bad_length: get(&self.bad_length),
            status_errors: get(&self.status_errors),
            last_status: self.last_status.load(Ordering::Relaxed),
            last_rdt_sequence: self.last_rdt_sequence.load(Ordering::Relaxed),
            timeouts: get(&self.timeouts),
            socket_errors: get(&self.socket_errors),
            stale_reads: get(&self.stale_reads),
            status_reads: get(&self.status_reads),
            fifo_priority: self.fifo_priority.load(Ordering::Relaxed),
            aligned_reads: get(&self.align_count),
            align_mean_us: match get(&self.align_count) {
                0 => f64::NAN,
                n => get(&self.align_sum_ns) as f64 / n as f64 / 1e3,
            },
            align_max_us: get(&self.align_max_ns) as f64 / 1e3,
        }
    }

    /// True once the sensor thread has ended.
    pub fn stopped(&self) -> bool {
        self.stopped.load(Ordering::Acquire)
    }
}

/// Sequence bookkeeping of accepted records (pure, for the tests): which of the last 64
/// numbers behind the newest are still missing.
#[derive(Debug, Default, Clone, Copy)]
pub struct SeqTracker {
    last: Option<u32>,
    /// Bit k set: `last - 1 - k` was skipped and has not arrived.
    missing: u64,
}

/// What one record's `rdt_sequence` means.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqVerdict {
    /// Newer than every record so far; `skipped` numbers were jumped over.
    Accept { skipped: u64 },
    /// Older than the newest or a repeat; `filled` when it is one that was skipped.
    Late { filled: bool },
}

impl SeqTracker {
    pub fn check(&mut self, seq: u32) -> SeqVerdict {
        let Some(last) = self.last else {
            self.last = Some(seq);
            return SeqVerdict::Accept { skipped: 0 };
        };
        let ahead = rdt::seq_ahead(seq, last);
        if ahead > 0 {
            let skipped = (ahead - 1) as u64;
            // shift the window by `ahead`, then mark the skipped numbers
            self.missing = if ahead >= 64 {
                0
            } else {
                self.missing << ahead
            };
            let mark = skipped.min(64);
            if mark > 0 {
                self.missing |= if mark == 64 {
                    u64::MAX
                } else {
                    (1u64 << mark) - 1
                };
            }
            self.last = Some(seq);
            SeqVerdict::Accept { skipped }
        } else {
            let back = (-ahead) as u64; // 0: a repeat of the newest
            let filled = (1..=64).contains(&back) && self.missing & (1 << (back - 1)) != 0;
            if filled {
                self.missing &= !(1 << (back - 1));
            }
            SeqVerdict::Late { filled }
        }
    }
}

/// A Net F/T streaming on the thread [`THREAD_NAME`]. Dropping it asks the sensor to stop
/// streaming, shuts the thread down and joins it (within `recv_timeout_ms`).
///
/// Invariants:
/// - every datagram received is counted once: `bad_length`, or a record that is `accepted`
///   or `reordered` (late or a duplicate by `rdt_sequence`, wrapping compare; rejected);
/// - `lost` is the number of sequence numbers skipped by accepted records that no late
///   record filled in afterwards (a window of the last 64 numbers is remembered), so with
///   the emulator's drops and swaps it equals exactly what was dropped;
/// - records are published in `rdt_sequence` order with their host receive time, so receive
///   times in the ring increase;
/// - the loop thread only reads the ring and atomics (`SampleRing`): it never waits on the
///   socket.
pub struct NetFt {
    address: String,
    options: NetFtOptions,
    shared: Arc<NetFtShared>,
    thread: Option<JoinHandle<()>>,
}

impl NetFt {
    /// Connect to the sensor at `address` ("host:port", or "host" for port 49152), ask it to
    /// stream and wait for the first record (up to `start_timeout_ms`).
    pub fn open(address: &str, options: NetFtOptions) -> Result<Self, CoreError> {
        options.validate()?;
        let peer = resolve(address)?;
        let sensor_error = |reason: String| CoreError::Sensor {
            address: address.to_string(),
            reason,
        };
        let local: SocketAddr = if peer.is_ipv4() {
            "0.0.0.0:0".parse().expect("a literal address")
        } else {
            "[::]:0".parse().expect("a literal address")
        };
        let socket = UdpSocket::bind(local).map_err(|e| sensor_error(format!("bind: {e}")))?;
        socket
            .connect(peer)
            .map_err(|e| sensor_error(format!("connect: {e}")))?;
        socket
            .set_read_timeout(Some(Duration::from_millis(options.recv_timeout_ms)))
            .map_err(|e| sensor_error(format!("set the read timeout: {e}")))?;
        let send = |cmd: u16, count: u32| {
            let req = rdt::encode_request(RdtRequest {
                command: cmd,
                sample_count: count,
            });
            socket.send(&req).map(|_| ())
        };
        send(command::START_REALTIME, options.sample_count)
            .map_err(|e| sensor_error(format!("send the start request: {e}")))?;
        let shared = Arc::new(NetFtShared::default());
        let mut reader = Reader::new(&options, Arc::clone(&shared));
        // The first record, on this thread: a sensor that does not answer is an error now,
        // not NaN forever.
        let deadline = Instant::now() + Duration::from_millis(options.start_timeout_ms);
        while shared.ring.published() == 0 {
            if Instant::now() >= deadline {
                let _ = send(command::STOP, 0);
                return Err(sensor_error(format!(
                    "no RDT record within {} ms of the start request (is it a Net F/T, and \
                     is UDP port {} reachable?)",
                    options.start_timeout_ms,
                    peer.port()
                )));
            }
            reader.receive_one(&socket);
        }
        if options.bias_at_start {
            send(command::SET_SOFTWARE_BIAS, 0)
                .map_err(|e| sensor_error(format!("send the bias request: {e}")))?;
        }
        let thread_shared = Arc::clone(&shared);
        let priority = options.fifo_priority;
        let thread = thread::Builder::new()
            .name(THREAD_NAME.into())
            .spawn(move || {
                if priority > 0 {
                    let report = sched::apply(&sched::RealtimeOptions {
                        fifo_priority: priority,
                        ..sched::RealtimeOptions::none()
                    });
                    let granted = report.fifo_priority.unwrap_or(0);
                    thread_shared
                        .fifo_priority
                        .store(granted as u32, Ordering::Relaxed);
                }
                while !thread_shared.shutdown.load(Ordering::Acquire) {
                    reader.receive_one(&socket);
                }
                // stop streaming: the sensor would otherwise stream to a closed port forever
                let _ = socket.send(&rdt::encode_request(RdtRequest {
                    command: command::STOP,
                    sample_count: 0,
                }));
                thread_shared.stopped.store(true, Ordering::Release);
            })
            .map_err(|e| CoreError::Thread(e.to_string()))?;
        Ok(Self {
            address: address.to_string(),
            options,
            shared,
            thread: Some(thread),
        })
    }

    pub fn address(&self) -> &str {
        &self.address
    }

    pub fn options(&self) -> &NetFtOptions {
        &self.options
    }

    /// The ring and counters, for other threads (they outlive the `NetFt`).
    pub fn shared(&self) -> Arc<NetFtShared> {
        Arc::clone(&self.shared)
    }

    pub fn stats(&self) -> NetFtStats {
        self.shared.stats()
    }

    /// The newest accepted sample.
    pub fn latest(&self) -> Option<SensorSample> {
        self.shared.ring.latest()
    }

    /// Stop streaming and join the thread (also done by `Drop`).
    pub fn stop(&mut self) {
        self.shared.shutdown.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for NetFt {
    fn drop(&mut self) {
        self.stop();
    }
}

/// "host:port" or "host" (port 49152); the error names `address`.
fn resolve(address: &str) -> Result<SocketAddr, CoreError> {
    let bad = |rule: String| CoreError::from(ConfigError::new("address", rule));
    if address.trim().is_empty() {
        return Err(bad(
            "must be a host or host:port; got an empty string".into()
        ));
    }
    let with_port = if address.parse::<SocketAddr>().is_ok() || address.contains(':') {
        address.to_string()
    } else {
        format!("{address}:{}", rdt::RDT_PORT)
    };
    with_port
        .to_socket_addrs()
        .map_err(|e| bad(format!("{address:?} is not a reachable host[:port] ({e})")))?
        .next()
        .ok_or_else(|| bad(format!("{address:?} resolves to no address")))
}

/// The receive side: checks and counts each datagram and publishes the good ones.
struct Reader {
    shared: Arc<NetFtShared>,
    seq: SeqTracker,
    counts_per_force: f64,
    counts_per_torque: f64,
}

impl Reader {
    fn new(options: &NetFtOptions, shared: Arc<NetFtShared>) -> Self {
        Self {
            shared,
            seq: SeqTracker::default(),
            counts_per_force: options.counts_per_force,
            counts_per_torque: options.counts_per_torque,
        }
    }

    /// Wait up to the read timeout for one datagram and handle it.
    fn receive_one(&mut self, socket: &UdpSocket) {
        // one byte more than a record, so a longer datagram is seen as too long
        let mut buf = [0u8; RECORD_LEN + 1];
        match socket.recv(&mut buf) {
            Ok(len) => {
                let host_ns = now_ns();
                self.handle(&buf[..len], host_ns);
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                self.shared.timeouts.fetch_add(1, Ordering::Relaxed);
            }
            Err(_) => {
                // e.g. ECONNREFUSED from an ICMP port-unreachable: counted, and the wait is
                // kept bounded so the thread does not spin on a dead peer
                self.shared.socket_errors.fetch_add(1, Ordering::Relaxed);
                thread::sleep(Duration::from_millis(1));
            }
        }
    }

    fn handle(&mut self, datagram: &[u8], host_ns: u64) {
        let sh = &self.shared;
        sh.packets.fetch_add(1, Ordering::Relaxed);
        let Ok(bytes) = <&[u8; RECORD_LEN]>::try_from(datagram) else {
            sh.bad_length.fetch_add(1, Ordering::Relaxed);
            return;
        };
        let record = rdt::parse_record(bytes);
        match self.seq.check(record.rdt_sequence) {
            SeqVerdict::Late { filled } => {
                sh.reordered.fetch_add(1, Ordering::Relaxed);
                if filled {
                    sh.filled.fetch_add(1, Ordering::Relaxed);
                }
            }
            SeqVerdict::Accept { skipped } => {
                sh.gaps.fetch_add(skipped, Ordering::Relaxed);
                if record.status != 0 {
                    sh.status_errors.fetch_add(1, Ordering::Relaxed);
                }
                sh.last_status.store(record.status, Ordering::Relaxed);
                sh.last_rdt_sequence
                    .store(record.rdt_sequence, Ordering::Relaxed);
                sh.ring.publish(&SensorSample {
                    host_ns,
                    ft: rdt::to_si(
                        &record.counts,
                        self.counts_per_force,
                        self.counts_per_torque,
                    ),
                    status: record.status,
                    rdt_sequence: record.rdt_sequence,
                    ft_sequence: record.ft_sequence,
                });
                sh.accepted.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn skipped_numbers_filled_late_are_not_lost() {
        let mut t = SeqTracker::default();
        assert_eq!(t.check(10), SeqVerdict::Accept { skipped: 0 });
        assert_eq!(t.check(11), SeqVerdict::Accept { skipped: 0 });
        assert_eq!(t.check(13), SeqVerdict::Accept { skipped: 1 }); // 12 skipped
        assert_eq!(t.check(12), SeqVerdict::Late { filled: true }); // ... and arrives late
        assert_eq!(t.check(12), SeqVerdict::Late { filled: false }); // a duplicate
        assert_eq!(t.check(13), SeqVerdict::Late { filled: false });
        assert_eq!(t.check(17), SeqVerdict::Accept { skipped: 3 }); // 14, 15, 16
        assert_eq!(t.check(15), SeqVerdict::Late { filled: true });
        assert_eq!(t.check(15), SeqVerdict::Late { filled: false });
        assert_eq!(t.check(14), SeqVerdict::Late { filled: true });
        // across the u32 wrap
        let mut w = SeqTracker::default();
        w.check(u32::MAX - 1);
        assert_eq!(w.check(1), SeqVerdict::Accept { skipped: 2 }); // MAX, 0
        assert_eq!(w.check(u32::MAX), SeqVerdict::Late { filled: true });
        // a jump past the window: every skipped number counted, none can be filled
        assert_eq!(w.check(1000), SeqVerdict::Accept { skipped: 998 });
        assert_eq!(w.check(2), SeqVerdict::Late { filled: false });
    }

    #[test]
    fn datagrams_are_checked_and_counted() {
        let shared = Arc::new(NetFtShared::default());
        let mut r = Reader::new(
            &NetFtOptions {
                counts_per_force: 1000.0,
                counts_per_torque: 10.0,
                ..NetFtOptions::default()
            },
            Arc::clone(&shared),
        );
        let rec = |seq: u32, status: u32| {
            rdt::encode_record(&rdt::RdtRecord {
                rdt_sequence: seq,
                ft_sequence: seq * 7,
                status,
                counts: [1000, -2000, 3500, 10, 0, -25],
            })
        };
        r.handle(&rec(1, 0), 100);
        r.handle(&rec(3, 0), 200);
        r.handle(&rec(2, 0), 300);
        r.handle(&rec(4, 0x8000_0000), 400);
        r.handle(&rec(5, 0)[..35], 500);
        let s = shared.stats();
        assert_eq!(
            (s.packets, s.accepted, s.lost, s.reordered, s.bad_length),
            (5, 3, 0, 1, 1)
        );
        assert_eq!(
            (s.status_errors, s.last_status, s.last_rdt_sequence),
            (1, 0x8000_0000, 4)
        );
        let newest = shared.ring.latest().unwrap();
        assert_eq!(newest.ft, [1.0, -2.0, 3.5, 1.0, 0.0, -2.5]);
        assert_eq!((newest.host_ns, newest.ft_sequence), (400, 28));
    }

    #[test]
    fn a_bad_address_names_the_field() {
        for address in ["", "no such host.invalid", "127.0.0.1:notaport"] {
            match NetFt::open(address, NetFtOptions::default()) {
                Err(CoreError::Config(e)) => assert_eq!(e.field, "address", "{address:?}"),
                Err(other) => panic!("{address:?}: {other}"),
                Ok(_) => panic!("{address:?} opened"),
            }
        }
    }

    #[test]
    fn a_silent_sensor_fails_open_within_the_timeout() {
        // a bound UDP socket that never answers
        let silent = UdpSocket::bind("127.0.0.1:0").unwrap();
        let address = silent.local_addr().unwrap().to_string();
        let t0 = Instant::now();
        let options = NetFtOptions {
            start_timeout_ms: 100,
            ..NetFtOptions::default()
        };
        match NetFt::open(&address, options) {
            Err(CoreError::Sensor { reason, .. }) => assert!(reason.contains("100 ms"), "{reason}"),
            Err(other) => panic!("{other}"),
            Ok(_) => panic!("opened a silent sensor"),
        }
        assert!(t0.elapsed() < Duration::from_secs(2));
        // and it asked the sensor to start, then to stop
        let mut buf = [0u8; 16];
        silent
            .set_read_timeout(Some(Duration::from_secs(1)))
            .unwrap();
        let n = silent.recv(&mut buf).unwrap();
        assert_eq!(&buf[..n], &[0x12, 0x34, 0, 2, 0, 0, 0, 0]);
        let n = silent.recv(&mut buf).unwrap();
        assert_eq!(&buf[..n], &[0x12, 0x34, 0, 0, 0, 0, 0, 0]);
    }
}
