//! Operator commands: `husky status`, `husky top`, `husky cmd`, `husky swap`.
//!
//! - `status` reads `husky/status/<node>` of every known node once (waiting up to two status
//!   intervals) and prints health, mode, loop statistics, counters and age.
//! - `top` does the same every second until Ctrl-C.
//! - `cmd` publishes one OperatorCommand. The operator channel has one publisher: while
//!   `husky run` owns it, `cmd` is refused with a message that says so. Its seq is the
//!   `CLOCK_MONOTONIC` ns of the command, so every Walk is a new event for the controller.
//! - `swap --to none` stops the simulated plant through the pid file it writes
//!   ([`crate::procs::plant_pid_file`]), with SIGTERM; `swap --to sim` starts a detached
//!   `husky plant-sim` (same `--config`/`--prefix`) and waits for its pid file. Detached means
//!   its own session (`setsid`: a Ctrl-C or a `timeout` on the caller's process group does not
//!   reach it) and none of the caller's descriptors: stdin and stdout are /dev/null, stderr is
//!   [`crate::procs::plant_log_file`] (so `x=$(husky swap --to sim 2>&1)` returns). The
//!   controller keeps running either way (on the robot: `systemctl start husky-sim.target` or
//!   `husky-hw.target`).

use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use ipc_types::{
    ChannelError, ControllerMode, Header, Health, Message, NodeStatus, OperatorCommand,
    OperatorMode, Source,
};

use crate::procs::{Common, is_live_plant, plant_log_file, plant_pid_file, read_pid_file};
use crate::{errln, out, outln};

/// Nodes `husky status` looks for.
pub const KNOWN_NODES: &[&str] = &[
    "controller",
    "plant-sim",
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
}

/// Arguments of `husky cmd`.
#[derive(Debug, Clone, clap::Args)]
#[command(group(clap::ArgGroup::new("what").required(true).multiple(true).args(["vx", "vy", "mode"])))]
pub struct CmdArgs {
    #[command(flatten)]
    /// `--config` and `--prefix`.
    pub common: Common,
    /// Forward velocity r, m/s.
    #[arg(long, allow_negative_numbers = true)]
    pub vx: Option<f64>,
    /// Lateral velocity r, m/s.
    #[arg(long, allow_negative_numbers = true)]
    pub vy: Option<f64>,
    /// Mode request (an event: acted on once).
    #[arg(long, value_parser = ["stand", "walk", "stop"])]
    pub mode: Option<String>,
}

/// Arguments of `husky swap`.
#[derive(Debug, Clone, clap::Args)]
pub struct SwapArgs {
    #[command(flatten)]
    /// `--config` and `--prefix`.
    pub common: Common,
    /// `none`: stop the simulated plant; `sim`: start one.
    #[arg(long, value_parser = ["sim", "none"])]
    pub to: String,
}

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
    out!(
        "{}",
        format_status(&read_statuses(&subs, status_wait(&config)))
    );
    Ok(())
}

/// `husky top`: [`status`] every second until Ctrl-C.
pub fn top(a: &StatusArgs) -> anyhow::Result<()> {
    let config = a.common.load().map_err(anyhow::Error::msg)?;
    let shutdown = husky_runtime::install_shutdown_handler()?;
    let n = node(&config, "top")?;
    let subs = status_subs(&n)?;
    while !shutdown.requested() {
        let table = format_status(&read_statuses(&subs, Duration::from_secs(1)));
        // Clear the screen and home the cursor. Nobody reading (a closed pipe): stop.
        if !crate::out::print_stdout(format_args!("\x1b[2J\x1b[H{table}")) {
            break;
        }
    }
    Ok(())
}

/// `husky cmd`.
pub fn cmd(a: &CmdArgs) -> anyhow::Result<()> {
    let config = a.common.load().map_err(anyhow::Error::msg)?;
    let n = node(&config, "cmd")?;
    let ch = ipc_types::operator_command(&n)?;
    let publisher = ipc_types::publisher(&ch).map_err(|e| match e {
        ChannelError::PublisherTaken { .. } => anyhow::anyhow!(
            "the operator channel is taken: `husky run` (or another `husky cmd`) owns it under prefix {:?}",
            config.ipc.prefix
        ),
        other => other.into(),
    })?;
    let mut op = OperatorCommand::zeroed();
    let now = husky_runtime::monotonic_ns();
    op.header = Header::new(Source::Software, husky_runtime::new_epoch(), now, now);
    op.velocity = [a.vx.unwrap_or(0.0), a.vy.unwrap_or(0.0)];
    op.mode = match a.mode.as_deref() {
        Some("stand") => OperatorMode::Stand,
        Some("walk") => OperatorMode::Walk,
        Some("stop") => OperatorMode::Stop,
        _ => OperatorMode::Keep,
    } as u32;
    op.validate()
        .map_err(|e| anyhow::anyhow!("invalid command: {e}"))?;
    ipc_types::send(&publisher, &op)?;
    // The controller drains every 0.5 ms; keep the sample alive until it has surely been read.
    std::thread::sleep(Duration::from_millis(100));
    println!(
        "sent: r = ({}, {}) m/s, mode {}",
        op.velocity[0],
        op.velocity[1],
        a.mode.as_deref().unwrap_or("keep")
    );
    Ok(())
}

/// The live plant named by the pid file; an untrusted file is reported, not used.
fn read_pid(path: &std::path::Path) -> Option<i32> {
    match read_pid_file(path) {
        Ok(pid) => pid.filter(|p| is_live_plant(*p)),
        Err(why) => {
            errln!("husky swap: ignoring the pid file {why}");
            None
        }
    }
}

/// The last non-empty line of a (small, bounded) log file, for a plant that exited at start.
fn last_log_line(path: &std::path::Path) -> Option<String> {
    let bytes = husky_config::fsio::read_regular(path, 1 << 20, false).ok()?;
    String::from_utf8_lossy(&bytes)
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .map(|l| husky_config::clip(l.trim()).into_owned())
}

fn alive(pid: i32) -> bool {
    // SAFETY: signal 0 only checks that the process exists.
    let exists = unsafe { libc::kill(pid, 0) == 0 };
    // An exited child its parent (`husky run`, a test, a supervisor) has not reaped yet is a
    // zombie: it still exists for kill(2) but has stopped.
    exists && !zombie(pid)
}

fn zombie(pid: i32) -> bool {
    // /proc/PID/stat: "pid (comm) S ...": the state follows the last ')'.
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|s| {
            s.rfind(')')
                .and_then(|i| s[i + 1..].trim_start().chars().next())
        })
        == Some('Z')
}

/// The detached plant's stderr: created or truncated, never through a symlink, only our own file.
fn open_log(path: &std::path::Path) -> anyhow::Result<std::fs::File> {
    use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
    let f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(false)
        .mode(0o600)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK | libc::O_CLOEXEC)
        .open(path)
        .with_context(|| format!("cannot open the plant's log {}", path.display()))?;
    let meta = f.metadata().context("plant log")?;
    // SAFETY: geteuid(2) cannot fail.
    let me = unsafe { libc::geteuid() };
    if !meta.is_file() || meta.uid() != me {
        bail!(
            "refusing the plant's log {}: not a regular file of yours",
            path.display()
        );
    }
    f.set_len(0).context("plant log")?;
    Ok(f)
}

/// `husky swap`.
pub fn swap(a: &SwapArgs) -> anyhow::Result<()> {
    let config = a.common.load().map_err(anyhow::Error::msg)?;
    let path = plant_pid_file(&config.ipc.prefix);
    let running = read_pid(&path);
    match (a.to.as_str(), running) {
        ("none", None) => bail!(
            "no simulated plant is running (no live pid in {})",
            path.display()
        ),
        ("none", Some(pid)) => {
            // SAFETY: a plain kill(2) on the pid the plant wrote (checked to be husky plant-sim).
            unsafe { libc::kill(pid, libc::SIGTERM) };
            let until = Instant::now() + Duration::from_secs(5);
            while alive(pid) && Instant::now() < until {
                std::thread::sleep(Duration::from_millis(10));
            }
            if alive(pid) {
                bail!("plant-sim (pid {pid}) did not stop within 5 s");
            }
            outln!("plant-sim (pid {pid}) stopped; the controller holds");
            Ok(())
        }
        ("sim", Some(pid)) => bail!("a simulated plant is already running (pid {pid})"),
        ("sim", None) => {
            use std::os::unix::process::CommandExt;
            // A pid file the plant would refuse (a symlink, another user's): say so now, before
            // a plant is started that nobody could find or stop through it.
            if let Err(why) = read_pid_file(&path) {
                bail!("cannot use the pid file {why}; remove it first");
            }
            let exe = std::env::current_exe().context("cannot find this executable")?;
            let log_path = plant_log_file(&config.ipc.prefix);
            let log = open_log(&log_path)?;
            let mut cmd = std::process::Command::new(exe);
            cmd.arg("plant-sim")
                .args(a.common.to_args())
                .env_remove("NOTIFY_SOCKET")
                .env_remove("WATCHDOG_USEC")
                .env_remove("WATCHDOG_PID")
                .stdin(std::process::Stdio::null())
                .stdout(std::process::Stdio::null())
                .stderr(log);
            // SAFETY: setsid(2) is async-signal-safe and touches no memory of the parent's.
            unsafe {
                cmd.pre_exec(|| {
                    if libc::setsid() < 0 {
                        return Err(std::io::Error::last_os_error());
                    }
                    Ok(())
                });
            }
            let mut child = cmd.spawn().context("cannot start husky plant-sim")?;
            let until = Instant::now() + Duration::from_secs(10);
            while Instant::now() < until {
                if let Some(s) = child.try_wait().context("plant-sim")? {
                    match last_log_line(&log_path) {
                        Some(l) => bail!("husky plant-sim exited at start ({s}): {l}"),
                        None => bail!("husky plant-sim exited at start ({s})"),
                    }
                }
                if read_pid_file(&path).ok().flatten() == Some(child.id() as i32) {
                    outln!(
                        "plant-sim started (pid {}, log {}); the controller re-initialises and stands",
                        child.id(),
                        log_path.display()
                    );
                    return Ok(());
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            // Not left running where nothing can find it.
            // SAFETY: a plain kill(2) on our own, unreaped child.
            unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
            let _ = child.wait();
            bail!("husky plant-sim did not start within 10 s (stopped it again)")
        }
        (other, _) => bail!("--to {other}: expected sim or none"),
    }
}
