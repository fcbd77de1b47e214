//! `husky run`: the stack on the simulated plant as child processes of this binary.
//!
//! Starts `husky controller`, waits for its NodeStatus, starts `husky plant-sim`, drives the
//! scenario (stand, then walk at `--vx`) by publishing OperatorCommand, shows a live line, stops
//! the children after the walk (SIGTERM, then SIGKILL after [`STOP_TIMEOUT`]) and prints the
//! summary table ([`crate::summary`]) computed from what was published: ControllerTelemetry,
//! GrfEstimate and SimTruth of every tick. Exit 1 when a child failed.
//!
//! The controller is passive until an operator's Stand, so the run sends one first, once the
//! controller is up (subscribed; a real-time controller ignores commands stamped before its
//! start) and before the plant starts. Real-time: the Stand stamped with `CLOCK_MONOTONIC`,
//! the Walk when the controller's telemetry has run `--stand` s since the first plant sample.
//! Lockstep: the Stand stamped 0 and the Walk stamped `--stand` s on the plant's simulated
//! clock; the controller applies each when its clock reaches the stamp, which makes the run
//! the same as `husky sim`.
//! Telemetry is paired with the SimTruth of the plant state the controller stepped on (equal
//! stamps in lockstep; the newest not later in real time) and with the GrfEstimate of the same
//! tick (same seq).
//!
//! Recording (unless `--no-record`): `husky record --out DIR` starts first, and the stack only
//! once the recorder's status shows its subscriptions are set up, so it has every tick; it stops
//! last, after the children, and writes the summary of its MCAP. `DIR` (default
//! `runs/<UTC time>/`) then holds `recording.mcap` and `summary.json` (the summary table's
//! values, the effective config, the version, the scenario) and `plots/`, the figures of
//! `husky plot`.
//!
//! The operator channel takes several publishers: a `husky cmd` during the run reaches the
//! controller too (a Stop stops the walk; the run does not send the Walk again).
//!
//! `--hil`: the robot's own path (docs/hil.md). Instead of `husky plant-sim` the run starts
//! `husky robot-sim` (the same plant behind simulated CAN drives and a simulated autopilot),
//! then `husky can-driver` and `husky mavlink-bridge` against it, unchanged: the controller
//! sees JointState and BodyState of source Hardware and runs on its estimator. The drives must
//! boot and the bridge must confirm the autopilot's failsafe parameters before the inputs are
//! fresh, so the scenario's clock starts when the controller starts to stand (its first
//! telemetry out of Idle), not at the plant's first sample; the summary has the same
//! definitions, scored from SimTruth. robot-sim measures the latency of the command and
//! attitude paths (`--latency-out`, [`crate::latency`]) and writes it at exit; the run prints it
//! under the summary (`latency` in `--json`, `latency.json` and `summary.json` in the run
//! directory).

use std::collections::VecDeque;
use std::io::IsTerminal;
use std::os::unix::process::CommandExt;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use husky_controller::Outputs;
use iceoryx2::port::update_connections::UpdateConnections;
use ipc_types::{
    ControllerMode, ControllerTelemetry, GrfEstimate, Header, JointCommand, Message, NodeStatus,
    OperatorCommand, OperatorMode, SUBSCRIBER_MAX_BUFFER, SimTruth, Source, ThrustCommand,
    hold_reason,
};

use crate::latency::LatencyReport;
use crate::procs::Common;
use crate::scenario::Row;
use crate::summary::{Summary, SummaryBuilder};

/// SIGTERM to SIGKILL.
pub const STOP_TIMEOUT: Duration = Duration::from_secs(3);
/// SIGTERM to SIGKILL for the recorder: it writes out its queue (up to
/// [`crate::record::QUEUE_DEPTH`] samples) and the MCAP summary first.
pub const RECORD_STOP_TIMEOUT: Duration = Duration::from_secs(60);
/// Longest wait for a child's first NodeStatus.
pub const START_TIMEOUT: Duration = Duration::from_secs(30);

/// Arguments of `husky run`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    #[command(flatten)]
    /// `--config` and `--prefix`.
    pub common: Common,
    /// Walking time, s (after the stand).
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
    /// Standing time before the Walk command (includes the 1 s stand-up), s.
    #[arg(long, default_value_t = 1.5)]
    pub stand: f64,
    /// Forward velocity r, m/s.
    #[arg(long, default_value_t = 0.2, allow_negative_numbers = true)]
    pub vx: f64,
    /// Lockstep: the processes step together as fast as they can (same result as `husky sim`).
    #[arg(long)]
    pub lockstep: bool,
    /// Print the summary as JSON (and the telemetry hash) instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Do not record (no `husky record`, no run directory).
    #[arg(long)]
    pub no_record: bool,
    /// The run directory (default: runs/<UTC time>): recording.mcap, summary.json.
    #[arg(long, value_name = "DIR", conflicts_with = "no_record")]
    pub out: Option<std::path::PathBuf>,
    /// The robot's own path: `husky robot-sim` + `husky can-driver` + `husky mavlink-bridge`
    /// instead of `husky plant-sim` (the config's CAN buses on `udp_multicast`, its MAVLink
    /// URL on UDP; docs/hil.md).
    #[arg(long, conflicts_with = "lockstep")]
    pub hil: bool,
}

/// FNV-1a over the deterministic fields of the telemetry (everything but epochs and
/// `compute_ns`): equal for two lockstep runs of the same config.
#[derive(Debug, Clone, Copy)]
pub struct TelemetryHash(u64);

impl Default for TelemetryHash {
    fn default() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }
}

impl TelemetryHash {
    fn word(&mut self, w: u64) {
        for b in w.to_le_bytes() {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
        }
    }
    /// Adds one message.
    pub fn push(&mut self, t: &ControllerTelemetry) {
        for w in [
            t.header.seq,
            t.header.stamp_ns,
            t.tick,
            u64::from(t.plant_source),
            u64::from(t.mode),
            u64::from(t.hold_reason),
            u64::from(t.stance_mask),
            t.rejected_inputs,
        ] {
            self.word(w);
        }
        let floats = [t.gait_phase, t.erg_margin, t.erg_delta]
            .into_iter()
            .chain(t.v_w)
            .chain(t.r)
            .chain(t.attitude_error)
            .chain(t.wrench)
            .chain(t.body_ref)
            .chain(t.est_position)
            .chain(t.est_velocity)
            .chain(t.est_covariance);
        for f in floats {
            self.word(f.to_bits());
        }
    }
    /// The hash.
    pub fn value(&self) -> u64 {
        self.0
    }
}

/// A child process of the run.
#[derive(Debug)]
struct Proc {
    name: &'static str,
    child: Child,
    status: Option<ExitStatus>,
}

impl Proc {
    fn spawn(name: &'static str, common: &Common, extra: &[String]) -> anyhow::Result<Self> {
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
        let parent = std::process::id() as libc::pid_t;
        // SAFETY: prctl(2) and getppid(2) are async-signal-safe; nothing else runs between fork
        // and exec, and the closure touches no memory of the parent's but the copied pid.
        unsafe {
            cmd.pre_exec(move || {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // The parent died before the prctl: nobody would send the signal.
                if libc::getppid() != parent {
                    return Err(std::io::Error::other("husky run exited while starting it"));
                }
                Ok(())
            });
        }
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
    fn poll(&mut self) -> Option<ExitStatus> {
        if self.status.is_none() {
            self.status = self.child.try_wait().ok().flatten();
        }
        self.status
    }

    /// SIGTERM, wait, SIGKILL after [`STOP_TIMEOUT`]. True when it exited 0 on SIGTERM.
    fn stop(&mut self) -> bool {
        self.stop_within(STOP_TIMEOUT)
    }

    /// SIGTERM, wait, SIGKILL after `timeout`. True when it exited 0 on SIGTERM.
    fn stop_within(&mut self, timeout: Duration) -> bool {
        if let Some(s) = self.poll() {
            return s.success();
        }
        // SAFETY: a plain kill(2) on our own child, which has not been reaped (poll is None).
        unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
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

/// The latency report of `--hil` in the run directory ([`crate::latency`]).
pub const LATENCY_FILE: &str = "latency.json";

fn read_latency(path: &std::path::Path) -> anyhow::Result<LatencyReport> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("cannot parse {}", path.display()))
}

/// Pairs telemetry with the truth and the estimate of the same tick.
#[derive(Debug, Default)]
struct Pairing {
    truth: VecDeque<SimTruth>,
    grf: VecDeque<GrfEstimate>,
    last_seq: Option<u64>,
    missed: u64,
}

impl Pairing {
    fn pair(&mut self, tel: &ControllerTelemetry) -> Option<(SimTruth, GrfEstimate)> {
        if let Some(s) = self.last_seq
            && tel.header.seq > s + 1
        {
            self.missed += tel.header.seq - s - 1;
        }
        self.last_seq = Some(tel.header.seq);
        let stamp = tel.header.stamp_ns;
        while self.truth.len() > 1 && self.truth[1].header.stamp_ns <= stamp {
            self.truth.pop_front();
        }
        while self
            .grf
            .front()
            .is_some_and(|g| g.header.seq < tel.header.seq)
        {
            self.grf.pop_front();
        }
        let truth = *self.truth.front().filter(|t| t.header.stamp_ns <= stamp)?;
        let grf = *self
            .grf
            .front()
            .filter(|g| g.header.seq == tel.header.seq)?;
        Some((truth, grf))
    }
}

fn operator(mode: OperatorMode, vx: f64, seq: u64, stamp_ns: u64) -> OperatorCommand {
    let mut op = OperatorCommand::zeroed();
    op.header = Header::new(Source::Software, husky_runtime::new_epoch(), seq, stamp_ns);
    op.velocity = [vx, 0.0];
    op.mode = mode as u32;
    op
}

fn wait_for_status(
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

/// `husky run`. Returns the exit code (0 when every child stopped cleanly).
pub fn run(a: &RunArgs) -> anyhow::Result<std::process::ExitCode> {
    let config = a.common.load_for_start().map_err(anyhow::Error::msg)?;
    if a.hil {
        let sim_buses = config
            .can
            .bus
            .iter()
            .all(|b| b.transport == husky_config::CanTransportKind::UdpMulticast);
        if !sim_buses || !config.mavlink.url.starts_with("udp") {
            bail!(
                "--hil needs the CAN buses on udp_multicast and mavlink.url on UDP (this config: \
                 {}, url {}); try --config config/hil.toml (docs/hil.md)",
                if sim_buses {
                    "udp_multicast"
                } else {
                    "not all udp_multicast"
                },
                config.mavlink.url
            );
        }
    }
    if !(a.duration.is_finite() && a.duration > 0.0 && a.stand.is_finite() && a.stand >= 0.0) {
        bail!("--duration must be positive and --stand non-negative");
    }
    let shutdown = husky_runtime::install_shutdown_handler()?;
    let node = husky_runtime::create_node(&config, &format!("husky-run-{}", std::process::id()))?;
    let op_pub = ipc_types::publisher(&ipc_types::operator_command(&node)?)?;
    let big = SUBSCRIBER_MAX_BUFFER;
    let tel_sub = ipc_types::subscriber(&ipc_types::controller_telemetry(&node)?, big)?;
    let grf_sub = ipc_types::subscriber(&ipc_types::grf_estimate(&node)?, big)?;
    let truth_sub = ipc_types::subscriber(&ipc_types::sim_truth(&node)?, big)?;
    let ctrl_status = ipc_types::subscriber(&ipc_types::node_status(&node, "controller")?, 4)?;
    let plant_name = if a.hil {
        crate::robot_sim::NODE_NAME
    } else {
        husky_plant_sim::process::NODE_NAME
    };
    let plant_status = ipc_types::subscriber(&ipc_types::node_status(&node, plant_name)?, 4)?;
    // Not starved by the children under load (a lost telemetry sample is a hole in the summary).
    let _ = husky_runtime::apply_realtime(
        false,
        &husky_config::RtProcess {
            priority: config.realtime.controller.priority.saturating_sub(20),
            cpus: Vec::new(),
        },
    );

    let dt = config.controller_period_s();
    let total_ns = ((a.stand + a.duration) / dt).round() as u64 * (dt * 1e9).round() as u64;
    let mut seq = 1u64;

    let run_dir = if a.no_record {
        None
    } else {
        let dir = a
            .out
            .clone()
            .unwrap_or_else(|| crate::record::default_run_dir(&config.record.runs_dir));
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        Some(dir)
    };
    let mut recorder = match &run_dir {
        Some(dir) => {
            let rec_status = ipc_types::subscriber(
                &ipc_types::node_status(&node, crate::record::NODE_NAME)?,
                4,
            )?;
            let mut out = vec!["--out".to_string(), dir.display().to_string()];
            if a.lockstep {
                out.push("--lockstep".into());
            }
            let mut r = Proc::spawn("record", &a.common, &out)?;
            if let Err(e) = wait_for_status(&rec_status, &mut r, &shutdown) {
                r.stop();
                return Err(e);
            }
            Some(r)
        }
        None => None,
    };
    // `--hil`: robot-sim measures the paths' latency and writes it here at exit (docs/hil.md).
    let latency_file = match &run_dir {
        Some(dir) => dir.join(LATENCY_FILE),
        None => std::env::temp_dir().join(format!("husky-run-{}-latency.json", std::process::id())),
    };
    let _ = std::fs::remove_file(&latency_file);
    let step_args: Vec<String> = if a.lockstep {
        vec!["--lockstep".into()]
    } else {
        Vec::new()
    };
    let mut procs = Vec::new();
    let started = (|| -> anyhow::Result<()> {
        procs.push(Proc::spawn("controller", &a.common, &step_args)?);
        wait_for_status(&ctrl_status, &mut procs[0], &shutdown)?;
        // The controller subscribes before its first status: the commands reach it, in order
        // (in lockstep both wait in its queue for their stamps on the plant's clock).
        let _ = op_pub.update_connections();
        if a.lockstep {
            ipc_types::send(&op_pub, &operator(OperatorMode::Stand, 0.0, seq, 0))?;
            seq += 1;
            let stamp = (a.stand * 1e9).round() as u64;
            ipc_types::send(&op_pub, &operator(OperatorMode::Walk, a.vx, seq, stamp))?;
        } else {
            let now = husky_runtime::monotonic_ns();
            ipc_types::send(&op_pub, &operator(OperatorMode::Stand, 0.0, seq, now))?;
        }
        if a.hil {
            // The robot first (its drives must listen when the driver boots them), then the
            // drivers against it.
            let out = vec![
                "--latency-out".to_string(),
                latency_file.display().to_string(),
            ];
            procs.push(Proc::spawn("robot-sim", &a.common, &out)?);
            let n = procs.len() - 1;
            wait_for_status(&plant_status, &mut procs[n], &shutdown)?;
            procs.push(Proc::spawn("can-driver", &a.common, &[])?);
            procs.push(Proc::spawn("mavlink-bridge", &a.common, &[])?);
        } else {
            procs.push(Proc::spawn("plant-sim", &a.common, &step_args)?);
        }
        Ok(())
    })();
    if let Err(e) = started {
        for p in procs.iter_mut().chain(recorder.as_mut()) {
            p.stop();
        }
        return Err(e);
    }

    let weight = husky_plant_sim::Plant::new(&config)
        .map(|p| p.params().weight())
        .context("plant parameters")?;
    let mut summary = SummaryBuilder::new(config.ground.mu_coulomb, weight, dt);
    summary.set_integrator(
        config.sim.integrator.name(),
        config.sim.integrator_substeps(),
    );
    summary.set_ground(
        config.ground.mu_coulomb,
        config.ground.mu_static,
        config.controller.mu,
    );
    let mut hash = TelemetryHash::default();
    let mut pairing = Pairing::default();
    let mut tel_buf: Vec<ControllerTelemetry> = Vec::with_capacity(big);
    let mut t0_ns: Option<u64> = None;
    let mut walk_sent = a.lockstep;
    let mut done = false;
    let mut failed = false;
    let mut ctrl_st: Option<NodeStatus> = None;
    let mut plant_st: Option<NodeStatus> = None;
    let tty = std::io::stderr().is_terminal();
    let mut next_line = Instant::now();
    let wall = Instant::now();
    let mut last_row: Option<(f64, ControllerTelemetry, SimTruth)> = None;
    // Every entry into Hold during the scenario: (t, hold_reason).
    let mut holds: Vec<(f64, u32)> = Vec::new();
    let mut prev_mode: Option<ControllerMode> = None;
    while !done && !shutdown.requested() {
        for p in &mut procs {
            if let Some(s) = p.poll()
                && !s.success()
            {
                crate::errln!("husky run: {} failed ({s})", p.name);
                failed = true;
            }
        }
        if failed || procs.iter_mut().all(|p| p.poll().is_some()) {
            break;
        }
        // Delivers the history (the Stand) to a subscriber that connected after it.
        let _ = op_pub.update_connections();
        // Telemetry first: its partners were published before it.
        tel_buf.clear();
        while tel_buf.len() < tel_buf.capacity() {
            match tel_sub.receive() {
                Ok(Some(s)) => tel_buf.push(*s.payload()),
                _ => break,
            }
        }
        while let Ok(Some(s)) = grf_sub.receive() {
            pairing.grf.push_back(*s.payload());
        }
        while let Ok(Some(s)) = truth_sub.receive() {
            let tr = *s.payload();
            if t0_ns.is_none() && !a.hil {
                t0_ns = Some(if a.lockstep { 0 } else { tr.header.stamp_ns });
            }
            pairing.truth.push_back(tr);
        }
        if a.hil && t0_ns.is_none() {
            // The scenario starts with the stand-up (module docs).
            t0_ns = tel_buf
                .iter()
                .find(|t| t.mode().is_some_and(|m| m != ControllerMode::Idle))
                .map(|t| t.header.stamp_ns);
        }
        for tel in &tel_buf {
            let Some(t0) = t0_ns else { continue };
            if tel.header.stamp_ns < t0 {
                continue;
            }
            let rel_ns = tel.header.stamp_ns - t0;
            if rel_ns >= total_ns {
                done = true;
                break;
            }
            let Some((truth, grf)) = pairing.pair(tel) else {
                continue;
            };
            if tel.mode() == Some(ControllerMode::Idle) && !a.lockstep {
                continue;
            }
            hash.push(tel);
            let t = rel_ns as f64 * 1e-9;
            let row = Row {
                t,
                truth,
                out: Outputs {
                    joints: JointCommand::zeroed(),
                    thrust: ThrustCommand::zeroed(),
                    grf,
                    telemetry: *tel,
                },
            };
            summary.push(&row.record());
            last_row = Some((t, *tel, truth));
            let mode = tel.mode();
            if mode == Some(ControllerMode::Hold) && prev_mode != Some(ControllerMode::Hold) {
                holds.push((t, tel.hold_reason));
                if tty {
                    crate::errln!();
                }
                crate::errln!(
                    "husky run: t {t:.2} s: the controller holds ({})",
                    hold_reason::describe(tel.hold_reason)
                );
            }
            prev_mode = mode;
            if !walk_sent && t >= a.stand {
                seq += 1;
                let now = husky_runtime::monotonic_ns();
                ipc_types::send(&op_pub, &operator(OperatorMode::Walk, a.vx, seq, now))?;
                walk_sent = true;
            }
        }
        ipc_types::drain_newest(&ctrl_status, &mut ctrl_st);
        ipc_types::drain_newest(&plant_status, &mut plant_st);
        if Instant::now() >= next_line
            && let Some((t, tel, truth)) = &last_row
        {
            next_line += Duration::from_millis(500);
            let p99 = |s: &Option<NodeStatus>| {
                s.map_or("-".to_string(), |s| {
                    format!("{:.0}", s.period_ns[1] as f64 / 1e3)
                })
            };
            let line = format!(
                "t {:6.2} s  {:<8}  speed {:6.3} m/s  v_w {:5.3} m/s  loop p99 us: controller {} plant {}",
                t,
                tel.mode().map_or("?", |m| m.name()),
                truth.velocity[0],
                tel.v_w[0],
                p99(&ctrl_st),
                p99(&plant_st)
            );
            if tty {
                crate::err!("\r{line}   ");
            } else {
                crate::errln!("{line}");
            }
        }
        if tel_buf.is_empty() {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    if tty {
        crate::errln!();
    }
    let mut clean = !failed;
    for p in procs.iter_mut().rev() {
        if !p.stop() {
            crate::errln!(
                "husky run: {} did not stop cleanly ({:?})",
                p.name,
                p.status
            );
            clean = false;
        }
    }
    // Last: the recorder takes what the children published before they stopped.
    if let Some(r) = recorder.as_mut()
        && !r.stop_within(RECORD_STOP_TIMEOUT)
    {
        crate::errln!("husky run: record did not stop cleanly ({:?})", r.status);
        clean = false;
    }
    drop((
        tel_sub,
        grf_sub,
        truth_sub,
        ctrl_status,
        plant_status,
        op_pub,
        node,
    ));
    let s: Summary = summary.summary();
    let latency = if a.hil {
        let l = read_latency(&latency_file);
        if run_dir.is_none() {
            let _ = std::fs::remove_file(&latency_file);
        }
        if let Err(e) = &l {
            crate::errln!("husky run: no latency figures: {e:#}");
        }
        l.ok()
    } else {
        None
    };
    crate::errln!(
        "ran {:.1} s of the scenario in {:.2} s of wall time{}",
        s.ticks as f64 * dt,
        wall.elapsed().as_secs_f64(),
        if a.lockstep { " (lockstep)" } else { "" }
    );
    if pairing.missed > 0 {
        crate::errln!(
            "husky run: warning: {} telemetry samples were missed (the summary has holes)",
            pairing.missed
        );
    }
    if let Some((t, reason)) = holds.first() {
        crate::errln!(
            "husky run: warning: the controller held {} time(s), first at t = {t:.2} s ({}). \
             After a hold it stands and walks only when told again, so this summary is not the \
             whole scenario. In real time on a loaded machine a hold is usually a stall of the \
             loops (README, \"Running the processes\"); `--lockstep` is immune to it.",
            holds.len(),
            hold_reason::describe(*reason)
        );
    }
    let holds_json: Vec<_> = holds
        .iter()
        .map(|(t, r)| serde_json::json!({"t_s": t, "hold_reason": r, "names": hold_reason::describe(*r)}))
        .collect();
    if let Some(dir) = &run_dir {
        let path = dir.join("summary.json");
        let v = serde_json::json!({
            "summary": s,
            "config": config,
            "version": env!("CARGO_PKG_VERSION"),
            "scenario": {
                "stand_s": a.stand,
                "walk_s": a.duration,
                "vx_m_s": a.vx,
                "lockstep": a.lockstep,
                "hil": a.hil,
            },
            "telemetry_hash": format!("{:016x}", hash.value()),
            "missed": pairing.missed,
            "holds": holds_json,
            "recording": crate::record::MCAP_FILE,
            "latency": latency,
        });
        std::fs::write(&path, serde_json::to_string_pretty(&v)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
        crate::errln!("husky run: recorded into {}", dir.display());
        // The figures: a failure to draw them is reported, and the recording stays.
        let plots = dir.join("plots");
        match crate::plot::plot_run(dir, &plots, &crate::plot::PlotOptions::default()) {
            Ok(r) => {
                for (fig, why) in &r.skipped {
                    crate::errln!("husky run: {fig} not drawn: {why}");
                }
                crate::errln!(
                    "husky run: {} figures in {}",
                    r.figures.len(),
                    plots.display()
                );
            }
            Err(e) => crate::errln!("husky run: warning: no figures: {e}"),
        }
    }
    if a.json {
        let v = serde_json::json!({
            "summary": s,
            "telemetry_hash": format!("{:016x}", hash.value()),
            "missed": pairing.missed,
            "holds": holds_json,
            "latency": latency,
        });
        crate::outln!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        crate::outln!(
            "Scenario over {}: stand {:.1} s, walk {:.1} s at r = {} m/s, ground mu = {}",
            if a.hil {
                "the hardware path (CAN + MAVLink, simulated robot)"
            } else {
                "IPC"
            },
            a.stand,
            a.duration,
            a.vx,
            config.ground.mu_coulomb
        );
        crate::out!("{}", s.table());
        if let Some(l) = &latency {
            crate::out!("{}", l.table());
        }
        crate::outln!("telemetry hash {:016x}", hash.value());
    }
    Ok(if clean {
        std::process::ExitCode::SUCCESS
    } else {
        std::process::ExitCode::FAILURE
    })
}
