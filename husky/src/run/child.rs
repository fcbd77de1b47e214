//! The children of `husky run`: spawned from this binary, tied to the run's life, stopped with
//! SIGTERM then SIGKILL.

use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use ipc_types::{Header, Message, NodeStatus, OperatorCommand, OperatorMode, Source};

use super::{START_TIMEOUT, STOP_TIMEOUT};
use crate::procs::Common;

/// A child process of the run.
#[derive(Debug)]
pub(super) struct Proc {
    pub(super) name: &'static str,
    child: Child,
    pub(super) status: Option<ExitStatus>,
}

impl Proc {
    pub(super) fn spawn(
        name: &'static str,
        common: &Common,
        extra: &[String],
    ) -> anyhow::Result<Self> {
        let exe = std::env::current_exe().context("cannot find this executable")?;
        let mut cmd = Command::new(exe);
        cmd.arg(name).args(common.to_args()).args(extra);
        // The children are ours, not systemd's.
        cmd.env_remove("NOTIFY_SOCKET")
            .env_remove("WATCHDOG_USEC")
            .env_remove("WATCHDOG_PID")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit());
        if std::env::var_os("RUST_LOG").is_none() {
            cmd.env("RUST_LOG", "warn");
        }
        // The children do not outlive the run: when it dies (SIGKILL, a panic, `husky run | head`
        // and the broken pipe) the kernel sends them SIGTERM, and they stop as on Ctrl-C (the
        // recorder finishes its MCAP). The run spawns them from its main thread, which lives as
        // long as the process (PR_SET_PDEATHSIG follows the spawning thread).
        husky_os::proc::terminate_with_parent(&mut cmd);
        let child = cmd
            .spawn()
            .with_context(|| format!("cannot start husky {name}"))?;
        Ok(Self {
            name,
            child,
            status: None,
        })
    }

    /// The exit status once it has exited.
    pub(super) fn poll(&mut self) -> Option<ExitStatus> {
        if self.status.is_none() {
            self.status = self.child.try_wait().ok().flatten();
        }
        self.status
    }

    /// SIGTERM, wait, SIGKILL after [`STOP_TIMEOUT`]. True when it exited 0 on SIGTERM.
    pub(super) fn stop(&mut self) -> bool {
        self.stop_within(STOP_TIMEOUT)
    }

    /// SIGTERM, wait, SIGKILL after `timeout`. True when it exited 0 on SIGTERM.
    pub(super) fn stop_within(&mut self, timeout: Duration) -> bool {
        if let Some(s) = self.poll() {
            return s.success();
        }
        // Our own child, which has not been reaped (poll is None).
        let _ = husky_os::proc::send_signal(self.child.id() as i32, husky_os::proc::Signal::Term);
        let until = Instant::now() + timeout;
        while Instant::now() < until {
            if let Some(s) = self.poll() {
                return s.success();
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        crate::errln!(
            "husky run: {} did not stop within {timeout:?}: SIGKILL",
            self.name
        );
        let _ = self.child.kill();
        self.status = self.child.wait().ok();
        false
    }
}

/// An operator command of the run (its own epoch: the run is a publisher of its own).
pub(super) fn operator(mode: OperatorMode, vx: f64, seq: u64, stamp_ns: u64) -> OperatorCommand {
    let mut op = OperatorCommand::zeroed();
    op.header = Header::new(Source::Software, husky_runtime::new_epoch(), seq, stamp_ns);
    op.velocity = [vx, 0.0];
    op.mode = mode as u32;
    op
}

/// Waits for the first NodeStatus of `proc_` on `sub`; an error when it exits first or is silent
/// for [`START_TIMEOUT`].
pub(super) fn wait_for_status(
    sub: &ipc_types::Sub<NodeStatus>,
    proc_: &mut Proc,
    shutdown: &husky_runtime::Shutdown,
) -> anyhow::Result<()> {
    let until = Instant::now() + START_TIMEOUT;
    let mut newest = None;
    while Instant::now() < until && !shutdown.requested() {
        ipc_types::drain_newest(sub, &mut newest);
        if newest.is_some() {
            return Ok(());
        }
        if let Some(s) = proc_.poll() {
            bail!("husky {} exited at start ({s})", proc_.name);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    bail!(
        "husky {} did not publish its status within {START_TIMEOUT:?}",
        proc_.name
    )
}
