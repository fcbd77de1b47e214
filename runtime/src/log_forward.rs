//! Every log line of a node onto the log channel `husky/log` ([`ipc_types::LogRecord`]), where
//! the recorder takes it (docs/recording.md, "Log lines").
//!
//! - [`IpcLogLayer`], installed by [`crate::init_tracing`] beside the terminal or journal
//!   layer, after the same level filter, turns each event into a fixed-size `LogRecord` (level,
//!   target, file, line, `CLOCK_MONOTONIC` stamp, the message and the event's other fields as
//!   ` name=value`, cut at [`ipc_types::LOG_MESSAGE_BYTES`]) and puts it into a bounded queue
//!   of [`LOG_QUEUE_DEPTH`] records with `try_send`: the emitting thread never blocks and never
//!   waits for iceoryx2; a full queue drops the line and counts it.
//! - The queue is drained by the forwarder thread [`NodeShell::start`](crate::NodeShell::start)
//!   starts ([`LogForwarder`]): iceoryx2 ports belong to one thread, so it has its own iceoryx2
//!   node (`<name>-log`) and publisher, fills in the node name, source, epoch and seq, and
//!   carries the count of dropped lines in every record's `dropped`. Lines logged before the
//!   shell started wait in the queue (up to its depth), so the start-up lines are sent too.
//!   The forwarder is stopped and joined when the shell is dropped, after sending what is
//!   queued.
//!
//! A process that is not a node (the CLI) installs the layer too; nothing drains its queue, so
//! its lines stop at the depth and are only counted.

use std::fmt::Write as _;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use iceoryx2::prelude::*;
use ipc_types::{Header, Ipc, LogLevel, LogRecord, Message, Source};
use tracing::field::{Field, Visit};
use tracing::{Event, Level, Subscriber};
use tracing_subscriber::layer::{Context, Layer};

use crate::{HelperThread, RuntimeError, iceoryx_config, monotonic_ns};

/// Log records a process holds before its forwarder sends them (about 190 KB).
pub const LOG_QUEUE_DEPTH: usize = 256;
/// How long the forwarder waits for a record before it looks at its stop flag.
const POLL: Duration = Duration::from_millis(50);

struct Queue {
    tx: SyncSender<LogRecord>,
    rx: Mutex<Option<Receiver<LogRecord>>>,
    dropped: AtomicU64,
}

static QUEUE: OnceLock<Queue> = OnceLock::new();

fn queue() -> &'static Queue {
    QUEUE.get_or_init(|| {
        let (tx, rx) = std::sync::mpsc::sync_channel(LOG_QUEUE_DEPTH);
        Queue {
            tx,
            rx: Mutex::new(Some(rx)),
            dropped: AtomicU64::new(0),
        }
    })
}

/// Lines this process dropped because its log queue was full.
pub fn dropped_log_lines() -> u64 {
    QUEUE.get().map_or(0, |q| q.dropped.load(Ordering::Relaxed))
}

/// The tracing layer that queues every event for the log channel (module docs).
#[derive(Debug, Clone, Copy, Default)]
pub struct IpcLogLayer;

impl IpcLogLayer {
    /// The layer; its queue exists from here on.
    pub fn new() -> Self {
        queue();
        Self
    }
}

/// The [`LogLevel`] of a tracing level.
pub fn log_level(level: &Level) -> LogLevel {
    match *level {
        Level::TRACE => LogLevel::Trace,
        Level::DEBUG => LogLevel::Debug,
        Level::INFO => LogLevel::Info,
        Level::WARN => LogLevel::Warn,
        _ => LogLevel::Error,
    }
}

impl<S: Subscriber> Layer<S> for IpcLogLayer {
    fn on_event(&self, event: &Event<'_>, _ctx: Context<'_, S>) {
        let q = queue();
        let r = record_of(event, monotonic_ns());
        if let Err(TrySendError::Full(_)) = q.tx.try_send(r) {
            q.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// The record of `event` at `stamp_ns` (without node, source, epoch, seq: the forwarder's).
pub fn record_of(event: &Event<'_>, stamp_ns: u64) -> LogRecord {
    let meta = event.metadata();
    let mut r = LogRecord::zeroed();
    r.header.stamp_ns = stamp_ns;
    r.level = log_level(meta.level()).raw();
    r.line = meta.line().unwrap_or(0);
    r.set_target(meta.target());
    r.set_file(meta.file().unwrap_or(""));
    let mut w = FixedText::new(&mut r.message);
    // The message first, then the other fields in order (two passes: a macro may record the
    // message after the fields).
    event.record(&mut Fields {
        out: &mut w,
        message: true,
    });
    event.record(&mut Fields {
        out: &mut w,
        message: false,
    });
    w.finish();
    r
}

/// Writes into a fixed byte field; what does not fit is cut at a character boundary and the
/// field then ends with `...`.
struct FixedText<'a> {
    buf: &'a mut [u8],
    len: usize,
    cut: bool,
}

impl<'a> FixedText<'a> {
    fn new(buf: &'a mut [u8]) -> Self {
        buf.fill(0);
        Self {
            buf,
            len: 0,
            cut: false,
        }
    }
    fn finish(&mut self) {
        if !self.cut {
            return;
        }
        let mut end = self.len.min(self.buf.len().saturating_sub(3));
        // Back to a character boundary (never inside a UTF-8 sequence).
        while end > 0 && self.buf[end] & 0xC0 == 0x80 {
            end -= 1;
        }
        self.buf[end..].fill(0);
        let dots = b"...";
        let n = dots.len().min(self.buf.len() - end);
        self.buf[end..end + n].copy_from_slice(&dots[..n]);
        self.len = end + n;
    }
}

impl std::fmt::Write for FixedText<'_> {
    fn write_str(&mut self, s: &str) -> std::fmt::Result {
        if self.cut {
            return Ok(());
        }
        let room = self.buf.len() - self.len;
        if s.len() <= room {
            self.buf[self.len..self.len + s.len()].copy_from_slice(s.as_bytes());
            self.len += s.len();
            return Ok(());
        }
        let mut n = room;
        while !s.is_char_boundary(n) {
            n -= 1;
        }
        self.buf[self.len..self.len + n].copy_from_slice(&s.as_bytes()[..n]);
        self.len += n;
        self.cut = true;
        Ok(())
    }
}

struct Fields<'a, 'b> {
    out: &'a mut FixedText<'b>,
    /// This pass writes the message (true) or the other fields (false).
    message: bool,
}

impl Fields<'_, '_> {
    fn sep(&mut self) {
        if self.out.len > 0 {
            let _ = self.out.write_str(" ");
        }
    }
}

impl Visit for Fields<'_, '_> {
    fn record_str(&mut self, field: &Field, value: &str) {
        match (field.name() == "message", self.message) {
            (true, true) => {
                let _ = self.out.write_str(value);
            }
            (false, false) => {
                self.sep();
                let _ = write!(self.out, "{}={value}", field.name());
            }
            _ => {}
        }
    }
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        match (field.name() == "message", self.message) {
            (true, true) => {
                let _ = write!(self.out, "{value:?}");
            }
            (false, false) => {
                self.sep();
                let _ = write!(self.out, "{}={value:?}", field.name());
            }
            _ => {}
        }
    }
}

/// The thread that sends the queued log records of this process on `husky/log` (module docs);
/// stopped and joined when dropped.
pub type LogForwarder = HelperThread;

/// Starts the forwarder of node `name` (`source`, `epoch`) under `config.ipc.prefix`. `None`
/// when the layer is not installed (no [`crate::init_tracing`]) or another shell of this
/// process forwards already.
pub(crate) fn start_forwarder(
    config: &husky_config::Config,
    name: &'static str,
    source: Source,
    epoch: u64,
) -> Result<Option<LogForwarder>, RuntimeError> {
    let Some(q) = QUEUE.get() else {
        return Ok(None);
    };
    let Some(rx) = q.rx.lock().ok().and_then(|mut r| r.take()) else {
        return Ok(None);
    };
    let iox = iceoryx_config(config)?;
    let stop = Arc::new(AtomicBool::new(false));
    let s = Arc::clone(&stop);
    let thread = format!("{name}-log");
    let handle = std::thread::Builder::new()
        .name(thread.clone())
        .spawn(move || {
            crate::use_normal_scheduling();
            let rx = forward(&iox, &thread, name, source, epoch, rx, &s);
            // Back for a later shell of this process (in-process tests start several).
            if let Ok(mut slot) = queue().rx.lock() {
                *slot = Some(rx);
            }
        })
        .map_err(|e| RuntimeError::Thread {
            name: format!("{name}-log"),
            reason: e.to_string(),
        })?;
    Ok(Some(HelperThread::from_parts(stop, handle)))
}

/// The forwarder's loop: its node and publisher, then every record until `stop` (and what is
/// queued then). Returns the receiver.
fn forward(
    iox: &iceoryx2::config::Config,
    node_name: &str,
    name: &str,
    source: Source,
    epoch: u64,
    rx: Receiver<LogRecord>,
    stop: &AtomicBool,
) -> Receiver<LogRecord> {
    let node = NodeName::new(node_name).ok().and_then(|n| {
        NodeBuilder::new()
            .name(&n)
            .config(iox)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .ok()
    });
    let Some(node) = node else {
        // Said on the terminal or the journal only: there is no log channel.
        eprintln!("{name}: cannot create the iceoryx2 node of the log forwarder");
        return rx;
    };
    let publisher = ipc_types::log_record(&node).and_then(|c| ipc_types::publisher(&c));
    let publisher = match publisher {
        Ok(p) => p,
        Err(e) => {
            eprintln!("{name}: no log channel: {e}");
            return rx;
        }
    };
    let mut seq = 0u64;
    let mut send = |mut r: LogRecord| {
        r.header = Header::new(source, epoch, seq, r.header.stamp_ns);
        r.set_node(name);
        r.dropped = dropped_log_lines();
        // A failed send (no room to loan) is a lost line: nobody waits for the recorder.
        if ipc_types::send(&publisher, &r).is_ok() {
            seq += 1;
        }
    };
    while !stop.load(Ordering::Relaxed) {
        match rx.recv_timeout(POLL) {
            Ok(r) => send(r),
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
    }
    while let Ok(r) = rx.try_recv() {
        send(r);
    }
    rx
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_long_message_is_cut_at_a_character_boundary_with_dots() {
        let mut buf = [0u8; 16];
        let mut w = FixedText::new(&mut buf);
        let _ = w.write_str("abcdefghijklmn");
        let _ = w.write_str("éééé");
        w.finish();
        let n = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
        let s = std::str::from_utf8(&buf[..n]).expect("UTF-8");
        assert_eq!(s, "abcdefghijklm...");

        let mut buf = [0u8; 8];
        let mut w = FixedText::new(&mut buf);
        let _ = w.write_str("aaaé€x");
        w.finish();
        let n = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
        let s = std::str::from_utf8(&buf[..n]).expect("UTF-8");
        assert_eq!(s, "aaaé...");
    }

    #[test]
    fn a_full_queue_drops_lines_and_every_node_status_counts_them() {
        use tracing_subscriber::layer::SubscriberExt;
        // No forwarder drains the queue here: 300 lines, 256 fit.
        let sub = tracing_subscriber::registry().with(IpcLogLayer::new());
        tracing::subscriber::with_default(sub, || {
            for i in 0..300 {
                tracing::warn!("line {i}");
            }
        });
        let dropped = (300 - LOG_QUEUE_DEPTH) as u64;
        assert_eq!(dropped_log_lines(), dropped);
        let mut counters = [ipc_types::Counter::default(); ipc_types::STATUS_COUNTERS];
        counters[0] = ipc_types::Counter::new("ticks", 5);
        crate::status::add_log_dropped(&mut counters);
        assert_eq!(counters[0].value, 5, "the node's own counter stays");
        assert_eq!(counters[1].name(), crate::status::LOG_DROPPED_COUNTER);
        assert_eq!(counters[1].value, dropped);
        // Again: the same slot, not a second one.
        crate::status::add_log_dropped(&mut counters);
        assert!(counters[2..].iter().all(|c| c.name[0] == 0));
        // A node that uses every slot keeps them all.
        let mut full = [ipc_types::Counter::new("x", 1); ipc_types::STATUS_COUNTERS];
        crate::status::add_log_dropped(&mut full);
        assert!(full.iter().all(|c| c.name() == "x"));
    }

    #[test]
    fn an_event_becomes_a_record_with_its_fields_after_the_message() {
        use tracing_subscriber::layer::SubscriberExt;
        struct Take(Arc<Mutex<Vec<LogRecord>>>);
        impl<S: Subscriber> Layer<S> for Take {
            fn on_event(&self, e: &Event<'_>, _c: Context<'_, S>) {
                self.0.lock().unwrap().push(record_of(e, 7));
            }
        }
        let got = Arc::new(Mutex::new(Vec::new()));
        let sub = tracing_subscriber::registry().with(Take(Arc::clone(&got)));
        tracing::subscriber::with_default(sub, || {
            tracing::warn!(epoch = 5, topic = "husky/x", "stale {} input", "joint");
        });
        let got = got.lock().unwrap();
        let r = &got[0];
        assert_eq!(r.message(), "stale joint input epoch=5 topic=husky/x");
        assert_eq!(r.level(), Some(LogLevel::Warn));
        assert_eq!(r.header.stamp_ns, 7);
        assert!(r.file().ends_with("log_forward.rs"), "{}", r.file());
        assert!(r.line > 0);
        assert_eq!(r.target(), "husky_runtime::log_forward::tests");
    }
}
