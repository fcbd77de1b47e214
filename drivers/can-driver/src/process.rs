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
//! a bus over its load limit (the numbers, from [`crate::busload`]), a JointState channel that
//! already has a publisher (a simulated plant is running: two plants are impossible by
//! construction), and a CAN interface that cannot be opened (named).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use core::fmt::Write as _;

use husky_config::Config;
use husky_runtime::{
    Cycle, RuntimeError, SdNotify, StatusPublisher, StatusUpdate, apply_realtime, create_node,
    install_shutdown_handler, monotonic_ns, new_epoch, spawn_watchdog, start_loop_stats,
    watchdog_interval,
};
use ipc_types::{
    ChannelError, Counter, EStopLatch, Header, Health, JOINTS, JointCommand, JointMode, JointState,
    Message, NodeStatus, REALTIME_BUFFER, SafetyCommand, Source,
};

use crate::bus_config::{BusConfig, BusConfigError, bus_configs};
use crate::master::{BusMaster, MasterError};
use crate::runner::{
    BusShared, BusSnapshot, BusWorker, MonotonicClock, merge_joint_states, open_transport,
    run_can_sim, sim_drives_at, write_node_status, write_safety_status,
};
use crate::transport::{CanTransport, TransportError};

/// The iceoryx2 node and status name of the driver.
pub const DRIVER_NODE: &str = "can-driver";
/// The iceoryx2 node name of the simulated drives (they publish nothing on iceoryx2).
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

/// The buses the panic hook stops: each bus's shared slots and configuration.
static PANIC_EXIT: std::sync::Mutex<Vec<(Arc<BusShared>, BusConfig)>> =
    std::sync::Mutex::new(Vec::new());

/// Registers a running bus with the panic hook (see [`install_panic_exit`]).
pub fn register_panic_exit(shared: &Arc<BusShared>, cfg: &BusConfig) {
    let mut v = PANIC_EXIT.lock().unwrap_or_else(|p| p.into_inner());
    v.push((Arc::clone(shared), cfg.clone()));
}

/// Removes every registered bus (the process is done with them).
pub fn clear_panic_exit() {
    PANIC_EXIT.lock().unwrap_or_else(|p| p.into_inner()).clear();
}

/// Installs (once) a panic hook that, before the previous hook runs (and before an abort in
/// the release profile): asks every registered bus to stop, sends the quick stop, disable and
/// NMT pre-operational frames itself for a bus whose own thread panicked
/// ([`emergency_stop`]), and waits for the other buses' exit sequences, at most their
/// `exit_timeout_ms` and 200 ms.
pub fn install_panic_exit() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            stop_registered_buses();
            previous(info);
        }));
    });
}

fn stop_registered_buses() {
    let buses: Vec<(Arc<BusShared>, BusConfig)> = match PANIC_EXIT.try_lock() {
        Ok(v) => v.clone(),
        Err(std::sync::TryLockError::Poisoned(p)) => p.into_inner().clone(),
        Err(std::sync::TryLockError::WouldBlock) => return,
    };
    let me = std::thread::current().id();
    for (shared, _) in &buses {
        shared.request_stop();
    }
    for (shared, cfg) in &buses {
        if shared.thread() == Some(me) && !shared.exit_done() {
            emergency_stop(cfg, shared);
        }
    }
    let wait = buses
        .iter()
        .map(|(_, c)| Duration::from_millis(u64::from(c.exit_timeout_ms) + 200))
        .max()
        .unwrap_or_default();
    let t0 = std::time::Instant::now();
    while t0.elapsed() < wait
        && buses
            .iter()
            .any(|(s, _)| s.thread() != Some(me) && s.thread().is_some() && !s.exit_done())
    {
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// The exit frames of a bus whose master cannot run any more (its thread panicked), sent on a
/// transport of its own without waiting for answers: per drive RPDO1 quick stop (target = the
/// last actual position the bus published), SYNC, one cycle, RPDO1 disable voltage, SYNC, one
/// cycle, NMT enter pre-operational. If this fails too, the drives' heartbeat consumers fault
/// them `can.heartbeat_consumer_ms` after the master's last heartbeat.
pub fn emergency_stop(cfg: &BusConfig, shared: &BusShared) {
    let Ok(mut t) = open_transport(cfg) else {
        return;
    };
    let period = Duration::from_micros(u64::from(cfg.period_us()));
    // Without the last positions (their lock is held) no RPDO: NMT and the consumers remain.
    let snap = shared.try_snapshot().filter(|s| s.stamp_ns != 0);
    let controlwords: &[u16] = if snap.is_some() {
        &[
            crate::cia402::controlword::QUICK_STOP,
            crate::cia402::controlword::DISABLE_VOLTAGE,
        ]
    } else {
        &[]
    };
    for &cw in controlwords {
        for d in &cfg.drives {
            let rad = snap.map_or(0.0, |s: BusSnapshot| s.joint_state.position[d.joint.get()]);
            let target = d.scaling.rad_to_counts(rad).unwrap_or(0).to_le_bytes();
            let w = cw.to_le_bytes();
            let _ = t.send(&crate::frame::CanFrame::from_array(
                crate::frame::CobId::for_node(crate::cia301::RPDO_FUNCTION[0], d.node),
                [w[0], w[1], target[0], target[1], target[2], target[3]],
            ));
        }
        let _ = t.send(&crate::cia301::sync_frame());
        std::thread::sleep(period);
    }
    for d in &cfg.drives {
        let _ = t.send(&crate::cia301::nmt_frame(
            crate::cia301::NmtCommand::EnterPreOperational,
            Some(d.node),
        ));
    }
}

/// `husky can-driver`: runs every configured bus until SIGINT/SIGTERM, then stops the buses
/// (each runs its exit sequence) and returns `Ok`. Errors at start name their cause (see the
/// module docs).
pub fn run_driver(config: &Config, opts: &DriverOptions) -> Result<(), ProcessError> {
    let shutdown = install_shutdown_handler()?;
    let buses = bus_configs(config)?;
    // Open every CAN interface before iceoryx2: a missing one is named, and nothing is sent
    // (the bus threads start below, once the channels are ours).
    let opened = open_buses(&buses)?;
    let prefix = &config.ipc.prefix;
    let node = create_node(config, DRIVER_NODE)?;
    let state_channel = ipc_types::joint_state(&node).map_err(|e| channel_error(e, prefix))?;
    let state_pub = ipc_types::publisher(&state_channel).map_err(|e| channel_error(e, prefix))?;
    let cmd_channel = ipc_types::joint_command(&node).map_err(|e| channel_error(e, prefix))?;
    let cmd_sub = ipc_types::subscriber(&cmd_channel, REALTIME_BUFFER)
        .map_err(|e| channel_error(e, prefix))?;
    let safety_channel = ipc_types::safety_command(&node).map_err(|e| channel_error(e, prefix))?;
    let safety_sub = ipc_types::subscriber(&safety_channel, SAFETY_BUFFER)
        .map_err(|e| channel_error(e, prefix))?;

    let summary = load_summary(&opened, config.can.load_limit_pct);
    tracing::info!("{summary}");

    let fastest_hz = buses.iter().map(|b| b.cycle_hz).fold(0.0f64, f64::max);
    let loop_hz = opts.loop_hz.max(fastest_hz).max(1.0);
    let period = Duration::from_secs_f64(1.0 / loop_hz);
    let stats = start_loop_stats(DRIVER_NODE, period)?;
    let mut recorder = stats.recorder;
    let epoch = new_epoch();
    let mut status = StatusPublisher::new(
        &node,
        config,
        DRIVER_NODE,
        Source::Hardware,
        epoch,
        Some(stats.reader.clone()),
    )?;

    // Before the bus threads are spawned, so they inherit the scheduling.
    let rt = apply_realtime(config.realtime.lock_memory, &config.realtime.can);
    tracing::info!("{rt}");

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
            });
        // Dropping `threads` on this error stops the buses started so far.
        let handle = handle?;
        register_panic_exit(&shared, cfg);
        threads.push(BusThread {
            bus: cfg.bus,
            interface: cfg.interface.clone(),
            shared,
            handle: Some(handle),
        });
    }

    let monitor_stop = Arc::new(AtomicBool::new(false));
    let monitor = spawn_monitor(&threads, Arc::clone(&monitor_stop))?;

    let notify = SdNotify::from_env();
    if let Err(e) = notify.ready() {
        tracing::warn!("{e}");
    }
    let _watchdog = match watchdog_interval() {
        Some(every) => {
            let r = stats.reader.clone();
            Some(spawn_watchdog(notify.clone(), every, move || r.ticks())?)
        }
        None => None,
    };
    tracing::info!(
        prefix = %prefix,
        epoch,
        "can-driver running: {} buses, main loop {loop_hz} Hz",
        threads.len()
    );

    let result = drive_loop(
        &shutdown,
        &mut cycle_or(period)?,
        &mut threads,
        &cmd_sub,
        &safety_sub,
        &state_pub,
        &mut status,
        &mut recorder,
        epoch,
        &summary,
    );

    // Every bus runs its exit sequence at once (joined below).
    let t0 = std::time::Instant::now();
    for t in &threads {
        t.shared.request_stop();
    }
    if let Err(e) = notify.stopping() {
        tracing::warn!("{e}");
    }
    let stopping = StatusUpdate {
        health: Health::Stopping,
        mode: 0,
        detail: "stopping",
        counters: &[],
    };
    status.publish_now(monotonic_ns(), &stopping);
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

fn cycle_or(period: Duration) -> Result<Cycle, ProcessError> {
    Ok(Cycle::new(period)?)
}

/// The driver's main loop; returns when a stop is requested or a bus thread ended.
#[allow(clippy::too_many_arguments)]
fn drive_loop(
    shutdown: &husky_runtime::Shutdown,
    cycle: &mut Cycle,
    threads: &mut [BusThread],
    cmd_sub: &ipc_types::Sub<JointCommand>,
    safety_sub: &ipc_types::Sub<SafetyCommand>,
    state_pub: &ipc_types::Pub<JointState>,
    status: &mut StatusPublisher,
    recorder: &mut husky_runtime::TickRecorder,
    epoch: u64,
    summary: &str,
) -> Result<(), ProcessError> {
    let mut snaps: Vec<BusSnapshot> = threads.iter().map(|t| t.shared.snapshot()).collect();
    let mut state = JointState::zeroed();
    state.header = Header::new(Source::Hardware, epoch, 0, 0);
    let mut node_status = NodeStatus::zeroed();
    let mut last_stamp = 0u64;
    let mut ipc_received = 0u64;
    let mut ipc_rejected = 0u64;
    let mut publish_failures = 0u64;
    let mut latch = EStopLatch::new();
    let mut latched = false;
    // The newest command says EStop: the controller's e-stop is latched (it reaches a driver
    // that started after the e-stop was sent, e.g. in a hot swap).
    let mut commanded_estop = false;
    while !shutdown.requested() {
        let tick = cycle.wait();
        // Safety first: every sample, in order, before any command.
        ipc_types::drain_safety(safety_sub, &mut latch);
        let mut newest = None;
        let (drained, _) = ipc_types::drain_newest(cmd_sub, &mut newest);
        ipc_received += u64::from(drained.received);
        ipc_rejected += u64::from(drained.rejected);
        if let Some(cmd) = &newest {
            commanded_estop = cmd.mode() == Some(JointMode::EStop);
        }
        let estop = latch.latched() || commanded_estop;
        if estop != latched {
            latched = estop;
            for t in threads.iter() {
                t.shared.set_estop(latched);
            }
        }
        let _ = latch.take_cleared();
        if latch.take_reset_request() {
            for t in threads.iter() {
                t.shared.request_fault_reset();
            }
        }
        // Forwarded while latched too (it feeds the watchdog); the buses ignore its targets.
        if let Some(cmd) = newest {
            for t in threads.iter() {
                t.shared.put_command(&cmd);
            }
        }
        let mut newest_stamp = 0;
        for (s, t) in snaps.iter_mut().zip(threads.iter()) {
            *s = t.shared.snapshot();
            newest_stamp = newest_stamp.max(s.stamp_ns);
        }
        // One JointState per bus cycle (the buses' newest data), not one per loop tick.
        if newest_stamp > last_stamp {
            last_stamp = newest_stamp;
            merge_joint_states(&snaps, &mut state);
            state.header.stamp_ns = newest_stamp;
            if ipc_types::send(state_pub, &state).is_ok() {
                state.header.seq += 1;
            } else {
                publish_failures += 1;
            }
        }
        write_node_status(&snaps, &mut node_status);
        write_safety_status(&latch, latched, &mut node_status);
        for c in node_status.counters.iter_mut() {
            if c.name() == "rejected_commands" {
                // Commands refused by validate() here never reach a bus: count them too.
                *c = Counter::new("rejected_commands", c.value + ipc_rejected);
            } else if c.name() == "frame_errors" {
                let dropped: u64 = snaps.iter().map(|s| s.transport_dropped).sum();
                *c = Counter::new("frame_errors", c.value + dropped);
            }
        }
        let detail = if node_status.detail().is_empty() {
            summary
        } else {
            node_status.detail()
        };
        let health = node_status.health().unwrap_or(Health::Fault);
        let update = StatusUpdate {
            health: if publish_failures > 0 && health == Health::Ok {
                Health::Warning
            } else {
                health
            },
            mode: 0,
            detail,
            counters: &node_status.counters,
        };
        status.publish_if_due(tick.wake_ns, &update);
        recorder.record(&tick, monotonic_ns().saturating_sub(tick.wake_ns));
        for t in threads.iter_mut() {
            if let Some(e) = t.ended() {
                tracing::error!("{e}");
                return Err(e);
            }
        }
    }
    tracing::info!(
        commands_received = ipc_received,
        commands_rejected = ipc_rejected,
        joint_state_send_failures = publish_failures,
        estops = latch.estops(),
        resets_refused = latch.refused_resets(),
        "can-driver: stop requested"
    );
    Ok(())
}

/// `husky can-sim`: simulated ELMO drives for every configured drive, on every configured bus's
/// transport, until SIGINT/SIGTERM. A transport that cannot be opened is an error at start.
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
