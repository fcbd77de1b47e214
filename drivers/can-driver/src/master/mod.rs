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
//! - Targets at the SYNC: a tracked command's position is brought to the cycle's scheduled
//!   instant along the command's own velocity, `q + qd (t_sync - stamp)`, the age
//!   `t_sync - stamp` (from the command's header stamp, CLOCK_MONOTONIC like the master's clock)
//!   taken within one cycle either way. The controller commands at 2 kHz and the bus cycles at
//!   500 Hz on clocks of their own: a SYNC that falls near a controller tick takes the newest
//!   command in one cycle and the one before in the next, so the targets sent without this step
//!   3 or 5 ticks apart instead of 4, a zigzag of 25 % in the rate of every stance joint
//!   (docs/hil.md, "Targets at the SYNC"). `t_sync` is the cycle's place on the master's grid,
//!   not the poll that sent it: the drives' cycles lock onto the grid (their PLLs average the
//!   SYNCs' jitter out), so a target for the poll's instant, late by the worker's wake-up, put
//!   the joint's rate times that latency into every segment (docs/hil.md, "Wake-up jitter").
//!   After a re-base (a poll late by a whole period) the poll's instant is the grid's. A
//!   command with no stamp (0) is sent as it is; one from ahead of this clock counts as made at
//!   its arrival.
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

mod drive;
mod status;

pub use status::{BUS_STATUS_COUNTERS, BusCounters, DriveProblem, DriveStatus};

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
#[derive(Debug, Clone, Copy, PartialEq)]
enum Target {
    /// No command since enable, or an e-stop cleared them: hold (latched after enable).
    None,
    /// JointMode::Hold: hold (latched after enable, or when Hold starts).
    Hold,
    /// JointMode::Track: the command's position and velocity offset, and what the cycle needs
    /// to bring its position to the SYNC's instant (module docs, "Targets at the SYNC").
    Track {
        /// The commanded position, counts.
        counts: i32,
        /// The velocity offset 0x60B1 sent with it, counts/s (0 when not mapped).
        offset: i32,
        /// The commanded velocity, counts/s.
        rate: f64,
        /// When the command was made (its header stamp), CLOCK_MONOTONIC ns; `None` for a
        /// command with no stamp, which is sent as it is.
        stamp_ns: Option<u64>,
    },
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
        // A stamp of 0 (unset): no instant to bring it from; from ahead of this clock: as of
        // its arrival.
        let stamp_ns = match cmd.header.stamp_ns {
            0 => None,
            s => Some(s.min(now_ns)),
        };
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
                let rate = d
                    .cfg
                    .scaling
                    .rad_per_s_to_counts_per_s(cmd.velocity[d.cfg.joint.get()]);
                // Finite (validated); saturated into the object's i32.
                let v = rate.round().clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32;
                d.command = Target::Track {
                    counts: t,
                    offset: if p_vo { v } else { 0 },
                    rate,
                    stamp_ns,
                };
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
            // The targets stand for the scheduled instant, on which the drives' cycles lock
            // (their PLLs average the SYNCs' jitter out); after a re-base, for now.
            let sync_ns = if now_ns - next < p.period_ns {
                next
            } else {
                now_ns
            };
            self.cycle(now_ns, sync_ns, started, out);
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

    fn cycle(&mut self, now_ns: u64, sync_ns: u64, started_ns: u64, out: &mut Outbox) {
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
            d.cycle(now_ns, sync_ns, dwd, stop, &p, &mut self.counters, out);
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
