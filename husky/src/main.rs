//! `husky`: the one binary of the Husky Carbon stack.
//!
//! Every process of the stack and every operator command is a subcommand, so one build deploys
//! processes that agree on every message type and on the iceoryx2 version.

use std::path::PathBuf;
use std::process::ExitCode;

use std::io::{IsTerminal, Write};

use clap::{Parser, Subcommand};
use husky::scenario::{self, Profile, Scenario};
use husky::{err, errln, outln};
use husky_config::Config;

/// Exit code for a configuration that does not validate (or cannot be read).
const EXIT_BAD_CONFIG: u8 = 2;

#[derive(Debug, Parser)]
#[command(name = "husky", version, about = "Husky Carbon control stack", long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Validate configuration files laid over the compiled-in defaults (no FILE: the defaults).
    ///
    /// Checks the values and everything a process would refuse at start (the plant's RK4 bound,
    /// the MAVLink URL and signing key file, the CAN bus plan and drive map): exit 0 with a
    /// one-line summary when valid, so "ok" means the services start; exit 2 with one line per
    /// problem otherwise. Several files are laid in order, a later file's keys winning, as the
    /// processes lay their repeated `--config`.
    CheckConfig {
        /// TOML files, e.g. /etc/husky/husky.toml (and /etc/husky/hil.toml over it).
        files: Vec<PathBuf>,
        /// Print the complete effective configuration (defaults plus the files) as TOML on
        /// stdout: a valid configuration file itself (the summary stays on stderr).
        #[arg(long)]
        print: bool,
    },
    /// Closed loop in one process (controller + simulated plant, lockstep, no IPC).
    ///
    /// Default: the paper's scenario: stand, then 10 s at r = 0.2 m/s forward, mu = 0.25,
    /// K_O = 1000. Writes one CSV row per tick (see --columns) and prints the summary table.
    Sim(SimArgs),
    /// The CAN driver: CANopen CiA 402 on the configured buses, JointCommand in, JointState out.
    ///
    /// Exits non-zero with one line naming the cause when a bus is over its load limit, a CAN
    /// interface is missing, or a simulated plant already publishes JointState.
    CanDriver(CanDriverArgs),
    /// Simulated ELMO drives for every configured drive, on the configured transports.
    CanSim(CanSimArgs),
    /// The MAVLink bridge process: EDF thrust to the Pixhawk, its attitude back as BodyState.
    ///
    /// Arms the fans only once the autopilot confirmed its failsafe parameters (mavlink.px4_params
    /// or mavlink.ardupilot_params, docs/mavlink-bridge.md); an e-stop on husky/cmd/safety zeroes
    /// the fans and disarms. SIGTERM/SIGINT: zero thrust, disarm, exit 0.
    MavlinkBridge(MavlinkBridgeArgs),
    /// The 2 kHz controller process (real-time, or --lockstep with the plant).
    Controller(husky::procs::ProcessArgs),
    /// The simulated plant process: JointState, BodyState, SimTruth at 2 kHz; command watchdog.
    PlantSim(husky::procs::ProcessArgs),
    /// The simulated robot behind the robot's protocols: the plant's joints as simulated ELMO
    /// drives on the configured CAN buses, its fans behind a simulated autopilot; SimTruth.
    ///
    /// Run `husky can-driver` and `husky mavlink-bridge` against it (`husky run --hil` does it
    /// all). The drives power on at the plant's standing joint angles. SIGUSR1 faults the drive
    /// of --fault-joint, SIGUSR2 silences (and un-silences) the simulated Pixhawk. SIGTERM/SIGINT: drives disabled, fans off, exit 0 (docs/hil.md).
    RobotSim(RobotSimArgs),
    /// Record every channel into DIR/recording.mcap (and CSV; --live: a Foxglove WebSocket view).
    ///
    /// Subscribes to every channel of the stack (plant, commands, estimates, telemetry, simulated
    /// truth, the status of every node) and writes DIR/recording.mcap: one MCAP channel per
    /// iceoryx2 service, JSON messages with a JSON schema each (opens in Foxglove and
    /// PlotJuggler). --csv adds DIR/csv/<channel>.csv; --live serves the Foxglove WebSocket
    /// protocol for a ground station (default 127.0.0.1:8765). Stops on SIGINT/SIGTERM (or after
    /// --duration): takes what is pending, writes the MCAP summary and exits 0. Samples lost to a
    /// full subscriber buffer (gaps in header.seq) are counted and reported.
    Record(husky::record::RecordArgs),
    /// Bring up plant-sim and controller as child processes, stand, walk, print the summary.
    ///
    /// With no arguments: the compiled-in config, 1.5 s stand, 10 s walk at 0.2 m/s in real time.
    Run(husky::run::RunArgs),
    /// Print the status of every live node (health, mode, loop statistics, counters, age).
    ///
    /// --json: the same as one JSON document (enums by name, epochs as strings). Exit 1 when
    /// no node reported within two status intervals.
    Status(husky::ops::StatusArgs),
    /// `husky status`, refreshed every second until Ctrl-C.
    Top(husky::ops::StatusArgs),
    /// Print one channel's samples as they arrive (pretty JSON, or --json: JSON Lines).
    ///
    /// CHANNEL: a service name (husky/plant/joint_state), a recording's CSV name (joint_state,
    /// status_controller) or the end of a service name (status/controller); `--list` lists them. -n N stops after N
    /// samples; --timeout S exits 1 when nothing came for S seconds.
    Echo(husky::introspect::EchoArgs),
    /// Print one channel's rate once a second, from the publishers' stamps: Hz, interval mean,
    /// min, max, std, and samples lost (gaps in header.seq).
    Hz(husky::introspect::HzArgs),
    /// Send one operator command (velocity and/or mode, or a fault reset) to the controller.
    ///
    /// Exit 1 when nobody is subscribed or no controller ticks after it; exit 2 for a value it
    /// refuses (non-finite or out of range).
    Cmd(husky::ops::CmdArgs),
    /// Emergency stop: every node latches it (drives hold, fans zero, disarmed) until --clear.
    ///
    /// Waits up to 1 s for the controller (mode EStop, with the time from the command) and every
    /// node that reports an `estop` counter to confirm; exit 1 when nobody is subscribed or
    /// nobody confirmed. After --clear the controller is passive until an operator's Stand.
    Estop(husky::ops::EStopArgs),
    /// Off the robot: move a running controller to another plant: plant-sim (--to sim), the simulated robot behind the real drivers (--to robot), or none; the controller runs on.
    Swap(husky::swap::SwapArgs),
    /// Draw the paper's figures 5-10 of a recorded run as PNG (RUN_DIR/recording.mcap).
    Plot(husky::plot::PlotArgs),
}

fn report(name: &str, r: anyhow::Result<()>) -> ExitCode {
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            errln!("husky {name}: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[derive(Debug, clap::Args)]
struct MavlinkBridgeArgs {
    /// Configuration file laid over the compiled-in defaults. Repeat it to lay several, in
    /// order: a later file's keys win (`--config husky.toml --config hil.toml`).
    #[arg(long, short, value_name = "FILE")]
    config: Vec<PathBuf>,
    /// iceoryx2 prefix (overrides ipc.prefix).
    #[arg(long)]
    prefix: Option<String>,
    /// Link url (overrides mavlink.url): udpin:HOST:PORT, udpout:HOST:PORT, serial:DEVICE:BAUD.
    #[arg(long)]
    url: Option<String>,
    /// Refuse to start (exit 1) without SCHED_FIFO and locked memory (`realtime.required`).
    #[arg(long)]
    realtime_required: bool,
}

#[derive(Debug, clap::Args)]
struct CanDriverArgs {
    /// Configuration file laid over the compiled-in defaults. Repeat it to lay several, in
    /// order: a later file's keys win (`--config husky.toml --config hil.toml`).
    #[arg(long, short, value_name = "FILE")]
    config: Vec<PathBuf>,
    /// iceoryx2 prefix (overrides ipc.prefix).
    #[arg(long)]
    prefix: Option<String>,
    /// Refuse to start (exit 1) without SCHED_FIFO and locked memory (`realtime.required`).
    #[arg(long)]
    realtime_required: bool,
}

#[derive(Debug, clap::Args)]
struct RobotSimArgs {
    #[command(flatten)]
    common: husky::procs::Common,
    /// The joint (0..11) whose simulated drive faults on SIGUSR1.
    #[arg(long, default_value_t = 0)]
    fault_joint: usize,
    /// Measure the latency of the command and attitude paths and write them here (JSON) at
    /// exit (docs/hil.md, "Latency"; `husky run --hil` does).
    #[arg(long, value_name = "FILE")]
    latency_out: Option<std::path::PathBuf>,
    /// Refuse to start (exit 1) without SCHED_FIFO and locked memory (`realtime.required`).
    #[arg(long)]
    realtime_required: bool,
}

#[derive(Debug, clap::Args)]
struct CanSimArgs {
    /// Configuration file laid over the compiled-in defaults. Repeat it to lay several, in
    /// order: a later file's keys win (`--config husky.toml --config hil.toml`).
    #[arg(long, short, value_name = "FILE")]
    config: Vec<PathBuf>,
    /// Where a joint's simulated drive rests at power-on: JOINT=RAD (joint 0..11), comma
    /// separated or repeated, e.g. `--initial-position 2=0.63,5=0.63`; others rest at 0.
    #[arg(long, value_name = "JOINT=RAD", value_delimiter = ',', value_parser = joint_position)]
    initial_position: Vec<(usize, f64)>,
}

/// `JOINT=RAD` of `husky can-sim --initial-position`.
fn joint_position(s: &str) -> Result<(usize, f64), String> {
    let (j, r) = s
        .split_once('=')
        .ok_or_else(|| format!("{s:?}: expected JOINT=RAD, e.g. 2=0.63"))?;
    let j: usize = j
        .trim()
        .parse()
        .ok()
        .filter(|j| *j < ipc_types::JOINTS)
        .ok_or_else(|| format!("{s:?}: the joint must be 0..{}", ipc_types::JOINTS - 1))?;
    let r: f64 = r
        .trim()
        .parse()
        .ok()
        .filter(|r: &f64| r.is_finite() && r.abs() <= std::f64::consts::PI)
        .ok_or_else(|| format!("{s:?}: the angle must be a number of radians within [-pi, pi]"))?;
    Ok((j, r))
}

#[derive(Debug, clap::Args)]
struct SimArgs {
    /// Configuration file laid over the compiled-in defaults. Repeat it to lay several, in
    /// order: a later file's keys win (`--config husky.toml --config hil.toml`).
    #[arg(long, short, value_name = "FILE")]
    config: Vec<PathBuf>,
    /// Walking time, s.
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// Standing time before the walk command (includes the 1 s stand-up), s.
    #[arg(long, default_value_t = 1.5)]
    stand: f64,
    /// Desired forward velocity r, m/s.
    #[arg(long, default_value_t = 0.2, allow_negative_numbers = true)]
    vx: f64,
    /// Desired lateral velocity r, m/s.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    vy: f64,
    /// The ground's sliding (Coulomb) friction coefficient; its static (Stribeck peak) one
    /// follows with the configured ratio `ground.mu_static / ground.mu_coulomb` (0.30 / 0.25)
    /// unless --mu-static is given. The plant's ground only: the controller keeps its own belief,
    /// `controller.mu`.
    #[arg(long)]
    mu: Option<f64>,
    /// The ground's static (Stribeck peak) friction coefficient, at least the sliding one.
    #[arg(long, value_name = "MU")]
    mu_static: Option<f64>,
    /// Run with the raw reference (ERG off), for the A/B comparison.
    #[arg(long)]
    no_erg: bool,
    /// Where the controller takes the body position and velocity from (overrides
    /// `controller.state_source`): `truth` (the plant's) or `estimate` (its own estimator).
    #[arg(long, value_name = "SOURCE", value_parser = ["truth", "estimate"])]
    state_source: Option<String>,
    /// Add the simulated IMU's noise and biases to BodyState (`sim.imu.noise = true`).
    #[arg(long)]
    imu_noise: bool,
    /// Alternate the reference between r and 0 every PERIOD seconds (an aggressive reference).
    #[arg(long, value_name = "PERIOD")]
    square: Option<f64>,
    /// CSV output file (default: runs/sim-<unix time>.csv).
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Do not write a CSV.
    #[arg(long, conflicts_with = "csv")]
    no_csv: bool,
    /// Print the summary as JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Print the CSV columns with their units and exit.
    #[arg(long)]
    columns: bool,
    /// The robot's own path in lockstep: the joints through the CAN driver's masters and
    /// simulated ELMO drives (CiA 402 CSP at `can.bus.cycle_hz`), the fans and the attitude
    /// through the MAVLink bridge and a simulated Pixhawk, the controller on its estimator;
    /// no IPC, no sockets (docs/hil.md, "Lockstep").
    #[arg(long)]
    hil: bool,
    /// With --hil: the scheduler's wake-up jitter, reproducibly: the controller and each bus's
    /// worker wake an exponentially distributed delay of this mean after each tick's instant
    /// (seeded from `sim.seed`; docs/hil.md, "Lockstep").
    #[arg(long, value_name = "US", requires = "hil")]
    jitter_us: Option<f64>,
    /// With --jitter-us: the simulated robot wakes with the same jitter, and its drives see the
    /// frames sent before its wake-up at the tick, those after it at the next, as robot-sim's
    /// tick takes them (docs/hil.md, "The race with the simulated robot").
    #[arg(long, requires = "jitter_us")]
    robot_race: bool,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::CheckConfig { files, print } => check_config(&files, print),
        Command::Sim(args) => match sim(args) {
            Ok(code) => code,
            Err(e) => {
                errln!("husky sim: {e:#}");
                ExitCode::FAILURE
            }
        },
        Command::CanDriver(a) => can_driver(a),
        Command::CanSim(a) => can_sim(a),
        Command::Controller(a) => husky::procs::controller(&a),
        Command::PlantSim(a) => husky::procs::plant_sim(&a),
        Command::RobotSim(a) => robot_sim(a),
        Command::Record(a) => husky::record::main(&a),
        Command::Run(a) => husky::run::run(&a).unwrap_or_else(|e| {
            errln!("husky run: {e:#}");
            ExitCode::FAILURE
        }),
        Command::Status(a) => report("status", husky::ops::status(&a)),
        Command::Top(a) => report("top", husky::ops::top(&a)),
        Command::Echo(a) => report("echo", husky::introspect::echo(&a)),
        Command::Hz(a) => report("hz", husky::introspect::hz(&a)),
        Command::Cmd(a) => husky::ops::cmd_main(&a),
        Command::Estop(a) => husky::ops::estop_main(&a),
        Command::Swap(a) => report("swap", husky::swap::swap(&a)),
        Command::Plot(a) => husky::plot::cli(&a),
        Command::MavlinkBridge(a) => {
            let mut config = match load_config("mavlink-bridge", &a.config) {
                Ok(c) => c,
                Err(code) => return code,
            };
            if let Err(code) = husky::procs::require_realtime(
                "mavlink-bridge",
                a.realtime_required,
                &mut config,
                |c| &c.realtime.mavlink,
            ) {
                return code;
            }
            let opts = husky::node::mavlink_bridge::RunOptions {
                prefix: a.prefix,
                url: a.url,
            };
            match husky::node::mavlink_bridge::run(config, &opts) {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => {
                    errln!("husky mavlink-bridge: {e:#}");
                    ExitCode::FAILURE
                }
            }
        }
    }
}

fn can_driver(a: CanDriverArgs) -> ExitCode {
    let mut config = match load_config("can-driver", &a.config) {
        Ok(c) => c,
        Err(code) => return code,
    };
    if let Some(p) = a.prefix {
        config.ipc.prefix = p;
    }
    if let Err(code) =
        husky::procs::require_realtime("can-driver", a.realtime_required, &mut config, |c| {
            &c.realtime.can
        })
    {
        return code;
    }
    if let Err(e) = husky_runtime::init_tracing(&config.logging) {
        errln!("husky can-driver: {e}");
    }
    let opts = husky::node::can_driver::DriverOptions::default();
    match husky::node::can_driver::run_driver(&config, &opts) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            errln!("husky can-driver: {e}");
            ExitCode::FAILURE
        }
    }
}

fn robot_sim(a: RobotSimArgs) -> ExitCode {
    let mut config = match load_config("robot-sim", &a.common.config) {
        Ok(c) => c,
        Err(code) => return code,
    };
    if let Some(p) = a.common.prefix {
        config.ipc.prefix = p;
    }
    if let Err(code) =
        husky::procs::require_realtime("robot-sim", a.realtime_required, &mut config, |c| {
            &c.realtime.plant
        })
    {
        return code;
    }
    if let Err(e) = husky_runtime::init_tracing(&config.logging) {
        errln!("husky robot-sim: {e}");
    }
    let opts = husky::robot_sim::RobotOptions {
        fault_joint: a.fault_joint,
        latency_out: a.latency_out,
    };
    let pid_path = husky::procs::pid_file(&config.ipc.prefix, "robot-sim");
    let mut pid_file = None;
    let r = husky::robot_sim::run(
        &config,
        opts,
        Some(&husky::robot_sim::SimPixhawkAutopilot::make),
        || {
            // Once the channels are ours (`husky swap` waits for it and stops the robot by it).
            match husky::procs::PidFile::create(&pid_path, "robot-sim") {
                Ok(p) => pid_file = Some(p),
                Err(e) => tracing::warn!("no pid file (`husky swap` cannot find this robot): {e}"),
            }
        },
    );
    drop(pid_file);
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            errln!("husky robot-sim: {e}");
            ExitCode::FAILURE
        }
    }
}

fn can_sim(a: CanSimArgs) -> ExitCode {
    let config = match load_config("can-sim", &a.config) {
        Ok(c) => c,
        Err(code) => return code,
    };
    if let Err(e) = husky_runtime::init_tracing(&config.logging) {
        errln!("husky can-sim: {e}");
    }
    let mut opts = husky::node::can_driver::SimOptions::default();
    for (j, rad) in a.initial_position {
        opts.initial_position_rad[j] = rad;
    }
    match husky::node::can_driver::run_sim(&config, &opts) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            errln!("husky can-sim: {e}");
            ExitCode::FAILURE
        }
    }
}

fn load_config(name: &str, paths: &[PathBuf]) -> Result<Config, ExitCode> {
    husky::startcheck::load(paths).map_err(|e| {
        husky::procs::print_refusal(name, &e);
        ExitCode::from(EXIT_BAD_CONFIG)
    })
}

fn sim(a: SimArgs) -> anyhow::Result<ExitCode> {
    use anyhow::Context;
    if a.columns {
        for (name, doc) in scenario::COLUMNS {
            outln!("{name:<22} {doc}");
        }
        return Ok(ExitCode::SUCCESS);
    }
    let config = match sim_config(&a)? {
        Ok(c) => c,
        Err(code) => return Ok(code),
    };
    let sc = Scenario {
        stand_s: a.stand,
        walk_s: a.duration,
        velocity: [a.vx, a.vy],
        profile: match a.square {
            Some(p) if p > 0.0 => Profile::Square { period_s: p },
            Some(p) => anyhow::bail!("--square must be positive, got {p}"),
            None => Profile::Step,
        },
    };
    let csv_path = if a.no_csv {
        None
    } else {
        Some(a.csv.clone().unwrap_or_else(|| {
            let secs = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0);
            PathBuf::from(format!("runs/sim-{secs}.csv"))
        }))
    };
    let mut csv = match &csv_path {
        Some(p) => Some(open_csv(p)?),
        None => None,
    };
    let tty = std::io::stderr().is_terminal();
    let total = sc.duration_s();
    let mut next_report = 0.0;
    let mut io_err: Option<std::io::Error> = None;
    let started = std::time::Instant::now();
    let sink = |row: &scenario::Row| {
        if let Some(w) = csv.as_mut()
            && io_err.is_none()
            && let Err(e) = scenario::write_csv_row(w, row)
        {
            io_err = Some(e);
        }
        if row.t >= next_report {
            next_report += 1.0;
            sim_progress(row, total, tty);
        }
    };
    let (summary, hil) = if a.hil {
        let jitter = match a.jitter_us {
            Some(j) if j.is_finite() && j > 0.0 && j <= 400.0 => {
                let jitter = husky::hil_sim::Jitter::new(
                    j,
                    (1e9 / config.controller.rate_hz).round() as u64,
                    config.sim.seed,
                );
                Some(if a.robot_race {
                    jitter.with_robot()
                } else {
                    jitter
                })
            }
            Some(j) => anyhow::bail!("--jitter-us must be within (0, 400], got {j}"),
            None => None,
        };
        let (s, c) = husky::hil_sim::run(&config, &sc, jitter, sink)?;
        (s, Some(c))
    } else {
        (scenario::run(&config, &sc, sink)?, None)
    };
    if tty {
        errln!();
    }
    if let Some(e) = io_err {
        return Err(e).context("writing the CSV");
    }
    if let Some(mut w) = csv {
        w.flush().context("writing the CSV")?;
    }
    errln!(
        "simulated {:.1} s in {:.2} s of wall time",
        total,
        started.elapsed().as_secs_f64()
    );
    if a.json {
        let mut v = serde_json::to_value(summary)?;
        if let (Some(c), Some(m)) = (&hil, v.as_object_mut()) {
            m.insert("hardware_path".into(), serde_json::to_value(c)?);
        }
        outln!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        outln!("{}", sim_heading(&a, &sc, &config));
        husky::out!("{}", summary.table());
        if let Some(c) = &hil {
            outln!(
                "  hardware path (lockstep): up after {:.3} s; {} CAN cycles, {} JointStates, \
                 {} BodyStates, {} thrust setpoints; errors: CAN {}, MAVLink {}",
                c.bring_up_s,
                c.can_cycles,
                c.joint_states,
                c.body_states,
                c.thrust_sent,
                c.can_errors,
                c.mavlink_errors
            );
        }
    }
    if let Some(p) = csv_path {
        errln!("CSV: {} (columns: husky sim --columns)", p.display());
    }
    Ok(ExitCode::SUCCESS)
}

/// The configuration of `husky sim`: the file, then the flags over it, validated. `Ok(Err)` is
/// the exit code of a configuration refused (the reasons are printed).
fn sim_config(a: &SimArgs) -> anyhow::Result<Result<husky_config::Config, ExitCode>> {
    let mut config = match load_config("sim", &a.config) {
        Ok(c) => c,
        Err(code) => return Ok(Err(code)),
    };
    if let Some(mu) = a.mu {
        if !(mu.is_finite() && mu > 0.0) {
            anyhow::bail!("--mu must be a positive number, got {mu}");
        }
        let ratio = if config.ground.mu_coulomb > 0.0 {
            config.ground.mu_static / config.ground.mu_coulomb
        } else {
            1.0
        };
        config.ground.mu_coulomb = mu;
        config.ground.mu_static = mu * ratio;
    }
    if let Some(mu_s) = a.mu_static {
        if !(mu_s.is_finite() && mu_s >= config.ground.mu_coulomb) {
            anyhow::bail!(
                "--mu-static must be at least the sliding coefficient {}, got {mu_s}",
                config.ground.mu_coulomb
            );
        }
        config.ground.mu_static = mu_s;
    }
    if a.no_erg {
        config.controller.erg.enabled = false;
    }
    match a.state_source.as_deref() {
        Some("truth") => config.controller.state_source = husky_config::StateSource::Truth,
        Some("estimate") => config.controller.state_source = husky_config::StateSource::Estimate,
        _ => {}
    }
    if a.imu_noise {
        config.sim.imu.noise = true;
    }
    let issues = config.validate();
    if !issues.is_empty() {
        for i in issues {
            errln!("husky sim: {i}");
        }
        return Ok(Err(ExitCode::from(EXIT_BAD_CONFIG)));
    }
    if !(a.duration.is_finite() && a.duration > 0.0 && a.stand.is_finite() && a.stand >= 0.0) {
        anyhow::bail!("--duration must be positive and --stand non-negative");
    }
    let v_max = config.controller.erg.v_max_m_s;
    for (name, v) in [("--vx", a.vx), ("--vy", a.vy)] {
        if v.abs() > v_max {
            errln!(
                "husky sim: warning: {name} {v} m/s is beyond controller.erg.v_max_m_s = {v_max} m/s: \
                 the controller clamps its reference to {} m/s (ERG on or off)",
                v.signum() * v_max
            );
        }
    }
    Ok(Ok(config))
}

/// The CSV of `husky sim`, its folder made and its header written.
fn open_csv(p: &std::path::Path) -> anyhow::Result<std::io::BufWriter<std::fs::File>> {
    use anyhow::Context;
    if let Some(dir) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let f = std::fs::File::create(p).with_context(|| format!("cannot create {}", p.display()))?;
    let mut w = std::io::BufWriter::new(f);
    scenario::write_csv_header(&mut w)?;
    Ok(w)
}

/// The progress line of `husky sim`, once a simulated second: in place on a terminal.
fn sim_progress(row: &scenario::Row, total: f64, tty: bool) {
    let t = &row.out.telemetry;
    let msg = format!(
        "sim {:5.1}/{:.1} s  {:<8} x {:6.3} m  v_w {:5.3} m/s",
        row.t,
        total,
        t.mode().map(|m| m.name()).unwrap_or("?"),
        row.truth.position[0],
        t.v_w[0]
    );
    if tty {
        err!("\r{msg}");
    } else {
        errln!("{msg}");
    }
}

/// The line above the summary table of `husky sim`.
fn sim_heading(a: &SimArgs, sc: &Scenario, config: &husky_config::Config) -> String {
    format!(
        "Scenario: stand {:.1} s, walk {:.1} s at r = ({}, {}) m/s{}, ground mu = {} (static {}), controller mu = {}, ERG {}, K_O = {}",
        sc.stand_s,
        sc.walk_s,
        a.vx,
        a.vy,
        match sc.profile {
            Profile::Square { period_s } => format!(" (square, {period_s} s)"),
            Profile::Step => String::new(),
        },
        config.ground.mu_coulomb,
        config.ground.mu_static,
        config.controller.mu,
        if config.controller.erg.enabled {
            "on"
        } else {
            "off"
        },
        config.controller.observer.gain
    )
}

fn check_config(files: &[PathBuf], print: bool) -> ExitCode {
    let origin = if files.is_empty() {
        "compiled-in defaults".into()
    } else {
        Config::origin_of(files)
    };
    match husky::startcheck::load(files) {
        Ok(c) => {
            if print {
                let text = match toml::to_string_pretty(&c) {
                    Ok(s) => s,
                    Err(e) => {
                        errln!("husky check-config: cannot print the configuration: {e}");
                        return ExitCode::FAILURE;
                    }
                };
                // A reader that has gone (`| head`) wanted no more; any other failure (a full
                // disk under `> full.toml`) is an error: the file is not whole.
                if let Err(e) = husky::out::write_stdout(format_args!("{text}"))
                    && !husky::out::is_broken_pipe(&e)
                {
                    errln!("husky check-config: cannot write the configuration: {e}");
                    return ExitCode::FAILURE;
                }
            }
            // With --print, stdout is the TOML alone (a valid config file) and the summary goes to
            // stderr.
            if print {
                errln!("{origin}: ok: {}", c.summary());
            } else {
                outln!("{origin}: ok: {}", c.summary());
            }
            ExitCode::SUCCESS
        }
        Err(e) => {
            errln!("{e}");
            ExitCode::from(EXIT_BAD_CONFIG)
        }
    }
}
