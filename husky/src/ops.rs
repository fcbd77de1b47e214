//! Operator commands: `husky status`, `husky top`, `husky cmd`, `husky estop`.
//!
//! - `status` reads `husky/status/<node>` of every known node once (waiting up to two status
//!   intervals) and prints health, mode, loop statistics, counters and age (`--json`: as JSON,
//!   [`crate::introspect::status_json`]). Exit 1 when no node reported.
//! - `top` does the same every second until Ctrl-C.
//! - `cmd` publishes one OperatorCommand (the operator channel takes several publishers, so it
//!   works beside `husky run` and another `husky cmd`; the controller applies every command in
//!   order of arrival). Its seq is the `CLOCK_MONOTONIC` ns of the command, so every Walk is a
//!   new event for the controller. Without `--vx`/`--vy` the command keeps the controller's
//!   velocity ([`operator_flags::KEEP_VELOCITY`]). Exit 1 when nobody is subscribed or no
//!   controller ticks after it; exit 2 for a value it refuses (non-finite, out of range).
//!   `cmd --reset-faults` publishes a [`SafetyAction::ResetFaults`] on the safety channel.
//! - `estop` publishes an e-stop (`--clear`: its clear) on the safety channel and waits up to
//!   [`ESTOP_CONFIRM`] for the nodes to show it: the controller's telemetry in mode EStop (the
//!   time from the command to its first EStop tick is printed), and every node whose NodeStatus
//!   has an `estop` counter with it set. Exit 1 when nobody is subscribed or nobody confirmed;
//!   the e-stop stays published (and latched where it arrived) meanwhile.
//!
//! `husky swap`: [`crate::swap`].

use std::time::{Duration, Instant};

use anyhow::bail;
use ipc_types::{
    ControllerMode, ControllerTelemetry, Header, Health, Message, NodeStatus, OperatorCommand,
    OperatorMode, SafetyAction, SafetyCommand, Source, operator_flags,
};

use crate::procs::Common;
use crate::{errln, out, outln};

/// Nodes `husky status` looks for.
pub const KNOWN_NODES: &[&str] = &[
    "controller",
    "plant-sim",
    "robot-sim",
    "can-driver",
    "mavlink-bridge",
    "recorder",
];

/// Arguments of `husky status` and `husky top`.
#[derive(Debug, Clone, clap::Args)]
pub struct StatusArgs {
    #[command(flatten)]
    /// `--config` and `--prefix`.
    pub common: Common,
    /// JSON instead of the table: `{"nodes": [...]}` with enums by name and epochs as strings
    /// (`husky top --json`: one such line a second).
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `husky cmd`.
#[derive(Debug, Clone, clap::Args)]
#[command(group(clap::ArgGroup::new("what").required(true).multiple(true).args(["vx", "vy", "mode", "reset_faults"])))]
pub struct CmdArgs {
    #[command(flatten)]
    /// `--config` and `--prefix`.
    pub common: Common,
    /// Forward velocity r, m/s (finite). With --vy missing, vy = 0. Neither given: the
    /// controller keeps its current velocity (a mode-only command).
    #[arg(long, allow_hyphen_values = true, value_name = "M_S")]
    pub vx: Option<f64>,
    /// Lateral velocity r, m/s (finite). With --vx missing, vx = 0.
    #[arg(long, allow_hyphen_values = true, value_name = "M_S")]
    pub vy: Option<f64>,
    /// Mode request (an event: acted on once). `stand` is the only way out of Idle and Hold
    /// (after a start, a fault, a swap, a cleared e-stop); `walk` walks from Standing;
    /// `stop` stops walking and stands.
    #[arg(long, value_parser = ["stand", "walk", "stop"])]
    pub mode: Option<String>,
    /// Ask the drives to leave Fault where the cause is gone (CiA 402 fault reset, on the
    /// safety channel). Refused by the drivers while the e-stop is latched.
    #[arg(long, conflicts_with_all = ["vx", "vy", "mode"])]
    pub reset_faults: bool,
}

/// Arguments of `husky estop`.
#[derive(Debug, Clone, clap::Args)]
pub struct EStopArgs {
    #[command(flatten)]
    /// `--config` and `--prefix`.
    pub common: Common,
    /// Clear a latched e-stop (nothing moves until an operator's Stand after it).
    #[arg(long)]
    pub clear: bool,
}

/// How long `husky estop` waits for the nodes to confirm.
pub const ESTOP_CONFIRM: Duration = Duration::from_secs(1);
/// How long `husky cmd` waits for a controller tick after its command.
pub const CMD_CONFIRM: Duration = Duration::from_secs(1);
/// Exit code for a refused argument value.
pub const EXIT_BAD_INPUT: u8 = 2;

fn node(
    config: &husky_config::Config,
    role: &str,
) -> anyhow::Result<iceoryx2::node::Node<ipc_types::Ipc>> {
    Ok(husky_runtime::create_node(
        config,
        &format!("husky-{role}-{}", std::process::id()),
    )?)
}

/// Newest status of each known node (None: no such node), after up to two status intervals.
fn read_statuses(
    subs: &[(&'static str, ipc_types::Sub<NodeStatus>)],
    wait: Duration,
) -> Vec<(&'static str, Option<NodeStatus>)> {
    let mut out: Vec<_> = subs.iter().map(|(n, _)| (*n, None)).collect();
    let until = Instant::now() + wait;
    loop {
        for ((_, sub), (_, newest)) in subs.iter().zip(out.iter_mut()) {
            ipc_types::drain_newest(sub, newest);
        }
        if Instant::now() >= until {
            return out;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn format_status(rows: &[(&'static str, Option<NodeStatus>)]) -> String {
    let now = husky_runtime::monotonic_ns();
    let mut o = format!(
        "{:<15} {:<9} {:<9} {:>9} {:>9} {:>9} {:>10} {:>9} {:>10} {:>8}  counters / detail\n",
        "node",
        "health",
        "mode",
        "per p50us",
        "per p99us",
        "per maxus",
        "cmp p99us",
        "overruns",
        "ticks",
        "age ms"
    );
    for (name, st) in rows {
        let Some(s) = st else {
            o.push_str(&format!("{name:<15} not running\n"));
            continue;
        };
        let age_ms = now.saturating_sub(s.header.stamp_ns) as f64 / 1e6;
        let stale = age_ms > 2000.0 || s.health() == Some(Health::Stopping);
        let mode = if *name == "controller" {
            ControllerMode::from_raw(s.mode).map_or("?", |m| m.name())
        } else {
            "-"
        };
        let us = |ns: u64| ns as f64 / 1e3;
        let mut counters = String::new();
        for c in s.counters.iter().filter(|c| !c.name().is_empty()) {
            counters.push_str(&format!("{}={} ", c.name(), c.value));
        }
        o.push_str(&format!(
            "{:<15} {:<9} {:<9} {:>9.1} {:>9.1} {:>9.1} {:>10.1} {:>9} {:>10} {:>8.0}  {}{}{}\n",
            name,
            if stale {
                "gone"
            } else {
                s.health().map_or("?", |h| h.name())
            },
            mode,
            us(s.period_ns[0]),
            us(s.period_ns[1]),
            us(s.period_ns[3]),
            us(s.compute_ns[1]),
            s.overruns,
            s.ticks,
            age_ms,
            counters,
            if s.detail().is_empty() { "" } else { "| " },
            s.detail()
        ));
    }
    o
}

fn status_subs(
    n: &iceoryx2::node::Node<ipc_types::Ipc>,
) -> anyhow::Result<Vec<(&'static str, ipc_types::Sub<NodeStatus>)>> {
    KNOWN_NODES
        .iter()
        .map(|name| {
            let ch = ipc_types::node_status(n, name)?;
            Ok((*name, ipc_types::subscriber(&ch, 1)?))
        })
        .collect()
}

fn status_wait(config: &husky_config::Config) -> Duration {
    Duration::from_secs_f64(2.0 / config.ipc.status_rate_hz.clamp(0.1, 1000.0))
        .min(Duration::from_secs(3))
}

/// `husky status`.
pub fn status(a: &StatusArgs) -> anyhow::Result<()> {
    let config = a.common.load().map_err(anyhow::Error::msg)?;
    let n = node(&config, "status")?;
    let subs = status_subs(&n)?;
    let rows = read_statuses(&subs, status_wait(&config));
    if a.json {
        let v = crate::introspect::status_json(&rows, husky_runtime::monotonic_ns());
        out!("{}\n", serde_json::to_string_pretty(&v)?);
    } else {
        out!("{}", format_status(&rows));
    }
    if rows.iter().all(|(_, s)| s.is_none()) {
        bail!(
            "no node is running under prefix {:?} (none published a status within {:?})",
            config.ipc.prefix,
            status_wait(&config)
        );
    }
    Ok(())
}

/// `husky top`: [`status`] every second until Ctrl-C.
pub fn top(a: &StatusArgs) -> anyhow::Result<()> {
    let config = a.common.load().map_err(anyhow::Error::msg)?;
    let shutdown = husky_runtime::install_shutdown_handler()?;
    let n = node(&config, "top")?;
    let subs = status_subs(&n)?;
    while !shutdown.requested() {
        let rows = read_statuses(&subs, Duration::from_secs(1));
        let shown = if a.json {
            let v = crate::introspect::status_json(&rows, husky_runtime::monotonic_ns());
            crate::out::print_stdout(format_args!("{v}\n"))
        } else {
            // Clear the screen and home the cursor.
            let table = format_status(&rows);
            crate::out::print_stdout(format_args!("\x1b[2J\x1b[H{table}"))
        };
        // Nobody reading (a closed pipe): stop.
        if !shown {
            break;
        }
    }
    Ok(())
}

/// Sends `msg` and returns how many subscribers it reached.
fn send_counted<T: Message>(publisher: &ipc_types::Pub<T>, msg: &T) -> anyhow::Result<usize> {
    let sample = publisher
        .loan_uninit()
        .map_err(|e| anyhow::anyhow!("cannot loan a sample: {e:?}"))?;
    sample
        .write_payload(*msg)
        .send()
        .map_err(|e| anyhow::anyhow!("cannot send: {e:?}"))
}

/// The operator command of `a`, stamped now; or why a value is refused (exit 2).
pub fn operator_command(a: &CmdArgs) -> anyhow::Result<OperatorCommand> {
    let mut op = OperatorCommand::zeroed();
    for (name, v) in [("--vx", a.vx), ("--vy", a.vy)] {
        if let Some(v) = v
            && !v.is_finite()
        {
            bail!("{name} {v}: a velocity must be a finite number (m/s)");
        }
    }
    if a.vx.is_none() && a.vy.is_none() {
        op.flags |= operator_flags::KEEP_VELOCITY;
    }
    op.velocity = [a.vx.unwrap_or(0.0), a.vy.unwrap_or(0.0)];
    op.mode = match a.mode.as_deref() {
        Some("stand") => OperatorMode::Stand,
        Some("walk") => OperatorMode::Walk,
        Some("stop") => OperatorMode::Stop,
        _ => OperatorMode::Keep,
    } as u32;
    let now = husky_runtime::monotonic_ns();
    op.header = Header::new(Source::Software, husky_runtime::new_epoch(), now, now);
    op.validate().map_err(|e| anyhow::anyhow!("refused: {e}"))?;
    Ok(op)
}

fn exit(name: &str, r: anyhow::Result<()>, code: u8) -> std::process::ExitCode {
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            errln!("husky {name}: {e:#}");
            std::process::ExitCode::from(code)
        }
    }
}

/// `husky cmd`: exit 0, 1 (nobody heard it, a runtime failure) or 2 (a refused value or
/// configuration).
pub fn cmd_main(a: &CmdArgs) -> std::process::ExitCode {
    let config = match a.common.load() {
        Ok(c) => c,
        Err(e) => return exit("cmd", Err(anyhow::anyhow!(e)), EXIT_BAD_INPUT),
    };
    if a.reset_faults {
        return exit("cmd", safety(&config, SafetyAction::ResetFaults), 1);
    }
    match operator_command(a) {
        Ok(op) => exit("cmd", cmd(&config, a, op), 1),
        Err(e) => exit("cmd", Err(e), EXIT_BAD_INPUT),
    }
}

/// `husky cmd`: sends `op` and waits for the controller to tick after it.
pub fn cmd(config: &husky_config::Config, a: &CmdArgs, op: OperatorCommand) -> anyhow::Result<()> {
    let n = node(config, "cmd")?;
    let tel = ipc_types::subscriber(
        &ipc_types::controller_telemetry(&n)?,
        ipc_types::SUBSCRIBER_MAX_BUFFER,
    )?;
    let publisher = ipc_types::publisher(&ipc_types::operator_command(&n)?)?;
    // Telemetry from before the send (the channel's history, the ticks while the publisher was
    // made) proves nothing: a command whose publisher is gone before the controller read it is
    // lost with it.
    while let Ok(Some(_)) = tel.receive() {}
    let reached = send_counted(&publisher, &op)?;
    if reached == 0 {
        bail!(
            "nobody is subscribed to {} under prefix {:?}: is the controller running? (nothing was sent)",
            OperatorCommand::SERVICE,
            config.ipc.prefix
        );
    }
    // Keep the sample (and the publisher) until the controller has ticked past it: it reads
    // every command at its next tick.
    let mut ticks = 0u32;
    let mut newest: Option<ControllerTelemetry> = None;
    let until = Instant::now() + CMD_CONFIRM;
    let confirmed = loop {
        while let Ok(Some(s)) = tel.receive() {
            ticks += 1;
            newest = Some(*s.payload());
        }
        if ticks >= 10 {
            break true;
        }
        if Instant::now() >= until {
            break false;
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    let what = match a.mode.as_deref() {
        Some(m) => format!("mode {m}"),
        None => "mode keep".into(),
    };
    let vel = if op.sets_velocity() {
        format!("r = ({}, {}) m/s", op.velocity[0], op.velocity[1])
    } else {
        "velocity kept".into()
    };
    let Some(t) = newest.filter(|_| confirmed) else {
        bail!(
            "sent ({vel}, {what}) to {reached} subscriber(s), but no controller ticked within {CMD_CONFIRM:?}: nobody acted on it"
        );
    };
    outln!(
        "sent: {vel}, {what}; the controller: {}, r = ({}, {}) m/s",
        t.mode().map_or("?", |m| m.name()),
        t.r[0],
        t.r[1]
    );
    Ok(())
}

/// `husky estop`: exit 0, 1 (nobody subscribed or confirmed) or 2 (configuration).
pub fn estop_main(a: &EStopArgs) -> std::process::ExitCode {
    let action = if a.clear {
        SafetyAction::Clear
    } else {
        SafetyAction::EStop
    };
    match a.common.load() {
        Ok(config) => exit("estop", safety(&config, action), 1),
        Err(e) => exit("estop", Err(anyhow::anyhow!(e)), EXIT_BAD_INPUT),
    }
}

/// Publishes `action` on the safety channel and waits for the nodes to show it (module docs).
pub fn safety(config: &husky_config::Config, action: SafetyAction) -> anyhow::Result<()> {
    let n = node(config, "estop")?;
    let tel = ipc_types::subscriber(
        &ipc_types::controller_telemetry(&n)?,
        ipc_types::SUBSCRIBER_MAX_BUFFER,
    )?;
    let subs = status_subs(&n)?;
    let publisher = ipc_types::publisher(&ipc_types::safety_command(&n)?)?;
    let mut msg = SafetyCommand::new(action, "husky estop");
    let now = husky_runtime::monotonic_ns();
    msg.header = Header::new(Source::Software, husky_runtime::new_epoch(), now, now);
    let reached = send_counted(&publisher, &msg)?;
    if reached == 0 {
        bail!(
            "nobody is subscribed to {} under prefix {:?}: no controller, plant or driver heard the {}",
            SafetyCommand::SERVICE,
            config.ipc.prefix,
            action.name()
        );
    }
    if action == SafetyAction::ResetFaults {
        // Keep the sample (and the publisher) for two status intervals: every live driver reads
        // the safety channel every cycle, many times over by then.
        std::thread::sleep(status_wait(config));
        outln!(
            "sent reset-faults to {reached} subscriber(s) (the drivers reset drives whose fault is gone; refused while the e-stop is latched)"
        );
        return Ok(());
    }
    let latched = action == SafetyAction::EStop;
    // The controller: the first telemetry tick in (or out of) EStop after the command.
    let mut controller: Option<(u64, ControllerTelemetry)> = None;
    let mut controller_seen = false;
    let mut nodes: Vec<(&'static str, Option<bool>)> =
        subs.iter().map(|(name, _)| (*name, None)).collect();
    let until = Instant::now() + ESTOP_CONFIRM;
    let settled = Instant::now() + status_wait(config).min(ESTOP_CONFIRM);
    loop {
        while let Ok(Some(s)) = tel.receive() {
            let t = *s.payload();
            controller_seen = true;
            let in_estop = t.mode() == Some(ControllerMode::EStop);
            if controller.is_none() && in_estop == latched && t.header.stamp_ns >= now {
                controller = Some((t.header.stamp_ns - now, t));
            }
        }
        for ((_, sub), (_, state)) in subs.iter().zip(nodes.iter_mut()) {
            while let Ok(Some(s)) = sub.receive() {
                let st = s.payload();
                if st.header.stamp_ns < now {
                    continue;
                }
                if let Some(v) = st.counter("estop") {
                    *state = Some((v != 0) == latched);
                }
            }
        }
        // Done when the controller has shown it and every node that reported an `estop`
        // counter since the command shows it too, after two status intervals (every live node
        // has reported by then).
        let nodes_done = nodes.iter().all(|(_, s)| *s != Some(false));
        if controller.is_some() && nodes_done && Instant::now() >= settled
            || Instant::now() >= until
        {
            break;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut confirmed: Vec<String> = Vec::new();
    if let Some((dt, t)) = &controller {
        confirmed.push(format!(
            "controller ({} {:.2} ms after the command, tick {})",
            t.mode().map_or("?", |m| m.name()),
            *dt as f64 / 1e6,
            t.tick
        ));
    }
    let mut unconfirmed: Vec<&str> = Vec::new();
    for (name, state) in &nodes {
        match state {
            Some(true) => confirmed.push((*name).to_string()),
            Some(false) => unconfirmed.push(name),
            None => {}
        }
    }
    if controller.is_none() && controller_seen {
        unconfirmed.push("controller");
    }
    let what = if latched { "e-stop" } else { "clear" };
    if confirmed.is_empty() {
        bail!(
            "{what} sent to {reached} subscriber(s), but no node confirmed it within {ESTOP_CONFIRM:?}"
        );
    }
    outln!(
        "{what}: sent to {reached} subscriber(s); confirmed by {}",
        confirmed.join(", ")
    );
    if !unconfirmed.is_empty() {
        bail!(
            "{what}: not confirmed within {ESTOP_CONFIRM:?} by {}",
            unconfirmed.join(", ")
        );
    }
    Ok(())
}
