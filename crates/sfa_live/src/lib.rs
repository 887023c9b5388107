//! sfa_live: the live view of a softforce loop in Foxglove.
//!
//! The server is the Foxglove SDK's (`foxglove` crate, `foxglove.websocket.v1`); this crate
//! only chooses the topics, builds their JSON from the core's field table and feeds them.

// This is its own crate, not a module of `sfa_core`, so that a rig embedding the loop does
// not compile tokio and a WebSocket stack, and so that the SDK's minimum Rust version (1.88)
// is not the core's.

pub mod topics;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::thread::{self, JoinHandle};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use foxglove::{ChannelBuilder, Context, FoxgloveError, PartialMetadata, RawChannel, Schema};
use sfa_core::record::json;
use sfa_core::runtime::telemetry::Layout;
use sfa_core::runtime::LatestFeed;
use sfa_core::{ConfigError, CoreError, LoopHandle};

/// The default publish rate (wall clock).
pub const DEFAULT_RATE_HZ: f64 = 50.0;
/// The highest publish rate accepted: past this a plot gains nothing and a browser suffers.
pub const MAX_RATE_HZ: f64 = 1000.0;
/// The default port, Foxglove's own.
pub const DEFAULT_PORT: u16 = 8765;
/// How long `start` waits for the server to bind before giving up.
const START_TIMEOUT: Duration = Duration::from_secs(5);
/// How long `stop` lets the server close its clients' connections gracefully.
const STOP_TIMEOUT: Duration = Duration::from_secs(1);

/// Where and how fast to serve.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveOptions {
    pub host: String,
    /// 0 picks a free port (`LiveServer::port` says which).
    pub port: u16,
    /// Records published per second of wall time, at most.
    pub rate_hz: f64,
}

impl Default for LiveOptions {
    fn default() -> Self {
        Self {
            host: "127.0.0.1".into(),
            port: DEFAULT_PORT,
            rate_hz: DEFAULT_RATE_HZ,
        }
    }
}

impl LiveOptions {
    /// Each error names the field and the rule.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0 && self.rate_hz <= MAX_RATE_HZ) {
            return Err(ConfigError::new(
                "rate_hz",
                format!(
                    "must be a number in (0, {MAX_RATE_HZ}] Hz; got {}",
                    self.rate_hz
                ),
            ));
        }
        if self.host.trim().is_empty() {
            return Err(ConfigError::new(
                "host",
                "must be a host name or address to bind, e.g. 127.0.0.1",
            ));
        }
        Ok(())
    }
}

/// The view's counters, readable while it runs.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LiveStats {
    /// Records published (each on every record topic).
    pub records: u64,
    /// Mode and fault messages published.
    pub events: u64,
    /// Publish periods that found no record newer than the last one published.
    pub idle_periods: u64,
    /// Reads that a concurrent write tore on every retry (the period then publishes nothing).
    pub torn_reads: u64,
    /// Clients connected now.
    pub clients: u64,
}

#[derive(Default)]
struct Progress {
    stop: AtomicBool,
    records: AtomicU64,
    events: AtomicU64,
    idle_periods: AtomicU64,
    torn_reads: AtomicU64,
    clients: AtomicU64,
    /// A client subscribed to /mode or /fault: send the current ones again (`Resend`).
    resend_state: AtomicBool,
}

/// Owns the `sfa-live` thread: the Foxglove WebSocket server and the publisher. Dropping it
/// stops the server and joins the thread.
///
/// ```text
///  loop thread ── LatestFeed (seqlock slot, one overwrite per tick) ──► sfa-live thread
///                                                    every 1/rate_hz of wall time:
///                                                    newest record → /force, /actuators (JSON)
///                                                    mode / fault changes → /mode, /fault
///                                                    foxglove::WebSocketServer (its own
///                                                    current-thread tokio runtime, same thread)
/// ```
///
/// Invariants:
/// - the loop never waits for the view: it overwrites one slot per tick while a view exists
///   and a slow or stalled view only sees fewer ticks (`sfa_core::runtime::LatestFeed`);
/// - the view publishes at most one record per `1 / rate_hz` of wall time, and only a record
///   newer than the last it published: on the real-time clock that is every
///   `loop rate / rate_hz`-th tick or so; on the virtual clock, which runs far faster than
///   real time, it is the newest record at each wall-clock period (most ticks are never shown;
///   the recording is the lossless path);
/// - `/mode` and `/fault` are derived from the published records: a fault latches, so it is
///   always shown; a mode held for less than one publish period may not be;
/// - a view takes nothing from a recording, from `take_telemetry` or from another view;
/// - `LiveServer` owns the `sfa-live` thread (and the runtime on it): `stop()` or drop shuts
///   the server down and joins it; it also ends by itself once the loop has finished, after
///   publishing the loop's last record.
pub struct LiveServer {
    progress: Arc<Progress>,
    wake: Arc<tokio::sync::Notify>,
    thread: Mutex<Option<JoinHandle<()>>>,
    host: String,
    port: u16,
    rate_hz: f64,
}

impl LiveServer {
    /// Serve the loop of `handle` live. The server is bound before this returns: a port in use
    /// is a `ConfigError` naming `port`, and nothing is left running.
    pub fn start(handle: &LoopHandle, options: LiveOptions) -> Result<Self, CoreError> {
        options.validate()?;
        let layout = handle.layout();
        let feed = handle.latest_feed()?;
        let progress = Arc::new(Progress::default());
        let wake = Arc::new(tokio::sync::Notify::new());
        let (ready_tx, ready_rx) = mpsc::channel();
        let thread = {
            let (progress, wake, options) = (progress.clone(), wake.clone(), options.clone());
            thread::Builder::new()
                .name("sfa-live".into())
                .spawn(move || serve(feed, layout, options, progress, wake, ready_tx))
                .map_err(|e| CoreError::Thread(format!("sfa-live: {e}")))?
        };
        let port = match ready_rx.recv_timeout(START_TIMEOUT) {
            Ok(Ok(port)) => port,
            Ok(Err(e)) => {
                let _ = thread.join();
                return Err(e);
            }
            Err(_) => {
                progress.stop.store(true, Ordering::Release);
                wake.notify_one();
                return Err(CoreError::Timeout {
                    what: "the live view's server to start".into(),
                    timeout_ms: START_TIMEOUT.as_millis() as u64,
                });
            }
        };
        Ok(Self {
            progress,
            wake,
            thread: Mutex::new(Some(thread)),
            host: options.host,
            port,
            rate_hz: options.rate_hz,
        })
    }

    /// The port the server listens on (the one picked, when asked for 0).
    pub fn port(&self) -> u16 {
        self.port
    }
    pub fn host(&self) -> &str {
        &self.host
    }
    pub fn rate_hz(&self) -> f64 {
        self.rate_hz
    }
    /// The address to open in Foxglove ("Open connection", Foxglove WebSocket).
    pub fn url(&self) -> String {
        format!("ws://{}:{}", self.host, self.port)
    }

    pub fn stats(&self) -> LiveStats {
        let p = &self.progress;
        LiveStats {
            records: p.records.load(Ordering::Acquire),
            events: p.events.load(Ordering::Acquire),
            idle_periods: p.idle_periods.load(Ordering::Acquire),
            torn_reads: p.torn_reads.load(Ordering::Acquire),
            clients: p.clients.load(Ordering::Acquire),
        }
    }

    /// The server has ended (stopped, or the loop ended).
    pub fn is_finished(&self) -> bool {
        self.thread
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .as_ref()
            .is_none_or(|t| t.is_finished())
    }

    /// Stop publishing, close the clients' connections and join the thread. Idempotent.
    pub fn stop(&self) -> LiveStats {
        self.progress.stop.store(true, Ordering::Release);
        self.wake.notify_one();
        let thread = self.thread.lock().unwrap_or_else(|e| e.into_inner()).take();
        if let Some(thread) = thread {
            let _ = thread.join();
        }
        self.stats()
    }
}

impl Drop for LiveServer {
    fn drop(&mut self) {
        self.stop();
    }
}

impl std::fmt::Debug for LiveServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveServer")
            .field("url", &self.url())
            .field("rate_hz", &self.rate_hz)
            .finish()
    }
}

fn bind_error(options: &LiveOptions, e: FoxgloveError) -> CoreError {
    match e {
        FoxgloveError::Bind(io) => match io.kind() {
            std::io::ErrorKind::AddrInUse => ConfigError::new(
                "port",
                format!(
                    "{} on {} is already in use (another live view or program); pick another \
                     port, or 0 for a free one",
                    options.port, options.host
                ),
            ),
            std::io::ErrorKind::PermissionDenied => ConfigError::new(
                "port",
                format!("{} may not be bound by this user: {io}", options.port),
            ),
            // an address that does not resolve or is not this machine's
            _ => ConfigError::new(
                "host",
                format!("cannot listen on {}:{}: {io}", options.host, options.port),
            ),
        }
        .into(),
        other => CoreError::Thread(format!("sfa-live: the Foxglove server: {other}")),
    }
}

/// The channels of one server, in its own context (not the SDK's global one), so that two
/// controllers' views never share a channel.
struct Channels {
    records: Vec<(Arc<RawChannel>, Vec<sfa_core::runtime::telemetry::Field>)>,
    mode: Arc<RawChannel>,
    fault: Arc<RawChannel>,
}

fn channels(ctx: &Arc<Context>, layout: &Layout) -> Result<Channels, FoxgloveError> {
    let channel = |topic: &str, name: &str, schema: String| {
        ChannelBuilder::new(topic)
            .context(ctx)
            .message_encoding("json")
            .schema(Schema::new(name, "jsonschema", schema.into_bytes()))
            .build_raw()
    };
    let mut records = Vec::new();
    for topic in topics::RECORD_TOPICS {
        let raw = channel(topic.topic, topic.schema_name, topic.schema(layout))?;
        records.push((raw, topic.placed(layout)));
    }
    Ok(Channels {
        records,
        mode: channel(
            topics::MODE,
            "softforce.Mode",
            topics::change_schema("softforce.Mode"),
        )?,
        fault: channel(
            topics::FAULT,
            "softforce.Fault",
            topics::change_schema("softforce.Fault"),
        )?,
    })
}

fn unix_now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// The `sfa-live` thread: a current-thread tokio runtime that runs the SDK's server and the
/// publisher, both on this thread.
fn serve(
    feed: LatestFeed,
    layout: Layout,
    options: LiveOptions,
    progress: Arc<Progress>,
    wake: Arc<tokio::sync::Notify>,
    ready: mpsc::Sender<Result<u16, CoreError>>,
) {
    let runtime = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            let _ = ready.send(Err(CoreError::Thread(format!("sfa-live: tokio: {e}"))));
            return;
        }
    };
    runtime.block_on(async move {
        let ctx = Context::new();
        let channels = match channels(&ctx, &layout) {
            Ok(c) => c,
            Err(e) => {
                let _ = ready.send(Err(CoreError::Thread(format!("sfa-live: channels: {e}"))));
                return;
            }
        };
        let server = foxglove::WebSocketServer::new()
            .name("softforce")
            .bind(options.host.clone(), options.port)
            .context(&ctx)
            .listener(Arc::new(Resend(progress.clone())))
            .start()
            .await;
        let server = match server {
            Ok(s) => s,
            Err(e) => {
                let _ = ready.send(Err(bind_error(&options, e)));
                return;
            }
        };
        if ready.send(Ok(server.port())).is_err() {
            return; // `start` gave up waiting
        }
        publish(
            &feed, &layout, &channels, &options, &progress, &wake, &server,
        )
        .await;
        // A graceful close, bounded: a client that never answers is cut when the runtime drops.
        let _ = tokio::time::timeout(STOP_TIMEOUT, server.stop().wait()).await;
    });
}

/// Asks for the current mode and fault to be sent again when a client subscribes to either:
/// they are otherwise sent only on change, which a client that joined later would never see.
struct Resend(Arc<Progress>);

impl foxglove::websocket::ServerListener for Resend {
    fn on_subscribe(
        &self,
        _client: foxglove::websocket::Client,
        channel: foxglove::websocket::ChannelView,
    ) {
        if channel.topic() == topics::MODE || channel.topic() == topics::FAULT {
            self.0.resend_state.store(true, Ordering::Release);
        }
    }
}

async fn publish(
    feed: &LatestFeed,
    layout: &Layout,
    channels: &Channels,
    options: &LiveOptions,
    progress: &Progress,
    wake: &tokio::sync::Notify,
    server: &foxglove::WebSocketServerHandle,
) {
    let period = Duration::from_secs_f64(1.0 / options.rate_hz);
    let mut interval = tokio::time::interval(period);
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    // `scratch` takes each read (a torn one leaves it mixed); `record` is the last whole one.
    let mut scratch = vec![0.0; layout.width()];
    let mut record = vec![0.0; layout.width()];
    let mut text = String::with_capacity(4096);
    let mut last_count: Option<u64> = None;
    let mut last_mode: Option<i64> = None;
    let mut last_fault: Option<i64> = None;
    loop {
        tokio::select! {
            _ = interval.tick() => {}
            () = wake.notified() => {}
        }
        let stop = progress.stop.load(Ordering::Acquire);
        // Read after `finished`, so the loop's last record is the one read.
        let finished = feed.loop_finished();
        progress
            .clients
            .store(server.client_count() as u64, Ordering::Release);
        if stop {
            return;
        }
        let fresh = match feed.read(&mut scratch) {
            None => {
                progress.torn_reads.fetch_add(1, Ordering::AcqRel);
                false
            }
            Some(count) if Some(count) == last_count => {
                progress.idle_periods.fetch_add(1, Ordering::AcqRel);
                false
            }
            Some(count) => {
                last_count = Some(count);
                record.copy_from_slice(&scratch);
                true
            }
        };
        let resend = last_count.is_some() && progress.resend_state.swap(false, Ordering::AcqRel);
        if fresh || resend {
            let log = PartialMetadata::with_log_time(unix_now_ns());
            let (tick, mode, fault) = topics::tick_mode_fault(&record);
            let t_s = record[sfa_core::runtime::telemetry::T_S];
            let mut events = 0;
            if resend || last_mode != Some(mode) {
                text.clear();
                json::encode_mode(tick, t_s, mode, &mut text);
                channels.mode.log_with_meta(text.as_bytes(), log);
                last_mode = Some(mode);
                events += 1;
            }
            if resend || last_fault != Some(fault) {
                text.clear();
                json::encode_fault(tick, t_s, fault, &mut text);
                channels.fault.log_with_meta(text.as_bytes(), log);
                last_fault = Some(fault);
                events += 1;
            }
            progress.events.fetch_add(events, Ordering::AcqRel);
            if fresh {
                // No JSON for a topic nobody subscribed to (the SDK would drop it).
                for (channel, fields) in channels.records.iter().filter(|(c, _)| c.has_sinks()) {
                    text.clear();
                    topics::encode(fields, &record, &mut text);
                    channel.log_with_meta(text.as_bytes(), log);
                }
                progress.records.fetch_add(1, Ordering::AcqRel);
            }
        }
        if finished {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_name_the_field_they_break() {
        assert!(LiveOptions::default().validate().is_ok());
        for rate_hz in [0.0, -1.0, f64::NAN, f64::INFINITY, MAX_RATE_HZ * 2.0] {
            let bad = LiveOptions {
                rate_hz,
                ..LiveOptions::default()
            };
            assert_eq!(bad.validate().unwrap_err().field, "rate_hz");
        }
        let bad = LiveOptions {
            host: " ".into(),
            ..LiveOptions::default()
        };
        assert_eq!(bad.validate().unwrap_err().field, "host");
    }
}
