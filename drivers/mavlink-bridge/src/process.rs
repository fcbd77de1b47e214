//! The `husky mavlink-bridge` process: the [`Bridge`] core and a [`Link`] wired to iceoryx2,
//! systemd and the signals, around [`run_link_loop_with_status`].
//!
//! Channels (ARCHITECTURE.md, "Channels"): subscribes `husky/cmd/thrust` (every sample goes to
//! [`Bridge::on_thrust_command`], which validates it and counts what it drops), publishes
//! `husky/plant/body_state` (source Hardware, an epoch new for every start) and NodeStatus on
//! `husky/status/mavlink-bridge` at `ipc.status_rate_hz` with the bridge's counters.
//!
//! Start-up order (husky-runtime's docs): tracing, the signal handler, the bridge config and the
//! link (bad url, unreadable or over-readable key file: refused before any shared memory is
//! touched), the iceoryx2 node and channels (the BodyState publisher first: when it is taken, a
//! simulated plant is running and the bridge refuses to start), real-time set-up, `READY=1`, the
//! watchdog, the loop. On SIGINT/SIGTERM: one zero-thrust setpoint and a disarm (if armed) go out
//! unacknowledged, a last NodeStatus says Stopping, `STOPPING=1`, exit 0.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{Context, bail};
use husky_config::Config;
use husky_runtime::{
    SdNotify, apply_realtime, create_node, init_tracing, install_shutdown_handler, new_epoch,
    spawn_watchdog, watchdog_interval,
};
use ipc_types::{
    ChannelError, Header, Health, Message, NodeStatus, REALTIME_BUFFER, Source, ThrustCommand,
};

use crate::bridge::{Bridge, BridgeConfig};
use crate::link::{Link, monotonic_ns};
use crate::runner::{LoopExit, NODE_NAME, run_link_loop_with_status};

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
    let shutdown = install_shutdown_handler()?;
    let m = &config.mavlink;
    let bridge_cfg = BridgeConfig::from_config(m)?;
    let mut link = Link::open(m)?;

    let node = create_node(&config, NODE_NAME)?;
    let body_channel = ipc_types::body_state(&node)?;
    let body_pub = ipc_types::publisher(&body_channel).map_err(|e| match e {
        ChannelError::PublisherTaken { service } => anyhow::anyhow!(
            "{service} already has a publisher: a simulated plant (husky plant-sim) or another \
             bridge is running under ipc.prefix {:?}; stop it first",
            config.ipc.prefix
        ),
        other => anyhow::Error::new(other),
    })?;
    let thrust_channel = ipc_types::thrust_command(&node)?;
    let thrust_sub = ipc_types::subscriber(&thrust_channel, REALTIME_BUFFER)?;
    let status_channel = ipc_types::node_status(&node, NODE_NAME)?;
    let status_pub = ipc_types::publisher(&status_channel)?;

    let epoch = new_epoch();
    let mut bridge = Bridge::new(bridge_cfg, epoch, monotonic_ns());
    let rt = apply_realtime(config.realtime.lock_memory, &config.realtime.mavlink);
    tracing::info!("{rt}");
    tracing::info!(
        url = link.url(),
        backend = ?m.backend,
        prefix = %config.ipc.prefix,
        epoch,
        "mavlink-bridge running"
    );

    let notify = SdNotify::from_env();
    notify.ready()?;
    let ticks = Arc::new(AtomicU64::new(0));
    let _watchdog = match watchdog_interval() {
        Some(every) => {
            let t = Arc::clone(&ticks);
            Some(spawn_watchdog(notify.clone(), every, move || {
                t.load(Ordering::Relaxed)
            })?)
        }
        None => None,
    };

    let status_period_ns = (1e9 / config.ipc.status_rate_hz.clamp(0.1, 1000.0)) as u64;
    let mut body_send_failures = 0u64;
    let mut status_send_failures = 0u64;
    let mut status_sent = 0u64;
    let flag = shutdown.flag();
    let exit = run_link_loop_with_status(
        &mut link,
        &mut bridge,
        // Every sample, not just the newest: the bridge validates and counts each one.
        || thrust_sub.receive().ok().flatten().map(|s| *s.payload()),
        |b| {
            if ipc_types::send(&body_pub, &b).is_err() {
                body_send_failures += 1;
            }
        },
        |s| {
            ticks.store(s.ticks, Ordering::Relaxed);
            status_sent += 1;
            if ipc_types::send(&status_pub, s).is_err() {
                status_send_failures += 1;
            }
        },
        status_period_ns,
        &flag,
    );
    if let LoopExit::LinkFailed(e) = exit {
        return Err(e).context("mavlink link failed");
    }

    tracing::info!("stopping: zero thrust and disarm to the autopilot");
    let _ = notify.stopping();
    safe_stop(&mut link, &mut bridge, epoch);
    let now = monotonic_ns();
    let mut status = NodeStatus::zeroed();
    status.set_node(NODE_NAME);
    bridge.fill_status(now, link.decode_counters(), link.tx_errors(), &mut status);
    status.health = Health::Stopping as u32;
    status.ticks = ticks.load(Ordering::Relaxed);
    *status.header_mut() = Header::new(Source::Hardware, epoch, status_sent, now);
    let _ = ipc_types::send(&status_pub, &status);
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

/// One last zero-thrust setpoint and, if the bridge had armed the EDFs, a disarm: a bridge that
/// is stopped on purpose does not leave the fans to the autopilot's own failsafe. Sent once, no
/// ACK awaited (the process is going).
fn safe_stop(link: &mut Link, bridge: &mut Bridge, epoch: u64) {
    let now = monotonic_ns();
    let mut stop = ThrustCommand::zeroed();
    stop.header = Header::new(Source::Software, epoch, 0, now);
    if bridge.on_thrust_command(&stop, now).is_err() {
        return;
    }
    // One thrust period on, so that the thrust slot is due whatever the schedule's phase.
    let out = bridge.poll(now + bridge.config().thrust_period_ns);
    for msg in out.iter() {
        if let Err(e) = link.send(msg) {
            tracing::warn!("{e}");
            return;
        }
    }
}
