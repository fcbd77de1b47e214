//! The loops a process runs around the sans-I/O cores: one [`BusWorker`] thread per bus, and
//! [`run_can_sim`] for simulated drives on any transport (`husky can-sim`).
//!
//! The process wrapper ([`crate::process`]) stays thin: it puts each received
//! JointCommand into every bus's [`BusShared`], and publishes the JointState it gets by merging
//! the buses' [`BusSnapshot`]s with [`merge_joint_states`]. Commands and snapshots cross threads
//! through a mutex each, held for a copy; nothing in the loop allocates.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use core::fmt::Write as _;

use ipc_types::{
    Counter, EStopLatch, Health, JOINTS, JointCommand, JointState, Message, NodeStatus,
};

use crate::bus_config::{BusConfig, TransportSpec};
use crate::frame::Outbox;
use crate::master::{
    BUS_STATUS_COUNTERS, BusCounters, BusMaster, DriveProblem, ExitPhase, MasterError, Watchdog,
};
use crate::sim::{Motion, SimDrive, SimDriveParams};
use crate::transport::socketcan::SocketCanTransport;
use crate::transport::udp_multicast::{UdpMulticastConfig, UdpMulticastTransport};
use crate::transport::{CanTransport, TransportError};

/// A source of CLOCK_MONOTONIC time, ns.
pub trait Clock: Send + Sync {
    /// Now, ns.
    fn now_ns(&self) -> u64;
}

/// `CLOCK_MONOTONIC`, the clock every Header stamp uses (docs/architecture.md).
#[derive(Debug, Clone, Copy, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        husky_os::time::monotonic_ns()
    }
}

/// What a bus worker publishes after each cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BusSnapshot {
    /// Positions, velocities, torques and flags of this bus's joints (others zero).
    pub joint_state: JointState,
    /// Bit j set for each joint on this bus.
    pub joints: u16,
    /// When the snapshot was taken, CLOCK_MONOTONIC ns.
    pub stamp_ns: u64,
    /// Counters.
    pub counters: BusCounters,
    /// The most important current drive problem.
    pub problem: Option<DriveProblem>,
    /// The command watchdog.
    pub watchdog: Watchdog,
    /// Every drive in Operation Enabled.
    pub all_enabled: bool,
    /// Transport errors since start.
    pub transport_errors: u64,
    /// Frames the transport dropped (not CAN 2.0A data).
    pub transport_dropped: u64,
}

/// The slots one bus worker shares with the process.
#[derive(Debug)]
pub struct BusShared {
    command: Mutex<Option<JointCommand>>,
    snapshot: Mutex<BusSnapshot>,
    stop: AtomicBool,
    fault_reset: AtomicBool,
    estop: AtomicBool,
    exit_done: AtomicBool,
    thread: std::sync::OnceLock<std::thread::ThreadId>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // Every critical section is a plain copy: a poisoned lock still holds a whole value.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Default for BusShared {
    fn default() -> Self {
        Self {
            command: Mutex::new(None),
            snapshot: Mutex::new(BusSnapshot {
                joint_state: JointState::zeroed(),
                joints: 0,
                stamp_ns: 0,
                counters: BusCounters::default(),
                problem: None,
                watchdog: Watchdog::Fresh,
                all_enabled: false,
                transport_errors: 0,
                transport_dropped: 0,
            }),
            stop: AtomicBool::new(false),
            fault_reset: AtomicBool::new(false),
            estop: AtomicBool::new(false),
            exit_done: AtomicBool::new(false),
            thread: std::sync::OnceLock::new(),
        }
    }
}

impl BusShared {
    /// New shared slots.
    pub fn new() -> Arc<Self> {
        Arc::new(Self::default())
    }
    /// Hands the newest JointCommand to the worker (an older one not yet taken is replaced).
    pub fn put_command(&self, cmd: &JointCommand) {
        *lock(&self.command) = Some(*cmd);
    }
    /// The newest snapshot.
    pub fn snapshot(&self) -> BusSnapshot {
        *lock(&self.snapshot)
    }
    /// The newest snapshot, unless its lock is held (for the panic hook, which must not wait).
    pub fn try_snapshot(&self) -> Option<BusSnapshot> {
        match self.snapshot.try_lock() {
            Ok(s) => Some(*s),
            Err(std::sync::TryLockError::Poisoned(p)) => Some(*p.into_inner()),
            Err(std::sync::TryLockError::WouldBlock) => None,
        }
    }
    /// Asks the worker to return.
    pub fn request_stop(&self) {
        self.stop.store(true, Ordering::Release);
    }
    /// Asks for a fault reset of the drives in Fault now and a new boot of lost ones (the
    /// operator's SafetyAction::ResetFaults; see [`BusMaster::request_fault_reset`]).
    pub fn request_fault_reset(&self) {
        self.fault_reset.store(true, Ordering::Release);
    }
    /// Latches or releases the e-stop on this bus ([`BusMaster::set_estop`]); the worker applies
    /// it at its next poll, at the latest at the next SYNC.
    pub fn set_estop(&self, latched: bool) {
        self.estop.store(latched, Ordering::Release);
    }
    /// True once the worker has run its exit sequence (quick stop, disable, NMT pre-operational)
    /// and returned.
    pub fn exit_done(&self) -> bool {
        self.exit_done.load(Ordering::Acquire)
    }
    /// The worker's thread, once it runs.
    pub fn thread(&self) -> Option<std::thread::ThreadId> {
        self.thread.get().copied()
    }
    fn stopped(&self) -> bool {
        self.stop.load(Ordering::Acquire)
    }
}

/// Copies each bus's joints into `out` (position, velocity, torque, status); the header is the
/// caller's.
pub fn merge_joint_states(buses: &[BusSnapshot], out: &mut JointState) {
    for b in buses {
        for j in 0..JOINTS {
            if b.joints & (1 << j) != 0 {
                out.position[j] = b.joint_state.position[j];
                out.velocity[j] = b.joint_state.velocity[j];
                out.torque[j] = b.joint_state.torque[j];
                out.status[j] = b.joint_state.status[j];
            }
        }
    }
}

/// Fills the health, detail line and counters of the CAN driver's NodeStatus from the buses'
/// snapshots (counters summed over the buses). No allocation: the detail is formatted into the
/// message's own 96 bytes.
pub fn write_node_status(buses: &[BusSnapshot], status: &mut NodeStatus) {
    let mut sum = BusCounters::default();
    let mut errors = 0;
    for b in buses {
        sum.add(&b.counters);
        errors += b.transport_errors;
    }
    for (slot, (name, value)) in status.counters.iter_mut().zip(sum.status_counters()) {
        *slot = Counter::new(name, value);
    }
    let problem = buses
        .iter()
        .enumerate()
        .find_map(|(i, b)| b.problem.map(|p| (i, p)));
    let quick_stop = buses.iter().any(|b| b.watchdog == Watchdog::QuickStop);
    let health = if problem.is_some() {
        Health::Fault
    } else if quick_stop || errors > 0 {
        Health::Warning
    } else if buses.iter().all(|b| b.all_enabled) {
        Health::Ok
    } else {
        Health::Starting
    };
    status.health = health as u32;
    let mut line = Line::default();
    let _ = match problem {
        Some((bus, p)) => write!(line, "can.bus[{bus}]: {p}"),
        None if quick_stop => write!(line, "no JointCommand: drives quick-stopped"),
        None if errors > 0 => write!(line, "{errors} transport errors"),
        None => Ok(()),
    };
    status.set_detail(line.as_str());
}

/// Fills the last two NodeStatus counters (`estop`: 1 while the drives are e-stopped, by the
/// latch or by the controller's EStop command, which `husky estop` reads as a confirmation;
/// `resets_refused`: fault resets the latch refused while an e-stop was latched) and, while
/// e-stopped, health Warning with a detail line that says so (unless a drive problem is
/// already a Fault). The number of e-stops received is in the exit log line.
pub fn write_safety_status(latch: &EStopLatch, estopped: bool, status: &mut NodeStatus) {
    status.counters[BUS_STATUS_COUNTERS] = Counter::new("estop", u64::from(estopped));
    status.counters[BUS_STATUS_COUNTERS + 1] =
        Counter::new("resets_refused", latch.refused_resets());
    if estopped && status.health() != Some(Health::Fault) {
        status.health = Health::Warning as u32;
        status.set_detail("e-stop latched: drives quick-stopped and disabled");
    }
}

/// A 96-byte line that truncates (NodeStatus::detail is 96 bytes).
#[derive(Debug)]
struct Line {
    buf: [u8; 96],
    len: usize,
}

impl Default for Line {
    fn default() -> Self {
        Self {
            buf: [0; 96],
            len: 0,
        }
    }
}

impl Line {
    fn as_str(&self) -> &str {
        let mut n = self.len;
        loop {
            match core::str::from_utf8(&self.buf[..n]) {
                Ok(s) => return s,
                Err(e) => n = e.valid_up_to(),
            }
        }
    }
}

impl core::fmt::Write for Line {
    fn write_str(&mut self, s: &str) -> core::fmt::Result {
        let n = s.len().min(self.buf.len() - self.len);
        self.buf[self.len..self.len + n].copy_from_slice(&s.as_bytes()[..n]);
        self.len += n;
        Ok(())
    }
}

/// Why a bus could not run.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The configuration is refused (bus load, interpolation period).
    #[error(transparent)]
    Master(#[from] MasterError),
    /// The transport failed.
    #[error(transparent)]
    Transport(#[from] TransportError),
}

/// Opens the configured transport and runs the bus until [`BusShared::request_stop`]: the
/// whole body of one bus thread of `husky can-driver`.
pub fn run_bus(cfg: &BusConfig, shared: &BusShared, clock: &dyn Clock) -> Result<(), RunError> {
    // Check the configuration before touching the bus.
    BusMaster::new(cfg)?;
    let transport = open_transport(cfg)?;
    let mut worker = BusWorker::new(cfg, transport)?;
    worker.run(clock, shared)?;
    Ok(())
}

/// Simulated drives for every node of `cfg` on its configured transport, until `stop`: the
/// body of one bus thread of `husky can-sim`.
pub fn simulate_bus(
    cfg: &BusConfig,
    clock: &dyn Clock,
    stop: &AtomicBool,
) -> Result<(), TransportError> {
    let mut transport = open_transport(cfg)?;
    let mut drives = sim_drives(cfg);
    run_can_sim(
        transport.as_mut(),
        &mut drives,
        clock,
        stop,
        Duration::from_millis(1),
    )
}

/// Opens the transport a bus is configured for.
pub fn open_transport(cfg: &BusConfig) -> Result<Box<dyn CanTransport>, TransportError> {
    Ok(match cfg.transport {
        TransportSpec::SocketCan => Box::new(SocketCanTransport::open(&cfg.interface)?),
        TransportSpec::UdpMulticast { group, port } => Box::new(UdpMulticastTransport::open(
            &cfg.interface,
            UdpMulticastConfig::loopback(group, port),
        )?),
    })
}

/// One bus: its master, its transport, its outbox.
#[derive(Debug)]
pub struct BusWorker<T: CanTransport> {
    master: BusMaster,
    transport: T,
    out: Outbox,
    joints: u16,
    transport_errors: u64,
    published_cycle: u64,
}

impl<T: CanTransport> BusWorker<T> {
    /// A worker for `cfg` on `transport`; refuses what [`BusMaster::new`] refuses.
    pub fn new(cfg: &BusConfig, transport: T) -> Result<Self, MasterError> {
        let master = BusMaster::new(cfg)?;
        let joints = cfg.drives.iter().fold(0u16, |m, d| m | 1 << d.joint.get());
        Ok(Self {
            master,
            transport,
            out: Outbox::new(),
            joints,
            transport_errors: 0,
            published_cycle: u64::MAX,
        })
    }

    /// The master (for status and tests).
    pub fn master(&self) -> &BusMaster {
        &self.master
    }

    fn flush(&mut self) {
        for f in self.out.frames() {
            if self.transport.send(f).is_err() {
                self.transport_errors += 1;
            }
        }
        self.out.clear();
    }

    fn publish(&mut self, now: u64, shared: &BusShared) {
        let c = self.master.counters().cycles;
        if c == self.published_cycle {
            return;
        }
        self.published_cycle = c;
        let mut s = lock(&shared.snapshot);
        self.master.write_joint_state(&mut s.joint_state);
        s.joints = self.joints;
        s.stamp_ns = now;
        s.counters = *self.master.counters();
        s.problem = self.master.problem();
        s.watchdog = self.master.watchdog();
        s.all_enabled = self.master.all_enabled();
        s.transport_errors = self.transport_errors;
        s.transport_dropped = self.transport.dropped();
    }

    /// Runs until [`BusShared::request_stop`], then the exit sequence (quick stop, disable,
    /// heartbeat consumer off, NMT pre-operational for every drive: [`BusMaster::begin_exit`])
    /// before it returns, also after a transport error. Send and receive errors are counted in
    /// the snapshot and the loop goes on (a bus can recover); an in-process bus whose peers are
    /// gone ends the loop with the error.
    pub fn run(&mut self, clock: &dyn Clock, shared: &BusShared) -> Result<(), TransportError> {
        let _ = shared.thread.set(std::thread::current().id());
        let mut result = Ok(());
        while !shared.stopped() {
            if let Err(e) = self.step(clock, shared) {
                result = Err(e);
                break;
            }
        }
        self.exit(clock, shared);
        shared.exit_done.store(true, Ordering::Release);
        result
    }

    /// The exit sequence, bounded by the configured exit time (and a margin for a late thread).
    fn exit(&mut self, clock: &dyn Clock, shared: &BusShared) {
        let now = clock.now_ns();
        self.master.begin_exit(now);
        let deadline = now + self.master.exit_timeout_ns() + 100_000_000;
        while self.master.exit_phase() != ExitPhase::Done && clock.now_ns() < deadline {
            if let Err(TransportError::Closed { .. }) = self.step(clock, shared) {
                break;
            }
        }
        // The NMT frames of the last poll.
        self.flush();
        self.publish(clock.now_ns(), shared);
    }

    /// One poll of the master and the receive wait until its next deadline.
    fn step(&mut self, clock: &dyn Clock, shared: &BusShared) -> Result<(), TransportError> {
        let now = clock.now_ns();
        if let Some(cmd) = lock(&shared.command).take() {
            // A refused command is counted by the master; the previous one stays in force.
            let _ = self.master.set_command(&cmd, now);
        }
        if shared.fault_reset.swap(false, Ordering::AcqRel) {
            self.master.request_fault_reset();
        }
        self.master.set_estop(shared.estop.load(Ordering::Acquire));
        self.master.poll(now, &mut self.out);
        self.flush();
        self.publish(now, shared);
        if self.master.exit_phase() == ExitPhase::Done {
            return Ok(());
        }
        let deadline = self.master.next_deadline_ns().unwrap_or(now + 1_000_000);
        loop {
            let now = clock.now_ns();
            // A stop request ends the wait, except in the exit sequence, which needs the answers.
            let stop = shared.stopped() && self.master.exit_phase() == ExitPhase::Running;
            if now >= deadline || stop {
                return Ok(());
            }
            // An e-stop set meanwhile is taken at the next poll, the next SYNC: its RPDOs are
            // synchronous and would not act sooner.
            let wait = deadline - now;
            match self.transport.recv_timeout(Duration::from_nanos(wait)) {
                Ok(Some(f)) => {
                    self.master.handle_frame(&f, clock.now_ns(), &mut self.out);
                    self.flush();
                }
                Ok(None) => {}
                Err(e @ TransportError::Closed { .. }) => return Err(e),
                Err(_) => {
                    self.transport_errors += 1;
                    std::thread::sleep(Duration::from_nanos(wait.min(1_000_000)));
                }
            }
        }
    }
}

/// Simulated drives for the nodes of `cfg`, each starting at joint angle 0 and reporting the
/// configured rated torque.
pub fn sim_drives(cfg: &BusConfig) -> Vec<SimDrive> {
    sim_drives_at(cfg, &[0.0; JOINTS])
}

/// Simulated drives for the nodes of `cfg`, each at rest at `initial_rad[joint]` (its absolute
/// encoder reads it from power-on), reporting the configured rated torque.
pub fn sim_drives_at(cfg: &BusConfig, initial_rad: &[f64; JOINTS]) -> Vec<SimDrive> {
    sim_drives_with(cfg, initial_rad, Motion::Lag, 0)
}

/// [`sim_drives_at`] with the given motion model ([`Motion::External`]: the simulated robot's
/// physics moves the joints) and sync phase ([`SimDriveParams::sync_phase_ns`]).
pub fn sim_drives_with(
    cfg: &BusConfig,
    initial_rad: &[f64; JOINTS],
    motion: Motion,
    sync_phase_ns: u64,
) -> Vec<SimDrive> {
    cfg.drives
        .iter()
        .map(|d| {
            let rad = initial_rad[d.joint.get()];
            SimDrive::new(
                d.node,
                SimDriveParams {
                    initial_position_counts: d.scaling.rad_to_counts(rad).unwrap_or(0),
                    rated_torque_mnm: d.rated_torque_mnm,
                    motion,
                    sync_phase_ns,
                    ..SimDriveParams::default()
                },
            )
        })
        .collect()
}

/// Runs simulated drives on `transport` until `stop`: frames in, answers out, and a poll of
/// every drive at least every `tick` (heartbeats, motion, boot-up).
pub fn run_can_sim(
    transport: &mut dyn CanTransport,
    drives: &mut [SimDrive],
    clock: &dyn Clock,
    stop: &AtomicBool,
    tick: Duration,
) -> Result<(), TransportError> {
    let mut out = Outbox::new();
    let flush = |t: &mut dyn CanTransport, out: &mut Outbox| -> Result<(), TransportError> {
        for f in out.frames() {
            match t.send(f) {
                Ok(()) => {}
                Err(e @ TransportError::Closed { .. }) => return Err(e),
                // A lost frame is what a real bus does under errors; the master's timeouts cope.
                Err(_) => {}
            }
        }
        out.clear();
        Ok(())
    };
    let mut first = true;
    while !stop.load(Ordering::Acquire) {
        // Frames that waited while this thread did not run go in before the drives' timers:
        // a stalled simulation must not take its own stall for a silent master.
        let mut next = if first {
            Ok(None)
        } else {
            transport.try_recv()
        };
        first = false;
        let mut polled = false;
        loop {
            match next {
                Ok(Some(f)) => {
                    let now = clock.now_ns();
                    for d in drives.iter_mut() {
                        d.handle_frame(&f, now, &mut out);
                    }
                    flush(transport, &mut out)?;
                    next = transport.try_recv();
                }
                Err(e @ TransportError::Closed { .. }) => return Err(e),
                Ok(None) | Err(_) if polled => break,
                Ok(None) | Err(_) => {
                    let now = clock.now_ns();
                    for d in drives.iter_mut() {
                        d.poll(now, &mut out);
                    }
                    flush(transport, &mut out)?;
                    polled = true;
                    next = transport.recv_timeout(tick);
                }
            }
        }
    }
    Ok(())
}
