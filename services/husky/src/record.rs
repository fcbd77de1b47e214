//! `husky record`: every channel of the stack into an MCAP file (and CSV on request), and the
//! Foxglove WebSocket live view (`--live`). Never the real-time process: it only subscribes.
//!
//! The file contract (`husky plot` reads it):
//! - `DIR/recording.mcap`: one MCAP channel per iceoryx2 service, topic = the service name,
//!   message encoding `json` (`serde_json` of the ipc-types struct: field names as in Rust, the
//!   header a nested object, arrays as JSON arrays, text fields as strings), schema encoding
//!   `jsonschema`, schema name = the iceoryx2 type name (`husky.BodyState.v1`);
//!   log time = publish time = `header.stamp_ns`, sequence = `header.seq` (low 32 bits).
//!   zstd chunks; the summary section (index, statistics) is written on every clean stop.
//! - `--csv`: `DIR/csv/<NAME>.csv` per channel (`status_<node>.csv` for status channels), a
//!   header row of flattened names (`header.seq`, `position.0`, `foot_force.3.2`), numbers in
//!   their shortest round-trip form.
//!
//! Threads: the main thread owns the iceoryx2 node and polls every subscriber (buffer
//! [`SUBSCRIBER_MAX_BUFFER`] = 0.5 s at 2 kHz) every [`POLL_INTERVAL`] at most; it sends owned
//! copies through a bounded queue ([`QUEUE_DEPTH`]) to the writer thread, which serializes and
//! writes. Memory is bounded whatever the run length: the queue, the MCAP chunk, the CSV buffers.
//! A sample lost to a subscriber overflow shows as a gap in `header.seq` of one publisher epoch:
//! counted per channel, in the 1 Hz log line, in the NodeStatus counters and at exit.
//!
//! Channels: the fixed ones of ipc-types plus `husky/status/<node>` of every node `husky status`
//! knows. The recorder opens (or creates) each service at start, so a publisher that starts
//! later (or a new plant after a swap) connects to the recorder's subscriber; a service that
//! cannot be opened is retried every [`RETRY_INTERVAL`]. A new publisher shows as a new
//! `(source, epoch)` in the headers; each is logged.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use iceoryx2::prelude::ZeroCopySend;
use ipc_types::{
    BodyState, ControllerTelemetry, Counter, GrfEstimate, Header, Health, Ipc, JointCommand,
    JointState, Message, NodeStatus, OperatorCommand, SUBSCRIBER_MAX_BUFFER, SimTruth, Source, Sub,
    ThrustCommand,
};
use serde_json::Value;

use crate::procs::Common;

/// The recorder's node name (its status channel is `husky/status/recorder`).
pub const NODE_NAME: &str = "recorder";
/// The MCAP file inside the output directory.
pub const MCAP_FILE: &str = "recording.mcap";
/// The CSV folder inside the output directory.
pub const CSV_DIR: &str = "csv";
/// Default address of the live view (`--live` without a value): loopback, Foxglove's port.
pub const DEFAULT_LIVE_ADDR: &str = "127.0.0.1:8765";
/// The WebSocket subprotocol of the live view (the `foxglove` crate's: the Foxglove WebSocket
/// protocol v1 under its current name; the crate also offers `foxglove.sdk.v1.1`).
pub const FOXGLOVE_SUBPROTOCOL: &str = "foxglove.sdk.v1";
/// Longest pause between two polls of the subscribers (a 1024-sample buffer holds 0.5 s at 2 kHz).
pub const POLL_INTERVAL: Duration = Duration::from_millis(1);
/// Samples in flight between the polling and the writer thread: the memory bound (an item is at
/// most 640 bytes, the size of a NodeStatus and its channel index: about 10 MB).
pub const QUEUE_DEPTH: usize = 16 * 1024;
/// How often a channel that could not be opened is tried again.
pub const RETRY_INTERVAL: Duration = Duration::from_secs(1);
/// The progress log line.
pub const PROGRESS_INTERVAL: Duration = Duration::from_secs(1);
/// MCAP chunk size before compression, bytes (the writer's memory for the open chunk).
pub const CHUNK_SIZE: u64 = 1024 * 1024;
/// The line `husky record` prints on stderr once every subscription is set up.
pub const READY_LINE: &str = "husky record: ready";
/// The line `husky record --live` prints on stderr with the address it serves.
pub const LIVE_LINE: &str = "husky record: live view on ws://";

/// Arguments of `husky record`.
#[derive(Debug, Clone, clap::Args)]
pub struct RecordArgs {
    #[command(flatten)]
    /// `--config` and `--prefix`.
    pub common: Common,
    /// Output directory (created): DIR/recording.mcap, DIR/csv/. Default: runs/<UTC time>.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Also write one CSV file per channel into DIR/csv/.
    #[arg(long)]
    pub csv: bool,
    /// Serve the Foxglove WebSocket protocol on ADDR (host:port; port 0 picks a free one).
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = DEFAULT_LIVE_ADDR)]
    pub live: Option<String>,
    /// Stop after this many seconds (default: until SIGINT/SIGTERM).
    #[arg(long, value_name = "SECONDS")]
    pub duration: Option<f64>,
}

macro_rules! message_kinds {
    ($($t:ident),* $(,)?) => {
        /// The message type of a recorded channel.
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        pub enum Kind {
            $(
                #[doc = concat!("[`", stringify!($t), "`]")]
                $t,
            )*
        }

        /// An owned copy of one sample of any channel.
        #[derive(Debug, Clone, Copy)]
        pub enum AnyMsg {
            $(
                #[doc = concat!("[`", stringify!($t), "`]")]
                $t($t),
            )*
        }

        $(impl From<$t> for AnyMsg {
            fn from(m: $t) -> Self {
                Self::$t(m)
            }
        })*

        impl AnyMsg {
            /// The header.
            pub fn header(&self) -> &Header {
                match self {
                    $(Self::$t(m) => m.header(),)*
                }
            }
            /// The JSON form of the message (the MCAP message data), appended to `buf`.
            pub fn write_json(&self, buf: &mut Vec<u8>) -> serde_json::Result<()> {
                match self {
                    $(Self::$t(m) => serde_json::to_writer(buf, m),)*
                }
            }
            /// The message as a JSON value (for the CSV columns).
            pub fn to_value(&self) -> serde_json::Result<Value> {
                match self {
                    $(Self::$t(m) => serde_json::to_value(m),)*
                }
            }
        }

        impl Kind {
            /// The iceoryx2 type name (`husky.BodyState.v1`), the MCAP schema name.
            pub fn type_name(self) -> &'static str {
                match self {
                    // SAFETY: `type_name` only returns the name given by `#[type_name]`; its
                    // safety contract is on the implementor (the layout), not on the caller.
                    $(Self::$t => unsafe { <$t as ZeroCopySend>::type_name() },)*
                }
            }
            /// The JSON schema of the message, from the serde shape of its zeroed value.
            pub fn json_schema(self) -> Value {
                let v = match self {
                    $(Self::$t => serde_json::to_value($t::zeroed()),)*
                };
                let mut s = schema_of(&v.unwrap_or(Value::Null));
                if let Value::Object(m) = &mut s {
                    m.insert("$schema".into(), "https://json-schema.org/draft/2020-12/schema".into());
                    m.insert("title".into(), self.type_name().into());
                }
                s
            }
            fn subscribe(self, node: &iceoryx2::node::Node<Ipc>, service: &str) -> Result<Box<dyn Tap>, ipc_types::ChannelError> {
                match self {
                    $(Self::$t => {
                        let ch = ipc_types::open_channel_named::<$t>(node, service)?;
                        Ok(Box::new(ipc_types::subscriber(&ch, SUBSCRIBER_MAX_BUFFER)?))
                    })*
                }
            }
        }
    };
}

message_kinds!(
    JointState,
    BodyState,
    JointCommand,
    ThrustCommand,
    OperatorCommand,
    GrfEstimate,
    ControllerTelemetry,
    SimTruth,
    NodeStatus,
);

/// One recorded channel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelSpec {
    /// The iceoryx2 service name, also the MCAP topic.
    pub topic: String,
    /// The CSV file stem (`body_state`, `status_controller`).
    pub csv_name: String,
    /// The message type.
    pub kind: Kind,
}

/// Every channel the recorder records: the fixed channels, then the status of every known node.
pub fn channels() -> Vec<ChannelSpec> {
    fn fixed<T: Message>(kind: Kind) -> ChannelSpec {
        ChannelSpec {
            topic: T::SERVICE.to_string(),
            csv_name: T::NAME.to_string(),
            kind,
        }
    }
    let mut v = vec![
        fixed::<JointState>(Kind::JointState),
        fixed::<BodyState>(Kind::BodyState),
        fixed::<JointCommand>(Kind::JointCommand),
        fixed::<ThrustCommand>(Kind::ThrustCommand),
        fixed::<OperatorCommand>(Kind::OperatorCommand),
        fixed::<GrfEstimate>(Kind::GrfEstimate),
        fixed::<ControllerTelemetry>(Kind::ControllerTelemetry),
        fixed::<SimTruth>(Kind::SimTruth),
    ];
    for node in crate::ops::KNOWN_NODES {
        v.push(ChannelSpec {
            topic: ipc_types::status_service_name(node),
            csv_name: format!("status_{node}"),
            kind: Kind::NodeStatus,
        });
    }
    v
}

/// A JSON schema for the shape of `v`: objects with their properties, fixed-length arrays
/// (`minItems` = `maxItems`), numbers (integers where the value is one), strings, booleans.
pub fn schema_of(v: &Value) -> Value {
    use serde_json::json;
    match v {
        Value::Object(m) => {
            let props: serde_json::Map<String, Value> =
                m.iter().map(|(k, v)| (k.clone(), schema_of(v))).collect();
            let required: Vec<Value> = m.keys().map(|k| Value::String(k.clone())).collect();
            json!({"type": "object", "properties": props, "required": required})
        }
        Value::Array(a) => {
            let items = a.first().map_or(json!({}), schema_of);
            json!({"type": "array", "items": items, "minItems": a.len(), "maxItems": a.len()})
        }
        Value::Number(n) if n.is_f64() => json!({"type": "number"}),
        Value::Number(_) => json!({"type": "integer"}),
        Value::String(_) => json!({"type": "string"}),
        Value::Bool(_) => json!({"type": "boolean"}),
        Value::Null => json!({}),
    }
}

/// The flattened column names of `v` (`header.seq`, `position.0`, `foot_force.3.2`).
pub fn column_names(v: &Value) -> Vec<String> {
    fn walk(v: &Value, prefix: &str, out: &mut Vec<String>) {
        let join = |k: &str| {
            if prefix.is_empty() {
                k.to_string()
            } else {
                format!("{prefix}.{k}")
            }
        };
        match v {
            Value::Object(m) => m.iter().for_each(|(k, v)| walk(v, &join(k), out)),
            Value::Array(a) => a
                .iter()
                .enumerate()
                .for_each(|(i, v)| walk(v, &join(&i.to_string()), out)),
            _ => out.push(prefix.to_string()),
        }
    }
    let mut out = Vec::new();
    walk(v, "", &mut out);
    out
}

/// Appends the values of `v` as one CSV row (no newline), in [`column_names`] order. Numbers in
/// serde_json's shortest round-trip form; a non-finite float (JSON null) is an empty cell.
pub fn write_csv_values(v: &Value, row: &mut String) {
    fn walk(v: &Value, row: &mut String, first: &mut bool) {
        match v {
            Value::Object(m) => m.values().for_each(|v| walk(v, row, first)),
            Value::Array(a) => a.iter().for_each(|v| walk(v, row, first)),
            leaf => {
                if !*first {
                    row.push(',');
                }
                *first = false;
                match leaf {
                    Value::Number(n) => row.push_str(&n.to_string()),
                    Value::Bool(b) => row.push_str(if *b { "true" } else { "false" }),
                    Value::String(s) => {
                        if s.contains([',', '"', '\n', '\r']) {
                            row.push('"');
                            row.push_str(&s.replace('"', "\"\""));
                            row.push('"');
                        } else {
                            row.push_str(s);
                        }
                    }
                    _ => {}
                }
            }
        }
    }
    let mut first = true;
    walk(v, row, &mut first);
}

/// Receives every pending sample of one channel, type-erased.
trait Tap {
    /// Takes up to `max` pending samples, in order; an error means no more samples now.
    fn poll(&mut self, max: usize, out: &mut dyn FnMut(AnyMsg)) -> Result<usize, String>;
}

impl<T: Message + Into<AnyMsg>> Tap for Sub<T> {
    fn poll(&mut self, max: usize, out: &mut dyn FnMut(AnyMsg)) -> Result<usize, String> {
        let mut n = 0;
        while n < max {
            match self.receive() {
                Ok(Some(s)) => {
                    out((*s.payload()).into());
                    n += 1;
                }
                Ok(None) => break,
                Err(e) => return Err(format!("{e:?}")),
            }
        }
        Ok(n)
    }
}

/// Per-channel bookkeeping on the polling side.
struct Tapped {
    tap: Option<Box<dyn Tap>>,
    next_try: Instant,
    /// `(source, epoch, seq)` of the newest sample.
    last: Option<(u32, u64, u64)>,
    received: u64,
    lost: u64,
    publishers: u64,
}

/// What the polling side counted for one channel.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct ChannelCount {
    /// The topic.
    pub topic: String,
    /// Samples received.
    pub received: u64,
    /// Samples missing from the seq sequence of a publisher (subscriber overflow).
    pub lost: u64,
    /// Publishers seen (distinct `(source, epoch)` in a row: 2 after one swap).
    pub publishers: u64,
}

/// Counts of a whole recording.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct RecordReport {
    /// Per channel.
    pub channels: Vec<ChannelCount>,
    /// Messages written to the MCAP file.
    pub written: u64,
    /// Size of the MCAP file, bytes.
    pub mcap_bytes: u64,
}

impl RecordReport {
    /// Samples lost on every channel together.
    pub fn lost(&self) -> u64 {
        self.channels.iter().map(|c| c.lost).sum()
    }
    /// Samples received on every channel together.
    pub fn received(&self) -> u64 {
        self.channels.iter().map(|c| c.received).sum()
    }
}

/// One sample on its way to the writer.
#[derive(Debug)]
struct Item {
    channel: usize,
    msg: AnyMsg,
}

/// Counters the writer thread shares with the progress line.
#[derive(Debug, Default)]
struct WriterProgress {
    written: AtomicU64,
    json_bytes: AtomicU64,
    errors: AtomicU64,
}

/// The CSV side of the writer: one file per channel, created with the channel's first sample.
struct CsvSet {
    dir: PathBuf,
    files: Vec<Option<BufWriter<File>>>,
    names: Vec<String>,
    row: String,
}

impl CsvSet {
    fn write(&mut self, channel: usize, msg: &AnyMsg) -> anyhow::Result<()> {
        let v = msg.to_value()?;
        if self.files[channel].is_none() {
            let path = self.dir.join(format!("{}.csv", self.names[channel]));
            let f =
                File::create(&path).with_context(|| format!("cannot create {}", path.display()))?;
            let mut w = BufWriter::new(f);
            writeln!(w, "{}", column_names(&v).join(","))?;
            self.files[channel] = Some(w);
        }
        if let Some(w) = self.files[channel].as_mut() {
            self.row.clear();
            write_csv_values(&v, &mut self.row);
            self.row.push('\n');
            w.write_all(self.row.as_bytes())?;
        }
        Ok(())
    }
    fn finish(&mut self) -> anyhow::Result<()> {
        for w in self.files.iter_mut().flatten() {
            w.flush()?;
        }
        Ok(())
    }
}

/// The live view: a Foxglove WebSocket server with one channel per recorded channel.
struct Live {
    /// Held for the server's and the channels' lifetime (they only keep a weak reference).
    _context: Arc<foxglove::Context>,
    server: foxglove::WebSocketServerHandle,
    channels: Vec<Arc<foxglove::RawChannel>>,
}

impl std::fmt::Debug for Live {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Live")
            .field("port", &self.server.port())
            .finish_non_exhaustive()
    }
}

fn start_live(addr: &str, specs: &[ChannelSpec]) -> anyhow::Result<Live> {
    let (host, port) = addr
        .rsplit_once(':')
        .and_then(|(h, p)| Some((h.trim_matches(['[', ']']), p.parse::<u16>().ok()?)))
        .with_context(|| format!("--live {addr:?}: expected HOST:PORT"))?;
    let ctx = foxglove::Context::new();
    let mut channels = Vec::with_capacity(specs.len());
    for s in specs {
        let schema = foxglove::Schema::new(
            s.kind.type_name(),
            "jsonschema",
            serde_json::to_vec(&s.kind.json_schema())?,
        );
        let ch = ctx
            .channel_builder(s.topic.as_str())
            .message_encoding("json")
            .schema(schema)
            .build_raw()
            .with_context(|| format!("live channel {}", s.topic))?;
        channels.push(ch);
    }
    let server = foxglove::WebSocketServer::new()
        .name("husky record")
        .context(&ctx)
        .bind(host, port)
        .start_blocking()
        .with_context(|| format!("cannot serve the live view on {addr}"))?;
    Ok(Live {
        _context: ctx,
        server,
        channels,
    })
}

/// The writer thread: serializes every sample, writes the MCAP (and CSV, and the live view),
/// finishes the file when the queue closes. Returns the MCAP file's size.
fn writer_thread(
    rx: Receiver<Item>,
    mut mcap: mcap::Writer<BufWriter<File>>,
    ids: Vec<u16>,
    mut csv: Option<CsvSet>,
    live: Option<Live>,
    progress: Arc<WriterProgress>,
    path: PathBuf,
) -> anyhow::Result<u64> {
    let mut buf = Vec::with_capacity(4096);
    let mut first_err: Option<anyhow::Error> = None;
    for item in rx {
        let h = *item.msg.header();
        buf.clear();
        let r = (|| -> anyhow::Result<()> {
            item.msg.write_json(&mut buf)?;
            let header = mcap::records::MessageHeader {
                channel_id: ids[item.channel],
                // The MCAP field is 32 bits; the full seq is in the message.
                sequence: h.seq as u32,
                log_time: h.stamp_ns,
                publish_time: h.stamp_ns,
            };
            mcap.write_to_known_channel(&header, &buf)?;
            if let Some(l) = &live {
                l.channels[item.channel].log(&buf);
            }
            if let Some(c) = csv.as_mut() {
                c.write(item.channel, &item.msg)?;
            }
            Ok(())
        })();
        match r {
            Ok(()) => {
                progress.written.fetch_add(1, Ordering::Relaxed);
                progress
                    .json_bytes
                    .fetch_add(buf.len() as u64, Ordering::Relaxed);
            }
            Err(e) => {
                // Keep draining the queue (the polling side must not block); report at the end.
                if progress.errors.fetch_add(1, Ordering::Relaxed) == 0 {
                    tracing::error!("recording: {e:#}");
                    first_err = Some(e);
                }
            }
        }
    }
    if let Some(l) = live {
        let _ = l.server.stop();
    }
    let finished = mcap
        .finish()
        .map(|_| ())
        .map_err(anyhow::Error::from)
        .and_then(|()| Ok(mcap.into_inner().flush()?))
        .with_context(|| format!("cannot finish {}", path.display()));
    let csv_done = csv.as_mut().map_or(Ok(()), CsvSet::finish);
    if let Some(e) = first_err {
        return Err(e.context("writing the recording"));
    }
    finished?;
    csv_done.context("writing the CSV files")?;
    Ok(std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0))
}

fn open_mcap(
    path: &Path,
    specs: &[ChannelSpec],
) -> anyhow::Result<(mcap::Writer<BufWriter<File>>, Vec<u16>)> {
    let f = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .chunk_size(Some(CHUNK_SIZE))
        .profile("")
        .library(concat!("husky record ", env!("CARGO_PKG_VERSION")))
        .create(BufWriter::new(f))
        .with_context(|| format!("cannot write {}", path.display()))?;
    let mut ids = Vec::with_capacity(specs.len());
    let mut schema_ids: BTreeMap<&'static str, u16> = BTreeMap::new();
    for s in specs {
        let name = s.kind.type_name();
        let sid = match schema_ids.get(name) {
            Some(id) => *id,
            None => {
                let data = serde_json::to_vec(&s.kind.json_schema())?;
                let id = w.add_schema(name, "jsonschema", &data)?;
                schema_ids.insert(name, id);
                id
            }
        };
        ids.push(w.add_channel(sid, &s.topic, "json", &BTreeMap::new())?);
    }
    Ok((w, ids))
}

/// `runs/<UTC time>` (`runs/20261213T021500Z`), with `-2`, `-3`, ... if it already exists.
pub fn default_run_dir() -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let base = PathBuf::from("runs").join(utc_stamp(secs));
    let mut dir = base.clone();
    let mut n = 2;
    while dir.exists() {
        dir = PathBuf::from(format!("{}-{n}", base.display()));
        n += 1;
    }
    dir
}

/// `YYYYMMDDTHHMMSSZ` of a Unix time (days to civil date: Howard Hinnant's algorithm).
pub fn utc_stamp(unix_secs: u64) -> String {
    let days = (unix_secs / 86_400) as i64;
    let rem = unix_secs % 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// `husky record`.
pub fn record(a: &RecordArgs) -> anyhow::Result<RecordReport> {
    // Never real time, whatever started it: `husky run` (SCHED_FIFO, so it is not starved by
    // the 2 kHz children) would hand its policy down, and a busy writer thread at a real-time
    // priority took the CPU time the loops need (JointState stalls > 5 ms every ~2 s in
    // `husky run`). Set before any thread is spawned, so every thread inherits it.
    husky_runtime::use_normal_scheduling();
    let config = a.common.load().map_err(anyhow::Error::msg)?;
    if let Err(e) = husky_runtime::init_tracing(&config.logging) {
        crate::errln!("husky record: {e}");
    }
    let duration = match a.duration {
        Some(d) if d.is_finite() && d > 0.0 => Some(Duration::from_secs_f64(d)),
        Some(d) => bail!("--duration must be a positive number of seconds, got {d}"),
        None => None,
    };
    let shutdown = husky_runtime::install_shutdown_handler()?;
    let notify = husky_runtime::SdNotify::from_env();
    let out = a.out.clone().unwrap_or_else(default_run_dir);
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let specs = channels();
    let mcap_path = out.join(MCAP_FILE);
    let (mcap, ids) = open_mcap(&mcap_path, &specs)?;
    let csv = if a.csv {
        let dir = out.join(CSV_DIR);
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        Some(CsvSet {
            dir,
            files: specs.iter().map(|_| None).collect(),
            names: specs.iter().map(|s| s.csv_name.clone()).collect(),
            row: String::with_capacity(8192),
        })
    } else {
        None
    };
    let live = match &a.live {
        Some(addr) => {
            let l = start_live(addr, &specs)?;
            let host = addr.rsplit_once(':').map_or("127.0.0.1", |(h, _)| h);
            crate::errln!("{LIVE_LINE}{host}:{}", l.server.port());
            Some(l)
        }
        None => None,
    };

    let node = husky_runtime::create_node(&config, NODE_NAME)?;
    let mut status = husky_runtime::StatusPublisher::new(
        &node,
        &config,
        NODE_NAME,
        Source::Software,
        husky_runtime::new_epoch(),
        None,
    )?;
    let now = Instant::now();
    let mut taps: Vec<Tapped> = specs
        .iter()
        .map(|_| Tapped {
            tap: None,
            next_try: now,
            last: None,
            received: 0,
            lost: 0,
            publishers: 0,
        })
        .collect();
    open_due(&node, &specs, &mut taps, now);

    let progress = Arc::new(WriterProgress::default());
    let (tx, rx) = std::sync::mpsc::sync_channel::<Item>(QUEUE_DEPTH);
    let writer = {
        let progress = Arc::clone(&progress);
        let path = mcap_path.clone();
        std::thread::Builder::new()
            .name("record-writer".into())
            .spawn(move || writer_thread(rx, mcap, ids, csv, live, progress, path))
            .context("cannot start the writer thread")?
    };

    let open = taps.iter().filter(|t| t.tap.is_some()).count();
    tracing::info!(
        "recording {open} of {} channels into {}{}",
        specs.len(),
        mcap_path.display(),
        if a.csv { " (and CSV)" } else { "" }
    );
    crate::errln!("{READY_LINE}: {} -> {}", specs.len(), mcap_path.display());
    let _ = notify.ready();
    let watchdog = husky_runtime::watchdog_interval();
    let started = Instant::now();
    let mut next_watchdog = started;
    let mut next_progress = started + PROGRESS_INTERVAL;
    let mut last_written = 0u64;
    let mut sent_ok = true;
    while sent_ok && !shutdown.requested() && duration.is_none_or(|d| started.elapsed() < d) {
        let (n, ok) = poll_all(&mut taps, &specs, &tx, SUBSCRIBER_MAX_BUFFER);
        sent_ok = ok;
        let now = Instant::now();
        open_due(&node, &specs, &mut taps, now);
        let counters = counters(&taps, &progress);
        let lost: u64 = taps.iter().map(|t| t.lost).sum();
        let health = if progress.errors.load(Ordering::Relaxed) > 0 {
            Health::Fault
        } else if lost > 0 {
            Health::Warning
        } else {
            Health::Ok
        };
        status.publish_if_due(
            husky_runtime::monotonic_ns(),
            &husky_runtime::StatusUpdate {
                health,
                mode: 0,
                detail: "",
                counters: &counters,
            },
        );
        if let Some(w) = watchdog
            && now >= next_watchdog
        {
            let _ = notify.watchdog();
            next_watchdog = now + w;
        }
        if now >= next_progress {
            next_progress += PROGRESS_INTERVAL;
            let written = progress.written.load(Ordering::Relaxed);
            tracing::info!(
                "recording: {} msg/s, {} messages, {:.1} MB JSON, lost {lost}",
                written - last_written,
                written,
                progress.json_bytes.load(Ordering::Relaxed) as f64 / 1e6
            );
            last_written = written;
        }
        if n == 0 {
            std::thread::sleep(POLL_INTERVAL);
        }
    }
    let _ = notify.stopping();
    // What was pending at the stop: at most one full buffer per channel (a publisher that goes on
    // publishing must not keep the recorder from stopping).
    if sent_ok {
        poll_all(&mut taps, &specs, &tx, SUBSCRIBER_MAX_BUFFER);
    }
    let counters = counters(&taps, &progress);
    status.publish_now(
        husky_runtime::monotonic_ns(),
        &husky_runtime::StatusUpdate {
            health: Health::Stopping,
            mode: 0,
            detail: "stopping",
            counters: &counters,
        },
    );
    drop(tx);
    let mcap_bytes = match writer.join() {
        Ok(r) => r?,
        Err(_) => bail!("the writer thread panicked"),
    };
    let report = RecordReport {
        channels: specs
            .iter()
            .zip(&taps)
            .map(|(s, t)| ChannelCount {
                topic: s.topic.clone(),
                received: t.received,
                lost: t.lost,
                publishers: t.publishers,
            })
            .collect(),
        written: progress.written.load(Ordering::Relaxed),
        mcap_bytes,
    };
    Ok(report)
}

fn counters(taps: &[Tapped], progress: &WriterProgress) -> [Counter; 5] {
    let sum = |f: fn(&Tapped) -> u64| taps.iter().map(f).sum::<u64>();
    [
        Counter::new("received", sum(|t| t.received)),
        Counter::new("lost", sum(|t| t.lost)),
        Counter::new("written", progress.written.load(Ordering::Relaxed)),
        Counter::new("write_errors", progress.errors.load(Ordering::Relaxed)),
        Counter::new(
            "channels_open",
            taps.iter().filter(|t| t.tap.is_some()).count() as u64,
        ),
    ]
}

/// Opens the channels that are not open and due for a try.
fn open_due(
    node: &iceoryx2::node::Node<Ipc>,
    specs: &[ChannelSpec],
    taps: &mut [Tapped],
    now: Instant,
) {
    for (s, t) in specs.iter().zip(taps.iter_mut()) {
        if t.tap.is_some() || now < t.next_try {
            continue;
        }
        match s.kind.subscribe(node, &s.topic) {
            Ok(tap) => {
                t.tap = Some(tap);
                tracing::debug!(topic = %s.topic, "subscribed");
            }
            Err(e) => {
                t.next_try = now + RETRY_INTERVAL;
                tracing::warn!("{e}; retrying every {RETRY_INTERVAL:?}");
            }
        }
    }
}

/// Takes up to `max` pending samples of every channel into the queue. Returns the number taken
/// and false when the writer has gone (the queue is closed).
fn poll_all(
    taps: &mut [Tapped],
    specs: &[ChannelSpec],
    tx: &SyncSender<Item>,
    max: usize,
) -> (usize, bool) {
    let mut total = 0;
    let mut ok = true;
    for (channel, (t, s)) in taps.iter_mut().zip(specs).enumerate() {
        let Some(tap) = t.tap.as_mut() else { continue };
        let (last, received, lost, publishers) =
            (&mut t.last, &mut t.received, &mut t.lost, &mut t.publishers);
        let r = tap.poll(max, &mut |msg| {
            let h = *msg.header();
            match *last {
                Some((src, epoch, seq)) if src == h.source && epoch == h.epoch => {
                    if h.seq > seq + 1 {
                        *lost += h.seq - seq - 1;
                    }
                }
                _ => {
                    *publishers += 1;
                    tracing::info!(
                        topic = %s.topic,
                        source = Source::from_raw(h.source).map_or("?", |s| s.name()),
                        epoch = h.epoch,
                        seq = h.seq,
                        "new publisher"
                    );
                }
            }
            *last = Some((h.source, h.epoch, h.seq));
            *received += 1;
            if ok && tx.send(Item { channel, msg }).is_err() {
                ok = false;
            }
        });
        match r {
            Ok(n) => total += n,
            Err(e) => tracing::debug!(topic = %s.topic, "receive: {e}"),
        }
    }
    (total, ok)
}

/// `husky record` as a subcommand: exit 0 after a clean stop.
pub fn main(a: &RecordArgs) -> std::process::ExitCode {
    match record(a) {
        Ok(r) => {
            crate::errln!(
                "husky record: {} messages on {} channels, {:.2} MB MCAP, {} lost",
                r.written,
                r.channels.iter().filter(|c| c.received > 0).count(),
                r.mcap_bytes as f64 / 1e6,
                r.lost()
            );
            for c in r.channels.iter().filter(|c| c.lost > 0) {
                crate::errln!("husky record: {}: {} samples lost", c.topic, c.lost);
            }
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            crate::errln!("husky record: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_stamp_of_known_times() {
        assert_eq!(utc_stamp(0), "19700101T000000Z");
        // 2000-02-29 12:34:56 UTC (a leap day of a century leap year).
        assert_eq!(utc_stamp(951_827_696), "20000229T123456Z");
    }

    #[test]
    fn every_channel_has_a_typed_schema_named_for_its_iceoryx2_type() {
        for s in channels() {
            let schema = s.kind.json_schema();
            assert_eq!(schema["type"], "object", "{}", s.topic);
            assert_eq!(
                schema["properties"]["header"]["properties"]["seq"]["type"],
                "integer"
            );
            assert!(
                s.kind.type_name().starts_with("husky."),
                "{}",
                s.kind.type_name()
            );
        }
        let bs = Kind::BodyState.json_schema();
        assert_eq!(bs["properties"]["position"]["type"], "array");
        assert_eq!(bs["properties"]["position"]["maxItems"], 3);
        assert_eq!(bs["properties"]["position"]["items"]["type"], "number");
        let st = Kind::NodeStatus.json_schema();
        assert_eq!(st["properties"]["node"]["type"], "string");
        assert_eq!(Kind::BodyState.type_name(), "husky.BodyState.v1");
        let plant = channels()
            .into_iter()
            .find(|c| c.topic == "husky/status/plant-sim")
            .expect("plant-sim status channel");
        assert_eq!(plant.csv_name, "status_plant-sim");
        assert_eq!(plant.kind, Kind::NodeStatus);
    }

    #[test]
    fn csv_columns_and_values_line_up_and_round_trip() {
        let mut m = BodyState::zeroed();
        m.header.seq = 42;
        m.position = [0.1, -1e-300, std::f64::consts::PI];
        let v = serde_json::to_value(m).unwrap();
        let names = column_names(&v);
        let mut row = String::new();
        write_csv_values(&v, &mut row);
        let cells: Vec<&str> = row.split(',').collect();
        assert_eq!(names.len(), cells.len());
        let at = |n: &str| cells[names.iter().position(|x| x == n).unwrap()];
        assert_eq!(at("header.seq"), "42");
        for (i, x) in m.position.iter().enumerate() {
            assert_eq!(at(&format!("position.{i}")).parse::<f64>().unwrap(), *x);
        }
    }

    #[test]
    fn csv_quotes_text_with_separators() {
        let v = serde_json::json!({"a": "x,\"y\"", "b": 1});
        let mut row = String::new();
        write_csv_values(&v, &mut row);
        assert_eq!(row, "\"x,\"\"y\"\"\",1");
    }
}
