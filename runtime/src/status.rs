//! `NodeStatus` on `husky/status/<node>` at `ipc.status_rate_hz`, from the loop statistics plus
//! the node's own health, mode, detail line and counters. Every process has one.
//!
//! [`StatusPublisher::publish_if_due`] is meant to be called every tick: it compares the time with
//! the next due time and, when due, fills the message on the stack and copies it into shared
//! memory. No allocation, no lock, no log; a failed send is counted, not reported.
//!
//! After the node's own counters, in the first free slot, every NodeStatus carries
//! [`LOG_DROPPED_COUNTER`]: the process's log lines its log queue had no room for
//! ([`crate::log_forward`]; one atomic load).

use iceoryx2::port::SendError;
use iceoryx2::prelude::*;
use ipc_types::{Counter, Header, Health, Ipc, Message, NodeStatus, Pub, Source};

use crate::{LoopSnapshot, RuntimeError, StatsReader};

/// The counter of log lines the process dropped (its log queue was full), in every NodeStatus
/// that has a free slot after the node's own counters.
pub const LOG_DROPPED_COUNTER: &str = "log_dropped";

/// Puts [`LOG_DROPPED_COUNTER`] into `counters`: its slot if it has one, else the first free one
/// (none free: left out).
pub fn add_log_dropped(counters: &mut [Counter]) {
    let c = Counter::new(LOG_DROPPED_COUNTER, crate::log_forward::dropped_log_lines());
    let slot = match counters
        .iter()
        .position(|x| x.name() == LOG_DROPPED_COUNTER)
    {
        Some(i) => Some(i),
        None => counters.iter().position(|x| x.name[0] == 0),
    };
    if let Some(i) = slot {
        counters[i] = c;
    }
}

/// What the node says about itself in one status message.
#[derive(Debug, Clone, Copy)]
pub struct StatusUpdate<'a> {
    /// Health.
    pub health: Health,
    /// Node-specific mode (the controller's raw `ControllerMode`; 0 elsewhere).
    pub mode: u32,
    /// One line: the current fault, or empty (truncated to 96 bytes).
    pub detail: &'a str,
    /// Node-specific counters; the first [`ipc_types::STATUS_COUNTERS`] are sent.
    pub counters: &'a [Counter],
}

/// A new epoch for a publishing process (docs/architecture.md: "new for every start"): the
/// `CLOCK_REALTIME` ns at the call, mixed with the pid, never 0.
pub fn new_epoch() -> u64 {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let e = t ^ (u64::from(std::process::id()) << 48);
    if e == 0 { 1 } else { e }
}

/// Publishes the node's `NodeStatus` at the configured rate.
#[derive(Debug)]
pub struct StatusPublisher {
    publisher: Pub<NodeStatus>,
    template: NodeStatus,
    interval_ns: u64,
    next_due_ns: u64,
    stats: Option<StatsReader>,
    last_stats: LoopSnapshot,
    send_failures: u64,
    last_error: Option<SendError>,
}

impl StatusPublisher {
    /// Opens `husky/status/<node_name>` and its publisher. `stats` fills the loop statistics;
    /// `None` for processes without a cycle (the CLI, the recorder).
    pub fn new(
        node: &Node<Ipc>,
        config: &husky_config::Config,
        node_name: &str,
        source: Source,
        epoch: u64,
        stats: Option<StatsReader>,
    ) -> Result<Self, RuntimeError> {
        let channel = ipc_types::node_status(node, node_name)?;
        let publisher = ipc_types::publisher(&channel)?;
        let mut template = NodeStatus::zeroed();
        template.header = Header::new(source, epoch, 0, 0);
        template.set_node(node_name);
        // Validated to 0.1..100 Hz by husky-config; clamp anyway so a zero cannot divide.
        let rate = config.ipc.status_rate_hz.clamp(0.1, 1000.0);
        Ok(Self {
            publisher,
            template,
            interval_ns: (1.0e9 / rate) as u64,
            next_due_ns: 0,
            stats,
            last_stats: LoopSnapshot::default(),
            send_failures: 0,
            last_error: None,
        })
    }

    /// Publishes when the status is due at `now_ns` (`CLOCK_MONOTONIC`); returns true when it
    /// published. The due times stay on the rate's grid (no drift) and skip what was missed.
    pub fn publish_if_due(&mut self, now_ns: u64, update: &StatusUpdate<'_>) -> bool {
        if now_ns < self.next_due_ns {
            return false;
        }
        self.next_due_ns = if self.next_due_ns == 0 {
            now_ns + self.interval_ns
        } else {
            crate::next_deadline(
                self.next_due_ns + self.interval_ns,
                now_ns,
                self.interval_ns,
            )
            .0
        };
        self.publish_now(now_ns, update)
    }

    /// Publishes now (e.g. `Health::Stopping` on the way out); returns true when sent.
    pub fn publish_now(&mut self, now_ns: u64, update: &StatusUpdate<'_>) -> bool {
        let msg = self.fill(now_ns, update);
        match self.publisher.send_copy(msg) {
            Ok(_) => {
                self.template.header.seq += 1;
                true
            }
            Err(e) => {
                self.send_failures += 1;
                self.last_error = Some(e);
                false
            }
        }
    }

    /// Publishes a NodeStatus the node filled itself (its own counters and detail): the header's
    /// source, epoch and sequence number and the node name are this publisher's; returns true
    /// when sent.
    pub fn publish_message(&mut self, msg: &NodeStatus) -> bool {
        let mut m = *msg;
        let stamp = m.header.stamp_ns;
        m.header = self.template.header;
        m.header.stamp_ns = stamp;
        m.node = self.template.node;
        add_log_dropped(&mut m.counters);
        match self.publisher.send_copy(m) {
            Ok(_) => {
                self.template.header.seq += 1;
                true
            }
            Err(e) => {
                self.send_failures += 1;
                self.last_error = Some(e);
                false
            }
        }
    }

    /// The message [`StatusPublisher::publish_now`] would send at `now_ns`.
    pub fn fill(&mut self, now_ns: u64, update: &StatusUpdate<'_>) -> NodeStatus {
        if let Some(s) = self.stats.as_ref().and_then(StatsReader::try_latest) {
            self.last_stats = s;
        }
        let mut msg = self.template;
        msg.header.stamp_ns = now_ns;
        msg.health = update.health as u32;
        msg.mode = update.mode;
        msg.set_detail(update.detail);
        msg.period_ns = self.last_stats.period_ns;
        msg.compute_ns = self.last_stats.compute_ns;
        if let Some(stats) = &self.stats {
            // Live counters, not the last window's.
            msg.overruns = stats.overruns();
            msg.ticks = stats.ticks();
        }
        for (slot, c) in msg.counters.iter_mut().zip(update.counters) {
            *slot = *c;
        }
        add_log_dropped(&mut msg.counters);
        msg
    }

    /// Sends that failed since start.
    pub fn send_failures(&self) -> u64 {
        self.send_failures
    }

    /// The last send failure, for a log line outside the tick.
    pub fn last_error(&self) -> Option<SendError> {
        self.last_error
    }

    /// The publishing interval, ns.
    pub fn interval_ns(&self) -> u64 {
        self.interval_ns
    }
}
