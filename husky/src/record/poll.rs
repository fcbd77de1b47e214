//! The polling side: the subscribers, the loss count per publisher, the log time of every
//! sample, and the [`RecordProgress`] a lockstep plant waits on.

use std::collections::BTreeMap;
use std::sync::mpsc::SyncSender;
use std::time::Instant;

use ipc_types::{Ipc, Message, Pub, RecordProgress, Source, Sub};

use super::{AnyMsg, ChannelSpec, Kind, RETRY_INTERVAL};

/// Receives every pending sample of one channel, type-erased.
pub(crate) trait Tap {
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

/// How the recorder sets the MCAP log time: one time base for every channel of the file (and
/// the live view), Unix time in ns, so that Foxglove shows the date of the run.
///
/// - Real time: every stamp is `CLOCK_MONOTONIC`; log time = stamp + (`CLOCK_REALTIME` -
///   `CLOCK_MONOTONIC`, measured once at the start, so it never jumps with NTP).
/// - Lockstep (`--lockstep`): the plant's and the controller's channels (and the operator's,
///   which `husky run` stamps on the plant's clock) are stamped in simulated time from 0; the
///   processes' own channels (NodeStatus, SafetyCommand) in `CLOCK_MONOTONIC`. The file's
///   base is the simulated clock, its 0 placed at the Unix time of the recorder's start: a
///   simulated-time stamp s logs at start + s, a `CLOCK_MONOTONIC` sample at start + the newest
///   simulated stamp received before it (where the simulation was when it arrived).
///
/// The publish time is always the header's `stamp_ns` as it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TimeBase {
    /// `CLOCK_REALTIME` - `CLOCK_MONOTONIC` at the start, ns.
    pub monotonic_to_unix_ns: i128,
    /// Lockstep: the Unix time of simulated time 0, ns.
    pub lockstep_zero_unix_ns: Option<u64>,
}

impl TimeBase {
    /// The time base now, in real time or lockstep.
    pub fn now(lockstep: bool) -> Self {
        let mono = husky_runtime::monotonic_ns();
        let unix = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        Self {
            monotonic_to_unix_ns: i128::from(unix) - i128::from(mono),
            lockstep_zero_unix_ns: lockstep.then_some(unix),
        }
    }
    /// The log time of a sample of `kind` stamped `stamp_ns`; `sim_now_ns` is the newest
    /// simulated-time stamp received so far (lockstep only).
    pub fn log_time(&self, kind: Kind, stamp_ns: u64, sim_now_ns: u64) -> u64 {
        match self.lockstep_zero_unix_ns {
            None => (i128::from(stamp_ns) + self.monotonic_to_unix_ns).max(0) as u64,
            Some(zero) if kind.on_plant_clock() => zero.saturating_add(stamp_ns),
            Some(zero) => zero.saturating_add(sim_now_ns),
        }
    }
}

impl Kind {
    /// True for the channels stamped on the plant's clock (simulated time in lockstep); the
    /// processes' own (status, safety, log lines) are stamped `CLOCK_MONOTONIC` always.
    pub fn on_plant_clock(self) -> bool {
        !matches!(
            self,
            Kind::NodeStatus | Kind::SafetyCommand | Kind::LogRecord
        )
    }
}

/// Per-channel bookkeeping on the polling side.
pub(crate) struct Tapped {
    pub tap: Option<Box<dyn Tap>>,
    pub next_try: Instant,
    /// Newest seq per publisher `(source, epoch)` (the safety channel has several at once).
    pub last: BTreeMap<(u32, u64), u64>,
    pub received: u64,
    pub lost: u64,
}

impl Tapped {
    pub fn new(now: Instant) -> Self {
        Self {
            tap: None,
            next_try: now,
            last: BTreeMap::new(),
            received: 0,
            lost: 0,
        }
    }
}

/// One sample on its way to the writer.
#[derive(Debug)]
pub(crate) struct Item {
    pub channel: usize,
    pub log_time: u64,
    pub msg: AnyMsg,
}

/// Opens the channels that are not open and due for a try.
pub(crate) fn open_due(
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

/// The polling side's state between passes.
pub(crate) struct Poller {
    pub time: TimeBase,
    /// Newest simulated-time stamp received (lockstep).
    pub sim_now_ns: u64,
    /// `(epoch, seq)` of the newest JointState taken.
    pub joint_state: Option<(u64, u64)>,
    progress_pub: Option<Pub<RecordProgress>>,
    progress_seq: u64,
    progress_epoch: u64,
    published: Option<(u64, u64)>,
}

impl Poller {
    pub fn new(node: &iceoryx2::node::Node<Ipc>, time: TimeBase, epoch: u64) -> Self {
        let progress_pub = ipc_types::record_progress(node)
            .and_then(|c| ipc_types::publisher(&c))
            .map_err(|e| {
                tracing::warn!("{e}: a lockstep plant will not wait for this recorder");
            })
            .ok();
        Self {
            time,
            sim_now_ns: 0,
            joint_state: None,
            progress_pub,
            progress_seq: 0,
            progress_epoch: epoch,
            published: None,
        }
    }

    /// Takes up to `max` pending samples of every channel into the queue, then publishes the
    /// progress. Returns the number taken and false when the writer has gone (the queue is
    /// closed).
    pub fn poll_all(
        &mut self,
        taps: &mut [Tapped],
        specs: &[ChannelSpec],
        tx: &SyncSender<Item>,
        max: usize,
    ) -> (usize, bool) {
        let mut total = 0;
        let mut ok = true;
        let time = self.time;
        for (channel, (t, s)) in taps.iter_mut().zip(specs).enumerate() {
            let Some(tap) = t.tap.as_mut() else { continue };
            let (last, received, lost) = (&mut t.last, &mut t.received, &mut t.lost);
            let sim_now = &mut self.sim_now_ns;
            let js = &mut self.joint_state;
            let r = tap.poll(max, &mut |msg| {
                let h = *msg.header();
                match last.insert((h.source, h.epoch), h.seq) {
                    Some(seq) if h.seq > seq + 1 => *lost += h.seq - seq - 1,
                    Some(_) => {}
                    None => tracing::info!(
                        topic = %s.topic,
                        source = Source::from_raw(h.source).map_or("?", |s| s.name()),
                        epoch = h.epoch,
                        seq = h.seq,
                        "new publisher"
                    ),
                }
                *received += 1;
                if s.kind.on_plant_clock() {
                    *sim_now = (*sim_now).max(h.stamp_ns);
                }
                if s.kind == Kind::JointState {
                    *js = Some((h.epoch, h.seq));
                }
                let log_time = time.log_time(s.kind, h.stamp_ns, *sim_now);
                if ok
                    && tx
                        .send(Item {
                            channel,
                            log_time,
                            msg,
                        })
                        .is_err()
                {
                    ok = false;
                }
            });
            match r {
                Ok(n) => total += n,
                Err(e) => tracing::debug!(topic = %s.topic, "receive: {e}"),
            }
        }
        self.publish_progress();
        (total, ok)
    }

    fn publish_progress(&mut self) {
        let (Some(p), Some((epoch, seq))) = (&self.progress_pub, self.joint_state) else {
            return;
        };
        if self.published == Some((epoch, seq)) {
            return;
        }
        let mut m = RecordProgress::zeroed();
        m.header = ipc_types::Header::new(
            Source::Software,
            self.progress_epoch,
            self.progress_seq,
            husky_runtime::monotonic_ns(),
        );
        m.joint_state_epoch = epoch;
        m.joint_state_seq = seq;
        if ipc_types::send(p, &m).is_ok() {
            self.progress_seq += 1;
            self.published = Some((epoch, seq));
        }
    }
}

/// Publishers seen on a channel.
pub(crate) fn publishers(t: &Tapped) -> u64 {
    t.last.len() as u64
}
