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
//! telemetry that is not passive: not Idle, nor the Hold while the inputs are not yet fresh),
//! not at the plant's first sample; the summary has the same
//! definitions, scored from SimTruth. robot-sim measures the latency of the command and
//! attitude paths (`--latency-out`, [`crate::latency`]) and writes it at exit; the run prints it
//! under the summary (`latency` in `--json`, `latency.json` and `summary.json` in the run
//! directory).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use iceoryx2::port::update_connections::UpdateConnections;
use ipc_types::OperatorMode;

use crate::latency::LatencyReport;
use crate::procs::Common;
use crate::summary::{Summary, SummaryBuilder};

mod child;
mod follow;
pub mod loops;

use child::{Proc, operator, wait_for_status};
pub use follow::TelemetryHash;
use follow::{Follow, Taps};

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
    /// The recording's encoding (`husky record --encoding`; `compact` is the service's).
    #[arg(long, value_enum, default_value_t = crate::record::Encoding::Protobuf, conflicts_with = "no_record")]
    pub encoding: crate::record::Encoding,
    /// The robot's own path: `husky robot-sim` + `husky can-driver` + `husky mavlink-bridge`
    /// instead of `husky plant-sim` (the config's CAN buses on `udp_multicast`, its MAVLink
    /// URL on UDP; docs/hil.md).
    #[arg(long, conflicts_with = "lockstep")]
    pub hil: bool,
}

/// The latency report of `--hil` in the run directory ([`crate::latency`]).
pub const LATENCY_FILE: &str = "latency.json";

fn read_latency(path: &std::path::Path) -> anyhow::Result<LatencyReport> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("cannot parse {}", path.display()))
}

/// `husky run`. Returns the exit code (0 when every child stopped cleanly).
pub fn run(a: &RunArgs) -> anyhow::Result<std::process::ExitCode> {
    let config = a.common.load_for_start().map_err(anyhow::Error::msg)?;
    check_args(a, &config)?;
    let shutdown = husky_runtime::install_shutdown_handler()?;
    let plant_name = if a.hil {
        crate::robot_sim::NODE_NAME
    } else {
        crate::node::plant_sim::NODE_NAME
    };
    let taps = Taps::open(&config, plant_name)?;
    // Not starved by the children under load (a lost telemetry sample is a hole in the summary).
    let _ = husky_runtime::apply_realtime(
        false,
        &husky_config::RtProcess {
            priority: config.realtime.controller.priority.saturating_sub(20),
            cpus: Vec::new(),
        },
    );
    let dt = config.controller_period_s();
    let mut follow = Follow::new(a, summary_builder(&config)?, dt);
    let run_dir = run_dir(a, &config)?;
    let mut recorder = match &run_dir {
        Some(dir) => Some(start_recorder(a, dir, &taps, &shutdown)?),
        None => None,
    };
    // `--hil`: robot-sim measures the paths' latency and writes it here at exit (docs/hil.md).
    let latency_file = match &run_dir {
        Some(dir) => dir.join(LATENCY_FILE),
        None => std::env::temp_dir().join(format!("husky-run-{}-latency.json", std::process::id())),
    };
    let _ = std::fs::remove_file(&latency_file);
    let mut procs = Vec::new();
    let started = start_children(a, &taps, &latency_file, &shutdown, &mut follow, &mut procs);
    if let Err(e) = started {
        for p in procs.iter_mut().chain(recorder.as_mut()) {
            p.stop();
        }
        return Err(e);
    }
    let wall = Instant::now();
    let failed = follow.run(a, &taps, &mut procs, &shutdown)?;
    let clean = stop_all(&mut procs, recorder.as_mut()) && !failed;
    drop(taps);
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
    let s: Summary = follow.summary.summary();
    crate::errln!(
        "ran {:.1} s of the scenario in {:.2} s of wall time{}",
        s.ticks as f64 * dt,
        wall.elapsed().as_secs_f64(),
        if a.lockstep { " (lockstep)" } else { "" }
    );
    for l in &mut follow.loops {
        l.finish();
    }
    warn_gaps(&follow);
    if !a.lockstep {
        warn_loops(&follow.loops);
    }
    report(
        a,
        &config,
        &s,
        &follow,
        run_dir.as_deref(),
        latency.as_ref(),
    )?;
    Ok(if clean {
        std::process::ExitCode::SUCCESS
    } else {
        std::process::ExitCode::FAILURE
    })
}

/// `--hil` needs the simulated robot's transports; the times must make sense.
fn check_args(a: &RunArgs, config: &husky_config::Config) -> anyhow::Result<()> {
    if a.hil {
        crate::robot_sim::require_simulated_transports(config, "--hil")
            .map_err(anyhow::Error::msg)?;
    }
    if !(a.duration.is_finite() && a.duration > 0.0 && a.stand.is_finite() && a.stand >= 0.0) {
        bail!("--duration must be positive and --stand non-negative");
    }
    Ok(())
}

/// The summary of the scenario, with the plant's weight and the ground of the config.
fn summary_builder(config: &husky_config::Config) -> anyhow::Result<SummaryBuilder> {
    let weight = husky_plant_sim::Plant::new(config)
        .map(|p| p.params().weight())
        .context("plant parameters")?;
    let mut summary = SummaryBuilder::new(
        config.ground.mu_coulomb,
        weight,
        config.controller_period_s(),
    );
    summary.set_integrator(
        config.sim.integrator.name(),
        config.sim.integrator_substeps(),
        config.sim.integrator_touchdown_substeps(),
    );
    summary.set_ground(
        config.ground.mu_coulomb,
        config.ground.mu_static,
        config.controller.mu,
    );
    Ok(summary)
}

/// The run directory, made (`None` with `--no-record`).
fn run_dir(a: &RunArgs, config: &husky_config::Config) -> anyhow::Result<Option<PathBuf>> {
    if a.no_record {
        return Ok(None);
    }
    let dir = a
        .out
        .clone()
        .unwrap_or_else(|| crate::record::default_run_dir(&config.record.runs_dir));
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    Ok(Some(dir))
}

/// `husky record --out DIR`, once its status shows its subscriptions are set up.
fn start_recorder(
    a: &RunArgs,
    dir: &Path,
    taps: &Taps,
    shutdown: &husky_runtime::Shutdown,
) -> anyhow::Result<Proc> {
    let mut out = vec![
        "--out".to_string(),
        dir.display().to_string(),
        "--encoding".into(),
        a.encoding.name().into(),
    ];
    if a.lockstep {
        out.push("--lockstep".into());
    }
    let mut r = Proc::spawn("record", &a.common, &out)?;
    if let Err(e) = wait_for_status(&taps.record_status, &mut r, shutdown) {
        r.stop();
        return Err(e);
    }
    Ok(r)
}

/// The controller, the Stand (and in lockstep the Walk at its stamp), then the plant or the
/// hardware path. What was started is in `procs`, also on an error.
fn start_children(
    a: &RunArgs,
    taps: &Taps,
    latency_file: &Path,
    shutdown: &husky_runtime::Shutdown,
    follow: &mut Follow,
    procs: &mut Vec<Proc>,
) -> anyhow::Result<()> {
    let step_args: Vec<String> = if a.lockstep {
        vec!["--lockstep".into()]
    } else {
        Vec::new()
    };
    procs.push(Proc::spawn("controller", &a.common, &step_args)?);
    wait_for_status(&taps.ctrl_status, &mut procs[0], shutdown)?;
    // The controller subscribes before its first status: the commands reach it, in order
    // (in lockstep both wait in its queue for their stamps on the plant's clock).
    let _ = taps.op_pub.update_connections();
    if a.lockstep {
        ipc_types::send(
            &taps.op_pub,
            &operator(OperatorMode::Stand, 0.0, follow.seq, 0),
        )?;
        follow.seq += 1;
        let stamp = (a.stand * 1e9).round() as u64;
        let walk = operator(OperatorMode::Walk, a.vx, follow.seq, stamp);
        ipc_types::send(&taps.op_pub, &walk)?;
    } else {
        let now = husky_runtime::monotonic_ns();
        let stand = operator(OperatorMode::Stand, 0.0, follow.seq, now);
        ipc_types::send(&taps.op_pub, &stand)?;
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
        wait_for_status(&taps.plant_status, &mut procs[n], shutdown)?;
        procs.push(Proc::spawn("can-driver", &a.common, &[])?);
        procs.push(Proc::spawn("mavlink-bridge", &a.common, &[])?);
    } else {
        procs.push(Proc::spawn("plant-sim", &a.common, &step_args)?);
    }
    Ok(())
}

/// Stops the controller (the first child) first, then the others in reverse order (the
/// drivers before the simulated robot), then the recorder (last: it takes what the children
/// published before they stopped). True when every one stopped cleanly. The controller first:
/// stopped after its plant, it saw its inputs go stale and held, a warning at the end of every
/// run; stopped first, the drivers' command watchdogs hold the drives and fans until their own
/// exit sequences stop them.
fn stop_all(procs: &mut [Proc], recorder: Option<&mut Proc>) -> bool {
    let mut clean = true;
    let (first, rest) = procs.split_at_mut(procs.len().min(1));
    for p in first.iter_mut().chain(rest.iter_mut().rev()) {
        if !p.stop() {
            crate::errln!(
                "husky run: {} did not stop cleanly ({:?})",
                p.name,
                p.status
            );
            clean = false;
        }
    }
    if let Some(r) = recorder
        && !r.stop_within(RECORD_STOP_TIMEOUT)
    {
        crate::errln!("husky run: record did not stop cleanly ({:?})", r.status);
        clean = false;
    }
    clean
}

/// What makes the summary less than the whole scenario: missed samples, holds.
fn warn_gaps(follow: &Follow) {
    if follow.pairing.missed > 0 {
        crate::errln!(
            "husky run: warning: {} telemetry samples were missed (the summary has holes)",
            follow.pairing.missed
        );
    }
    if let Some((t, reason)) = follow.holds.first() {
        crate::errln!(
            "husky run: warning: the controller held {} time(s), first at t = {t:.2} s ({}). \
             After a hold it stands and walks only when told again, so this summary is not the \
             whole scenario. In real time on a loaded machine a hold is usually a stall of the \
             loops (README, \"Running the processes\"); `--lockstep` is immune to it.",
            follow.holds.len(),
            ipc_types::hold_reason::describe(*reason)
        );
    }
}

/// A real-time run whose loops did not keep their rate says so (see [`loops`]).
fn warn_loops(loops: &[loops::LoopStats]) {
    let trouble: Vec<String> = loops.iter().filter_map(loops::LoopStats::trouble).collect();
    if !trouble.is_empty() {
        crate::errln!(
            "husky run: warning: the machine did not keep the loops' rate ({}). In real time \
             this run's figures are the machine's as much as the controller's (docs/hil.md, \
             \"Stalls in the recording\"); `husky sim` (or `husky sim --hil`) runs the same \
             code without it.",
            trouble.join("; ")
        );
    }
}

/// `summary.json` and the figures in the run directory; the table (or `--json`) on stdout.
fn report(
    a: &RunArgs,
    config: &husky_config::Config,
    s: &Summary,
    follow: &Follow,
    run_dir: Option<&Path>,
    latency: Option<&LatencyReport>,
) -> anyhow::Result<()> {
    let hash = format!("{:016x}", follow.hash.value());
    let holds_json: Vec<_> = follow
        .holds
        .iter()
        .map(|(t, r)| serde_json::json!({"t_s": t, "hold_reason": r, "names": ipc_types::hold_reason::describe(*r)}))
        .collect();
    if let Some(dir) = run_dir {
        let path = dir.join("summary.json");
        let decimated = crate::record::decimated_channels(a.encoding, &config.record)?;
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
            "telemetry_hash": hash,
            "missed": follow.pairing.missed,
            "holds": holds_json,
            "loops": follow.loops,
            "recording": crate::record::MCAP_FILE,
            "recording_encoding": a.encoding.name(),
            "recording_decimated": decimated,
            "latency": latency,
        });
        std::fs::write(&path, serde_json::to_string_pretty(&v)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
        crate::errln!("husky run: recorded into {}", dir.display());
        if !decimated.is_empty() {
            crate::errln!(
                "husky run: recorded {}: at most (Hz) {}, every other channel whole \
                 (record.compact_channel_hz)",
                a.encoding.name(),
                decimated.join(", ")
            );
        }
        plots(dir);
    }
    if a.json {
        let v = serde_json::json!({
            "summary": s,
            "telemetry_hash": hash,
            "missed": follow.pairing.missed,
            "holds": holds_json,
            "loops": follow.loops,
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
        if let Some(l) = latency {
            crate::out!("{}", l.table());
        }
        crate::outln!("telemetry hash {hash}");
    }
    Ok(())
}

/// The figures of the run: a failure to draw them is reported, and the recording stays.
fn plots(dir: &Path) {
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
