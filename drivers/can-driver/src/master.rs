//! The sans-I/O CANopen master of one bus: frames and time in, frames out.
//!
//! What it does, and where each rule comes from:
//! - SYNC producer (CiA 301 section 7.2.5) at the bus's cycle; after each SYNC one RPDO1 per
//!   running drive (controlword + target position) and, when the bus plan has room for it
//!   ([`crate::busload`]), one RPDO2 (the velocity offset 0x60B1: the JointCommand's velocity,
//!   the CSP velocity feed-forward; 0 whenever the target is not the command's). Synchronous
//!   RPDOs are actuated at the next SYNC, TPDOs sampled at each SYNC (CiA 301 section 7.2.2.2).
//! - Boot per drive ([`crate::boot`]): NMT reset communication, boot-up, SDO configuration with
//!   the COB-ID bit-31 sequence, CSP, interpolation period, NMT start, first TPDO1, then the
//!   CiA 402 walk to Operation Enabled (fault reset first if in Fault). Any failure retries the
//!   whole sequence, up to `boot_retries` attempts.
//! - Heartbeat consumer (CiA 301 section 7.2.8.3.2): a drive silent for
//!   [`HEARTBEAT_TIMEOUT_PERIODS`] producer periods is lost and reported faulted.
//! - Heartbeat producer: the master's own heartbeat (COB-ID 0x700 + `can.master_node_id`, state
//!   Operational) every `can.master_heartbeat_ms`; each drive's heartbeat consumer 0x1016:01 is
//!   set at boot to `can.heartbeat_consumer_ms` on that id and its abort connection option 0x6007
//!   to 1 ("fault signal", CiA 402 section 6.3), so a drive whose master falls silent goes to its
//!   fault reaction on its own.
//! - EMCY consumer (CiA 301 section 7.2.7): decoded, counted, kept per drive.
//! - Command watchdog (docs/architecture.md, "Safety"): no JointCommand for `command_hold_ms` holds
//!   the last target; for `quick_stop_ms` sends quick stop (CiA 402 controlword 0x02).
//! - Targets: the actual position until the drive reports Operation Enabled; a hold target
//!   (JointMode::Hold, or no command since enable) is latched from the first TPDO1 that reports
//!   Operation Enabled, never from a position read before it.
//! - A drive in CiA 402 Fault is reported (drive_status::FAULT) and counted; it is reset (rising
//!   edge of controlword bit 7) only on [`BusMaster::request_fault_reset`] (the operator's
//!   SafetyAction::ResetFaults), never on its own, not even at boot. A fault that is still there
//!   after the reset edge stays and is reported as persisting.
//! - E-stop ([`BusMaster::set_estop`]): every drive quick stop, then disable voltage once it has
//!   stopped; commands are ignored while latched. Released, the drives walk back to Operation
//!   Enabled and hold where they are (a fresh hold latch).
//! - Exit ([`BusMaster::begin_exit`]): quick stop, then disable voltage, then the heartbeat
//!   consumer switched off (0x1016:01 = 0, so the drive does not fault on the master's orderly
//!   absence), then NMT enter pre-operational, for every drive, each phase waiting for the
//!   drives' TPDO1 to confirm or for its share of `can.exit_timeout_ms`.
//!
//! Nothing here allocates after [`BusMaster::new`]: the drives are a fixed `Vec` made at start,
//! frames go into an [`Outbox`], errors are `Copy` values formatted only when displayed.

use core::fmt;

use ipc_types::{JointCommand, JointMode, JointState, Message, drive_status};

use crate::boot::{BootError, BootPlan, BootStep};
use crate::bus_config::{BusConfig, DriveConfig};
use crate::busload::{BusLoad, BusLoadError, plan_bus_load};
use crate::cia301::{
    EMCY_FUNCTION, Emcy, HEARTBEAT_FUNCTION, NmtCommand, NmtState, RPDO_FUNCTION, SDO_TX_FUNCTION,
    TPDO_FUNCTION, heartbeat_frame, nmt_frame, sync_frame,
};
use crate::cia402::{
    DriveState, STATUS_INTERNAL_LIMIT, STATUS_WARNING, controlword, controlword_towards_enabled,
};
use crate::frame::{CanFrame, CobId, NodeId, Outbox};
use crate::sdo::{SdoClient, SdoDone};

/// A drive whose heartbeat is missing for this many producer periods is lost. CiA 301 leaves the
/// consumer time to the integrator; twice the producer time tolerates one lost heartbeat and
/// still reports within three periods.
pub const HEARTBEAT_TIMEOUT_PERIODS: u64 = 2;
/// A running drive without TPDO1 for this many cycles is reported stale.
pub const STALE_AFTER_CYCLES: u32 = 3;
/// Cycles the fault-reset bit is held high; a drive still in Fault after it keeps its fault.
const FAULT_RESET_HOLD_CYCLES: u32 = 10;
/// A quick-stopping drive slower than this (joint rad/s) has stopped: disable voltage may follow.
pub const STOPPED_RAD_S: f64 = 0.05;
/// CiA 402 0x6007 abort connection option code written at boot: 1 = fault signal (the drive
/// goes through Fault Reaction Active to Fault when its heartbeat consumer times out).
pub const ABORT_CONNECTION_FAULT: u32 = 1;

/// Where the exit sequence of [`BusMaster::begin_exit`] is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExitPhase {
    /// Not exiting.
    Running,
    /// Controlword quick stop until every drive reports a stopped, non-enabled state.
    QuickStop,
    /// Controlword disable voltage until every drive reports Switch On Disabled (or Fault).
    Disable,
    /// SDO 0x1016:01 = 0 (heartbeat consumer off) to every drive that had it set.
    Consumer,
    /// NMT enter pre-operational sent to every drive: nothing more is sent.
    Done,
}

/// What the command watchdog does now (ordered by severity).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Watchdog {
    /// Commands are fresh: targets follow them.
    Fresh,
    /// No command for `command_hold_ms`: the last target is held.
    Hold,
    /// No command for `quick_stop_ms`: the drives are quick-stopped.
    QuickStop,
}

/// Where a drive is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DrivePhase {
    /// Being configured and enabled.
    Booting,
    /// Booted: in the cycle.
    Running,
    /// Heartbeat lost, node reset or left Operational: needs a new boot.
    Lost,
    /// Every boot attempt failed.
    Failed,
}

/// Why a drive is not doing its job; `Copy`, formatted only when displayed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriveProblem {
    /// A boot attempt failed; another one follows.
    BootRetry {
        /// Attempt that failed, 1-based.
        attempt: u32,
        /// Why.
        error: BootError,
    },
    /// Every boot attempt failed.
    BootFailed {
        /// Attempts made.
        attempts: u32,
        /// Why the last one failed.
        error: BootError,
    },
    /// No heartbeat for longer than the consumer time.
    HeartbeatLost {
        /// The drive.
        node: NodeId,
        /// The consumer time, ms.
        timeout_ms: u64,
    },
    /// The drive sent a boot-up message while running: it was reset.
    NodeReset {
        /// The drive.
        node: NodeId,
    },
    /// The drive's heartbeat reports an NMT state other than Operational while running.
    LeftOperational {
        /// The drive.
        node: NodeId,
        /// The state it reports.
        state: NmtState,
    },
    /// CiA 402 Fault.
    Fault {
        /// The drive.
        node: NodeId,
        /// The last emergency it sent, if any.
        emcy: Option<Emcy>,
        /// A fault reset was tried and the drive stayed in Fault (its cause is not gone).
        persists: bool,
    },
}

impl fmt::Display for DriveProblem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::BootRetry { attempt, error } => {
                write!(f, "boot attempt {attempt} failed: {error}")
            }
            Self::BootFailed { attempts, error } => {
                write!(f, "boot failed after {attempts} attempts: {error}")
            }
            Self::HeartbeatLost { node, timeout_ms } => {
                write!(f, "{node}: heartbeat lost (none for {timeout_ms} ms)")
            }
            Self::NodeReset { node } => {
                write!(f, "{node}: sent boot-up while running (drive was reset)")
            }
            Self::LeftOperational { node, state } => {
                write!(f, "{node}: left NMT Operational (heartbeat says {state:?})")
            }
            Self::Fault {
                node,
                emcy,
                persists,
            } => {
                write!(f, "{node}: CiA 402 Fault")?;
                if *persists {
                    f.write_str(" (persists after a fault reset)")?;
                }
                match emcy {
                    Some(e) => write!(f, "; last {e}"),
                    None => Ok(()),
                }
            }
        }
    }
}

/// How many of NodeStatus's counters [`BusCounters::status_counters`] fills.
pub const BUS_STATUS_COUNTERS: usize = ipc_types::STATUS_COUNTERS - 2;

/// Counters of one bus, since start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BusCounters {
    /// SYNC cycles produced.
    pub cycles: u64,
    /// Cycles started late by more than one period (the schedule was re-based).
    pub overruns: u64,
    /// Frames handed to the master.
    pub frames_rx: u64,
    /// Frames that are not for this master (other nodes, other services), ignored.
    pub frames_ignored: u64,
    /// PDOs or EMCYs shorter than their mapping.
    pub pdo_length_errors: u64,
    /// Cycles in which a running drive's TPDO1 did not arrive.
    pub tpdo_missed: u64,
    /// SDO transfers that timed out.
    pub sdo_timeouts: u64,
    /// SDO transfers the drive aborted.
    pub sdo_aborts: u64,
    /// Failed boot attempts.
    pub boot_failures: u64,
    /// Heartbeat losses.
    pub heartbeat_losses: u64,
    /// EMCY messages received.
    pub emcy: u64,
    /// Entries into CiA 402 Fault.
    pub faults: u64,
    /// Fault-reset edges sent.
    pub fault_resets: u64,
    /// JointCommands refused (invalid, or a target outside the counts range).
    pub rejected_commands: u64,
    /// Entries into watchdog Hold.
    pub watchdog_holds: u64,
    /// Entries into watchdog quick stop.
    pub watchdog_quick_stops: u64,
    /// Frames dropped because the outbox was full.
    pub outbox_dropped: u64,
    /// JointCommands ignored because the e-stop is latched.
    pub estop_ignored_commands: u64,
}

impl BusCounters {
    /// Adds `other` (to sum the buses of a process).
    pub fn add(&mut self, o: &Self) {
        self.cycles += o.cycles;
        self.overruns += o.overruns;
        self.frames_rx += o.frames_rx;
        self.frames_ignored += o.frames_ignored;
        self.pdo_length_errors += o.pdo_length_errors;
        self.tpdo_missed += o.tpdo_missed;
        self.sdo_timeouts += o.sdo_timeouts;
        self.sdo_aborts += o.sdo_aborts;
        self.boot_failures += o.boot_failures;
        self.heartbeat_losses += o.heartbeat_losses;
        self.emcy += o.emcy;
        self.faults += o.faults;
        self.fault_resets += o.fault_resets;
        self.rejected_commands += o.rejected_commands;
        self.watchdog_holds += o.watchdog_holds;
        self.watchdog_quick_stops += o.watchdog_quick_stops;
        self.outbox_dropped += o.outbox_dropped;
        self.estop_ignored_commands += o.estop_ignored_commands;
    }
    /// The bus counters a NodeStatus carries, by name: ten of its twelve slots (ipc-types
    /// `STATUS_COUNTERS`; the process adds its e-stop counters). SDO timeouts and aborts only
    /// happen at boot and are in `boot_failures`.
    pub fn status_counters(&self) -> [(&'static str, u64); BUS_STATUS_COUNTERS] {
        [
            ("cycles", self.cycles),
            ("overruns", self.overruns),
            ("tpdo_missed", self.tpdo_missed),
            ("boot_failures", self.boot_failures),
            ("heartbeat_losses", self.heartbeat_losses),
            ("emcy", self.emcy),
            ("faults", self.faults),
            ("rejected_commands", self.rejected_commands),
            ("watchdog_quick_stops", self.watchdog_quick_stops),
            ("frame_errors", self.pdo_length_errors + self.outbox_dropped),
        ]
    }
}

/// A snapshot of one drive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveStatus {
    /// Configuration (node, joint, scaling).
    pub config: DriveConfig,
    /// Life phase.
    pub phase: DrivePhase,
    /// CiA 402 state from the last statusword, if any was received.
    pub state: Option<DriveState>,
    /// Last statusword.
    pub statusword: u16,
    /// NMT state from the last heartbeat.
    pub nmt: Option<NmtState>,
    /// Last actual position, counts.
    pub position_counts: i32,
    /// Last actual velocity, counts/s (TPDO2, or differentiated from TPDO1).
    pub velocity_counts_s: f64,
    /// Last actual torque, per mille of rated torque (TPDO2; 0 without).
    pub torque_permille: i16,
    /// Target position in the last RPDO1, counts.
    pub target_counts: i32,
    /// Velocity offset in the last RPDO2, counts/s (0 when RPDO2 is not mapped).
    pub velocity_offset_counts_s: i32,
    /// Controlword in the last RPDO1.
    pub controlword: u16,
    /// Last EMCY.
    pub last_emcy: Option<Emcy>,
    /// Current problem, if any.
    pub problem: Option<DriveProblem>,
    /// drive_status flags as reported in JointState.
    pub flags: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ResetEdge {
    Idle,
    Low,
    High(u32),
}

#[derive(Debug)]
struct Drive {
    cfg: DriveConfig,
    plan: BootPlan,
    sdo: SdoClient,
    phase: DrivePhase,
    step: usize,
    step_started: bool,
    step_deadline_ns: u64,
    attempt: u32,
    hb_active: bool,
    hb_last_ns: u64,
    nmt: Option<NmtState>,
    have_tpdo1: bool,
    tpdo1_this_cycle: bool,
    missed_cycles: u32,
    statusword: u16,
    state: Option<DriveState>,
    position: i32,
    prev_position: Option<i32>,
    velocity: f64,
    torque: i16,
    target: i32,
    velocity_offset: i32,
    controlword: u16,
    command: Target,
    /// A TPDO1 reporting Operation Enabled arrived since the drive last left that state.
    enabled_tpdo: bool,
    /// The hold target, latched from the actual position of such a TPDO1.
    hold_target: Option<i32>,
    enabled_at_ns: u64,
    reset_edge: ResetEdge,
    reset_requested: bool,
    /// The last fault-reset edge left the drive in Fault.
    fault_persists: bool,
    /// The boot wrote the heartbeat consumer 0x1016:01 (the exit switches it off).
    consumer_set: bool,
    /// In the exit sequence or the e-stop: the drive confirmed the current phase.
    confirmed: bool,
    /// Exiting: no more boot steps.
    frozen: bool,
    /// The operator's reset started this boot: a fault at its end is reset.
    reset_after_boot: bool,
    last_emcy: Option<Emcy>,
    problem: Option<DriveProblem>,
}

/// What a drive's target follows once it is enabled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Target {
    /// No command since enable, or an e-stop cleared them: hold (latched after enable).
    None,
    /// JointMode::Hold: hold (latched after enable, or when Hold starts).
    Hold,
    /// JointMode::Track: this target, counts, and this velocity offset, counts/s.
    Track(i32, i32),
}

/// Timing and policy the drives share.
#[derive(Debug, Clone, Copy)]
struct Params {
    period_ns: u64,
    boot_timeout_ns: u64,
    boot_retries: u32,
    heartbeat_timeout_ns: u64,
    hold_ns: u64,
    quick_stop_ns: u64,
    tpdo2: bool,
    velocity_offset: bool,
    master_node: NodeId,
    master_heartbeat_ns: u64,
    /// Each of the three waiting exit phases gets a third of `can.exit_timeout_ms`.
    exit_phase_ns: u64,
}

impl Params {
    fn watchdog(&self, now_ns: u64, since_ns: u64) -> Watchdog {
        let age = now_ns.saturating_sub(since_ns);
        if age >= self.quick_stop_ns {
            Watchdog::QuickStop
        } else if age >= self.hold_ns {
            Watchdog::Hold
        } else {
            Watchdog::Fresh
        }
    }
}

/// What the cycle makes of the drives beyond the command watchdog.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum StopMode {
    /// Normal operation.
    No,
    /// Latched e-stop: quick stop per drive until stopped, then disable voltage.
    EStop,
    /// Exit, first phase: quick stop.
    QuickStop,
    /// Exit, later phases: disable voltage.
    Disable,
}

/// The master of one CAN bus.
#[derive(Debug)]
pub struct BusMaster {
    bus: usize,
    interface: String,
    load: BusLoad,
    p: Params,
    drives: Vec<Drive>,
    by_node: [u8; 128],
    next_sync_ns: Option<u64>,
    started_ns: Option<u64>,
    last_command_ns: Option<u64>,
    last_mode_hold: bool,
    watchdog: Watchdog,
    counters: BusCounters,
    next_heartbeat_ns: Option<u64>,
    estop: bool,
    exit: ExitPhase,
    exit_phase_started_ns: u64,
}

const NO_DRIVE: u8 = u8::MAX;

fn ms_to_ns(ms: f64) -> u64 {
    if ms.is_finite() && ms > 0.0 {
        (ms * 1e6) as u64
    } else {
        0
    }
}

impl BusMaster {
    /// A master for `cfg`. Refuses a bus whose worst-case load exceeds the limit, and a cycle
    /// the drives' interpolation period (0x60C2) cannot express.
    pub fn new(cfg: &BusConfig) -> Result<Self, MasterError> {
        let load = plan_bus_load(
            cfg.bus,
            &cfg.interface,
            cfg.drives.len(),
            cfg.cycle_hz,
            cfg.bitrate,
            u32::from(cfg.heartbeat_period_ms),
            cfg.load_limit_pct,
            cfg.velocity_offset,
        )?;
        let period_us = cfg.period_us();
        let mut by_node = [NO_DRIVE; 128];
        let mut drives = Vec::with_capacity(cfg.drives.len());
        for (i, d) in cfg.drives.iter().enumerate() {
            let plan = BootPlan::new(
                d.node,
                period_us,
                cfg.heartbeat_period_ms,
                Some((cfg.master_node, cfg.heartbeat_consumer_ms)),
                load.tpdo2,
                load.velocity_offset,
            )
            .ok_or(MasterError::Period {
                bus: cfg.bus,
                period_us,
            })?;
            by_node[d.node.get() as usize] = i as u8;
            drives.push(Drive::new(*d, plan, cfg.sdo_timeout_ms));
        }
        Ok(Self {
            bus: cfg.bus,
            interface: cfg.interface.clone(),
            load,
            p: Params {
                period_ns: u64::from(period_us) * 1000,
                boot_timeout_ns: u64::from(cfg.boot_timeout_ms) * 1_000_000,
                boot_retries: cfg.boot_retries.max(1),
                heartbeat_timeout_ns: HEARTBEAT_TIMEOUT_PERIODS
                    * u64::from(cfg.heartbeat_period_ms)
                    * 1_000_000,
                hold_ns: ms_to_ns(cfg.command_hold_ms),
                quick_stop_ns: ms_to_ns(cfg.quick_stop_ms),
                tpdo2: load.tpdo2,
                velocity_offset: load.velocity_offset,
                master_node: cfg.master_node,
                master_heartbeat_ns: u64::from(cfg.master_heartbeat_ms) * 1_000_000,
                exit_phase_ns: u64::from(cfg.exit_timeout_ms) * 1_000_000 / 3,
            },
            drives,
            by_node,
            next_sync_ns: None,
            started_ns: None,
            last_command_ns: None,
            last_mode_hold: false,
            watchdog: Watchdog::Fresh,
            counters: BusCounters::default(),
            next_heartbeat_ns: None,
            estop: false,
            exit: ExitPhase::Running,
            exit_phase_started_ns: 0,
        })
    }

    /// The bus index.
    pub fn bus(&self) -> usize {
        self.bus
    }
    /// The interface name.
    pub fn interface(&self) -> &str {
        &self.interface
    }
    /// The planned worst-case load (and whether TPDO2 is used).
    pub fn load(&self) -> &BusLoad {
        &self.load
    }
    /// Counters since start.
    pub fn counters(&self) -> &BusCounters {
        &self.counters
    }
    /// The command watchdog's state at the last cycle: the most severe one applied to a running
    /// drive (Fresh while none runs).
    pub fn watchdog(&self) -> Watchdog {
        self.watchdog
    }
    /// Number of drives.
    pub fn drive_count(&self) -> usize {
        self.drives.len()
    }
    /// A snapshot of drive `i` (in configuration order).
    pub fn drive(&self, i: usize) -> Option<DriveStatus> {
        self.drives.get(i).map(Drive::status)
    }
    /// True when every drive is running in Operation Enabled.
    pub fn all_enabled(&self) -> bool {
        self.drives.iter().all(|d| {
            d.phase == DrivePhase::Running && d.state == Some(DriveState::OperationEnabled)
        })
    }
    /// The most important current problem of any drive on this bus.
    pub fn problem(&self) -> Option<DriveProblem> {
        self.drives.iter().find_map(|d| d.problem)
    }
    /// When [`BusMaster::poll`] next has work (the next SYNC), ns.
    pub fn next_deadline_ns(&self) -> Option<u64> {
        self.next_sync_ns
    }
    /// The operator's fault reset (SafetyAction::ResetFaults): a CiA 402 fault reset (rising
    /// edge of controlword bit 7) for each drive in Fault now, and a new boot of each lost or
    /// failed drive. Drives not faulted now are left alone (the request is not kept for a later
    /// fault). Nothing else resets a fault.
    pub fn request_fault_reset(&mut self) {
        for d in &mut self.drives {
            let faulted = d.state.is_some_and(DriveState::is_fault);
            if faulted || matches!(d.phase, DrivePhase::Lost | DrivePhase::Failed) {
                d.reset_requested = true;
            }
        }
    }

    /// Latches (`true`) or releases the e-stop. Latched: every drive quick stop, then disable
    /// voltage once it reports a stopped, non-enabled state; commands are ignored and the ones
    /// in force forgotten. Released: the drives walk back to Operation Enabled and hold where
    /// they are (latched from the first TPDO1 after enable) until a new command.
    pub fn set_estop(&mut self, latched: bool) {
        if latched == self.estop {
            return;
        }
        self.estop = latched;
        for d in &mut self.drives {
            d.command = Target::None;
            d.hold_target = None;
            d.confirmed = false;
        }
        self.last_mode_hold = false;
    }

    /// True while the e-stop is latched.
    pub fn estop(&self) -> bool {
        self.estop
    }

    /// Starts the exit sequence (see the module docs); [`BusMaster::poll`] then runs it to
    /// [`ExitPhase::Done`]. Commands are ignored from here on.
    pub fn begin_exit(&mut self, now_ns: u64) {
        if self.exit == ExitPhase::Running {
            for d in &mut self.drives {
                d.frozen = true;
            }
            self.enter_exit_phase(ExitPhase::QuickStop, now_ns);
        }
    }

    /// Where the exit sequence is.
    pub fn exit_phase(&self) -> ExitPhase {
        self.exit
    }

    /// The longest the exit sequence takes (`can.exit_timeout_ms`), ns.
    pub fn exit_timeout_ns(&self) -> u64 {
        3 * self.p.exit_phase_ns
    }

    fn enter_exit_phase(&mut self, phase: ExitPhase, now_ns: u64) {
        self.exit = phase;
        self.exit_phase_started_ns = now_ns;
        for d in &mut self.drives {
            d.confirmed = false;
        }
    }

    /// Takes the newest JointCommand. Invalid commands, and targets outside the drives' counts
    /// range, are refused whole and counted; the previous command stays in force.
    pub fn set_command(&mut self, cmd: &JointCommand, now_ns: u64) -> Result<(), CommandRejected> {
        if let Err(e) = cmd.validate() {
            self.counters.rejected_commands += 1;
            return Err(CommandRejected::Invalid(e));
        }
        if self.estop || self.exit != ExitPhase::Running {
            // Latched e-stop or exiting: the drives stay stopped whatever is commanded (the
            // command still tells the watchdog that the controller is alive).
            self.counters.estop_ignored_commands += 1;
            self.last_command_ns = Some(now_ns);
            return Ok(());
        }
        // EStop is never tracked: the process latches the e-stop from it (set_estop) before the
        // command reaches here; should it come first, it holds.
        let hold = matches!(cmd.mode(), Some(JointMode::Hold | JointMode::EStop));
        let p_vo = self.p.velocity_offset;
        if !hold {
            for d in &self.drives {
                if d.cfg
                    .scaling
                    .rad_to_counts(cmd.position[d.cfg.joint.get()])
                    .is_none()
                {
                    self.counters.rejected_commands += 1;
                    return Err(CommandRejected::OutOfRange {
                        node: d.cfg.node,
                        joint: d.cfg.joint.get(),
                    });
                }
            }
        }
        for d in &mut self.drives {
            if hold {
                // Hold where the joint is when Hold starts (targets ignored): latched in the
                // cycle from a TPDO1 that reports Operation Enabled, never from an older one.
                if !self.last_mode_hold || d.command != Target::Hold {
                    d.command = Target::Hold;
                    d.hold_target = None;
                }
            } else if let Some(t) = d.cfg.scaling.rad_to_counts(cmd.position[d.cfg.joint.get()]) {
                let w = d
                    .cfg
                    .scaling
                    .rad_per_s_to_counts_per_s(cmd.velocity[d.cfg.joint.get()])
                    .round();
                // Finite (validated); saturated into the object's i32.
                let v = w.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32;
                d.command = Target::Track(t, if p_vo { v } else { 0 });
            }
        }
        self.last_mode_hold = hold;
        self.last_command_ns = Some(now_ns);
        Ok(())
    }

    /// Hands a received frame to the master. Responses that complete a boot step may queue the
    /// next request in `out` at once.
    pub fn handle_frame(&mut self, frame: &CanFrame, now_ns: u64, out: &mut Outbox) {
        self.counters.frames_rx += 1;
        let id = frame.id();
        let (Some(node), func) = (id.node(), id.function()) else {
            // SYNC and NMT from another master, or node id 0: not ours.
            self.counters.frames_ignored += 1;
            return;
        };
        let i = self.by_node[node.get() as usize];
        if i == NO_DRIVE {
            self.counters.frames_ignored += 1;
            return;
        }
        let p = self.p;
        let c = &mut self.counters;
        let d = &mut self.drives[i as usize];
        let data = frame.data();
        if self.exit != ExitPhase::Running && func == SDO_TX_FUNCTION {
            // The consumer-off transfer of the exit: done either way, no boot step follows.
            if let Some(Err(e)) = d.sdo.handle_response(data, out)
                && matches!(e, crate::sdo::SdoError::Abort { .. })
            {
                c.sdo_aborts += 1;
            }
            return;
        }
        match func {
            HEARTBEAT_FUNCTION => d.on_heartbeat(data, now_ns, &p, c, out),
            SDO_TX_FUNCTION => d.on_sdo(data, now_ns, &p, c, out),
            f if f == TPDO_FUNCTION[0] => d.on_tpdo1(data, now_ns, &p, c, out),
            f if f == TPDO_FUNCTION[1] && p.tpdo2 => d.on_tpdo2(data, c),
            EMCY_FUNCTION => match Emcy::decode(node, data) {
                Some(e) => {
                    c.emcy += 1;
                    d.last_emcy = Some(e);
                }
                None => c.pdo_length_errors += 1,
            },
            _ => c.frames_ignored += 1,
        }
    }

    /// Advances time: boot steps, SDO and heartbeat timeouts, recovery, and (when due) the cycle:
    /// SYNC then one RPDO1 per drive in the cycle.
    pub fn poll(&mut self, now_ns: u64, out: &mut Outbox) {
        let dropped_before = out.dropped();
        let started = *self.started_ns.get_or_insert(now_ns);
        let p = self.p;
        if self.exit == ExitPhase::Done {
            return;
        }
        // The master's heartbeat, from the first poll on (the drives' consumers start on it).
        let hb = *self.next_heartbeat_ns.get_or_insert(now_ns);
        if p.master_heartbeat_ns > 0 && now_ns >= hb {
            out.push(heartbeat_frame(p.master_node, NmtState::Operational));
            let mut n = hb + p.master_heartbeat_ns;
            if n <= now_ns {
                n = now_ns + p.master_heartbeat_ns;
            }
            self.next_heartbeat_ns = Some(n);
        }
        let exiting = self.exit != ExitPhase::Running;
        for d in &mut self.drives {
            if exiting {
                // No boot steps any more; SDO timeouts still end the consumer-off transfers.
                if d.sdo.poll(now_ns, out).is_some() {
                    self.counters.sdo_timeouts += 1;
                }
            } else {
                d.housekeeping(now_ns, &p, &mut self.counters, out);
            }
        }
        if exiting {
            self.poll_exit(now_ns, out);
            if self.exit == ExitPhase::Done {
                self.counters.outbox_dropped += out.dropped() - dropped_before;
                return;
            }
        }
        let next = *self.next_sync_ns.get_or_insert(now_ns);
        if now_ns >= next {
            self.cycle(now_ns, started, out);
            let mut n = next + p.period_ns;
            if n <= now_ns {
                // Late by a whole period: re-base instead of bursting SYNCs.
                self.counters.overruns += 1;
                n = now_ns + p.period_ns;
            }
            self.next_sync_ns = Some(n);
        }
        self.counters.outbox_dropped += out.dropped() - dropped_before;
    }

    /// The exit sequence's phase changes (the PDOs go out with the cycle; the SDO and NMT
    /// frames here).
    fn poll_exit(&mut self, now_ns: u64, out: &mut Outbox) {
        let p = self.p;
        let timed_out = now_ns.saturating_sub(self.exit_phase_started_ns) >= p.exit_phase_ns;
        let all = self.drives.iter().all(|d| !d.in_cycle() || d.confirmed);
        match self.exit {
            ExitPhase::QuickStop if timed_out || all => {
                self.enter_exit_phase(ExitPhase::Disable, now_ns);
            }
            ExitPhase::Disable if timed_out || all => {
                self.enter_exit_phase(ExitPhase::Consumer, now_ns);
                for d in &mut self.drives {
                    d.sdo.cancel();
                    if d.consumer_set {
                        let o = crate::cia301::OD_HEARTBEAT_CONSUMER_1;
                        if d.sdo.download(o, 0, 4, now_ns, out).is_err() {
                            d.consumer_set = false;
                        }
                    }
                }
            }
            ExitPhase::Consumer => {
                let pending = self
                    .drives
                    .iter()
                    .any(|d| d.consumer_set && d.sdo.is_busy());
                if timed_out || !pending {
                    for d in &mut self.drives {
                        d.sdo.cancel();
                        out.push(nmt_frame(NmtCommand::EnterPreOperational, Some(d.cfg.node)));
                    }
                    self.exit = ExitPhase::Done;
                    self.exit_phase_started_ns = now_ns;
                }
            }
            _ => {}
        }
    }

    fn cycle(&mut self, now_ns: u64, started_ns: u64, out: &mut Outbox) {
        self.counters.cycles += 1;
        let since = self.last_command_ns.unwrap_or(started_ns);
        out.push(sync_frame());
        let p = self.p;
        let stop = match (self.exit, self.estop) {
            (ExitPhase::QuickStop, _) => StopMode::QuickStop,
            (ExitPhase::Running, true) => StopMode::EStop,
            (ExitPhase::Running, false) => StopMode::No,
            _ => StopMode::Disable,
        };
        // The bus reports the most severe watchdog state applied to a running drive.
        let mut wd = Watchdog::Fresh;
        for d in &mut self.drives {
            // A freshly enabled drive gets the full watchdog time before a quick stop.
            let dwd = p.watchdog(now_ns, since.max(d.enabled_at_ns));
            if d.phase == DrivePhase::Running {
                wd = wd.max(dwd);
            }
            d.cycle(now_ns, dwd, stop, &p, &mut self.counters, out);
        }
        if wd != self.watchdog {
            match wd {
                Watchdog::Hold => self.counters.watchdog_holds += 1,
                Watchdog::QuickStop => self.counters.watchdog_quick_stops += 1,
                Watchdog::Fresh => {}
            }
            self.watchdog = wd;
        }
    }

    /// Writes position, velocity, torque and drive_status flags of this bus's joints into
    /// `state`; other joints are left alone (each bus fills its own).
    pub fn write_joint_state(&self, state: &mut JointState) {
        for d in &self.drives {
            let j = d.cfg.joint.get();
            let s = &d.cfg.scaling;
            state.position[j] = s.counts_to_rad(d.position);
            state.velocity[j] = s.counts_per_s_to_rad_per_s(d.velocity);
            state.torque[j] = if self.p.tpdo2 {
                s.permille_to_nm(d.torque)
            } else {
                0.0
            };
            state.status[j] = d.flags();
        }
    }
}

/// Why a [`BusMaster`] could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MasterError {
    /// Over the bus-load limit.
    #[error(transparent)]
    Load(#[from] BusLoadError),
    /// A cycle the interpolation period 0x60C2 cannot express.
    #[error(
        "can.bus[{bus}]: a cycle of {period_us} us cannot be written to 0x60C2 (u8 value * 10^index s)"
    )]
    Period {
        /// Bus index.
        bus: usize,
        /// The period.
        period_us: u32,
    },
}

/// Why a JointCommand was refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum CommandRejected {
    /// It failed `validate()`.
    #[error("invalid JointCommand: {0}")]
    Invalid(ipc_types::ValidationError),
    /// A target does not fit the drive's i32 counts.
    #[error("JointCommand joint {joint} ({node}): target outside the drive's position range")]
    OutOfRange {
        /// The drive.
        node: NodeId,
        /// The joint.
        joint: usize,
    },
}

impl Drive {
    fn new(cfg: DriveConfig, plan: BootPlan, sdo_timeout_ms: u32) -> Self {
        Self {
            cfg,
            plan,
            sdo: SdoClient::new(cfg.node, sdo_timeout_ms),
            phase: DrivePhase::Booting,
            step: 0,
            step_started: false,
            step_deadline_ns: 0,
            attempt: 0,
            hb_active: false,
            hb_last_ns: 0,
            nmt: None,
            have_tpdo1: false,
            tpdo1_this_cycle: false,
            missed_cycles: 0,
            statusword: 0,
            state: None,
            position: 0,
            prev_position: None,
            velocity: 0.0,
            torque: 0,
            target: 0,
            velocity_offset: 0,
            controlword: 0,
            command: Target::None,
            enabled_tpdo: false,
            hold_target: None,
            enabled_at_ns: 0,
            reset_edge: ResetEdge::Idle,
            reset_requested: false,
            fault_persists: false,
            consumer_set: false,
            confirmed: false,
            frozen: false,
            reset_after_boot: false,
            last_emcy: None,
            problem: None,
        }
    }

    fn step(&self) -> Option<BootStep> {
        if self.phase == DrivePhase::Booting {
            self.plan.steps().get(self.step).copied()
        } else {
            None
        }
    }

    fn restart_boot(&mut self) {
        self.phase = DrivePhase::Booting;
        self.step = 0;
        self.step_started = false;
        self.sdo.cancel();
        self.hb_active = false;
        self.have_tpdo1 = false;
        self.prev_position = None;
        self.command = Target::None;
        self.enabled_tpdo = false;
        self.hold_target = None;
        self.consumer_set = false;
        self.reset_edge = ResetEdge::Idle;
    }

    fn fail(&mut self, error: BootError, p: &Params, c: &mut BusCounters) {
        c.boot_failures += 1;
        self.attempt += 1;
        if self.attempt < p.boot_retries {
            self.problem = Some(DriveProblem::BootRetry {
                attempt: self.attempt,
                error,
            });
            self.restart_boot();
        } else {
            self.problem = Some(DriveProblem::BootFailed {
                attempts: self.attempt,
                error,
            });
            self.phase = DrivePhase::Failed;
            self.sdo.cancel();
            self.hb_active = false;
        }
    }

    fn next_step(&mut self) {
        self.step += 1;
        self.step_started = false;
    }

    /// Runs boot steps that need no answer until one that waits.
    fn advance(&mut self, now: u64, p: &Params, c: &mut BusCounters, out: &mut Outbox) {
        if self.frozen {
            return;
        }
        while let Some(step) = self.step() {
            if self.step_started {
                return;
            }
            self.step_started = true;
            self.step_deadline_ns = now.saturating_add(p.boot_timeout_ns);
            match step {
                BootStep::Nmt(cmd) => {
                    out.push(nmt_frame(cmd, Some(self.cfg.node)));
                    if cmd == NmtCommand::ResetCommunication {
                        self.hb_active = false;
                        self.nmt = None;
                    }
                    self.next_step();
                }
                BootStep::WaitBootUp | BootStep::WaitTpdo | BootStep::Enable => return,
                BootStep::Write { object, value, len } => {
                    if let Err(e) = self.sdo.download(object, value, len, now, out) {
                        self.fail(BootError::Sdo(e), p, c);
                    }
                    return;
                }
                BootStep::Expect { object, .. } => {
                    if let Err(e) = self.sdo.upload(object, now, out) {
                        self.fail(BootError::Sdo(e), p, c);
                    }
                    return;
                }
            }
        }
    }

    fn housekeeping(&mut self, now: u64, p: &Params, c: &mut BusCounters, out: &mut Outbox) {
        if let Some(e) = self.sdo.poll(now, out) {
            c.sdo_timeouts += 1;
            self.fail(BootError::Sdo(e), p, c);
        }
        match self.step() {
            Some(BootStep::WaitBootUp | BootStep::WaitTpdo | BootStep::Enable)
                if self.step_started && now >= self.step_deadline_ns =>
            {
                let err = match self.step() {
                    Some(BootStep::WaitBootUp) => BootError::NoBootUp {
                        node: self.cfg.node,
                        timeout_ms: p.boot_timeout_ns / 1_000_000,
                    },
                    Some(BootStep::WaitTpdo) => BootError::NoTpdo {
                        node: self.cfg.node,
                        timeout_ms: p.boot_timeout_ns / 1_000_000,
                    },
                    _ => BootError::NotEnabled {
                        node: self.cfg.node,
                        state: self.state,
                        timeout_ms: p.boot_timeout_ns / 1_000_000,
                    },
                };
                self.fail(err, p, c);
            }
            _ => {}
        }
        if self.hb_active && now.saturating_sub(self.hb_last_ns) > p.heartbeat_timeout_ns {
            c.heartbeat_losses += 1;
            self.hb_active = false;
            let node = self.cfg.node;
            let timeout_ms = p.heartbeat_timeout_ns / 1_000_000;
            if self.phase == DrivePhase::Booting {
                self.fail(BootError::HeartbeatLost { node, timeout_ms }, p, c);
            } else {
                self.phase = DrivePhase::Lost;
                self.problem = Some(DriveProblem::HeartbeatLost { node, timeout_ms });
            }
        }
        if matches!(self.phase, DrivePhase::Lost | DrivePhase::Failed) && self.reset_requested {
            // A new boot; a fault found at its end is reset as part of the same request.
            self.reset_requested = false;
            self.reset_after_boot = true;
            self.attempt = 0;
            self.restart_boot();
        }
        self.advance(now, p, c, out);
    }

    fn on_heartbeat(
        &mut self,
        data: &[u8],
        now: u64,
        p: &Params,
        c: &mut BusCounters,
        out: &mut Outbox,
    ) {
        let Some(st) = data.first().and_then(|b| NmtState::from_raw(*b)) else {
            c.pdo_length_errors += 1;
            return;
        };
        self.nmt = Some(st);
        self.hb_last_ns = now;
        let node = self.cfg.node;
        match (self.phase, st) {
            (DrivePhase::Booting, NmtState::BootUp)
                if self.step() == Some(BootStep::WaitBootUp) && self.step_started =>
            {
                self.next_step();
                self.advance(now, p, c, out);
            }
            (DrivePhase::Running, NmtState::BootUp) => {
                self.phase = DrivePhase::Lost;
                self.hb_active = false;
                self.problem = Some(DriveProblem::NodeReset { node });
            }
            (DrivePhase::Running, NmtState::Stopped | NmtState::PreOperational) => {
                self.phase = DrivePhase::Lost;
                self.hb_active = false;
                self.problem = Some(DriveProblem::LeftOperational { node, state: st });
            }
            // A lost drive that shows life again waits for the operator's reset
            // (request_fault_reset), like a faulted one.
            _ => {}
        }
    }

    fn on_sdo(&mut self, data: &[u8], now: u64, p: &Params, c: &mut BusCounters, out: &mut Outbox) {
        let Some(result) = self.sdo.handle_response(data, out) else {
            c.frames_ignored += 1;
            return;
        };
        let step = self.step();
        match (result, step) {
            (Ok(SdoDone::Downloaded(o)), Some(BootStep::Write { object, .. })) if o == object => {
                if object == crate::cia301::OD_HEARTBEAT_TIME {
                    self.hb_active = true;
                    self.hb_last_ns = now;
                }
                if object == crate::cia301::OD_HEARTBEAT_CONSUMER_1 {
                    self.consumer_set = true;
                }
                self.next_step();
            }
            (
                Ok(SdoDone::Uploaded(o, v, _)),
                Some(BootStep::Expect {
                    object,
                    value,
                    mask,
                }),
            ) if o == object => {
                if v & mask == value & mask {
                    self.next_step();
                } else {
                    self.fail(
                        BootError::Readback {
                            node: self.cfg.node,
                            object,
                            expected: value & mask,
                            got: v & mask,
                        },
                        p,
                        c,
                    );
                    return;
                }
            }
            (Ok(_), _) => {
                // A response for a transfer no step is waiting for any more.
                c.frames_ignored += 1;
                return;
            }
            (Err(e), _) => {
                if matches!(e, crate::sdo::SdoError::Abort { .. }) {
                    c.sdo_aborts += 1;
                }
                self.fail(BootError::Sdo(e), p, c);
                return;
            }
        }
        self.advance(now, p, c, out);
    }

    fn on_tpdo1(
        &mut self,
        data: &[u8],
        now: u64,
        p: &Params,
        c: &mut BusCounters,
        out: &mut Outbox,
    ) {
        if data.len() < crate::busload::TPDO1_BYTES {
            c.pdo_length_errors += 1;
            return;
        }
        let sw = u16::from_le_bytes([data[0], data[1]]);
        let pos = i32::from_le_bytes([data[2], data[3], data[4], data[5]]);
        let state = DriveState::from_statusword(sw);
        if state.is_some_and(DriveState::is_fault) && !self.state.is_some_and(DriveState::is_fault)
        {
            c.faults += 1;
        }
        if !p.tpdo2 {
            if let Some(prev) = self.prev_position {
                self.velocity = f64::from(pos.wrapping_sub(prev)) * 1e9 / p.period_ns as f64;
            }
            self.prev_position = Some(pos);
        }
        self.statusword = sw;
        self.state = state;
        self.position = pos;
        // Only a TPDO1 that reports Operation Enabled may give the hold target.
        self.enabled_tpdo = state == Some(DriveState::OperationEnabled);
        if !self.enabled_tpdo {
            self.hold_target = None;
        }
        self.have_tpdo1 = true;
        self.tpdo1_this_cycle = true;
        if self.step() == Some(BootStep::WaitTpdo) && self.step_started {
            self.target = pos;
            self.next_step();
            self.advance(now, p, c, out);
        }
    }

    fn on_tpdo2(&mut self, data: &[u8], c: &mut BusCounters) {
        if data.len() < crate::busload::TPDO2_BYTES {
            c.pdo_length_errors += 1;
            return;
        }
        self.velocity = f64::from(i32::from_le_bytes([data[0], data[1], data[2], data[3]]));
        self.torque = i16::from_le_bytes([data[4], data[5]]);
    }

    /// Whether this drive's RPDO1 is in the cycle: after its first TPDO1 in this boot (so the
    /// first target is its actual position), and while running or lost.
    fn in_cycle(&self) -> bool {
        match self.phase {
            DrivePhase::Booting => self.step() == Some(BootStep::Enable),
            DrivePhase::Running | DrivePhase::Lost => self.have_tpdo1,
            DrivePhase::Failed => false,
        }
    }

    /// Whether the drive is stopped: not enabled, and (in Quick Stop Active) slower than
    /// [`STOPPED_RAD_S`].
    fn stopped(&self) -> bool {
        match self.state {
            Some(DriveState::OperationEnabled) | None => false,
            Some(DriveState::QuickStopActive) => {
                self.cfg
                    .scaling
                    .counts_per_s_to_rad_per_s(self.velocity)
                    .abs()
                    < STOPPED_RAD_S
            }
            Some(_) => true,
        }
    }

    fn disabled(&self) -> bool {
        matches!(
            self.state,
            Some(
                DriveState::SwitchOnDisabled
                    | DriveState::NotReadyToSwitchOn
                    | DriveState::Fault
                    | DriveState::FaultReactionActive
            )
        )
    }

    /// The controlword for a drive in Fault: disable voltage, and the fault-reset edge (low,
    /// then bit 7 high for [`FAULT_RESET_HOLD_CYCLES`]) only when the operator asked for it.
    fn fault_controlword(&mut self, c: &mut BusCounters) -> u16 {
        match self.reset_edge {
            ResetEdge::Idle if self.reset_requested => {
                self.reset_requested = false;
                self.reset_edge = ResetEdge::Low;
                controlword::DISABLE_VOLTAGE
            }
            ResetEdge::Idle => controlword::DISABLE_VOLTAGE,
            ResetEdge::Low => {
                c.fault_resets += 1;
                self.reset_edge = ResetEdge::High(0);
                controlword::FAULT_RESET
            }
            ResetEdge::High(n) if n + 1 >= FAULT_RESET_HOLD_CYCLES => {
                // Still in Fault after the edge: the cause is not gone.
                self.reset_edge = ResetEdge::Idle;
                self.fault_persists = true;
                controlword::DISABLE_VOLTAGE
            }
            ResetEdge::High(n) => {
                self.reset_edge = ResetEdge::High(n + 1);
                controlword::FAULT_RESET
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn cycle(
        &mut self,
        now: u64,
        wd: Watchdog,
        stop: StopMode,
        p: &Params,
        c: &mut BusCounters,
        out: &mut Outbox,
    ) {
        if self.phase == DrivePhase::Running {
            if self.tpdo1_this_cycle {
                self.missed_cycles = 0;
            } else {
                self.missed_cycles = self.missed_cycles.saturating_add(1);
                c.tpdo_missed += 1;
            }
        }
        self.tpdo1_this_cycle = false;
        if !self.in_cycle() {
            return;
        }
        let state = self.state;
        let faulted = state.is_some_and(DriveState::is_fault);
        // The boot ends in Operation Enabled; in Fault (left for the operator's reset); or
        // disabled, under a latched e-stop or the exit.
        if self.phase == DrivePhase::Booting
            && (state == Some(DriveState::OperationEnabled) || faulted || stop != StopMode::No)
        {
            self.phase = DrivePhase::Running;
            self.step = self.plan.steps().len();
            self.enabled_at_ns = now;
            self.problem = None;
            self.attempt = 0;
            self.missed_cycles = 0;
            if faulted && self.reset_after_boot {
                self.reset_requested = true;
            }
            self.reset_after_boot = false;
        }
        let booting = self.phase == DrivePhase::Booting;
        // A lost drive is quick-stopped; so is every drive the watchdog finds without commands.
        let watchdog_stop = match self.phase {
            DrivePhase::Lost => true,
            DrivePhase::Running => wd == Watchdog::QuickStop,
            _ => false,
        };
        let cw = if faulted {
            if !booting {
                self.problem = Some(DriveProblem::Fault {
                    node: self.cfg.node,
                    emcy: self.last_emcy,
                    persists: self.fault_persists,
                });
            }
            self.confirmed = true;
            self.fault_controlword(c)
        } else {
            self.reset_edge = ResetEdge::Idle;
            self.reset_requested = false;
            self.fault_persists = false;
            if matches!(self.problem, Some(DriveProblem::Fault { .. })) {
                self.problem = None;
            }
            match stop {
                StopMode::QuickStop => {
                    self.confirmed = self.stopped();
                    controlword::QUICK_STOP
                }
                StopMode::Disable => {
                    self.confirmed = self.disabled();
                    controlword::DISABLE_VOLTAGE
                }
                StopMode::EStop if !self.confirmed => {
                    // Quick stop until stopped, then disable voltage for as long as latched.
                    self.confirmed = self.stopped();
                    controlword::QUICK_STOP
                }
                StopMode::EStop => controlword::DISABLE_VOLTAGE,
                StopMode::No if watchdog_stop => controlword::QUICK_STOP,
                StopMode::No => state
                    .and_then(controlword_towards_enabled)
                    .unwrap_or(controlword::DISABLE_VOLTAGE),
            }
        };
        // Targets: the actual position until the drive is enabled, booted and free to move
        // (enabling never jumps); then the command while it is fresh, or the hold target
        // latched from a TPDO1 that reported Operation Enabled.
        let free = state == Some(DriveState::OperationEnabled)
            && !booting
            && !watchdog_stop
            && stop == StopMode::No;
        // The velocity offset is the command's only while its target is followed.
        self.velocity_offset = 0;
        if !free {
            self.target = self.position;
        } else {
            match self.command {
                Target::Track(t, v) if wd == Watchdog::Fresh => {
                    self.target = t;
                    self.velocity_offset = v;
                }
                Target::Track(..) => {}
                Target::None | Target::Hold => {
                    if self.hold_target.is_none() && self.enabled_tpdo {
                        self.hold_target = Some(self.position);
                    }
                    self.target = self.hold_target.unwrap_or(self.position);
                }
            }
        }
        self.controlword = cw;
        let t = self.target.to_le_bytes();
        let w = cw.to_le_bytes();
        out.push(CanFrame::from_array(
            CobId::for_node(RPDO_FUNCTION[0], self.cfg.node),
            [w[0], w[1], t[0], t[1], t[2], t[3]],
        ));
        if p.velocity_offset {
            out.push(CanFrame::from_array(
                CobId::for_node(RPDO_FUNCTION[1], self.cfg.node),
                self.velocity_offset.to_le_bytes(),
            ));
        }
    }

    fn flags(&self) -> u32 {
        let mut f = 0;
        let s = self.state;
        match self.phase {
            DrivePhase::Running => {
                if s == Some(DriveState::OperationEnabled) {
                    f |= drive_status::ENABLED;
                }
                if self.missed_cycles >= STALE_AFTER_CYCLES {
                    f |= drive_status::STALE;
                }
            }
            DrivePhase::Booting => f |= drive_status::STALE,
            DrivePhase::Lost | DrivePhase::Failed => f |= drive_status::FAULT | drive_status::STALE,
        }
        if s.is_some_and(DriveState::is_fault) {
            f |= drive_status::FAULT;
        }
        if s == Some(DriveState::QuickStopActive) {
            f |= drive_status::QUICK_STOP;
        }
        if self.statusword & STATUS_WARNING != 0 {
            f |= drive_status::WARNING;
        }
        if self.statusword & STATUS_INTERNAL_LIMIT != 0 {
            f |= drive_status::AT_LIMIT;
        }
        f
    }

    fn status(&self) -> DriveStatus {
        DriveStatus {
            config: self.cfg,
            phase: self.phase,
            state: self.state,
            statusword: self.statusword,
            nmt: self.nmt,
            position_counts: self.position,
            velocity_counts_s: self.velocity,
            torque_permille: self.torque,
            target_counts: self.target,
            velocity_offset_counts_s: self.velocity_offset,
            controlword: self.controlword,
            last_emcy: self.last_emcy,
            problem: self.problem,
            flags: self.flags(),
        }
    }
}
