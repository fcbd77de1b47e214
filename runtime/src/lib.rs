//! What every Husky Carbon process shares (docs/architecture.md, "Time" and
//! "Logging and telemetry"): the iceoryx2 node with the configured prefix and dead-node clean-up,
//! the absolute-deadline cycle, real-time set-up, tracing, sd_notify, SIGINT/SIGTERM, loop
//! statistics and the NodeStatus publisher.
//!
//! Every process goes through one lifecycle, [`NodeShell`] (the module `lifecycle`'s docs give
//! its five steps): it declares itself, opens its ports on the shell's node, and hands the shell
//! its tick. Start-up allocates freely; the loop does not:
//!
//! ```no_run
//! # fn main() -> Result<(), husky_runtime::RuntimeError> {
//! use husky_runtime::*;
//! use ipc_types::{Health, Source};
//! use std::time::Duration;
//!
//! struct Node;
//! impl CycleTask for Node {
//!     type Error = RuntimeError;
//!     fn tick(&mut self, _tick: &Tick) -> Result<(), RuntimeError> {
//!         // ... receive, step, publish: no allocation, no log, no blocking ...
//!         Ok(())
//!     }
//!     fn status(&mut self) -> StatusUpdate<'_> {
//!         StatusUpdate { health: Health::Ok, mode: 0, detail: "", counters: &[] }
//!     }
//! }
//!
//! let config = husky_config::Config::defaults();
//! init_tracing(&config.logging)?;
//! let mut shell = NodeShell::start(&config, NodeSpec {
//!     name: "controller",
//!     source: Source::Software,
//!     period: Some(Duration::from_micros(500)),
//!     realtime: Some(&config.realtime.controller),
//! })?;
//! // ... open channels and ports on shell.node() (ipc-types) ...
//! let result = shell.run_cycle(&mut Node);
//! // ... leave what the node drives stopped ...
//! shell.stopping(0, &[]);
//! result
//! # }
//! ```
//!
//! Inside the loop only [`Cycle::wait`], [`TickRecorder::record`], [`StatsReader`] reads and
//! [`StatusPublisher::publish_if_due`] are used: none of them allocates, logs or blocks (other
//! than the cycle's sleep); `tests/no_alloc.rs` proves it with a counting allocator. Every
//! system call is in `husky-os`.

#![warn(missing_docs)]

mod cycle;
mod error;
pub mod lifecycle;
pub mod log_forward;
mod logging;
mod node;
mod notify;
mod periodic;
mod realtime;
mod shm;
mod shutdown;
mod stats;
mod status;

pub use cycle::{Cycle, Tick, monotonic_ns, next_deadline};
pub use error::RuntimeError;
pub use lifecycle::{CycleTask, Lockstep, NodeShell, NodeSpec};
pub use logging::{LogOutput, choose_log_output, init_tracing, no_color};
pub use node::{
    CleanupReport, cleanup_dead_nodes, create_node, create_node_reporting, create_waitset,
    iceoryx_config,
};
pub use notify::{SdNotify, spawn_watchdog, watchdog_interval, watchdog_interval_from};
pub use periodic::HelperThread;
pub use realtime::{
    RtOutcome, RtReport, apply_realtime, check_realtime_permitted, use_normal_scheduling,
};
pub use shm::{
    Leftovers, leftovers, prefix_leftovers, release_prefix, remove_management_segment,
    restrict_management_segment,
};
pub use shutdown::{Shutdown, install_shutdown_handler};
pub use stats::{
    LoopSnapshot, LoopStats, RunningStats, StatsCollector, StatsReader, TickRecorder, percentiles,
    start_loop_stats,
};
pub use status::{LOG_DROPPED_COUNTER, StatusPublisher, StatusUpdate, add_log_dropped, new_epoch};
