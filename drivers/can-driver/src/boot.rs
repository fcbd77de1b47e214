//! The boot sequence of one drive, as data: the master walks it step by step.
//!
//! 1. NMT reset communication (CiA 301 section 7.2.8.3.1.5), wait for the boot-up message
//!    (section 7.2.8.3.2.3).
//! 2. Heartbeat producer time 0x1017 (section 7.4.8.11); heartbeat consumer 0x1016:01 on the
//!    master's heartbeat (section 7.4.8.10) and the abort connection option 0x6007 = 1 (CiA 402
//!    section 6.3: fault signal), so the drive faults on its own when the master falls silent.
//! 3. PDO configuration (section 7.2.2.4 and 7.4.8.5-7.4.8.10), for each used PDO: COB-ID with
//!    bit 31 set (invalid), transmission type 1 (synchronous, every SYNC), mapping count 0, the
//!    mapping entries, the mapping count, then the COB-ID with bit 31 clear. The PDOs this master
//!    does not use are written invalid (ELMO's defaults map RPDO2/TPDO2 to its binary interpreter,
//!    docs/drivers.md): RPDO1 = controlword + target position; RPDO2 = velocity offset 0x60B1
//!    when the bus budget allows (and `can.velocity_offset`); TPDO1 = statusword + position
//!    actual; TPDO2 = velocity actual + torque actual when the bus budget allows.
//! 4. Modes of operation 0x6060 = 8 (CSP), read back from 0x6061 (CiA 402 section 6.3).
//! 5. Interpolation time period 0x60C2 = the SYNC period (CiA 402 section 9.3.2).
//! 6. NMT start, wait for the first TPDO1, then the CiA 402 walk to Operation Enabled.

use crate::cia301::{
    NmtCommand, OD_HEARTBEAT_CONSUMER_1, OD_HEARTBEAT_TIME, PDO_COB_INVALID,
    PDO_TRANSMISSION_SYNC_EVERY, RPDO_COMM_BASE, RPDO_FUNCTION, RPDO_MAP_BASE, TPDO_COMM_BASE,
    TPDO_FUNCTION, TPDO_MAP_BASE, heartbeat_consumer_entry,
};
use crate::cia402::{
    ABORT_CONNECTION_OPTION, CONTROLWORD, INTERPOLATION_PERIOD_INDEX, INTERPOLATION_PERIOD_VALUE,
    MODE_CSP, MODES_OF_OPERATION, MODES_OF_OPERATION_DISPLAY, POSITION_ACTUAL, STATUSWORD,
    TARGET_POSITION, TORQUE_ACTUAL, VELOCITY_ACTUAL, VELOCITY_OFFSET, interpolation_period,
};
use crate::frame::{CobId, NodeId, ObjectIndex};
use crate::sdo::SdoError;
use core::fmt;

/// One step of the boot sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BootStep {
    /// Send an NMT command to the drive.
    Nmt(NmtCommand),
    /// Wait for the boot-up message.
    WaitBootUp,
    /// SDO expedited download of the low `len` bytes of `value`.
    Write {
        /// The object.
        object: ObjectIndex,
        /// The value.
        value: u32,
        /// Bytes, 1..=4.
        len: u8,
    },
    /// SDO upload; `value & mask` must come back.
    Expect {
        /// The object.
        object: ObjectIndex,
        /// The expected value.
        value: u32,
        /// Bits compared.
        mask: u32,
    },
    /// Wait for the first TPDO1 (statusword and actual position).
    WaitTpdo,
    /// Walk the CiA 402 state machine to Operation Enabled through RPDO1.
    Enable,
}

/// Why one boot attempt failed; names the node and, for SDO, the object and abort code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum BootError {
    /// An SDO transfer failed.
    #[error(transparent)]
    Sdo(#[from] SdoError),
    /// No boot-up message after reset communication.
    #[error("{node}: no boot-up message within {timeout_ms} ms of NMT reset communication")]
    NoBootUp {
        /// The drive.
        node: NodeId,
        /// The wait, ms.
        timeout_ms: u64,
    },
    /// No TPDO1 after NMT start.
    #[error("{node}: no TPDO1 within {timeout_ms} ms of NMT start")]
    NoTpdo {
        /// The drive.
        node: NodeId,
        /// The wait, ms.
        timeout_ms: u64,
    },
    /// The CiA 402 walk did not reach Operation Enabled.
    #[error("{node}: not in Operation Enabled within {timeout_ms} ms (last state {})", state_name(*.state))]
    NotEnabled {
        /// The drive.
        node: NodeId,
        /// Last state seen.
        state: Option<crate::cia402::DriveState>,
        /// The wait, ms.
        timeout_ms: u64,
    },
    /// A value read back differs from the one written.
    #[error("{node}: {object} reads back 0x{got:X}, expected 0x{expected:X}")]
    Readback {
        /// The drive.
        node: NodeId,
        /// The object.
        object: ObjectIndex,
        /// Expected.
        expected: u32,
        /// Read.
        got: u32,
    },
    /// The heartbeat stopped during boot.
    #[error("{node}: heartbeat lost during boot (none for {timeout_ms} ms)")]
    HeartbeatLost {
        /// The drive.
        node: NodeId,
        /// The consumer time, ms.
        timeout_ms: u64,
    },
}

fn state_name(s: Option<crate::cia402::DriveState>) -> &'static str {
    s.map_or("unknown", crate::cia402::DriveState::name)
}

/// Steps of one boot: at most 6 + 3 * (2 + 4 + 2) + 4 * 1 + 5; sized at start, never grown.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BootPlan {
    steps: Vec<BootStep>,
}

struct Builder(Vec<BootStep>);

impl Builder {
    fn write(&mut self, index: u16, sub: u8, value: u32, len: u8) {
        self.0.push(BootStep::Write {
            object: ObjectIndex::new(index, sub),
            value,
            len,
        });
    }
    /// The CiA 301 bit-31 sequence for one PDO.
    fn pdo(&mut self, comm: u16, map: u16, cob: CobId, entries: &[(ObjectIndex, u8)]) {
        let cob = u32::from(cob.raw());
        self.write(comm, 1, PDO_COB_INVALID | cob, 4);
        self.write(comm, 2, u32::from(PDO_TRANSMISSION_SYNC_EVERY), 1);
        self.write(map, 0, 0, 1);
        for (i, (o, bits)) in entries.iter().enumerate() {
            self.write(map, i as u8 + 1, o.mapping(*bits), 4);
        }
        self.write(map, 0, entries.len() as u32, 1);
        self.write(comm, 1, cob, 4);
    }
    fn disable(&mut self, comm: u16, cob: CobId) {
        self.write(comm, 1, PDO_COB_INVALID | u32::from(cob.raw()), 4);
    }
}

impl BootPlan {
    /// The plan for `node` at a SYNC period of `period_us`; `None` when 0x60C2 cannot express
    /// the period.
    /// `consumer`: the master's node id and the consumer time, ms, written to 0x1016:01 (and
    /// 0x6007 = fault signal); `None` leaves both alone.
    pub fn new(
        node: NodeId,
        period_us: u32,
        heartbeat_ms: u16,
        consumer: Option<(NodeId, u16)>,
        tpdo2: bool,
        velocity_offset: bool,
    ) -> Option<Self> {
        let (ip_value, ip_index) = interpolation_period(period_us)?;
        let mut b = Builder(Vec::with_capacity(48));
        b.0.push(BootStep::Nmt(NmtCommand::ResetCommunication));
        b.0.push(BootStep::WaitBootUp);
        b.write(
            OD_HEARTBEAT_TIME.index,
            OD_HEARTBEAT_TIME.sub,
            u32::from(heartbeat_ms),
            2,
        );
        if let Some((master, time_ms)) = consumer {
            b.write(
                OD_HEARTBEAT_CONSUMER_1.index,
                OD_HEARTBEAT_CONSUMER_1.sub,
                heartbeat_consumer_entry(master, time_ms),
                4,
            );
            b.write(
                ABORT_CONNECTION_OPTION.index,
                ABORT_CONNECTION_OPTION.sub,
                crate::master::ABORT_CONNECTION_FAULT,
                2,
            );
        }
        let rpdo = |k: usize| CobId::for_node(RPDO_FUNCTION[k], node);
        let tpdo = |k: usize| CobId::for_node(TPDO_FUNCTION[k], node);
        b.pdo(
            RPDO_COMM_BASE,
            RPDO_MAP_BASE,
            rpdo(0),
            &[(CONTROLWORD, 16), (TARGET_POSITION, 32)],
        );
        let first_unused_rpdo = if velocity_offset {
            b.pdo(
                RPDO_COMM_BASE + 1,
                RPDO_MAP_BASE + 1,
                rpdo(1),
                &[(VELOCITY_OFFSET, 32)],
            );
            2
        } else {
            1
        };
        for k in first_unused_rpdo..4 {
            b.disable(RPDO_COMM_BASE + k as u16, rpdo(k));
        }
        b.pdo(
            TPDO_COMM_BASE,
            TPDO_MAP_BASE,
            tpdo(0),
            &[(STATUSWORD, 16), (POSITION_ACTUAL, 32)],
        );
        let first_unused = if tpdo2 {
            b.pdo(
                TPDO_COMM_BASE + 1,
                TPDO_MAP_BASE + 1,
                tpdo(1),
                &[(VELOCITY_ACTUAL, 32), (TORQUE_ACTUAL, 16)],
            );
            2
        } else {
            1
        };
        for k in first_unused..4 {
            b.disable(TPDO_COMM_BASE + k as u16, tpdo(k));
        }
        b.write(
            MODES_OF_OPERATION.index,
            MODES_OF_OPERATION.sub,
            MODE_CSP as u8 as u32,
            1,
        );
        b.0.push(BootStep::Expect {
            object: MODES_OF_OPERATION_DISPLAY,
            value: MODE_CSP as u8 as u32,
            mask: 0xFF,
        });
        b.write(
            INTERPOLATION_PERIOD_VALUE.index,
            INTERPOLATION_PERIOD_VALUE.sub,
            u32::from(ip_value),
            1,
        );
        b.write(
            INTERPOLATION_PERIOD_INDEX.index,
            INTERPOLATION_PERIOD_INDEX.sub,
            ip_index as u8 as u32,
            1,
        );
        b.0.push(BootStep::Nmt(NmtCommand::Start));
        b.0.push(BootStep::WaitTpdo);
        b.0.push(BootStep::Enable);
        Some(Self { steps: b.0 })
    }

    /// The steps in order.
    pub fn steps(&self) -> &[BootStep] {
        &self.steps
    }
}

impl fmt::Display for BootStep {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Nmt(c) => write!(f, "NMT {c:?}"),
            Self::WaitBootUp => f.write_str("wait for boot-up"),
            Self::Write { object, value, len } => {
                write!(f, "write {object} = 0x{value:X} ({len} bytes)")
            }
            Self::Expect { object, value, .. } => write!(f, "read {object}, expect 0x{value:X}"),
            Self::WaitTpdo => f.write_str("wait for TPDO1"),
            Self::Enable => f.write_str("walk to Operation Enabled"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plan_follows_the_bit_31_sequence_for_rpdo1() {
        let n = NodeId::new(2).unwrap();
        let p = BootPlan::new(n, 2000, 100, None, true, false).unwrap();
        let w: Vec<_> = p
            .steps()
            .iter()
            .filter_map(|s| match s {
                BootStep::Write { object, value, .. }
                    if object.index == 0x1400 || object.index == 0x1600 =>
                {
                    Some((object.index, object.sub, *value))
                }
                _ => None,
            })
            .collect();
        assert_eq!(
            w,
            [
                (0x1400, 1, 0x8000_0202),
                (0x1400, 2, 1),
                (0x1600, 0, 0),
                (0x1600, 1, 0x6040_0010),
                (0x1600, 2, 0x607A_0020),
                (0x1600, 0, 2),
                (0x1400, 1, 0x0000_0202),
            ]
        );
    }

    #[test]
    fn without_tpdo2_it_is_disabled_and_not_mapped() {
        let n = NodeId::new(2).unwrap();
        let p = BootPlan::new(n, 2000, 100, None, false, false).unwrap();
        assert!(p.steps().contains(&BootStep::Write {
            object: ObjectIndex::new(0x1801, 1),
            value: 0x8000_0282,
            len: 4
        }));
        assert!(
            !p.steps()
                .iter()
                .any(|s| matches!(s, BootStep::Write { object, .. } if object.index == 0x1A01))
        );
    }

    #[test]
    fn velocity_offset_is_rpdo2_mapped_to_0x60b1() {
        let n = NodeId::new(2).unwrap();
        let p = BootPlan::new(n, 2000, 100, None, true, true).unwrap();
        let w: Vec<_> = p
            .steps()
            .iter()
            .filter_map(|s| match s {
                BootStep::Write { object, value, .. }
                    if object.index == 0x1401 || object.index == 0x1601 =>
                {
                    Some((object.index, object.sub, *value))
                }
                _ => None,
            })
            .collect();
        assert_eq!(
            w,
            [
                (0x1401, 1, 0x8000_0302),
                (0x1401, 2, 1),
                (0x1601, 0, 0),
                (0x1601, 1, 0x60B1_0020),
                (0x1601, 0, 1),
                (0x1401, 1, 0x0000_0302),
            ]
        );
    }

    #[test]
    fn unrepresentable_period_gives_no_plan() {
        assert!(BootPlan::new(NodeId::new(1).unwrap(), 1001, 100, None, true, true).is_none());
    }
}
