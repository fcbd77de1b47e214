//! `husky record`: every channel of the stack into an MCAP file (and CSV on request), and the
//! Foxglove WebSocket live view (`--live`). Never the real-time process: it only subscribes.
//!
//! The file contract (`husky plot` reads it; docs/recording.md has the whole of it):
//! - `DIR/recording.mcap`: one MCAP channel per iceoryx2 service, topic = the service name.
//!   Encoding `protobuf` (the default: [`proto`], schema = a `FileDescriptorSet`, schema name
//!   `husky.v1.<Type>`), `compact` (`--encoding compact`, the service's: the same with every
//!   number a rounded `float`, `husky.v1.compact.<Type>`, some channels limited in rate:
//!   [`compact`]) or `json` (`--encoding json`: `serde_json` of the ipc-types struct,
//!   schema encoding `jsonschema`, schema name = the iceoryx2 type name `husky.BodyState.v1`).
//!   Log time: one time base for the file ([`TimeBase`]); publish time = `header.stamp_ns`;
//!   sequence = `header.seq` (low 32 bits). zstd chunks; the summary section (index,
//!   statistics) is written on every clean stop. Metadata record `husky` names the encoding
//!   and the time base.
//! - `--csv`: `DIR/csv/<NAME>.csv` per channel (`status_<node>.csv` for status channels), a
//!   header row of flattened names (`header.seq`, `position.0`, `foot_force.3.2`), numbers in
//!   their shortest round-trip form.
//!
//! Threads: the main thread owns the iceoryx2 node and polls every subscriber (buffer
//! [`SUBSCRIBER_MAX_BUFFER`] = 0.5 s at 2 kHz) every [`POLL_INTERVAL`] at most; it sends owned
//! copies through a bounded queue ([`QUEUE_DEPTH`]) to the writer thread, which serializes and
//! writes. Memory is bounded whatever the run length: the queue, the MCAP chunk, the CSV buffers.
//! A sample lost to a subscriber overflow shows as a gap in `header.seq` of one publisher:
//! counted per channel, in the 1 Hz log line, in the NodeStatus counters and at exit.
//! After every pass it publishes [`ipc_types::RecordProgress`] (the newest JointState taken):
//! a lockstep plant waits on it, so a lockstep recording has every tick however loaded the
//! machine is.
//!
//! Channels: the fixed ones of ipc-types plus `husky/status/<node>` of every node `husky status`
//! knows. The recorder opens (or creates) each service at start, so a publisher that starts
//! later (or a new plant after a swap) connects to the recorder's subscriber; a service that
//! cannot be opened is retried every [`RETRY_INTERVAL`]. A new publisher shows as a new
//! `(source, epoch)` in the headers; each is logged.

pub mod compact;
mod csv;
pub mod disk;
pub mod enums;
mod kinds;
mod live;
pub mod parts;
mod poll;
pub mod proto;
pub mod viz;
pub mod wkt;
mod writer;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use ipc_types::{Counter, Health, SUBSCRIBER_MAX_BUFFER, Source};

use crate::procs::Common;

pub(crate) use csv::CsvSet;
pub use csv::{column_names, write_csv_values};
pub use kinds::{AnyMsg, ChannelSpec, Kind, NULLABLE, channels, schema_of};
pub(crate) use live::{Live, start_live};
pub use poll::TimeBase;
pub(crate) use poll::{Item, Poller, Tap, Tapped, open_due};
pub use writer::METADATA_NAME;
pub(crate) use writer::{VizSink, WriterProgress, open_mcap, writer_thread};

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
/// A compact recording's chunk (uncompressed bytes: about 3 s of the stack at 2 kHz; 8 % smaller
/// files than 1 MiB chunks, measured in docs/recording.md "Compact").
pub const COMPACT_CHUNK_SIZE: u64 = 4 * 1024 * 1024;
/// A compact recording's zstd level (the default, 3, for the others): 11 % smaller than 3, at
/// 35 MB/s of one core here against the recording's 1.4 MB/s (docs/recording.md "Compact").
pub const COMPACT_ZSTD_LEVEL: u32 = 9;
/// The line `husky record` prints on stderr once every subscription is set up.
pub const READY_LINE: &str = "husky record: ready";
/// The line `husky record --live` prints on stderr with the address it serves.
pub const LIVE_LINE: &str = "husky record: live view on ws://";

/// The message encoding of a recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Encoding {
    /// protobuf with a FileDescriptorSet schema per channel (lossless; Foxglove, PlotJuggler).
    #[default]
    Protobuf,
    /// JSON with a JSON schema per channel (readable as text; about 4 times the size).
    Json,
    /// protobuf with every number a `float` rounded to what the robot measures, the channels
    /// of `record.compact_channel_hz` at most at their rate, no message index (the service's:
    /// a day on the Jetson; docs/recording.md "Compact").
    Compact,
}

impl Encoding {
    /// The MCAP message encoding.
    pub fn message_encoding(self) -> &'static str {
        match self {
            Self::Protobuf | Self::Compact => "protobuf",
            Self::Json => "json",
        }
    }
    /// The name of the encoding (`--encoding`, the `husky` metadata's `encoding`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Protobuf => "protobuf",
            Self::Json => "json",
            Self::Compact => "compact",
        }
    }
    /// The MCAP schema encoding.
    pub fn schema_encoding(self) -> &'static str {
        match self {
            Self::Protobuf | Self::Compact => "protobuf",
            Self::Json => "jsonschema",
        }
    }
    /// The schema name of a channel of `kind` (the log channel's is `foxglove.Log` in both).
    pub fn schema_name(self, kind: Kind) -> String {
        match self {
            Self::Protobuf => kind.proto_name(),
            Self::Compact => kind.compact_name(),
            Self::Json if kind == Kind::LogRecord => wkt::LOG_SCHEMA.to_string(),
            Self::Json => kind.type_name().to_string(),
        }
    }
    /// The schema data of a channel of `kind`.
    pub fn schema_data(self, kind: Kind) -> Vec<u8> {
        match self {
            Self::Protobuf => kind.proto_schema(),
            Self::Compact => kind.compact_schema(),
            Self::Json => serde_json::to_vec(&kind.json_schema()).unwrap_or_default(),
        }
    }
    /// Appends the message data of `msg`, logged at `log_time`, to `buf` (a log line is a
    /// `foxglove.Log` stamped with its log time).
    pub fn write(self, msg: &AnyMsg, log_time: u64, buf: &mut Vec<u8>) -> anyhow::Result<()> {
        match (self, msg) {
            (Self::Protobuf | Self::Compact, AnyMsg::LogRecord(r)) => {
                wkt::write_log_proto(r, log_time, buf)?
            }
            (Self::Json, AnyMsg::LogRecord(r)) => wkt::write_log_json(r, log_time, buf)?,
            (Self::Protobuf, _) => msg.write_proto(buf)?,
            (Self::Compact, _) => msg.write_compact(buf)?,
            (Self::Json, _) => msg.write_json(buf)?,
        }
        Ok(())
    }
}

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
    /// Message encoding of every channel.
    #[arg(long, value_enum, default_value_t = Encoding::Protobuf)]
    pub encoding: Encoding,
    /// The stack runs in lockstep (`husky run --lockstep` passes it): the plant's and the
    /// controller's stamps are simulated time, which becomes the file's time base.
    #[arg(long)]
    pub lockstep: bool,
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
    /// Publishers seen (distinct `(source, epoch)`: 2 after one swap).
    pub publishers: u64,
}

/// Counts of a whole recording.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct RecordReport {
    /// Per channel.
    pub channels: Vec<ChannelCount>,
    /// Messages written to the MCAP file.
    pub written: u64,
    /// Messages a compact recording kept out of the file (`record.compact_channel_hz`).
    pub decimated: u64,
    /// The channels limited in the file, `"topic=Hz"` (a compact recording's).
    pub limited: Vec<String>,
    /// Size of the MCAP file, bytes.
    pub mcap_bytes: u64,
    /// Older runs removed for `record.quota_gb`.
    pub runs_removed: u64,
    /// Why the disk guard stopped the recording early (free space, quota), if it did.
    pub disk_stop: Option<String>,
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

/// `<runs_dir>/<UTC time>` (`runs/20261213T021500Z`), with `-2`, `-3`, ... if it already
/// exists (`record.runs_dir`).
pub fn default_run_dir(runs_dir: &str) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let base = PathBuf::from(runs_dir).join(utc_stamp(secs));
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
    let out = make_run_dir(a, &config.record)?;
    let mut guard = disk::DiskGuard::new(&out, &config.record, Instant::now());
    let specs = channels();
    let mcap_path = out.join(MCAP_FILE);
    let time = TimeBase::now(a.lockstep);
    let sinks = Sinks::open(a, &config, &out, &specs, &time)?;

    // The node lifecycle without a periodic loop: no statistics, normal scheduling; the
    // watchdog watches the poll loop's iterations.
    let mut shell = husky_runtime::NodeShell::start(
        &config,
        husky_runtime::NodeSpec {
            name: NODE_NAME,
            source: Source::Software,
            period: None,
            realtime: None,
        },
    )?;
    let iterations = Arc::new(AtomicU64::new(0));
    let i = Arc::clone(&iterations);
    shell.watch_progress(move || i.load(Ordering::Relaxed));
    let epoch = shell.epoch();
    let now = Instant::now();
    let mut taps: Vec<Tapped> = specs.iter().map(|_| Tapped::new(now)).collect();
    open_due(shell.node(), &specs, &mut taps, now);
    let mut poller = Poller::new(shell.node(), time, epoch);

    let progress = Arc::new(WriterProgress::default());
    let (tx, rx) = std::sync::mpsc::sync_channel::<Item>(QUEUE_DEPTH);
    let writer = sinks.spawn_writer(rx, Arc::clone(&progress), a.encoding)?;

    announce(a, &taps, &mcap_path, &guard, &config.record);
    shell.ready("recording")?;
    let started = Instant::now();
    let mut next_progress = started + PROGRESS_INTERVAL;
    let mut last_written = 0u64;
    let mut sent_ok = true;
    let mut disk_stop: Option<String> = None;
    while sent_ok && !shell.stop_requested() && duration.is_none_or(|d| started.elapsed() < d) {
        iterations.fetch_add(1, Ordering::Relaxed);
        let (n, ok) = poller.poll_all(&mut taps, &specs, &tx, SUBSCRIBER_MAX_BUFFER);
        sent_ok = ok;
        let now = Instant::now();
        if let disk::Verdict::Stop(why) = guard.check(now) {
            tracing::error!("recording {why}; the file is finished and stays readable");
            disk_stop = Some(why);
            break;
        }
        open_due(shell.node(), &specs, &mut taps, now);
        let lost = publish_status(&mut shell, &taps, &progress, guard.removed);
        if now >= next_progress {
            next_progress += PROGRESS_INTERVAL;
            last_written = log_progress(&progress, last_written, lost);
        }
        if n == 0 {
            std::thread::sleep(POLL_INTERVAL);
        }
    }
    // What was pending at the stop: at most one full buffer per channel (a publisher that goes on
    // publishing must not keep the recorder from stopping).
    if sent_ok {
        poller.poll_all(&mut taps, &specs, &tx, SUBSCRIBER_MAX_BUFFER);
    }
    let counters = counters(&taps, &progress, guard.removed);
    drop(tx);
    let mcap_bytes = match writer.join() {
        Ok(r) => r?,
        Err(_) => bail!("the writer thread panicked"),
    };
    if let Some(why) = &disk_stop {
        // The file is finished. Stay, saying why, until told to go (or --duration): a recorder
        // that exited would be restarted into a new run on the same full disk.
        for t in &mut taps {
            t.tap = None;
        }
        let until = duration.map(|d| started + d);
        stay_after_disk_stop(&mut shell, why, &counters, until, &iterations);
    }
    shell.stopping(0, &counters);
    Ok(RecordReport {
        channels: specs
            .iter()
            .zip(&taps)
            .map(|(s, t)| ChannelCount {
                topic: s.topic.clone(),
                received: t.received,
                lost: t.lost,
                publishers: poll::publishers(t),
            })
            .collect(),
        written: progress.written.load(Ordering::Relaxed),
        decimated: progress.decimated.load(Ordering::Relaxed),
        limited: limited_channels(&specs, a.encoding, &config.record)?,
        mcap_bytes,
        runs_removed: guard.removed,
        disk_stop,
    })
}

/// NodeStatus when due: the counters, Fault on a write error, Warning on a loss. Returns the
/// samples lost so far.
fn publish_status(
    shell: &mut husky_runtime::NodeShell,
    taps: &[Tapped],
    progress: &WriterProgress,
    runs_removed: u64,
) -> u64 {
    let counters = counters(taps, progress, runs_removed);
    let lost: u64 = taps.iter().map(|t| t.lost).sum();
    let health = if progress.errors.load(Ordering::Relaxed) > 0 {
        Health::Fault
    } else if lost > 0 {
        Health::Warning
    } else {
        Health::Ok
    };
    shell.status().publish_if_due(
        husky_runtime::monotonic_ns(),
        &husky_runtime::StatusUpdate {
            health,
            mode: 0,
            detail: "",
            counters: &counters,
        },
    );
    lost
}

/// What is recorded where (the log, and the ready line `husky run` and the tests wait for).
fn announce(
    a: &RecordArgs,
    taps: &[Tapped],
    mcap_path: &std::path::Path,
    guard: &disk::DiskGuard,
    limits: &husky_config::Record,
) {
    let open = taps.iter().filter(|t| t.tap.is_some()).count();
    tracing::info!(
        "recording {open} of {} channels into {} ({}{}{})",
        taps.len(),
        mcap_path.display(),
        a.encoding.name(),
        if a.lockstep { ", lockstep" } else { "" },
        if a.csv { ", and CSV" } else { "" }
    );
    crate::errln!("{READY_LINE}: {} -> {}", taps.len(), mcap_path.display());
    if !guard.has_quota() {
        let dir = mcap_path.parent().unwrap_or(mcap_path);
        tracing::info!(
            "no quota covers {} (record.quota_gb covers the runs in record.runs_dir = {:?})",
            dir.display(),
            limits.runs_dir
        );
    }
}

/// The run folder, made; refused (not even made) on a disk that is already full.
fn make_run_dir(a: &RecordArgs, limits: &husky_config::Record) -> anyhow::Result<PathBuf> {
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| default_run_dir(&limits.runs_dir));
    if let Some(why) = disk::refuse_start(&out, limits) {
        bail!("not recording into {}: {why}", out.display());
    }
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    Ok(out)
}

/// Where the writer thread writes: the MCAP parts, the CSV set, the live view.
struct Sinks {
    parts: parts::McapParts,
    csv: Option<CsvSet>,
    live: Option<Live>,
}

impl Sinks {
    fn open(
        a: &RecordArgs,
        config: &husky_config::Config,
        out: &std::path::Path,
        specs: &[ChannelSpec],
        time: &TimeBase,
    ) -> anyhow::Result<Self> {
        let parts = parts::McapParts::open(out, specs, a.encoding, time, config)?;
        let csv = if a.csv {
            let dir = out.join(CSV_DIR);
            std::fs::create_dir_all(&dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
            Some(CsvSet::new(dir, specs))
        } else {
            None
        };
        let live = match &a.live {
            Some(addr) => {
                let l = start_live(addr, specs, a.encoding, config)?;
                let host = addr.rsplit_once(':').map_or("127.0.0.1", |(h, _)| h);
                crate::errln!("{LIVE_LINE}{host}:{}", l.port());
                Some(l)
            }
            None => None,
        };
        Ok(Self { parts, csv, live })
    }

    /// The writer thread over these sinks, fed by `rx`; it returns the bytes of the MCAP parts.
    fn spawn_writer(
        self,
        rx: std::sync::mpsc::Receiver<Item>,
        progress: Arc<WriterProgress>,
        encoding: Encoding,
    ) -> anyhow::Result<std::thread::JoinHandle<anyhow::Result<u64>>> {
        let Self { parts, csv, live } = self;
        std::thread::Builder::new()
            .name("record-writer".into())
            .spawn(move || writer_thread(rx, parts, encoding, csv, live, progress))
            .context("cannot start the writer thread")
    }
}

/// The once-a-PROGRESS_INTERVAL log line; returns the messages written so far.
fn log_progress(progress: &WriterProgress, last_written: u64, lost: u64) -> u64 {
    let written = progress.written.load(Ordering::Relaxed);
    tracing::info!(
        "recording: {} msg/s, {} messages, {:.1} MB before compression, lost {lost}",
        written - last_written,
        written,
        progress.data_bytes.load(Ordering::Relaxed) as f64 / 1e6
    );
    written
}

/// After the disk guard stopped the recording: NodeStatus Fault with the reason until a stop
/// request or `until`.
fn stay_after_disk_stop(
    shell: &mut husky_runtime::NodeShell,
    why: &str,
    counters: &[Counter],
    until: Option<Instant>,
    iterations: &AtomicU64,
) {
    while !shell.stop_requested() && until.is_none_or(|u| Instant::now() < u) {
        iterations.fetch_add(1, Ordering::Relaxed);
        shell.status().publish_if_due(
            husky_runtime::monotonic_ns(),
            &husky_runtime::StatusUpdate {
                health: Health::Fault,
                mode: 0,
                detail: why,
                counters,
            },
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The channels a recording of `encoding` with `[record]` = `r` limits in the file,
/// `"topic=Hz"` (a compact recording's `record.compact_channel_hz`; none otherwise).
pub fn decimated_channels(
    encoding: Encoding,
    r: &husky_config::Record,
) -> anyhow::Result<Vec<String>> {
    limited_channels(&channels(), encoding, r)
}

/// The channels a recording of `encoding` limits in the file, `"topic=Hz"`.
fn limited_channels(
    specs: &[ChannelSpec],
    encoding: Encoding,
    r: &husky_config::Record,
) -> anyhow::Result<Vec<String>> {
    let intervals = parts::file_intervals(specs, encoding, r)?;
    Ok(parts::limit_entries(specs, &intervals))
}

fn counters(taps: &[Tapped], progress: &WriterProgress, runs_removed: u64) -> [Counter; 7] {
    let sum = |f: fn(&Tapped) -> u64| taps.iter().map(f).sum::<u64>();
    [
        Counter::new("runs_removed", runs_removed),
        Counter::new("received", sum(|t| t.received)),
        Counter::new("lost", sum(|t| t.lost)),
        Counter::new("written", progress.written.load(Ordering::Relaxed)),
        Counter::new("decimated", progress.decimated.load(Ordering::Relaxed)),
        Counter::new("write_errors", progress.errors.load(Ordering::Relaxed)),
        Counter::new(
            "channels_open",
            taps.iter().filter(|t| t.tap.is_some()).count() as u64,
        ),
    ]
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
            if !r.limited.is_empty() {
                crate::errln!(
                    "husky record: compact: {} messages kept out of the file, at most {} \
                     (record.compact_channel_hz)",
                    r.decimated,
                    r.limited.join(", ")
                );
            }
            for c in r.channels.iter().filter(|c| c.lost > 0) {
                crate::errln!("husky record: {}: {} samples lost", c.topic, c.lost);
            }
            if r.runs_removed > 0 {
                crate::errln!(
                    "husky record: {} older run(s) removed for record.quota_gb",
                    r.runs_removed
                );
            }
            if let Some(why) = &r.disk_stop {
                crate::errln!("husky record: the recording {why}");
                return std::process::ExitCode::FAILURE;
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
    use ipc_types::{BodyState, Message};

    #[test]
    fn erg_margin_schema_admits_the_null_that_stands_for_infinity() {
        let s = Kind::ControllerTelemetry.json_schema();
        assert_eq!(
            s["properties"]["erg_margin"]["type"],
            serde_json::json!(["number", "null"])
        );
        let mut t = ipc_types::ControllerTelemetry::zeroed();
        t.erg_margin = f64::INFINITY;
        assert!(serde_json::to_value(t).unwrap()["erg_margin"].is_null());
        // Every other double is a plain number.
        assert_eq!(s["properties"]["erg_delta"]["type"], "number");
    }

    #[test]
    fn every_kind_has_a_protobuf_schema_named_in_the_husky_v1_package() {
        for s in channels() {
            assert!(!s.kind.proto_schema().is_empty());
            if s.kind == Kind::LogRecord {
                assert_eq!(s.kind.proto_name(), "foxglove.Log");
                continue;
            }
            assert!(s.kind.proto_name().starts_with("husky.v1."), "{}", s.topic);
        }
    }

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
            if s.kind == Kind::LogRecord {
                assert_eq!(schema["title"], "foxglove.Log");
                continue;
            }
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
