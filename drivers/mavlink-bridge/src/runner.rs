//! The loop around a [`Link`] and a [`Bridge`], so that the bridge process stays thin: it opens
//! iceoryx2 and the link, builds the bridge, and hands this loop a ThrustCommand source, a
//! BodyState sink and (optionally) a NodeStatus sink.
//!
//! One iteration: drain the link into the bridge, apply the safety channel (an e-stop before any
//! ThrustCommand of the same iteration, so that none of those counts), drain the ThrustCommand
//! source, send what
//! [`Bridge::poll`] says is due, hand over a new BodyState, publish status when due, then sleep
//! until the bridge's next deadline or until bytes arrive, whichever is first. The loop wakes at
//! least once per thrust period, so a ThrustCommand waits at most one period for its slot.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use ipc_types::{BodyState, Header, Message, NodeStatus, Source, ThrustCommand};

use crate::bridge::Bridge;
use crate::link::{Link, LinkError, monotonic_ns};

/// Most ThrustCommands taken from the source per iteration (a source that never says `None`
/// cannot starve the link).
pub const MAX_COMMANDS_PER_ITERATION: usize = 64;
/// Most messages taken from the link per iteration, for the same reason.
pub const MAX_FRAMES_PER_ITERATION: usize = 256;
/// Node name in NodeStatus.
pub const NODE_NAME: &str = "mavlink-bridge";

/// Why the loop returned.
#[derive(Debug)]
pub enum LoopExit {
    /// `shutdown` was set.
    Shutdown,
    /// The link failed (serial port gone); the process should exit non-zero.
    LinkFailed(LinkError),
}

/// Runs until `shutdown` is set or the link fails. `thrust_source` returns each pending
/// ThrustCommand once, then `None` (an iceoryx2 subscriber's `receive`); `body_sink` publishes.
pub fn run_link_loop(
    link: &mut Link,
    bridge: &mut Bridge,
    thrust_source: impl FnMut() -> Option<ThrustCommand>,
    body_sink: impl FnMut(BodyState),
    shutdown: &AtomicBool,
) -> LoopExit {
    run_link_loop_with_status(
        link,
        bridge,
        thrust_source,
        body_sink,
        |_| {},
        u64::MAX,
        shutdown,
    )
}

/// [`run_link_loop`], plus a NodeStatus (health, detail, counters, ticks) every `status_period_ns`.
pub fn run_link_loop_with_status(
    link: &mut Link,
    bridge: &mut Bridge,
    thrust_source: impl FnMut() -> Option<ThrustCommand>,
    body_sink: impl FnMut(BodyState),
    status_sink: impl FnMut(&NodeStatus),
    status_period_ns: u64,
    shutdown: &AtomicBool,
) -> LoopExit {
    run_link_loop_with_safety(
        link,
        bridge,
        |_, _| {},
        thrust_source,
        body_sink,
        status_sink,
        status_period_ns,
        shutdown,
    )
}

/// [`run_link_loop_with_status`], plus `safety(bridge, now)` once per iteration before the
/// ThrustCommands: the process drains the safety channel there and calls [`Bridge::estop`] /
/// [`Bridge::clear_estop`] (the `husky mavlink-bridge` process's `SafetyInput`).
#[allow(clippy::too_many_arguments)]
pub fn run_link_loop_with_safety(
    link: &mut Link,
    bridge: &mut Bridge,
    mut safety: impl FnMut(&mut Bridge, u64),
    mut thrust_source: impl FnMut() -> Option<ThrustCommand>,
    mut body_sink: impl FnMut(BodyState),
    mut status_sink: impl FnMut(&NodeStatus),
    status_period_ns: u64,
    shutdown: &AtomicBool,
) -> LoopExit {
    let mut status = NodeStatus::zeroed();
    status.set_node(NODE_NAME);
    let mut status_seq = 0u64;
    let mut next_status = monotonic_ns();
    let mut ticks = 0u64;
    while !shutdown.load(Ordering::Relaxed) {
        let now = monotonic_ns();
        for _ in 0..MAX_FRAMES_PER_ITERATION {
            match link.recv() {
                Ok(Some((h, m))) => bridge.on_mavlink(&h, &m, now),
                Ok(None) => break,
                Err(e) => return LoopExit::LinkFailed(e),
            }
        }
        let mut now = monotonic_ns();
        safety(bridge, now);
        // Stamped when taken, not at the top of the iteration: the failsafe timers count from when
        // the bridge really had the command.
        for _ in 0..MAX_COMMANDS_PER_ITERATION {
            let Some(cmd) = thrust_source() else { break };
            now = monotonic_ns();
            // Invalid commands are counted by the bridge; nothing else to do with them here.
            let _ = bridge.on_thrust_command(&cmd, now);
        }
        let out = bridge.poll(now);
        for m in out.iter() {
            if let Err(e) = link.send(m) {
                return LoopExit::LinkFailed(e);
            }
        }
        if let Some(b) = bridge.body_state(now) {
            body_sink(b);
        }
        ticks += 1;
        if status_period_ns != u64::MAX && now >= next_status {
            bridge.fill_status(now, link.decode_counters(), link.tx_errors(), &mut status);
            status.ticks = ticks;
            *status.header_mut() = Header::new(Source::Hardware, bridge.epoch(), status_seq, now);
            status_seq += 1;
            status_sink(&status);
            next_status = now.saturating_add(status_period_ns);
        }
        let deadline = bridge.next_deadline().min(next_status);
        let wait = deadline.saturating_sub(monotonic_ns());
        if wait > 0 {
            link.wait_readable(Duration::from_nanos(wait));
        }
    }
    LoopExit::Shutdown
}
