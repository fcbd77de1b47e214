//! The `husky mavlink-bridge` process: the [`Bridge`] core and a [`Link`] wired to iceoryx2,
//! systemd and the signals, around
//! [`run_link_loop_with_safety`](husky_mavlink_bridge::runner::run_link_loop_with_safety).
//!
//! Channels (docs/architecture.md, "Channels"): subscribes `husky/cmd/safety` (every sample, in order,
//! through [`ipc_types::drain_safety`]: an e-stop, or anything malformed, latches
//! [`Bridge::estop`]: zero thrust in the same loop iteration, then a disarm; a clear releases it,
//! [`SafetyInput`]) and `husky/cmd/thrust` (every sample goes to
//! [`Bridge::on_thrust_command`], which validates it and counts what it drops), publishes
//! `husky/plant/body_state` (source Hardware, an epoch new for every start) and NodeStatus on
//! `husky/status/mavlink-bridge` at `ipc.status_rate_hz` with the bridge's counters.
//!
//! Start-up order (the runtime's node lifecycle, [`NodeShell`]): tracing, the bridge config and
//! the link (bad url, unreadable or over-readable key file: refused before any shared memory is
//! touched), the signal handler and the iceoryx2 node, the channels (the BodyState publisher
//! first: when it is taken, a simulated plant is running and the bridge refuses to start), the
//! watchdog (fed by the loop's status ticks), real-time set-up, `READY=1`, the loop. On SIGINT/SIGTERM: a zero-thrust setpoint at once, then a disarm (if the
//! bridge or the autopilot says armed), retransmitted until its COMMAND_ACK or for at most
//! [`STOP_WAIT_MAX_NS`]; a last NodeStatus says Stopping, `STOPPING=1`, exit 0. A link that failed
//! (serial port gone) cannot carry either: the process exits 1 and the autopilot's own failsafe
//! (`docs/mavlink-bridge.md`) stops the fans, as after SIGKILL or a crash.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{Context, bail};
use husky_config::Config;
use husky_runtime::{NodeShell, NodeSpec, init_tracing};
use std::time::Duration;

use ipc_types::{
    ChannelError, EStopLatch, Message, NodeStatus, REALTIME_BUFFER, SUBSCRIBER_MAX_BUFFER,
    SafetyCommand, Source, Sub,
};

use husky_mavlink_bridge::bridge::{Bridge, BridgeConfig};
use husky_mavlink_bridge::link::{Link, monotonic_ns};
use husky_mavlink_bridge::runner::{LoopExit, NODE_NAME, run_link_loop_with_safety};

/// The longest the process waits on its way out for the disarm's COMMAND_ACK.
pub const STOP_WAIT_MAX_NS: u64 = 3_000_000_000;

/// The safety channel as the bridge reads it: every sample, in order, into an [`EStopLatch`];
/// each e-stop (a malformed message is one) becomes [`Bridge::estop`], a clear that released the
/// latch becomes [`Bridge::clear_estop`]. Allocation-free.
pub struct SafetyInput {
    sub: Sub<SafetyCommand>,
    latch: EStopLatch,
    estops_seen: u64,
}

impl core::fmt::Debug for SafetyInput {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("SafetyInput")
            .field("latch", &self.latch)
            .finish()
    }
}

impl SafetyInput {
    /// Reads `sub`.
    pub fn new(sub: Sub<SafetyCommand>) -> Self {
        Self {
            sub,
            latch: EStopLatch::new(),
            estops_seen: 0,
        }
    }

    /// Drains the channel into `bridge`. An e-stop and a clear in the same batch: the e-stop is
    /// applied (zero, disarm) and the clear after its disarm is answered.
    pub fn apply(&mut self, bridge: &mut Bridge, now_ns: u64) {
        if ipc_types::drain_safety(&self.sub, &mut self.latch) == 0 {
            return;
        }
        if self.latch.estops() != self.estops_seen {
            self.estops_seen = self.latch.estops();
            bridge.estop(now_ns);
        }
        if self.latch.take_cleared() && !self.latch.latched() {
            bridge.clear_estop();
        }
    }
}

/// Command-line overrides of the configuration.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// `ipc.prefix` (tests and side-by-side stacks use their own).
    pub prefix: Option<String>,
    /// `mavlink.url`.
    pub url: Option<String>,
}

/// Applies `opts` to `config` and validates the result.
pub fn effective_config(mut config: Config, opts: &RunOptions) -> anyhow::Result<Config> {
    if let Some(p) = &opts.prefix {
        config.ipc.prefix = p.clone();
    }
    if let Some(u) = &opts.url {
        config.mavlink.url = u.clone();
    }
    let issues = config.validate();
    if let Some(first) = issues.first() {
        bail!("invalid configuration: {first}");
    }
    Ok(config)
}

/// Runs the bridge process until SIGINT/SIGTERM (`Ok`) or until it cannot go on (`Err`, one line
/// naming the cause: `{:#}`).
pub fn run(config: Config, opts: &RunOptions) -> anyhow::Result<()> {
    let config = effective_config(config, opts)?;
    init_tracing(&config.logging)?;
    let m = &config.mavlink;
    let bridge_cfg = BridgeConfig::from_config(m)?;
    let mut link = Link::open(m)?;

    let mut shell = NodeShell::start(
        &config,
        NodeSpec {
            name: NODE_NAME,
            source: Source::Hardware,
            period: None,
            realtime: Some(&config.realtime.mavlink),
        },
    )?;
    let node = shell.node();
    let body_channel = ipc_types::body_state(node)?;
    let body_pub = ipc_types::publisher(&body_channel).map_err(|e| match e {
        ChannelError::PublisherTaken { service } => anyhow::anyhow!(
            "{service} already has a publisher: a simulated plant (husky plant-sim) or another \
             bridge is running under ipc.prefix {:?}; stop it first",
            config.ipc.prefix
        ),
        other => anyhow::Error::new(other),
    })?;
    // Every sample matters on the safety channel: the largest buffer.
    let safety_channel = ipc_types::safety_command(node)?;
    let mut safety = SafetyInput::new(ipc_types::subscriber(
        &safety_channel,
        SUBSCRIBER_MAX_BUFFER,
    )?);
    let thrust_channel = ipc_types::thrust_command(node)?;
    let thrust_sub = ipc_types::subscriber(&thrust_channel, REALTIME_BUFFER)?;

    let epoch = shell.epoch();
    let mut bridge = Bridge::new(bridge_cfg, epoch, monotonic_ns());
    let ticks = Arc::new(AtomicU64::new(0));
    let t = Arc::clone(&ticks);
    shell.watch_progress(move || t.load(Ordering::Relaxed));
    tracing::info!(
        url = link.url(),
        backend = ?m.backend,
        prefix = %config.ipc.prefix,
        epoch,
        "mavlink-bridge running"
    );
    shell.ready("event loop")?;

    let status_period_ns = (1e9 / config.ipc.status_rate_hz.clamp(0.1, 1000.0)) as u64;
    let mut body_send_failures = 0u64;
    let flag = shell.shutdown().flag();
    let status = shell.status();
    let exit = run_link_loop_with_safety(
        &mut link,
        &mut bridge,
        |b, now| {
            let before = b.estop_latched();
            safety.apply(b, now);
            if b.estop_latched() != before {
                tracing::warn!("e-stop from husky/cmd/safety: zero thrust, disarm");
            }
        },
        // Every sample, not just the newest: the bridge validates and counts each one.
        || thrust_sub.receive().ok().flatten().map(|s| *s.payload()),
        |b| {
            if ipc_types::send(&body_pub, &b).is_err() {
                body_send_failures += 1;
            }
        },
        |s| {
            ticks.store(s.ticks, Ordering::Relaxed);
            status.publish_message(s);
        },
        status_period_ns,
        &flag,
    );
    if let LoopExit::LinkFailed(e) = exit {
        return Err(e).context("mavlink link failed");
    }

    tracing::info!("stopping: zero thrust and disarm to the autopilot");
    if let Err(e) = safe_stop(&mut link, &mut bridge) {
        tracing::warn!("{e}");
    }
    let now = monotonic_ns();
    let mut status = NodeStatus::zeroed();
    bridge.fill_status(now, link.decode_counters(), link.tx_errors(), &mut status);
    status.ticks = ticks.load(Ordering::Relaxed);
    status.header.stamp_ns = now;
    let status_send_failures = shell.status().send_failures();
    shell.stopping_with(&status);
    let c = bridge.counters();
    tracing::info!(
        thrust_commands = c.thrust_commands,
        thrust_invalid = c.thrust_invalid,
        thrust_sent = c.thrust_sent,
        body_send_failures,
        status_send_failures,
        "mavlink-bridge stopped"
    );
    Ok(())
}

/// Zero thrust at once and, if the bridge or the autopilot says armed, a disarm, retransmitted
/// until its COMMAND_ACK (or given up after the retries, at most [`STOP_WAIT_MAX_NS`]): a bridge
/// that is stopped on purpose does not leave the fans to the autopilot's own failsafe.
fn safe_stop(
    link: &mut Link,
    bridge: &mut Bridge,
) -> Result<(), husky_mavlink_bridge::link::LinkError> {
    let start = monotonic_ns();
    bridge.stop(start);
    let c = bridge.config();
    let wait = (c.ack_timeout_ns * (u64::from(c.command_retries) + 1)).min(STOP_WAIT_MAX_NS);
    // Every setpoint after `stop` is zero thrust.
    let sent_before = bridge.counters().thrust_sent;
    loop {
        let now = monotonic_ns();
        while let Some((h, m)) = link.recv()? {
            bridge.on_mavlink(&h, &m, now);
        }
        let out = bridge.poll(now);
        for msg in out.iter() {
            link.send(msg)?;
        }
        if bridge.counters().thrust_sent > sent_before && !bridge.arm_pending() {
            return Ok(());
        }
        if now.saturating_sub(start) > wait {
            tracing::warn!(
                "stopping: no COMMAND_ACK for the disarm; the autopilot's failsafe stays"
            );
            return Ok(());
        }
        let next = bridge.next_deadline().saturating_sub(monotonic_ns());
        link.wait_readable(Duration::from_nanos(next.min(10_000_000)));
    }
}
