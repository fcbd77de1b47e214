//! What every Husky Carbon process shares (docs/architecture.md, "Time" and
//! "Logging and telemetry"): the iceoryx2 node with the configured prefix and dead-node clean-up,
//! the absolute-deadline cycle, real-time set-up, tracing, sd_notify, SIGINT/SIGTERM, loop
//! statistics and the NodeStatus publisher.
//!
//! A process is wired like this (start-up allocates freely; the loop does not):
//!
//! ```no_run
//! # fn main() -> Result<(), husky_runtime::RuntimeError> {
//! use husky_runtime::*;
//! use ipc_types::{Health, Source};
//! use std::time::Duration;
//!
//! let config = husky_config::Config::defaults();
//! init_tracing(&config.logging)?;
//! let shutdown = install_shutdown_handler()?;
//! let node = create_node(&config, "controller")?;
//! // ... open channels and ports (ipc-types) ...
//! let period = Duration::from_micros(500);
//! let stats = start_loop_stats("controller", period)?;
//! let mut recorder = stats.recorder;
//! let mut status = StatusPublisher::new(
//!     &node, &config, "controller", Source::Software, new_epoch(), Some(stats.reader.clone()),
//! )?;
//! let rt = apply_realtime(config.realtime.lock_memory, &config.realtime.controller);
//! tracing::info!("{rt}");
//! let notify = SdNotify::from_env();
//! notify.ready()?;
//! let _watchdog = match watchdog_interval() {
//!     Some(every) => { let r = stats.reader.clone(); Some(spawn_watchdog(notify.clone(), every, move || r.ticks())?) }
//!     None => None,
//! };
//! let mut cycle = Cycle::new(period)?;
//! while !shutdown.requested() {
//!     let tick = cycle.wait();
//!     // ... receive, step, publish ...
//!     recorder.record(&tick, monotonic_ns().saturating_sub(tick.wake_ns));
//!     let update = StatusUpdate { health: Health::Ok, mode: 0, detail: "", counters: &[] };
//!     status.publish_if_due(tick.wake_ns, &update);
//! }
//! notify.stopping()?;
//! # Ok(()) }
//! ```
//!
//! Inside the loop only [`Cycle::wait`], [`TickRecorder::record`], [`StatsReader`] reads and
//! [`StatusPublisher::publish_if_due`] are used: none of them allocates, logs or blocks (other
//! than the cycle's sleep); `tests/no_alloc.rs` proves it with a counting allocator.

#![warn(missing_docs)]

mod cycle;
mod error;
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
pub use status::{StatusPublisher, StatusUpdate, new_epoch};
