//! The two processes around the master core: `husky can-driver` ([`run_driver`]) and
//! `husky can-sim` ([`run_sim`]).
//!
//! `husky can-driver` is the hardware half of the plant (docs/architecture.md, "Channels"): it takes
//! JointCommand from `husky/cmd/joints` and publishes JointState (source Hardware, a new epoch
//! per start) on `husky/plant/joint_state`, and its NodeStatus on `husky/status/can-driver`.
//! One thread per bus runs a [`BusWorker`] (SYNC, PDOs, boot, watchdog); the main thread runs
//! an absolute-deadline cycle at [`DriverOptions::loop_hz`] that validates the newest command,
//! hands it to every bus, and merges the buses' snapshots into one JointState.
//!
//! Safety (docs/can-driver.md): the driver reads `husky/cmd/safety` ([`ipc_types::SafetyCommand`],
//! every sample in order) into an [`EStopLatch`]: an e-stop (or anything malformed) latches
//! every bus's e-stop (quick stop, then disable; the buses ignore JointCommands), a clear
//! releases it (the drives re-enable and hold where they are), a fault reset is passed to the
//! buses unless the latch refuses it. Every way out of the process runs each bus's exit
//! sequence (quick stop, disable, heartbeat consumer off, NMT pre-operational): a stop request
//! and an error return through the bus threads' own loops (and [`Drop`] of their handles), a
//! panic through a panic hook that stops every bus and waits for its sequence (the release
//! profile aborts on panic, so no unwinding is relied on); a panic on a bus thread sends that
//! bus's quick stop, disable and NMT frames from the hook itself. SIGKILL leaves the drives'
//! heartbeat consumers to fault them.
//!
//! Start-up refuses, with one line naming the cause and before anything is sent on a bus:
//! a bus over its load limit (the numbers, from [`husky_can_driver::busload`]), a JointState channel that
//! already has a publisher (a simulated plant is running: two plants are impossible by
//! construction), and a CAN interface that cannot be opened (named).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use core::fmt::Write as _;

use husky_config::Config;
use husky_runtime::{
    CycleTask, NodeShell, NodeSpec, RuntimeError, SdNotify, StatusUpdate, Tick,
    install_shutdown_handler,
};
use ipc_types::{
    ChannelError, Counter, EStopLatch, Header, Health, JOINTS, JointCommand, JointMode, JointState,
    Message, NodeStatus, REALTIME_BUFFER, SafetyCommand, Source,
};

use husky_can_driver::exit::{clear_panic_exit, install_panic_exit, register_panic_exit};
use husky_can_driver::runner::{
    BusShared, BusSnapshot, BusWorker, MonotonicClock, merge_joint_states, open_transport,
    run_can_sim, sim_drives_at, write_node_status, write_safety_status,
};
use husky_can_driver::{
    BusConfig, BusConfigError, BusMaster, CanTransport, MasterError, TransportError, bus_configs,
};

/// The iceoryx2 node and status name of the driver.
pub const DRIVER_NODE: &str = "can-driver";
/// The name of the simulated drives' process (not an iceoryx2 node: they publish nothing there).
pub const SIM_NODE: &str = "can-sim";
/// Default rate of the driver's main loop, Hz: twice the default 500 Hz SYNC, so a command
/// waits at most half a bus cycle before a bus sees it.
pub const DEFAULT_LOOP_HZ: f64 = 1000.0;
/// How often `husky can-sim` checks for a stop request and for a failed bus thread.
const SIM_SUPERVISE_PERIOD: Duration = Duration::from_millis(20);
/// How often a simulated drive is polled at least (heartbeats, motion).
const SIM_TICK: Duration = Duration::from_millis(1);

/// Options of [`run_driver`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriverOptions {
    /// Main loop rate, Hz; raised to the fastest bus's SYNC rate when lower.
    pub loop_hz: f64,
}

impl Default for DriverOptions {
    fn default() -> Self {
        Self {
            loop_hz: DEFAULT_LOOP_HZ,
        }
    }
}

/// Options of [`run_sim`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SimOptions {
    /// Where each joint's simulated drive rests at power-on, rad (its absolute encoder reads
    /// it): real legs rest at non-zero angles, which a hot swap must not jump from.
    pub initial_position_rad: [f64; JOINTS],
}

/// Why a CAN process could not start or could not go on.
#[derive(Debug, thiserror::Error)]
pub enum ProcessError {
    /// The `can` section cannot be turned into buses.
    #[error(transparent)]
    BusConfig(#[from] BusConfigError),
    /// A bus is refused (bus load over the limit, interpolation period).
    #[error(transparent)]
    Master(#[from] MasterError),
    /// A bus's transport could not be opened or failed for good.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// The node, a channel, signals, a thread.
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    /// Another process already publishes JointState.
    #[error(
        "{service} already has a publisher: a simulated plant (husky plant-sim) or another \
         can-driver is running under iceoryx2 prefix {prefix:?}; stop it first (two plants are refused)"
    )]
    PlantRunning {
        /// The service.
        service: String,
        /// The prefix.
        prefix: String,
    },
    /// A channel or port could not be opened.
    #[error(transparent)]
    Channel(ChannelError),
    /// A bus thread could not be started.
    #[error("cannot start the thread of can.bus[{bus}]: {reason}")]
    Thread {
        /// Bus index.
        bus: usize,
        /// The OS error.
        reason: String,
    },
    /// A bus thread ended while the process was running.
    #[error("can.bus[{bus}] ({interface}) stopped: {reason}")]
    BusEnded {
        /// Bus index.
        bus: usize,
        /// Interface.
        interface: String,
        /// Its error, or the panic.
        reason: String,
    },
}

/// A bus whose load is accepted, with its transport open.
type OpenedBus = (BusMaster, Box<dyn CanTransport>);
/// The handle of a bus thread.
type BusJoin = JoinHandle<Result<(), TransportError>>;

fn channel_error(e: ChannelError, prefix: &str) -> ProcessError {
    match e {
        ChannelError::PublisherTaken { service } => ProcessError::PlantRunning {
            service,
            prefix: prefix.to_string(),
        },
        e => ProcessError::Channel(e),
    }
}

/// Checks every bus against its load limit (all of them first: a refused plan is refused
/// whatever else is wrong), then opens every transport; nothing is sent yet.
fn open_buses(buses: &[BusConfig]) -> Result<Vec<OpenedBus>, ProcessError> {
    let masters = buses
        .iter()
        .map(BusMaster::new)
        .collect::<Result<Vec<_>, _>>()?;
    let mut out = Vec::with_capacity(buses.len());
    for (m, cfg) in masters.into_iter().zip(buses) {
        out.push((m, open_transport(cfg)?));
    }
    Ok(out)
}

/// The one-line summary of the bus plan (logged at start, NodeStatus detail while healthy).
fn load_summary(opened: &[OpenedBus], limit_pct: f64) -> String {
    let worst = opened
        .iter()
        .map(|(m, _)| m.load().load_pct)
        .fold(0.0f64, f64::max);
    let mut s = format!(
        "{} buses, worst-case load max {worst:.1} % (limit {limit_pct} %)",
        opened.len()
    );
    for (m, _) in opened {
        let l = m.load();
        let _ = write!(
            s,
            "; can.bus[{}] {} {:.1} %{}",
            m.bus(),
            m.interface(),
            l.load_pct,
            match (l.velocity_offset, l.tpdo2) {
                (true, true) => " (velocity offset, TPDO2)",
                (true, false) => " (velocity offset, no TPDO2)",
                (false, true) => " (no velocity offset)",
                (false, false) => " (no velocity offset, no TPDO2)",
            }
        );
    }
    s
}

struct BusThread {
    bus: usize,
    interface: String,
    shared: Arc<BusShared>,
    handle: Option<BusJoin>,
}

impl BusThread {
    /// The error of a thread that has ended on its own, if it has.
    fn ended(&mut self) -> Option<ProcessError> {
        if !self.handle.as_ref().is_some_and(JoinHandle::is_finished) {
            return None;
        }
        self.join(false)
    }

    /// Asks the bus thread to stop (it runs the exit sequence) and joins it.
    fn stop_and_join(&mut self) -> Option<ProcessError> {
        self.shared.request_stop();
        self.join(true)
    }

    /// Joins the thread; its error, or (unless a stop was asked for) its early return.
    fn join(&mut self, stopping: bool) -> Option<ProcessError> {
        let reason = match self.handle.take()?.join() {
            Ok(Ok(())) if stopping => return None,
            Ok(Ok(())) => "the bus loop returned".to_string(),
            Ok(Err(e)) => e.to_string(),
            Err(_) => "the bus thread panicked".to_string(),
        };
        Some(ProcessError::BusEnded {
            bus: self.bus,
            interface: self.interface.clone(),
            reason,
        })
    }
}

impl Drop for BusThread {
    /// Any way out of [`run_driver`] (an error return, an unwinding panic) still runs the bus's
    /// exit sequence.
    fn drop(&mut self) {
        if self.handle.is_some() {
            let _ = self.stop_and_join();
        }
    }
}

/// `husky can-driver`: runs every configured bus until SIGINT/SIGTERM, then stops the buses
/// (each runs its exit sequence) and returns `Ok`. Errors at start name their cause (see the
/// module docs).
pub fn run_driver(config: &Config, opts: &DriverOptions) -> Result<(), ProcessError> {
    let buses = bus_configs(config)?;
    // Open every CAN interface before iceoryx2: a missing one is named, and nothing is sent
    // (the bus threads start below, once the channels are ours).
    let opened = open_buses(&buses)?;
    let fastest_hz = buses.iter().map(|b| b.cycle_hz).fold(0.0f64, f64::max);
    let loop_hz = opts.loop_hz.max(fastest_hz).max(1.0);
    let mut shell = NodeShell::start(
        config,
        NodeSpec {
            name: DRIVER_NODE,
            source: Source::Hardware,
            period: Some(Duration::from_secs_f64(1.0 / loop_hz)),
            realtime: Some(&config.realtime.can),
        },
    )?;
    let prefix = &config.ipc.prefix;
    let node = shell.node();
    let state_channel = ipc_types::joint_state(node).map_err(|e| channel_error(e, prefix))?;
    let state_pub = ipc_types::publisher(&state_channel).map_err(|e| channel_error(e, prefix))?;
    let cmd_channel = ipc_types::joint_command(node).map_err(|e| channel_error(e, prefix))?;
    let cmd_sub = ipc_types::subscriber(&cmd_channel, REALTIME_BUFFER)
        .map_err(|e| channel_error(e, prefix))?;
    let safety_channel = ipc_types::safety_command(node).map_err(|e| channel_error(e, prefix))?;
    let safety_sub = ipc_types::subscriber(&safety_channel, SAFETY_BUFFER)
        .map_err(|e| channel_error(e, prefix))?;

    let summary = load_summary(&opened, config.can.load_limit_pct);
    tracing::info!("{summary}");

    // Before the bus threads are spawned, so they inherit the scheduling.
    shell.enter_realtime()?;
    let mut threads = spawn_buses(&buses, opened)?;
    let monitor_stop = Arc::new(AtomicBool::new(false));
    let monitor = spawn_monitor(&threads, Arc::clone(&monitor_stop))?;
    let mut state = JointState::zeroed();
    state.header = Header::new(Source::Hardware, shell.epoch(), 0, 0);
    let mut task = DriveLoop {
        snaps: threads.iter().map(|t| t.shared.snapshot()).collect(),
        threads: &mut threads,
        cmd_sub: &cmd_sub,
        safety_sub: &safety_sub,
        state_pub: &state_pub,
        summary: &summary,
        state,
        node_status: NodeStatus::zeroed(),
        last_stamp: 0,
        ipc_received: 0,
        ipc_rejected: 0,
        publish_failures: 0,
        latch: EStopLatch::new(),
        latched: false,
        commanded_estop: false,
    };
    tracing::info!(
        prefix = %prefix,
        epoch = shell.epoch(),
        "can-driver running: {} buses, main loop {loop_hz} Hz",
        task.threads.len()
    );
    let result = shell.run_cycle(&mut task);
    match &result {
        Ok(()) => task.log_stop(),
        Err(e) => tracing::error!("{e}"),
    }

    // Every bus runs its exit sequence at once (joined below).
    let t0 = std::time::Instant::now();
    for t in &threads {
        t.shared.request_stop();
    }
    shell.stopping(0, &[]);
    monitor_stop.store(true, Ordering::Release);
    let _ = monitor.join();
    let mut first_err = result.err();
    for t in &mut threads {
        if let Some(e) = t.stop_and_join()
            && first_err.is_none()
        {
            first_err = Some(e);
        }
    }
    clear_panic_exit();
    tracing::info!(
        "exit sequence (quick stop, disable, NMT pre-operational) of {} buses done in {:.1} ms",
        threads.len(),
        t0.elapsed().as_secs_f64() * 1e3
    );
    match first_err {
        Some(e) => Err(e),
        None => {
            tracing::info!("can-driver stopped");
            Ok(())
        }
    }
}

/// One thread per bus, each running a [`BusWorker`] on its opened transport and registered with
/// the panic hook. On an error the buses started so far are stopped (dropping their handles).
fn spawn_buses(
    buses: &[BusConfig],
    opened: Vec<OpenedBus>,
) -> Result<Vec<BusThread>, ProcessError> {
    install_panic_exit();
    let mut threads = Vec::with_capacity(buses.len());
    for (cfg, (_, transport)) in buses.iter().zip(opened) {
        let shared = BusShared::new();
        let mut worker = BusWorker::new(cfg, transport)?;
        let s = Arc::clone(&shared);
        let handle = std::thread::Builder::new()
            .name(format!("can-bus{}", cfg.bus))
            .spawn(move || worker.run(&MonotonicClock, &s))
            .map_err(|e| ProcessError::Thread {
                bus: cfg.bus,
                reason: e.to_string(),
            })?;
        register_panic_exit(&shared, cfg);
        threads.push(BusThread {
            bus: cfg.bus,
            interface: cfg.interface.clone(),
            shared,
            handle: Some(handle),
        });
    }
    Ok(threads)
}

/// Safety samples the subscriber keeps (every one is read in order, at each loop tick).
const SAFETY_BUFFER: usize = 16;

/// How often the monitor thread looks at the buses.
const MONITOR_PERIOD: Duration = Duration::from_millis(100);

/// The log side of the buses (nothing logs from the loop): a thread that logs each change of a
/// bus's drive problem, of its all-enabled state and of its command watchdog.
fn spawn_monitor(
    threads: &[BusThread],
    stop: Arc<AtomicBool>,
) -> Result<JoinHandle<()>, ProcessError> {
    let buses: Vec<(usize, String, Arc<BusShared>)> = threads
        .iter()
        .map(|t| (t.bus, t.interface.clone(), Arc::clone(&t.shared)))
        .collect();
    std::thread::Builder::new()
        .name("can-monitor".into())
        .spawn(move || {
            let mut last: Vec<Option<BusSnapshot>> = vec![None; buses.len()];
            while !stop.load(Ordering::Acquire) {
                for ((bus, interface, shared), last) in buses.iter().zip(last.iter_mut()) {
                    let s = shared.snapshot();
                    if s.stamp_ns == 0 {
                        continue;
                    }
                    let before = last.replace(s);
                    if before.map(|b| b.problem) != Some(s.problem) {
                        match s.problem {
                            Some(p) => tracing::warn!("can.bus[{bus}] ({interface}): {p}"),
                            None if before.is_some() => {
                                tracing::info!("can.bus[{bus}] ({interface}): no drive problem")
                            }
                            None => {}
                        }
                    }
                    if s.all_enabled && !before.is_some_and(|b| b.all_enabled) {
                        tracing::info!(
                            "can.bus[{bus}] ({interface}): every drive in Operation Enabled"
                        );
                    }
                    if before.map(|b| b.watchdog) != Some(s.watchdog) && before.is_some() {
                        tracing::info!(
                            "can.bus[{bus}] ({interface}): command watchdog {:?}",
                            s.watchdog
                        );
                    }
                }
                std::thread::sleep(MONITOR_PERIOD);
            }
        })
        .map_err(|e| {
            ProcessError::Runtime(RuntimeError::Thread {
                name: "can-monitor".into(),
                reason: e.to_string(),
            })
        })
}

/// The driver's main loop on the shell's cycle; a tick fails when a bus thread has ended.
struct DriveLoop<'a> {
    threads: &'a mut [BusThread],
    cmd_sub: &'a ipc_types::Sub<JointCommand>,
    safety_sub: &'a ipc_types::Sub<SafetyCommand>,
    state_pub: &'a ipc_types::Pub<JointState>,
    summary: &'a str,
    snaps: Vec<BusSnapshot>,
    state: JointState,
    node_status: NodeStatus,
    last_stamp: u64,
    ipc_received: u64,
    ipc_rejected: u64,
    publish_failures: u64,
    latch: EStopLatch,
    latched: bool,
    /// The newest command says EStop: the controller's e-stop is latched (it reaches a driver
    /// that started after the e-stop was sent, e.g. in a hot swap).
    commanded_estop: bool,
}

impl DriveLoop<'_> {
    /// Safety first: every sample, in order, before any command; then the newest command to
    /// every bus (forwarded while latched too: it feeds the watchdog; the buses ignore its
    /// targets).
    fn commands(&mut self) {
        ipc_types::drain_safety(self.safety_sub, &mut self.latch);
        let mut newest = None;
        let (drained, _) = ipc_types::drain_newest(self.cmd_sub, &mut newest);
        self.ipc_received += u64::from(drained.received);
        self.ipc_rejected += u64::from(drained.rejected);
        if let Some(cmd) = &newest {
            self.commanded_estop = cmd.mode() == Some(JointMode::EStop);
        }
        let estop = self.latch.latched() || self.commanded_estop;
        if estop != self.latched {
            self.latched = estop;
            for t in self.threads.iter() {
                t.shared.set_estop(estop);
            }
        }
        let _ = self.latch.take_cleared();
        if self.latch.take_reset_request() {
            for t in self.threads.iter() {
                t.shared.request_fault_reset();
            }
        }
        if let Some(cmd) = newest {
            for t in self.threads.iter() {
                t.shared.put_command(&cmd);
            }
        }
    }

    /// One JointState per bus cycle (the buses' newest data), not one per loop tick; the
    /// buses' counters into the NodeStatus.
    fn states(&mut self) {
        let mut newest_stamp = 0;
        for (s, t) in self.snaps.iter_mut().zip(self.threads.iter()) {
            *s = t.shared.snapshot();
            newest_stamp = newest_stamp.max(s.stamp_ns);
        }
        if newest_stamp > self.last_stamp {
            self.last_stamp = newest_stamp;
            merge_joint_states(&self.snaps, &mut self.state);
            self.state.header.stamp_ns = newest_stamp;
            if ipc_types::send(self.state_pub, &self.state).is_ok() {
                self.state.header.seq += 1;
            } else {
                self.publish_failures += 1;
            }
        }
        write_node_status(&self.snaps, &mut self.node_status);
        write_safety_status(&self.latch, self.latched, &mut self.node_status);
        for c in self.node_status.counters.iter_mut() {
            if c.name() == "rejected_commands" {
                // Commands refused by validate() here never reach a bus: count them too.
                *c = Counter::new("rejected_commands", c.value + self.ipc_rejected);
            } else if c.name() == "frame_errors" {
                let dropped: u64 = self.snaps.iter().map(|s| s.transport_dropped).sum();
                *c = Counter::new("frame_errors", c.value + dropped);
            }
        }
    }

    fn log_stop(&self) {
        tracing::info!(
            commands_received = self.ipc_received,
            commands_rejected = self.ipc_rejected,
            joint_state_send_failures = self.publish_failures,
            estops = self.latch.estops(),
            resets_refused = self.latch.refused_resets(),
            "can-driver: stop requested"
        );
    }
}

impl CycleTask for DriveLoop<'_> {
    type Error = ProcessError;

    fn tick(&mut self, _tick: &Tick) -> Result<(), ProcessError> {
        self.commands();
        self.states();
        for t in self.threads.iter_mut() {
            if let Some(e) = t.ended() {
                return Err(e);
            }
        }
        Ok(())
    }

    fn status(&mut self) -> StatusUpdate<'_> {
        let detail = if self.node_status.detail().is_empty() {
            self.summary
        } else {
            self.node_status.detail()
        };
        let health = self.node_status.health().unwrap_or(Health::Fault);
        StatusUpdate {
            health: if self.publish_failures > 0 && health == Health::Ok {
                Health::Warning
            } else {
                health
            },
            mode: 0,
            detail,
            counters: &self.node_status.counters,
        }
    }
}

/// `husky can-sim`: simulated ELMO drives for every configured drive, on every configured bus's
/// transport, until SIGINT/SIGTERM. A transport that cannot be opened is an error at start.
///
/// Deliberately not a [`NodeShell`]: the simulated drives stand in for the hardware on the other
/// side of the CAN bus, which is not a node of the stack (no iceoryx2, no NodeStatus, nothing
/// under `ipc.prefix`); only the stop request and sd_notify are the runtime's.
pub fn run_sim(config: &Config, opts: &SimOptions) -> Result<(), ProcessError> {
    let shutdown = install_shutdown_handler()?;
    let buses = bus_configs(config)?;
    let mut transports = Vec::with_capacity(buses.len());
    for b in &buses {
        transports.push(open_transport(b)?);
    }
    let mut handles: Vec<(usize, String, BusJoin)> = Vec::with_capacity(buses.len());
    let mut spawn_error = None;
    for (cfg, mut transport) in buses.iter().zip(transports) {
        let mut drives = sim_drives_at(cfg, &opts.initial_position_rad);
        let stop = shutdown.flag();
        let spawned = std::thread::Builder::new()
            .name(format!("can-sim{}", cfg.bus))
            .spawn(move || {
                run_can_sim(
                    transport.as_mut(),
                    &mut drives,
                    &MonotonicClock,
                    &stop,
                    SIM_TICK,
                )
            });
        match spawned {
            Ok(h) => handles.push((cfg.bus, cfg.interface.clone(), h)),
            Err(e) => {
                spawn_error = Some(ProcessError::Thread {
                    bus: cfg.bus,
                    reason: e.to_string(),
                });
                shutdown.request();
                break;
            }
        }
    }
    let drives: usize = buses.iter().map(|b| b.drives.len()).sum();
    let notify = SdNotify::from_env();
    if spawn_error.is_none() {
        if let Err(e) = notify.ready() {
            tracing::warn!("{e}");
        }
        tracing::info!(
            "can-sim running: {drives} simulated drives on {} buses",
            buses.len()
        );
    }
    let mut first_err = spawn_error;
    while !shutdown.requested() {
        std::thread::sleep(SIM_SUPERVISE_PERIOD);
        if handles.iter().any(|(_, _, h)| h.is_finished()) {
            // A bus of simulated drives is gone: the rest would be a half robot.
            shutdown.request();
        }
    }
    if let Err(e) = notify.stopping() {
        tracing::warn!("{e}");
    }
    for (bus, interface, h) in handles {
        let reason = match h.join() {
            Ok(Ok(())) => continue,
            Ok(Err(e)) => e.to_string(),
            Err(_) => "the bus thread panicked".to_string(),
        };
        if first_err.is_none() {
            first_err = Some(ProcessError::BusEnded {
                bus,
                interface,
                reason,
            });
        }
    }
    match first_err {
        Some(e) => Err(e),
        None => {
            tracing::info!("can-sim stopped");
            Ok(())
        }
    }
}
