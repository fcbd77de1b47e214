//! The status every node publishes: health, loop statistics and named counters.

use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

use super::{Header, Message, read_name, text, write_name};
use crate::raw_enum;
use crate::validate::{ValidationError, check_enum, check_text};

raw_enum! {
    /// Health of a node. Raw value in [`NodeStatus::health`].
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum Health: u32 {
        /// Starting up.
        Starting = 0 => "starting",
        /// Running normally.
        Ok = 1 => "ok",
        /// Running, with something to look at.
        Warning = 2 => "warning",
        /// Not doing its job.
        Fault = 3 => "fault",
        /// Shutting down.
        Stopping = 4 => "stopping",
    }
}

/// A named counter in a [`NodeStatus`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("husky.Counter.v1")]
pub struct Counter {
    /// NUL-padded ASCII name; empty = unused slot.
    #[serde(with = "text")]
    pub name: [u8; 24],
    /// Value.
    pub value: u64,
}

impl Counter {
    /// A counter named `name` (truncated to 24 bytes).
    pub fn new(name: &str, value: u64) -> Self {
        let mut c = Self {
            name: [0; 24],
            value,
        };
        write_name(&mut c.name, name);
        c
    }
    /// The name, up to the first NUL (`"?"` if it is not UTF-8).
    pub fn name(&self) -> &str {
        read_name(&self.name)
    }
}

/// Number of counter slots in a [`NodeStatus`].
pub const STATUS_COUNTERS: usize = 12;

/// Health, loop statistics and counters of one process, at 1-10 Hz. Channel `husky/status/<node>`.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("husky.NodeStatus.v1")]
pub struct NodeStatus {
    /// Header; source of the node.
    pub header: Header,
    /// NUL-padded node name (`controller`, `plant-sim`, ...).
    #[serde(with = "text")]
    pub node: [u8; 24],
    /// NUL-padded one-line detail (the current fault, or empty).
    #[serde(with = "text")]
    pub detail: [u8; 96],
    /// Raw [`Health`].
    pub health: u32,
    /// Node-specific mode (the controller's raw [`ControllerMode`]; 0 elsewhere).
    pub mode: u32,
    /// Loop period percentiles p50, p99, p99.9, max over the last second, ns.
    pub period_ns: [u64; 4],
    /// Compute time percentiles p50, p99, p99.9, max over the last second, ns.
    pub compute_ns: [u64; 4],
    /// Deadline overruns since start.
    pub overruns: u64,
    /// Ticks since start.
    pub ticks: u64,
    /// Node-specific counters (rejected samples, dropped frames, ...).
    pub counters: [Counter; STATUS_COUNTERS],
}

impl NodeStatus {
    /// The node name.
    pub fn node(&self) -> &str {
        read_name(&self.node)
    }
    /// Sets the node name (truncated to 24 bytes).
    pub fn set_node(&mut self, name: &str) {
        write_name(&mut self.node, name);
    }
    /// The value of the counter `name`, `None` when the node has none of that name.
    pub fn counter(&self, name: &str) -> Option<u64> {
        self.counters
            .iter()
            .find(|c| c.name() == name)
            .map(|c| c.value)
    }
    /// The detail line.
    pub fn detail(&self) -> &str {
        read_name(&self.detail)
    }
    /// Sets the detail line (truncated to 96 bytes).
    pub fn set_detail(&mut self, detail: &str) {
        write_name(&mut self.detail, detail);
    }
    /// The decoded health, `None` when unknown.
    pub fn health(&self) -> Option<Health> {
        Health::from_raw(self.health)
    }
}

impl Message for NodeStatus {
    message_header! {
        /// Prefix: the channel of a node is `husky/status/<node>` (see [`crate::status_service_name`]).
        service: "husky/status/",
        name: "node_status",
    }
    fn validate(&self) -> Result<(), ValidationError> {
        self.header.validate()?;
        check_enum("node_status.health", self.health, self.health().is_some())?;
        check_text("node_status.node", &self.node)
    }
    fn zeroed() -> Self {
        Self {
            header: Header::default(),
            node: [0; 24],
            detail: [0; 96],
            health: Health::Starting as u32,
            mode: 0,
            period_ns: [0; 4],
            compute_ns: [0; 4],
            overruns: 0,
            ticks: 0,
            counters: [Counter::default(); STATUS_COUNTERS],
        }
    }
}
