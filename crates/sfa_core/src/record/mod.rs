//! Lossless recording to MCAP: the `sfa-recorder` thread and the `Recorder` handle that owns it.

pub mod json;
pub mod proto;

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use crate::control::config::choice_enum;
use crate::error::CoreError;
use crate::runtime::telemetry::{self, Layout};
use crate::runtime::{LoopHandle, TapConsumer};
use crate::Fault;

/// How often the recorder thread wakes to empty the tap ring.
const WAKE_INTERVAL: Duration = Duration::from_millis(5);
/// How often the chunk being written is finished and flushed to the file: what a killed
/// process (SIGKILL, a power cut) loses at most; a fault, an e-stop, Ctrl-C and SIGTERM finish
/// the file. 4 s, not 1: zstd finds more of each record's repeats in a longer chunk (1000
/// records at 250 Hz), about 3 B of ~60 per record on the real-time clock.
const FLUSH_INTERVAL: Duration = Duration::from_secs(4);
/// zstd's level for the chunks (its default is 3). Level 14 is zstd's first with a binary-tree
/// match finder: about 8 B per record less than level 3 at 250 Hz, for about 7 us of the
/// recorder thread's time per record (150 000 records/s: 13 % of a core at 20 kHz, 0.2 % at
/// 250 Hz), and
/// about 50 MB of match tables and window while a recording runs; the loop thread never
/// compresses. lz4 keeps its fast default: it is chosen for speed.
const ZSTD_LEVEL: u32 = 14;

/// How long `Recorder::start` waits for a just-started loop thread to read its wall-clock
/// origin (it does so before its first tick).
const ORIGIN_TIMEOUT: Duration = Duration::from_secs(2);

choice_enum! {
    /// How `/telemetry` is encoded (the default first). The other channels (mode, fault,
    /// command: a few messages a run) are JSON either way.
    #[derive(Default)]
    pub enum Encoding {
        /// `softforce.Telemetry` (`proto`): typed; the measurements and estimates as
        /// fixed-point integers at the resolutions of `proto::PROTO_FIELDS`.
        #[default]
        Protobuf = "protobuf",
        /// One JSON object per record, with a JSON Schema: every f64 bit for bit.
        Json = "json",
    }
}

choice_enum! {
    /// How the MCAP chunks are compressed (the default first, as in `Encoding`: `NAMES` is
    /// what Python offers, in this order).
    #[derive(Default)]
    pub enum Compression {
        #[default]
        Zstd = "zstd",
        Lz4 = "lz4",
        None = "none",
    }
}

impl Compression {
    fn mcap(self) -> Option<mcap::Compression> {
        match self {
            Compression::None => None,
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::Zstd => Some(mcap::Compression::Zstd),
        }
    }
}

/// How a recording is written: the defaults are protobuf telemetry in zstd chunks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RecordOptions {
    pub encoding: Encoding,
    pub compression: Compression,
}

/// A message's MCAP log (and publish) time: wall-clock Unix ns = the loop's origin + `t_s`.
/// Monotonic within a file, as `t_s` is; a `t_s` below 0 (none is) counts as 0.
pub fn log_time_ns(origin_unix_ns: u64, t_s: f64) -> u64 {
    origin_unix_ns.saturating_add((t_s.max(0.0) * 1e9).round() as u64)
}

/// The recorder's counters, readable while it runs.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RecordStats {
    /// Telemetry records written.
    pub records: u64,
    /// Records the loop could not hand over because the tap ring was full (real-time clock).
    pub dropped: u64,
    /// Mode, fault and command messages written.
    pub events: u64,
    /// Bytes of message payload written (before the container's framing).
    pub payload_bytes: u64,
    /// Why the recording ended early (an I/O error), if it did.
    pub error: Option<String>,
}

#[derive(Default)]
struct Progress {
    stop: AtomicBool,
    records: AtomicU64,
    dropped: AtomicU64,
    events: AtomicU64,
    payload_bytes: AtomicU64,
    error: Mutex<Option<String>>,
    /// What the owner says ended the run (a signal's name), if it knows (`set_ended_by`).
    cause: Mutex<Option<String>>,
}

impl Progress {
    fn snapshot(&self) -> RecordStats {
        RecordStats {
            records: self.records.load(Ordering::Acquire),
            dropped: self.dropped.load(Ordering::Acquire),
            events: self.events.load(Ordering::Acquire),
            payload_bytes: self.payload_bytes.load(Ordering::Acquire),
            error: self.error.lock().unwrap_or_else(|e| e.into_inner()).clone(),
        }
    }
}

/// Owns the `sfa-recorder` thread. Dropping it stops the recording, finishes the file and joins.
///
/// ```text
///  loop thread ── tap ring (SPSC, preallocated) ──► sfa-recorder ──► MCAP file (zstd chunks)
///  handle.send() ── command copy (mpsc) ─────────────┘   /telemetry every record
///                                                        /mode, /fault on every change
///                                                        /command every queued command
/// ```
///
/// Invariants:
/// - the loop never waits on the disk: it pushes into the tap ring (real-time: drop and count
///   when full; virtual: wait, as virtual time stands still), and this thread alone does the
///   encoding, the compression and the I/O; nothing here depends on Python draining anything
///   or on the GIL;
/// - every message's log time is wall-clock Unix time: the loop's origin (CLOCK_REALTIME read
///   once as it started, at t_s = 0) + the record's `t_s`, so it is monotonic within a file
///   whatever the wall clock does meanwhile, and lines up with the live view and other logs;
/// - mode and fault changes are derived from the records themselves, so they are as complete
///   as the records;
/// - the file is finished (summary, footer) when the recording is stopped, when its handle is
///   dropped, and when the loop ends; a fault or an e-stop does not end the loop, so the file
///   goes on to hold what follows the fault too. Each chunk is finished and flushed to the file
///   every 4 s (`FLUSH_INTERVAL`), so a killed process loses at most that much.
pub struct Recorder {
    progress: Arc<Progress>,
    /// Taken out under the lock and joined outside it, so `stop` works from any thread.
    thread: Mutex<Option<JoinHandle<()>>>,
    path: PathBuf,
}

fn io_error(path: &Path, e: impl std::fmt::Display) -> CoreError {
    CoreError::Record {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

type McapWriter = mcap::Writer<BufWriter<File>>;

/// What ended a recording, as `ended_by` in its `softforce.recording_end` metadata says: an
/// I/O error (`error`) over the cause its owner gave (`SIGINT`, `SIGTERM`: `set_ended_by`),
/// over the fault latched at the last record (`estop`, or `fault:<name>`), over how the
/// recorder stopped (`loop_end`: the loop ended; `stop`: its owner stopped it while the loop
/// ran on). A pure function of what the recorder saw.
pub fn ended_by(base: &str, cause: Option<&str>, last_fault: i64) -> String {
    if base == "error" {
        return base.to_string();
    }
    if let Some(cause) = cause {
        return cause.to_string();
    }
    let fault = u8::try_from(last_fault).ok().filter(|&c| c != 0);
    match fault.map(|c| (c, Fault::from_code(c))) {
        None => base.to_string(),
        Some((_, Some(Fault::Estop))) => "estop".to_string(),
        Some((_, Some(f))) => format!("fault:{}", f.name()),
        Some((code, None)) => format!("fault:{code}"),
    }
}

/// The channel ids of a recording.
struct Channels {
    telemetry: u16,
    mode: u16,
    fault: u16,
    command: u16,
}

fn open(
    path: &Path,
    layout: &Layout,
    tap: &TapConsumer,
    metadata: &[(String, BTreeMap<String, String>)],
    options: RecordOptions,
    origin_unix_ns: u64,
) -> Result<(McapWriter, Channels), CoreError> {
    let file = File::create(path).map_err(|e| io_error(path, e))?;
    let level = match options.compression {
        Compression::Zstd => ZSTD_LEVEL,
        Compression::None | Compression::Lz4 => 0, // the library's default
    };
    let mut writer = mcap::WriteOptions::new()
        .compression(options.compression.mcap())
        .compression_level(level)
        // zstd on this thread: the crate's default is a worker per physical CPU, threads that
        // would compete with the loop, unnamed, on a 2-core box
        .compression_threads(0)
        .profile("")
        .library(concat!("softforce sfa_core ", env!("CARGO_PKG_VERSION")))
        .create(BufWriter::with_capacity(1 << 20, file))
        .map_err(|e| io_error(path, e))?;
    let err = |e| io_error(path, e);
    let none = BTreeMap::new();
    let schema = |w: &mut McapWriter, name: &str, text: String| {
        w.add_schema(name, "jsonschema", text.as_bytes())
    };
    let telemetry = match options.encoding {
        Encoding::Json => {
            let s = schema(
                &mut writer,
                "softforce.Telemetry",
                json::telemetry_schema(layout),
            )
            .map_err(err)?;
            writer.add_channel(s, "/telemetry", "json", &none)
        }
        Encoding::Protobuf => {
            let name = format!("{}.{}", proto::PACKAGE, proto::MESSAGE);
            let s = writer
                .add_schema(&name, "protobuf", &proto::descriptor_set())
                .map_err(err)?;
            writer.add_channel(s, "/telemetry", "protobuf", &none)
        }
    }
    .map_err(err)?;
    let s = schema(
        &mut writer,
        "softforce.Mode",
        json::change_schema("softforce.Mode"),
    )
    .map_err(err)?;
    let mode = writer.add_channel(s, "/mode", "json", &none).map_err(err)?;
    let s = schema(
        &mut writer,
        "softforce.Fault",
        json::change_schema("softforce.Fault"),
    )
    .map_err(err)?;
    let fault = writer
        .add_channel(s, "/fault", "json", &none)
        .map_err(err)?;
    let s = schema(&mut writer, "softforce.Command", json::command_schema()).map_err(err)?;
    let command = writer
        .add_channel(s, "/command", "json", &none)
        .map_err(err)?;

    // The layout, so a reader rebuilds the record's dtype from the file alone.
    let fields: Vec<String> = layout
        .fields()
        .iter()
        .map(|f| {
            format!(
                r#"["{}",{},{},"{}"]"#,
                f.name,
                f.offset,
                f.len,
                f.kind.name()
            )
        })
        .collect();
    let started_unix_ns = crate::runtime::sched::unix_now_ns();
    let mut recording = BTreeMap::from([
        ("n".to_string(), layout.n.to_string()),
        ("m".to_string(), layout.m.to_string()),
        ("width".to_string(), layout.width().to_string()),
        ("fields".to_string(), format!("[{}]", fields.join(","))),
        ("rate_hz".to_string(), format!("{:?}", tap.rate_hz())),
        ("clock".to_string(), tap.clock().name().to_string()),
        ("first_tick".to_string(), tap.first_tick().to_string()),
        ("started_unix_ns".to_string(), started_unix_ns.to_string()),
        ("origin_unix_ns".to_string(), origin_unix_ns.to_string()),
        (
            "log_time".to_string(),
            "unix_ns: origin_unix_ns + t_s of the loop's slot clock, in ns".to_string(),
        ),
        ("encoding".to_string(), options.encoding.name().to_string()),
        (
            "compression".to_string(),
            options.compression.name().to_string(),
        ),
    ]);
    if options.encoding == Encoding::Protobuf {
        // what a reader divides each fixed-point count by (record field -> counts per unit)
        recording.insert(
            "protobuf_fixed_point".to_string(),
            proto::fixed_point_metadata(),
        );
    }
    let mut all = vec![("softforce.recording".to_string(), recording)];
    all.extend(metadata.iter().cloned());
    for (name, entries) in all {
        writer
            .write_metadata(&mcap::records::Metadata {
                name,
                metadata: entries,
            })
            .map_err(err)?;
    }
    Ok((
        writer,
        Channels {
            telemetry,
            mode,
            fault,
            command,
        },
    ))
}

impl Recorder {
    /// Start recording the loop of `handle` to a new MCAP file at `path` (replaced if it
    /// exists). `metadata` is written as MCAP metadata records (name, key -> value), e.g. the
    /// package version and the configuration. The file is created, and its header, schemas,
    /// channels and metadata written, before this returns: an unwritable path is an error
    /// here, and no tick is taken from the loop.
    pub fn start(
        handle: &LoopHandle,
        path: impl AsRef<Path>,
        metadata: &[(String, BTreeMap<String, String>)],
        options: RecordOptions,
    ) -> Result<Self, CoreError> {
        let path = path.as_ref().to_path_buf();
        let layout = handle.layout();
        let tap = handle.take_tap()?;
        // On error the tap is dropped here, which gives it back.
        let origin_unix_ns =
            tap.origin_unix_ns(ORIGIN_TIMEOUT)
                .ok_or_else(|| CoreError::Timeout {
                    what: "the loop thread to read its wall-clock origin".into(),
                    timeout_ms: ORIGIN_TIMEOUT.as_millis() as u64,
                })?;
        let (writer, channels) = open(&path, &layout, &tap, metadata, options, origin_unix_ns)?;
        let progress = Arc::new(Progress::default());
        let dropped_before = tap.dropped();
        let thread = {
            let progress = progress.clone();
            thread::Builder::new()
                .name("sfa-recorder".into())
                .spawn(move || {
                    let mut body = Body {
                        writer: Some(writer),
                        channels,
                        encoding: options.encoding,
                        origin_unix_ns,
                        layout,
                        tap,
                        dropped_before,
                        progress,
                        last_fault: 0,
                    };
                    body.run();
                })
                .map_err(|e| CoreError::Thread(format!("sfa-recorder: {e}")))?
        };
        Ok(Self {
            progress,
            thread: Mutex::new(Some(thread)),
            path,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Say what ended the run, when the owner knows better than the records (a signal: the
    /// records then show only the e-stop it caused). Written as `ended_by` when the file is
    /// finished (see `ended_by`); the last call before that wins.
    pub fn set_ended_by(&self, cause: &str) {
        *self
            .progress
            .cause
            .lock()
            .unwrap_or_else(|e| e.into_inner()) = Some(cause.to_string());
    }

    /// The counters so far.
    pub fn stats(&self) -> RecordStats {
        self.progress.snapshot()
    }

    /// The recording has ended (stopped, the loop ended, or an I/O error).
    pub fn is_finished(&self) -> bool {
        self.thread
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .as_ref()
            .is_none_or(|t| t.is_finished())
    }

    /// Stop the recording: every record the loop made before this call is written, then the
    /// file is finished and the thread joined. Idempotent. An I/O error that ended the
    /// recording is returned (the file then holds what was written before it).
    pub fn stop(&self) -> Result<RecordStats, CoreError> {
        self.progress.stop.store(true, Ordering::Release);
        let thread = self.thread.lock().unwrap_or_else(|e| e.into_inner()).take();
        if let Some(thread) = thread {
            thread.thread().unpark();
            let _ = thread.join();
        }
        let stats = self.progress.snapshot();
        match &stats.error {
            Some(reason) => Err(CoreError::Record {
                path: self.path.display().to_string(),
                reason: reason.clone(),
            }),
            None => Ok(stats),
        }
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        let _ = self.stop();
    }
}

/// What the recorder thread owns.
struct Body {
    writer: Option<McapWriter>,
    channels: Channels,
    encoding: Encoding,
    /// Wall-clock Unix ns at t_s = 0: every message's log time is this + its t_s.
    origin_unix_ns: u64,
    layout: Layout,
    tap: TapConsumer,
    progress: Arc<Progress>,
    /// The tap's drop count when this recording started (it counts over the loop's life).
    dropped_before: u64,
    /// The fault code of the last record written (0: none latched).
    last_fault: i64,
}

impl Body {
    fn run(&mut self) {
        let reason = match self.records() {
            Ok(reason) => reason,
            Err(e) => {
                *self
                    .progress
                    .error
                    .lock()
                    .unwrap_or_else(|e| e.into_inner()) = Some(e.clone());
                "error"
            }
        };
        // Stop the loop pushing before anything else: it must never wait for a reader that
        // is gone (virtual clock).
        self.tap.deactivate();
        let result = self.finish(reason);
        if let Err(e) = result {
            let mut error = self
                .progress
                .error
                .lock()
                .unwrap_or_else(|e| e.into_inner());
            error.get_or_insert(e);
        }
    }

    fn finish(&mut self, reason: &str) -> Result<(), String> {
        let Some(mut writer) = self.writer.take() else {
            return Ok(());
        };
        let stats = self.progress.snapshot();
        let cause = self
            .progress
            .cause
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone();
        let end = BTreeMap::from([
            ("records".to_string(), stats.records.to_string()),
            ("dropped".to_string(), stats.dropped.to_string()),
            ("events".to_string(), stats.events.to_string()),
            (
                "ended_by".to_string(),
                ended_by(reason, cause.as_deref(), self.last_fault),
            ),
        ]);
        writer
            .write_metadata(&mcap::records::Metadata {
                name: "softforce.recording_end".to_string(),
                metadata: end,
            })
            .map_err(|e| e.to_string())?;
        writer.finish().map_err(|e| e.to_string())?;
        Ok(())
    }

    /// The thread's work until a stop, the loop's end or an error; Ok names which ended it.
    fn records(&mut self) -> Result<&'static str, String> {
        let width = self.layout.width();
        let fields = self.layout.fields();
        let (n, m) = (self.layout.n, self.layout.m);
        let mut flat: Vec<f64> = Vec::with_capacity(width * 4096);
        let mut text = String::with_capacity(4096);
        let mut binary: Vec<u8> = Vec::with_capacity(1024);
        // /telemetry's sequence stays 0, "not assigned" in the MCAP spec: every message holds
        // its tick, and a counter that changes every record costs ~2 B of each, compressed.
        // The other channels (a few messages a run) count theirs.
        const TELEMETRY: usize = 0; // the `channel` of `write` for /telemetry
        let mut sequence = [0u32; 4];
        let mut last_mode: Option<i64> = None;
        let mut last_fault: Option<i64> = None;
        let mut last_flush = Instant::now();
        let c = &self.channels;
        let (telemetry_id, mode_id, fault_id, command_id) =
            (c.telemetry, c.mode, c.fault, c.command);
        let (encoding, origin_unix_ns) = (self.encoding, self.origin_unix_ns);
        loop {
            let stop = self.progress.stop.load(Ordering::Acquire);
            let finished = self.tap.loop_finished();
            if stop {
                // No record after this point is wanted; the tick in flight may still land.
                self.tap.deactivate();
            }
            flat.clear();
            self.tap.read_into(&mut flat);
            let writer = self.writer.as_mut().expect("open until finish");
            let mut write = |channel: usize, id: u16, t_s: f64, data: &[u8]| {
                let log_time = log_time_ns(origin_unix_ns, t_s);
                let header = mcap::records::MessageHeader {
                    channel_id: id,
                    sequence: sequence[channel],
                    log_time,
                    publish_time: log_time,
                };
                if channel != TELEMETRY {
                    sequence[channel] = sequence[channel].wrapping_add(1);
                }
                writer
                    .write_to_known_channel(&header, data)
                    .map_err(|e| e.to_string())
            };
            let mut payload = 0u64;
            let mut events = 0u64;
            for record in flat.chunks_exact(width) {
                let t_s = record[telemetry::T_S];
                let tick = telemetry::slot_int(record[telemetry::TICK]) as u64;
                let mode = telemetry::slot_int(record[telemetry::MODE]);
                let fault = telemetry::slot_int(record[telemetry::FAULT]);
                if last_mode != Some(mode) {
                    text.clear();
                    json::encode_mode(tick, t_s, mode, &mut text);
                    write(1, mode_id, t_s, text.as_bytes())?;
                    payload += text.len() as u64;
                    events += 1;
                    last_mode = Some(mode);
                }
                if last_fault != Some(fault) {
                    text.clear();
                    json::encode_fault(tick, t_s, fault, &mut text);
                    write(2, fault_id, t_s, text.as_bytes())?;
                    payload += text.len() as u64;
                    events += 1;
                    last_fault = Some(fault);
                }
                self.last_fault = fault;
                let data = match encoding {
                    Encoding::Json => {
                        text.clear();
                        json::encode_record(&fields, record, &mut text);
                        text.as_bytes()
                    }
                    Encoding::Protobuf => {
                        binary.clear();
                        proto::encode_record(&fields, record, &mut binary);
                        &binary[..]
                    }
                };
                write(TELEMETRY, telemetry_id, t_s, data)?;
                payload += data.len() as u64;
            }
            for queued in self.tap.commands() {
                text.clear();
                json::encode_command(&queued, n, m, &mut text);
                write(3, command_id, queued.t_s, text.as_bytes())?;
                payload += text.len() as u64;
                events += 1;
            }
            let p = &self.progress;
            p.records
                .fetch_add((flat.len() / width) as u64, Ordering::AcqRel);
            p.events.fetch_add(events, Ordering::AcqRel);
            p.payload_bytes.fetch_add(payload, Ordering::AcqRel);
            p.dropped
                .store(self.tap.dropped() - self.dropped_before, Ordering::Release);
            if last_flush.elapsed() >= FLUSH_INTERVAL {
                last_flush = Instant::now();
                writer.flush().map_err(|e| e.to_string())?;
            }
            if finished {
                // The loop's last record was pushed before `finished`; the read above got it.
                return Ok("loop_end");
            }
            if stop {
                return Ok("stop");
            }
            if flat.is_empty() {
                thread::park_timeout(WAKE_INTERVAL);
            }
        }
    }
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("path", &self.path)
            .finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_name_of_each_format_is_its_default() {
        // Python offers NAMES in this order, the default first (softforce.recording).
        assert_eq!(Encoding::NAMES[0], Encoding::default().name());
        assert_eq!(Compression::NAMES[0], Compression::default().name());
        assert_eq!(Compression::from_name("lz4"), Some(Compression::Lz4));
        assert_eq!(Encoding::from_name("yaml"), None);
    }

    #[test]
    fn ended_by_names_the_signal_then_the_fault_at_the_end_then_the_stop() {
        assert_eq!(ended_by("loop_end", None, 0), "loop_end");
        assert_eq!(ended_by("stop", None, 0), "stop");
        assert_eq!(ended_by("loop_end", None, Fault::Estop as i64), "estop");
        let over = Fault::OverPressure as i64;
        assert_eq!(ended_by("loop_end", None, over), "fault:over_pressure");
        // a signal e-stops: the signal is the cause, the e-stop in the records its effect
        let estop = Fault::Estop as i64;
        assert_eq!(ended_by("loop_end", Some("SIGINT"), estop), "SIGINT");
        assert_eq!(ended_by("stop", Some("SIGTERM"), 0), "SIGTERM");
        assert_eq!(ended_by("error", Some("SIGINT"), over), "error");
        assert_eq!(ended_by("loop_end", None, 200), "fault:200");
    }
}
