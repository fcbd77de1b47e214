//! What a bus master reports: its drives' problems, its counters and a snapshot per drive.

use core::fmt;

use super::DrivePhase;
use crate::boot::BootError;
use crate::bus_config::DriveConfig;
use crate::cia301::{Emcy, NmtState};
use crate::cia402::DriveState;
use crate::frame::NodeId;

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
