//! The device side of ATI's Net F/T RDT protocol (`sfa_core::plant::netft::rdt`): a UDP
//! server on 127.0.0.1 that answers RDT requests and streams records from a force source, in
//! practice the [`Bench`]'s simulated force sensor on the same simulated robot the pump
//! emulator serves. The lab's reference instrument, emulated like the pumps are.

use std::io::{Read, Write};
use std::net::{Ipv4Addr, SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use sfa_core::error::{ConfigError, CoreError};
use sfa_core::plant::netft::config::{self, BoxCalibration};
use sfa_core::plant::netft::rdt::{self, command, RdtRecord};
use sfa_core::runtime::sched;

use super::bench::Bench;
use crate::rng::Rng;

/// Name of the serving thread.
pub const RDT_THREAD_NAME: &str = "sfa-netft-emu";
/// The emulated box's web server (netftapi2.xml): at most 15 bytes, what Linux keeps of a name.
pub const HTTP_THREAD_NAME: &str = "sfa-netft-web";

/// Force (N) and torque (N m) now: Fx, Fy, Fz, Tx, Ty, Tz.
pub type ForceSource = Box<dyn Fn() -> [f64; 6] + Send>;

/// Parameters of the emulated Net F/T.
#[derive(Debug, Clone, PartialEq)]
pub struct RdtOptions {
    /// Records per second while streaming (1..=10000; the box does up to 7000).
    pub rate_hz: u32,
    /// The box's calibration, as its `netftapi2.xml` says: counts per force unit (`cfgcpf`)
    /// and per torque unit (`cfgcpt`), and the units (`scfgfu`, `scfgtu`; those
    /// `sfa_core::plant::netft::config` knows).
    pub counts_per_force: f64,
    pub counts_per_torque: f64,
    pub force_unit: String,
    pub torque_unit: String,
    /// Serve `netftapi2.xml` over HTTP at this TCP port (0: a free one; None: no web
    /// server).
    pub http_port: Option<u16>,
    /// The address both servers bind (default 127.0.0.1; another loopback address such as
    /// 127.0.0.2 lets a client with a box's default ports, 49152 and 80, find it without
    /// clashing with a second emulator).
    pub host: Ipv4Addr,
    /// Fraction of records dropped, in [0, 1).
    pub loss: f64,
    /// Fraction of records held back and sent after the next one, in [0, 1).
    pub reorder: f64,
    pub seed: u64,
    /// Where the load acts, from the sensor's origin (m): torque = lever x force.
    pub lever_m: [f64; 3],
    /// SCHED_FIFO priority asked for the serving thread (0 = none), best effort: the box is
    /// hardware and keeps its rate; an emulator sharing a loaded machine must not stall.
    /// Default 70, as the pump emulator's.
    pub fifo_priority: i32,
}

impl Default for RdtOptions {
    fn default() -> Self {
        Self {
            rate_hz: 1000,
            counts_per_force: rdt::DEFAULT_COUNTS,
            counts_per_torque: rdt::DEFAULT_COUNTS,
            force_unit: "N".into(),
            torque_unit: "N-m".into(),
            http_port: Some(0),
            host: Ipv4Addr::LOCALHOST,
            loss: 0.0,
            reorder: 0.0,
            seed: 0,
            lever_m: [0.01, 0.0, 0.02],
            fifo_priority: 70,
        }
    }
}

impl RdtOptions {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(1..=10_000).contains(&self.rate_hz) {
            return Err(ConfigError::new("rate_hz", "must be in 1..=10000"));
        }
        for (field, v) in [
            ("counts_per_force", self.counts_per_force),
            ("counts_per_torque", self.counts_per_torque),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ConfigError::new(field, "must be a finite number > 0"));
            }
        }
        if config::force_unit_n(&self.force_unit).is_none() {
            return Err(ConfigError::new(
                "force_unit",
                format!("must be one of {}", config::FORCE_UNITS),
            ));
        }
        if config::torque_unit_nm(&self.torque_unit).is_none() {
            return Err(ConfigError::new(
                "torque_unit",
                format!("must be one of {}", config::TORQUE_UNITS),
            ));
        }
        for (field, v) in [("loss", self.loss), ("reorder", self.reorder)] {
            if !(0.0..1.0).contains(&v) {
                return Err(ConfigError::new(field, "must be a fraction in [0, 1)"));
            }
        }
        if !(0..=99).contains(&self.fifo_priority) {
            return Err(ConfigError::new(
                "fifo_priority",
                "must be in 0..=99 (0: none)",
            ));
        }
        if !self.lever_m.iter().all(|v| v.is_finite()) {
            return Err(ConfigError::new("lever_m", "needs 3 finite values (m)"));
        }
        Ok(())
    }

    /// What the box publishes in `netftapi2.xml`.
    pub fn calibration(&self) -> BoxCalibration {
        BoxCalibration {
            counts_per_force_unit: self.counts_per_force,
            counts_per_torque_unit: self.counts_per_torque,
            force_unit: self.force_unit.clone(),
            torque_unit: self.torque_unit.clone(),
        }
    }
}

/// Counters of the emulated sensor, readable while it serves.
#[derive(Debug, Default)]
pub struct RdtControl {
    shutdown: AtomicBool,
    status: AtomicU32,
    pub records_sent: AtomicU64,
    pub dropped: AtomicU64,
    pub reordered: AtomicU64,
    pub requests: AtomicU64,
    pub bad_requests: AtomicU64,
    pub streams_started: AtomicU64,
    pub streams_stopped: AtomicU64,
    pub biases: AtomicU64,
    pub send_errors: AtomicU64,
    /// True while a stream is on.
    pub streaming: AtomicBool,
    /// `netftapi2.xml` pages served (HTTP 200) and other HTTP requests (404 or unreadable).
    pub http_pages: AtomicU64,
    pub http_other: AtomicU64,
    /// Start requests that took the stream from another address.
    pub takeovers: AtomicU64,
    /// True while "powered off" (`set_powered`): the box answers nothing.
    powered_off: AtomicBool,
}

/// A plain copy of the counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RdtStats {
    pub records_sent: u64,
    pub dropped: u64,
    pub reordered: u64,
    pub requests: u64,
    pub bad_requests: u64,
    pub streams_started: u64,
    pub streams_stopped: u64,
    pub biases: u64,
    pub send_errors: u64,
    pub streaming: bool,
    pub status: u32,
    pub http_pages: u64,
    pub http_other: u64,
    pub takeovers: u64,
    pub powered: bool,
}

impl RdtControl {
    /// The status word of every record from now on (0 = healthy).
    pub fn set_status(&self, status: u32) {
        self.status.store(status, Ordering::Relaxed);
    }

    /// Power the box off (false: it answers nothing, RDT or HTTP, and forgets its stream and
    /// its bias) or on again (true: as after a reboot, its sequence numbers start again from 1).
    pub fn set_powered(&self, on: bool) {
        self.powered_off.store(!on, Ordering::Release);
    }

    fn powered(&self) -> bool {
        !self.powered_off.load(Ordering::Acquire)
    }

    pub fn stats(&self) -> RdtStats {
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        RdtStats {
            records_sent: get(&self.records_sent),
            dropped: get(&self.dropped),
            reordered: get(&self.reordered),
            requests: get(&self.requests),
            bad_requests: get(&self.bad_requests),
            streams_started: get(&self.streams_started),
            streams_stopped: get(&self.streams_stopped),
            biases: get(&self.biases),
            send_errors: get(&self.send_errors),
            streaming: self.streaming.load(Ordering::Relaxed),
            status: self.status.load(Ordering::Relaxed),
            http_pages: get(&self.http_pages),
            http_other: get(&self.http_other),
            takeovers: get(&self.takeovers),
            powered: self.powered(),
        }
    }
}

/// The force source of the bench's simulated sensor: its force (a one-axis robot's reading is
/// Fz), NaN as 0, and the torque `lever_m` x force.
pub fn bench_source(bench: Arc<Bench>, lever_m: [f64; 3]) -> ForceSource {
    Box::new(move || {
        let r = bench.readings();
        let f = force_xyz(&r.force_true_n, r.axes);
        let t = cross(lever_m, f);
        [f[0], f[1], f[2], t[0], t[1], t[2]]
    })
}

/// Fx, Fy, Fz of a reading with `axes` axes (1: the SFA's z only); NaN and absent as 0.
pub fn force_xyz(force_true_n: &[f64], axes: usize) -> [f64; 3] {
    let finite = |v: f64| if v.is_finite() { v } else { 0.0 };
    match axes {
        1 => [0.0, 0.0, finite(force_true_n[0])],
        a if a >= 3 => [
            finite(force_true_n[0]),
            finite(force_true_n[1]),
            finite(force_true_n[2]),
        ],
        _ => [0.0; 3],
    }
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// An emulated Net F/T serving on [`RDT_THREAD_NAME`]. Dropping it stops and joins.
///
/// Requests: 0x0002 starts streaming to the sender (`sample_count` records, 0 = until
/// stopped), 0x0000 stops, 0x0042 sets the software bias (the load now reads as zero). Any
/// other datagram is counted in `bad_requests` and ignored, as the box does.
///
/// Test aids, all seeded (`crate::rng`): a fraction of records is dropped (`loss`), and a
/// fraction held back and sent after the next one (`reorder`); a status word can be set at
/// any time (`RdtControl::set_status`).
///
/// Invariants:
/// - `rdt_sequence` counts every record made, sent or dropped (it runs on across streams,
///   as the box's does since power-up); `ft_sequence` counts the samples (one per record);
/// - every record made is counted once: `records_sent` or `dropped`, and a held record that a
///   STOP discarded is `dropped`; each held record sent late is one `reordered`;
/// - the last record of a finite stream is never dropped or held, and flushes a held one
///   first, so a client that saw it can account for every loss;
/// - counts are the source's value times the counts per unit, rounded (`rdt::from_si`).
pub struct RunningRdt {
    pub address: SocketAddr,
    /// Where `netftapi2.xml` is served (None: no web server).
    pub http_address: Option<SocketAddr>,
    pub control: Arc<RdtControl>,
    thread: Option<JoinHandle<()>>,
    http_thread: Option<JoinHandle<()>>,
}

impl RunningRdt {
    /// Serve on `options.host`:`port` (0: an ephemeral port; `address` says which).
    pub fn spawn(port: u16, source: ForceSource, options: RdtOptions) -> Result<Self, CoreError> {
        options.validate()?;
        let host = options.host;
        let socket = UdpSocket::bind((host, port)).map_err(|e| CoreError::Sensor {
            address: format!("{host}:{port}"),
            reason: format!("the emulator could not bind: {e}"),
        })?;
        let address = socket
            .local_addr()
            .map_err(|e| CoreError::Thread(e.to_string()))?;
        let control = Arc::new(RdtControl::default());
        let (http_address, http_thread) = match options.http_port {
            None => (None, None),
            Some(http_port) => {
                let page = config::render(&options.calibration());
                let (addr, t) = spawn_http(host, http_port, page, Arc::clone(&control))?;
                (Some(addr), Some(t))
            }
        };
        let mut server = Server {
            socket,
            source,
            rng: Rng::new(options.seed),
            period: Duration::from_secs_f64(1.0 / f64::from(options.rate_hz)),
            counts_per_n: options.calibration().counts_per_n(),
            counts_per_nm: options.calibration().counts_per_nm(),
            options,
            control: Arc::clone(&control),
            stream: None,
            bias: [0.0; 6],
            rdt_sequence: 0,
            ft_sequence: 0,
        };
        let thread = thread::Builder::new()
            .name(RDT_THREAD_NAME.into())
            .spawn(move || server.run())
            .map_err(|e| CoreError::Thread(e.to_string()))?;
        Ok(Self {
            address,
            http_address,
            control,
            thread: Some(thread),
            http_thread,
        })
    }

    pub fn stop(&mut self) {
        self.control.shutdown.store(true, Ordering::Release);
        for t in [self.thread.take(), self.http_thread.take()]
            .into_iter()
            .flatten()
        {
            let _ = t.join();
        }
    }
}

impl Drop for RunningRdt {
    fn drop(&mut self) {
        self.stop();
    }
}

struct Stream {
    peer: SocketAddr,
    /// Records still to send (None: until stopped).
    remaining: Option<u32>,
    next: Instant,
    held: Option<[u8; rdt::RECORD_LEN]>,
}

struct Server {
    socket: UdpSocket,
    source: ForceSource,
    rng: Rng,
    period: Duration,
    options: RdtOptions,
    /// The box's scaling in SI: counts per N and per N m (its counts per unit over the
    /// unit's size in SI).
    counts_per_n: f64,
    counts_per_nm: f64,
    control: Arc<RdtControl>,
    stream: Option<Stream>,
    bias: [f64; 6],
    rdt_sequence: u32,
    ft_sequence: u32,
}

/// Longest sleep between two looks at the socket: the bound on how late a request (and a
/// shutdown) is seen while no stream is on.
const IDLE_WAIT: Duration = Duration::from_millis(1);

impl Server {
    fn run(&mut self) {
        if self.options.fifo_priority > 0 {
            let _ = sched::apply(&sched::RealtimeOptions {
                fifo_priority: self.options.fifo_priority,
                ..sched::RealtimeOptions::none()
            });
        }
        // Non-blocking reads and a sleep to the next record's deadline: a socket read timeout
        // is counted in scheduler ticks (4 ms at HZ=250), which would send the records in
        // bursts, where the box streams them evenly.
        if self.socket.set_nonblocking(true).is_err() {
            return;
        }
        let c = Arc::clone(&self.control);
        let mut was_powered = true;
        while !c.shutdown.load(Ordering::Acquire) {
            let mut buf = [0u8; 64];
            let powered = c.powered();
            if !powered && was_powered {
                self.end_stream(); // the stream and the bias are volatile
                self.bias = [0.0; 6];
            }
            if powered && !was_powered {
                // a reboot: the box counts its packets and samples from power-up
                self.rdt_sequence = 0;
                self.ft_sequence = 0;
            }
            was_powered = powered;
            while let Ok((len, from)) = self.socket.recv_from(&mut buf) {
                if powered {
                    self.request(&buf[..len], from);
                }
            }
            self.stream_due();
            let now = Instant::now();
            let wake = match &self.stream {
                Some(s) => s.next.min(now + IDLE_WAIT),
                None => now + IDLE_WAIT,
            };
            thread::sleep(wake.saturating_duration_since(now));
        }
    }

    fn request(&mut self, datagram: &[u8], from: SocketAddr) {
        let c = Arc::clone(&self.control);
        c.requests.fetch_add(1, Ordering::Relaxed);
        let Some(req) = rdt::parse_request(datagram) else {
            c.bad_requests.fetch_add(1, Ordering::Relaxed);
            return;
        };
        match req.command {
            command::START_REALTIME => {
                // The box streams to one address: the newest start request's (see
                // docs/netft.md, "Two clients"); a stream to another address ends.
                if self.stream.as_ref().is_some_and(|s| s.peer != from) {
                    c.takeovers.fetch_add(1, Ordering::Relaxed);
                }
                self.end_stream();
                c.streams_started.fetch_add(1, Ordering::Relaxed);
                c.streaming.store(true, Ordering::Relaxed);
                self.stream = Some(Stream {
                    peer: from,
                    remaining: (req.sample_count > 0).then_some(req.sample_count),
                    next: Instant::now(),
                    held: None,
                });
            }
            command::STOP => self.end_stream(),
            command::SET_SOFTWARE_BIAS => {
                self.bias = (self.source)();
                c.biases.fetch_add(1, Ordering::Relaxed);
            }
            _ => {
                c.bad_requests.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Stop the stream; a record held back is never sent: dropped.
    fn end_stream(&mut self) {
        if let Some(s) = self.stream.take() {
            if s.held.is_some() {
                self.control.dropped.fetch_add(1, Ordering::Relaxed);
            }
            self.control.streams_stopped.fetch_add(1, Ordering::Relaxed);
        }
        self.control.streaming.store(false, Ordering::Relaxed);
    }

    /// Send every record that is due (several after a stall, at most 10; then the grid is
    /// moved to now: the box does not catch up either).
    fn stream_due(&mut self) {
        for _ in 0..10 {
            let Some(s) = &self.stream else { return };
            if Instant::now() < s.next {
                return;
            }
            self.one_record();
        }
        if let Some(s) = &mut self.stream {
            s.next = s.next.max(Instant::now());
        }
    }

    fn one_record(&mut self) {
        let ft = (self.source)();
        let biased: [f64; 6] = std::array::from_fn(|i| ft[i] - self.bias[i]);
        self.rdt_sequence = self.rdt_sequence.wrapping_add(1);
        self.ft_sequence = self.ft_sequence.wrapping_add(1);
        let bytes = rdt::encode_record(&RdtRecord {
            rdt_sequence: self.rdt_sequence,
            ft_sequence: self.ft_sequence,
            status: self.control.status.load(Ordering::Relaxed),
            counts: rdt::from_si(&biased, self.counts_per_n, self.counts_per_nm),
        });
        let (loss, reorder) = (self.options.loss, self.options.reorder);
        let c = Arc::clone(&self.control);
        let Some(s) = &mut self.stream else { return };
        let last = s.remaining == Some(1);
        // draw both every time, so the drop pattern of a seed does not depend on `reorder`
        let (drop_draw, hold_draw) = (self.rng.uniform(), self.rng.uniform());
        if !last && drop_draw < loss {
            c.dropped.fetch_add(1, Ordering::Relaxed);
        } else if !last && s.held.is_none() && hold_draw < reorder {
            s.held = Some(bytes);
        } else {
            send(&self.socket, &bytes, s.peer, &c);
            if let Some(held) = s.held.take() {
                send(&self.socket, &held, s.peer, &c);
                c.reordered.fetch_add(1, Ordering::Relaxed);
            }
        }
        s.next += self.period;
        if let Some(r) = &mut s.remaining {
            *r -= 1;
            if *r == 0 {
                self.end_stream();
            }
        }
    }
}

/// The box's web server: `GET /netftapi2.xml` answers `page` (HTTP/1.0, then close), any
/// other request 404; nothing while powered off. Its own thread (a slow client must not
/// stall the records), polling a non-blocking listener every `IDLE_WAIT * 10`.
fn spawn_http(
    host: Ipv4Addr,
    port: u16,
    page: String,
    control: Arc<RdtControl>,
) -> Result<(SocketAddr, JoinHandle<()>), CoreError> {
    let listener = TcpListener::bind((host, port)).map_err(|e| CoreError::Sensor {
        address: format!("{host}:{port}"),
        reason: format!("the emulator could not bind its web server (TCP): {e}"),
    })?;
    let address = listener
        .local_addr()
        .and_then(|a| listener.set_nonblocking(true).map(|_| a))
        .map_err(|e| CoreError::Thread(e.to_string()))?;
    let thread = thread::Builder::new()
        .name(HTTP_THREAD_NAME.into())
        .spawn(move || {
            while !control.shutdown.load(Ordering::Acquire) {
                match listener.accept() {
                    Ok((stream, _)) if control.powered() => answer_http(stream, &page, &control),
                    Ok(_) => {} // powered off: the connection is dropped unanswered
                    Err(_) => thread::sleep(IDLE_WAIT * 10),
                }
            }
        })
        .map_err(|e| CoreError::Thread(e.to_string()))?;
    Ok((address, thread))
}

fn answer_http(mut stream: TcpStream, page: &str, control: &RdtControl) {
    let _ = stream.set_nonblocking(false);
    let _ = stream.set_read_timeout(Some(Duration::from_millis(500)));
    let _ = stream.set_write_timeout(Some(Duration::from_millis(500)));
    // the request line and headers: read until the blank line (or 8 KiB, or the timeout)
    let mut head = Vec::new();
    let mut buf = [0u8; 1024];
    while !head.windows(4).any(|w| w == b"\r\n\r\n") && head.len() < 8192 {
        match stream.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => head.extend_from_slice(&buf[..n]),
        }
    }
    let text = String::from_utf8_lossy(&head);
    let mut words = text.split_whitespace();
    let wanted =
        words.next() == Some("GET") && words.next().is_some_and(|p| p == config::CONFIG_PATH);
    let (status, body) = if wanted {
        control.http_pages.fetch_add(1, Ordering::Relaxed);
        ("200 OK", page)
    } else {
        control.http_other.fetch_add(1, Ordering::Relaxed);
        ("404 Not Found", "not found\r\n")
    };
    let answer = format!(
        "HTTP/1.0 {status}\r\nContent-Type: text/xml\r\nContent-Length: {}\r\n\
         Connection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = stream.write_all(answer.as_bytes());
}

fn send(socket: &UdpSocket, bytes: &[u8], peer: SocketAddr, c: &RdtControl) {
    match socket.send_to(bytes, peer) {
        Ok(_) => c.records_sent.fetch_add(1, Ordering::Relaxed),
        Err(_) => c.send_errors.fetch_add(1, Ordering::Relaxed),
    };
}

#[cfg(test)]
mod tests {
    use super::*;
    use sfa_core::plant::netft::{config, NetFt, NetFtOptions};

    /// The client's options for `emu`: its calibration read from its web server.
    fn options_for(emu: &RunningRdt) -> NetFtOptions {
        NetFtOptions {
            http_port: emu.http_address.expect("a web server").port(),
            ..NetFtOptions::default()
        }
    }

    fn constant(ft: [f64; 6]) -> ForceSource {
        Box::new(move || ft)
    }

    fn wait_until(what: &str, secs: f64, mut ok: impl FnMut() -> bool) {
        let t0 = Instant::now();
        while !ok() {
            assert!(
                t0.elapsed().as_secs_f64() < secs,
                "not within {secs} s: {what}"
            );
            thread::sleep(Duration::from_millis(2));
        }
    }

    #[test]
    fn the_client_reads_the_emulator_exactly_and_accounts_for_every_loss() {
        let options = RdtOptions {
            rate_hz: 2000,
            counts_per_force: 1000.0,
            counts_per_torque: 100_000.0,
            loss: 0.05,
            reorder: 0.05,
            seed: 3,
            ..RdtOptions::default()
        };
        let mut emu =
            RunningRdt::spawn(0, constant([0.5, -1.25, 2.0, 0.01, 0.0, -0.02]), options).unwrap();
        let count = 1500;
        let sensor = NetFt::open(
            &emu.address.to_string(),
            NetFtOptions {
                sample_count: count,
                ..options_for(&emu)
            },
        )
        .unwrap();
        // Every packet sent in, not just the last sequence: a reordered one is held back and
        // may arrive after the last (a CI failure under load: 1364 packets of 1365).
        wait_until("every record sent to be read", 5.0, || {
            let e = emu.control.stats();
            let s = sensor.stats();
            !e.streaming && s.last_rdt_sequence == count && s.packets == e.records_sent
        });
        let s = sensor.stats();
        let e = emu.control.stats();
        assert!(e.dropped > 20 && e.reordered > 20, "{e:?}");
        assert_eq!(s.lost, e.dropped, "{s:?} {e:?}");
        assert_eq!(s.reordered, e.reordered);
        assert_eq!(s.accepted, u64::from(count) - e.dropped - e.reordered);
        assert_eq!(s.packets, e.records_sent);
        assert_eq!(
            sensor.latest().unwrap().ft,
            [0.5, -1.25, 2.0, 0.01, 0.0, -0.02]
        );
        assert!(!e.streaming);
        emu.stop();
    }

    #[test]
    fn dropping_the_client_stops_the_stream_and_status_is_surfaced() {
        let emu = RunningRdt::spawn(0, constant([0.0; 6]), RdtOptions::default()).unwrap();
        let sensor = NetFt::open(&emu.address.to_string(), options_for(&emu)).unwrap();
        emu.control.set_status(0x8000_0004);
        wait_until("a record with the status", 2.0, || {
            sensor.latest().is_some_and(|s| s.status == 0x8000_0004)
        });
        assert!(sensor.stats().status_errors > 0);
        assert_eq!(sensor.stats().last_status, 0x8000_0004);
        drop(sensor);
        wait_until("the stream to stop", 2.0, || !emu.control.stats().streaming);
        assert_eq!(emu.control.stats().streams_stopped, 1);
    }

    #[test]
    fn bias_zeroes_the_load_and_bad_requests_are_counted() {
        let emu = RunningRdt::spawn(
            0,
            constant([1.0, 2.0, 3.0, 0.1, 0.2, 0.3]),
            RdtOptions::default(),
        )
        .unwrap();
        let sensor = NetFt::open(
            &emu.address.to_string(),
            NetFtOptions {
                bias_at_start: true,
                ..options_for(&emu)
            },
        )
        .unwrap();
        wait_until("a biased record", 2.0, || {
            sensor.latest().is_some_and(|s| s.ft == [0.0; 6])
        });
        let probe = UdpSocket::bind("127.0.0.1:0").unwrap();
        probe
            .send_to(&[0x12, 0x35, 0, 2, 0, 0, 0, 0], emu.address)
            .unwrap();
        probe
            .send_to(&[0x12, 0x34, 0, 9, 0, 0, 0, 0], emu.address)
            .unwrap();
        wait_until("two bad requests", 2.0, || {
            emu.control.stats().bad_requests == 2
        });
        assert_eq!(emu.control.stats().biases, 1);
    }

    #[test]
    fn any_plant_gets_the_reference_and_nan_once_it_is_stale() {
        use sfa_core::plant::netft::WithForceSensor;
        use sfa_core::plant::{Plant, Sample};
        let ft = [0.5, -1.0, 2.0, 0.01, 0.02, -0.03];
        let mut emu = RunningRdt::spawn(0, constant(ft), RdtOptions::default()).unwrap();
        let open = || NetFt::open(&emu.address.to_string(), options_for(&emu)).unwrap();
        let (inner, _) = super::super::testing::test_plant(2);
        let mut plant = WithForceSensor::new(inner, open(), 3, 20.0).unwrap();
        assert_eq!((plant.channels(), plant.axes()), (2, 3));
        let mut s = Sample::default();
        plant.read(&mut s);
        assert_eq!(&s.force_true_n[..3], &ft[..3]);
        assert_eq!(s.torque_true_nm, [0.01, 0.02, -0.03]);
        assert!(s.force_true_n[3].is_nan());
        let (inner, _) = super::super::testing::test_plant(1);
        let mut sfa = WithForceSensor::new(inner, open(), 1, 20.0).unwrap();
        sfa.read(&mut s);
        assert_eq!(s.force_true_n[0], 2.0);
        assert!(s.force_true_n[1].is_nan());
        emu.stop(); // the sensor falls silent
        let stale_before = plant.sensor().stats().stale_reads;
        thread::sleep(Duration::from_millis(50)); // past the 20 ms bound
        plant.read(&mut s);
        assert!(s.force_true_n[..3].iter().all(|f| f.is_nan()));
        assert!(s.torque_true_nm.iter().all(|t| t.is_nan()));
        assert_eq!(plant.sensor().stats().stale_reads, stale_before + 1);
        let (inner, _) = super::super::testing::test_plant(1);
        let err = WithForceSensor::new(inner, open_silent_ok(), 2, 5.0);
        assert_eq!(err.err().map(|e| e.field), Some("axes".to_string()));
    }

    /// A sensor that opened (its first record came) from an emulator that then went away.
    fn open_silent_ok() -> NetFt {
        let emu = RunningRdt::spawn(0, constant([0.0; 6]), RdtOptions::default()).unwrap();
        NetFt::open(&emu.address.to_string(), options_for(&emu)).unwrap()
    }

    #[test]
    fn a_box_in_lbf_reads_in_newtons_and_a_power_cycle_recovers() {
        let options = RdtOptions {
            counts_per_force: 1_000_000.0,
            counts_per_torque: 1000.0,
            force_unit: "lbf".into(),
            torque_unit: "lbf-in".into(),
            ..RdtOptions::default()
        };
        let ft = [0.0, 0.0, 10.0, 0.0, 0.5, 0.0];
        let emu = RunningRdt::spawn(0, constant(ft), options).unwrap();
        let sensor = NetFt::open(&emu.address.to_string(), options_for(&emu)).unwrap();
        assert_eq!(sensor.scaling().force_unit.as_deref(), Some("lbf"));
        let s = sensor.latest().unwrap().ft;
        // within one count of the box's resolution (1e-6 lbf, 1e-3 lbf-in)
        assert!((s[2] - 10.0).abs() <= config::LBF_N * 1e-6, "{s:?}");
        assert!((s[4] - 0.5).abs() <= config::LBF_N * 0.0254 * 1e-3, "{s:?}");
        let shared = sensor.shared();
        assert!(shared.streaming());
        wait_until("300 records", 2.0, || {
            sensor.stats().last_rdt_sequence > 300
        });
        emu.control.set_powered(false);
        wait_until("silence seen", 1.0, || !shared.streaming());
        thread::sleep(Duration::from_millis(500));
        assert!(!shared.streaming());
        let before = sensor.stats();
        assert_eq!(before.silences, 1);
        assert!(before.restarts >= 2, "{before:?}");
        emu.control.set_powered(true); // a reboot: sequence numbers start again
        wait_until("the stream back", 2.0, || shared.streaming());
        // the first records of the new stream are taken (not rejected as "late" behind the
        // 300 of the old one): the client started a new sequence with its request
        let seq = sensor.latest().unwrap().rdt_sequence;
        assert!(seq < 100, "a rebooted box's numbers restart: {seq}");
        assert_eq!(emu.control.stats().streams_started, 2);
    }

    #[test]
    fn a_second_clients_start_takes_the_stream() {
        let emu = RunningRdt::spawn(0, constant([0.0; 6]), RdtOptions::default()).unwrap();
        let sensor = NetFt::open(&emu.address.to_string(), options_for(&emu)).unwrap();
        let other = UdpSocket::bind("127.0.0.1:0").unwrap();
        other
            .set_read_timeout(Some(Duration::from_millis(500)))
            .unwrap();
        other
            .send_to(&[0x12, 0x34, 0, 2, 0, 0, 0, 0], emu.address)
            .unwrap();
        let mut buf = [0u8; 64];
        assert_eq!(other.recv(&mut buf).unwrap(), rdt::RECORD_LEN);
        assert_eq!(emu.control.stats().takeovers, 1);
        let shared = sensor.shared();
        wait_until("the first client sees the silence", 1.0, || {
            !shared.streaming()
        });
        // ... and takes it back with its next start request (the back-off's first)
        wait_until("the first client streams again", 2.0, || shared.streaming());
        assert!(emu.control.stats().takeovers >= 2);
    }

    #[test]
    fn options_name_the_field() {
        let bad = |o: RdtOptions| o.validate().unwrap_err().field;
        let d = RdtOptions::default;
        assert_eq!(bad(RdtOptions { rate_hz: 0, ..d() }), "rate_hz");
        assert_eq!(bad(RdtOptions { loss: 1.0, ..d() }), "loss");
        assert_eq!(
            bad(RdtOptions {
                reorder: -0.1,
                ..d()
            }),
            "reorder"
        );
        assert_eq!(
            bad(RdtOptions {
                counts_per_torque: 0.0,
                ..d()
            }),
            "counts_per_torque"
        );
    }

    #[test]
    fn a_one_axis_reading_is_fz() {
        assert_eq!(force_xyz(&[2.0, f64::NAN, f64::NAN], 1), [0.0, 0.0, 2.0]);
        assert_eq!(force_xyz(&[1.0, f64::NAN, 3.0], 3), [1.0, 0.0, 3.0]);
        assert_eq!(cross([0.01, 0.0, 0.02], [0.0, 0.0, 2.0]), [0.0, -0.02, 0.0]);
    }
}
