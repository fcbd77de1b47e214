//! `husky swap`: the plant under a running controller, from the shell (docs/running.md, "Swap
//! the plant"). Three plants:
//!
//! - `--to sim`: `husky plant-sim`;
//! - `--to robot`: the simulated robot behind the robot's own protocols (docs/hil.md):
//!   `husky robot-sim` first (its drives must listen when the driver boots them), then the real
//!   `husky can-driver` and `husky mavlink-bridge` against it. The config must put the CAN buses
//!   on udp_multicast and the MAVLink URL on UDP, as `husky run --hil` requires (e.g.
//!   `--config config/hil.toml`): a simulated robot is never put on the robot's own buses;
//! - `--to none`: no plant (the controller holds).
//!
//! Whatever other plant runs is stopped first, with SIGTERM, and waited for: the drivers before
//! robot-sim (their way out disables the drives and disarms the fans, and robot-sim answers it),
//! so at no time do two plants publish. The controller keeps running throughout; it holds on the
//! new epoch and stands only when an operator asks (docs/state-machine.md).
//!
//! Each process is found by its pid file in [`crate::procs::runtime_dir`]
//! (`husky-<prefix><name>.pid`; `plant-sim` and `robot-sim` write their own once their channels
//! are theirs, this command writes the drivers' when it starts them), trusted only when it is a
//! regular file of this user that names a live `husky <name>`. A started process is detached:
//! its own session (`setsid`: a Ctrl-C or a `timeout` on the caller's process group does not
//! reach it) and none of the caller's descriptors: stdin and stdout are /dev/null, stderr is
//! [`crate::procs::log_file`] (so `x=$(husky swap --to sim 2>&1)` returns). On the robot the
//! same swaps are `systemctl start husky-sim.target`, `husky-hw.target` (docs/bring-up.md).

use std::path::Path;
use std::process::Child;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};

use crate::procs::{Common, create_private_file, is_live, log_file, pid_file, read_pid_file};
use crate::{errln, outln};

/// Arguments of `husky swap`.
#[derive(Debug, Clone, clap::Args)]
pub struct SwapArgs {
    #[command(flatten)]
    /// `--config` and `--prefix`.
    pub common: Common,
    /// `sim`: husky plant-sim; `robot`: husky robot-sim behind the real can-driver and
    /// mavlink-bridge (a config with udp_multicast buses and a UDP MAVLink URL, e.g.
    /// config/hil.toml); `none`: no plant. The plant that runs is stopped first.
    #[arg(long, value_parser = ["sim", "robot", "none"])]
    pub to: String,
}

/// The simulated robot's processes, in their start order (stopped in the reverse one).
const ROBOT: [&str; 3] = ["robot-sim", "can-driver", "mavlink-bridge"];
/// The longest a process may take to stop after SIGTERM (the drivers' way out: a disarm's
/// COMMAND_ACK for up to 3 s, the drives' exit sequence).
const STOP_TIMEOUT: Duration = Duration::from_secs(5);
/// The longest `plant-sim` or `robot-sim` may take to own its channels.
const START_TIMEOUT: Duration = Duration::from_secs(10);
/// A driver that is still running this long after its start has started.
const DRIVER_SETTLE: Duration = Duration::from_millis(500);

/// `husky swap`.
pub fn swap(a: &SwapArgs) -> anyhow::Result<()> {
    let config = a.common.load().map_err(anyhow::Error::msg)?;
    let prefix = config.ipc.prefix.clone();
    let sim = live(&prefix, "plant-sim");
    let robot: Vec<(&str, i32)> = ROBOT
        .iter()
        .filter_map(|n| live(&prefix, n).map(|p| (*n, p)))
        .collect();
    match a.to.as_str() {
        "none" => {
            if sim.is_none() && robot.is_empty() {
                bail!(
                    "no simulated plant is running (no live pid in {})",
                    pid_file(&prefix, "plant-sim").display()
                );
            }
            stop_robot(&prefix, &robot)?;
            if let Some(pid) = sim {
                stop(&prefix, "plant-sim", pid)?;
            }
            outln!("the controller holds (no plant)");
            Ok(())
        }
        "sim" => {
            if let Some(pid) = sim {
                bail!("a simulated plant is already running (pid {pid})");
            }
            stop_robot(&prefix, &robot)?;
            let child = start_owning(a, &prefix, "plant-sim")?;
            outln!(
                "plant-sim started (pid {}, log {}); the controller re-initialises and stands",
                child,
                log_file(&prefix, "plant-sim").display()
            );
            Ok(())
        }
        "robot" => {
            if let Some((_, pid)) = robot.iter().find(|(n, _)| *n == "robot-sim") {
                bail!("the simulated robot is already running (robot-sim pid {pid})");
            }
            crate::robot_sim::require_simulated_transports(&config, "--to robot")
                .map_err(anyhow::Error::msg)?;
            stop_robot(&prefix, &robot)?;
            if let Some(pid) = sim {
                stop(&prefix, "plant-sim", pid)?;
            }
            start_robot(a, &prefix)
        }
        other => bail!("--to {other}: expected sim, robot or none"),
    }
}

/// robot-sim (once it owns its channels), then the drivers; a failure stops what started.
fn start_robot(a: &SwapArgs, prefix: &str) -> anyhow::Result<()> {
    let mut started: Vec<(&str, i32)> = Vec::new();
    let result = (|| -> anyhow::Result<()> {
        started.push(("robot-sim", start_owning(a, prefix, "robot-sim")?));
        for name in &ROBOT[1..] {
            started.push((name, start_driver(a, prefix, name)?));
        }
        Ok(())
    })();
    if let Err(e) = result {
        // Not left running where nothing expects it.
        let _ = stop_robot(prefix, &started);
        return Err(e);
    }
    let pids: Vec<String> = started.iter().map(|(n, p)| format!("{n} {p}")).collect();
    outln!(
        "the simulated robot started ({}; logs {}); the controller re-initialises and stands when told",
        pids.join(", "),
        log_file(prefix, "*").display()
    );
    Ok(())
}

/// The robot's processes that run, drivers first.
fn stop_robot(prefix: &str, running: &[(&str, i32)]) -> anyhow::Result<()> {
    for name in ROBOT.iter().rev() {
        if let Some((_, pid)) = running.iter().find(|(n, _)| n == name) {
            stop(prefix, name, *pid)?;
        }
    }
    Ok(())
}

/// The live `husky name` of its pid file; an untrusted file is reported, not used.
fn live(prefix: &str, name: &str) -> Option<i32> {
    match read_pid_file(&pid_file(prefix, name)) {
        Ok(pid) => pid.filter(|p| is_live(*p, name)),
        Err(why) => {
            errln!("husky swap: ignoring the pid file {why}");
            None
        }
    }
}

/// SIGTERM, and the wait for the exit; the pid file this command wrote goes with it.
fn stop(prefix: &str, name: &str, pid: i32) -> anyhow::Result<()> {
    // The pid its file named (checked to be `husky name`); gone already is fine.
    let _ = husky_os::proc::send_signal(pid, husky_os::proc::Signal::Term);
    let until = Instant::now() + STOP_TIMEOUT;
    while alive(pid) && Instant::now() < until {
        std::thread::sleep(Duration::from_millis(10));
    }
    if alive(pid) {
        bail!("{name} (pid {pid}) did not stop within {STOP_TIMEOUT:?}");
    }
    let path = pid_file(prefix, name);
    if read_pid_file(&path) == Ok(Some(pid)) {
        let _ = std::fs::remove_file(&path);
    }
    outln!("{name} (pid {pid}) stopped");
    Ok(())
}

/// `husky name` detached, with the caller's `--config`/`--prefix`.
fn spawn_detached(a: &SwapArgs, prefix: &str, name: &str) -> anyhow::Result<Child> {
    let exe = std::env::current_exe().context("cannot find this executable")?;
    let log = open_log(&log_file(prefix, name))?;
    let mut cmd = std::process::Command::new(exe);
    cmd.arg(name)
        .args(a.common.to_args())
        .env_remove("NOTIFY_SOCKET")
        .env_remove("WATCHDOG_USEC")
        .env_remove("WATCHDOG_PID")
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(log);
    husky_os::proc::new_session_before_exec(&mut cmd);
    cmd.spawn()
        .with_context(|| format!("cannot start husky {name}"))
}

/// A process that writes its own pid file once its channels are its (`plant-sim`,
/// `robot-sim`): started and waited for. Its pid.
fn start_owning(a: &SwapArgs, prefix: &str, name: &str) -> anyhow::Result<i32> {
    let path = pid_file(prefix, name);
    // A pid file the process would refuse (a symlink, another user's): say so now, before a
    // process is started that nobody could find or stop through it.
    if let Err(why) = read_pid_file(&path) {
        bail!("cannot use the pid file {why}; remove it first");
    }
    let mut child = spawn_detached(a, prefix, name)?;
    let pid = child.id() as i32;
    let until = Instant::now() + START_TIMEOUT;
    while Instant::now() < until {
        exited_at_start(&mut child, prefix, name)?;
        if read_pid_file(&path).ok().flatten() == Some(pid) {
            return Ok(pid);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // Our own, unreaped child: not left running where nothing can find it.
    let _ = husky_os::proc::send_signal(pid, husky_os::proc::Signal::Term);
    let _ = child.wait();
    bail!("husky {name} did not start within {START_TIMEOUT:?} (stopped it again)")
}

/// A driver: started, its pid file written, and still running after [`DRIVER_SETTLE`].
fn start_driver(a: &SwapArgs, prefix: &str, name: &str) -> anyhow::Result<i32> {
    let path = pid_file(prefix, name);
    match read_pid_file(&path) {
        Err(why) => bail!("cannot use the pid file {why}; remove it first"),
        Ok(Some(pid)) if is_live(pid, name) => {
            bail!("husky {name} is already running (pid {pid}) outside the simulated robot")
        }
        Ok(Some(_)) => std::fs::remove_file(&path)
            .with_context(|| format!("cannot remove the stale {}", path.display()))?,
        Ok(None) => {}
    }
    let mut child = spawn_detached(a, prefix, name)?;
    let pid = child.id() as i32;
    let write = || -> std::io::Result<()> {
        use std::io::Write;
        create_private_file(&path)?.write_all(format!("{pid}\n").as_bytes())
    };
    if let Err(e) = write() {
        let _ = husky_os::proc::send_signal(pid, husky_os::proc::Signal::Term);
        let _ = child.wait();
        bail!(
            "cannot write {}: {e} (stopped husky {name} again)",
            path.display()
        );
    }
    let until = Instant::now() + DRIVER_SETTLE;
    while Instant::now() < until {
        if let Err(e) = exited_at_start(&mut child, prefix, name) {
            let _ = std::fs::remove_file(&path);
            return Err(e);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(pid)
}

/// An error naming the last line of its log when `child` has exited.
fn exited_at_start(child: &mut Child, prefix: &str, name: &str) -> anyhow::Result<()> {
    if let Some(s) = child.try_wait().with_context(|| name.to_string())? {
        match last_log_line(&log_file(prefix, name)) {
            Some(l) => bail!("husky {name} exited at start ({s}): {l}"),
            None => bail!("husky {name} exited at start ({s})"),
        }
    }
    Ok(())
}

/// The last non-empty line of a (small, bounded) log file, for a process that exited at start.
fn last_log_line(path: &Path) -> Option<String> {
    let bytes = husky_config::fsio::read_regular(path, 1 << 20, false).ok()?;
    String::from_utf8_lossy(&bytes)
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .map(|l| husky_config::clip(l.trim()).into_owned())
}

fn alive(pid: i32) -> bool {
    let exists = husky_os::proc::exists(pid);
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

/// A detached process's stderr: created or truncated, never through a symlink, only our own file.
fn open_log(path: &Path) -> anyhow::Result<std::fs::File> {
    use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
    let f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(false)
        .mode(0o600)
        .custom_flags(husky_os::fs::NOFOLLOW | husky_os::fs::NONBLOCK | husky_os::fs::CLOEXEC)
        .open(path)
        .with_context(|| format!("cannot open the log {}", path.display()))?;
    let meta = f.metadata().context("log")?;
    let me = husky_os::proc::euid();
    if !meta.is_file() || meta.uid() != me {
        bail!(
            "refusing the log {}: not a regular file of yours",
            path.display()
        );
    }
    f.set_len(0).context("log")?;
    Ok(f)
}
