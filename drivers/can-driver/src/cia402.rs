//! CiA 402 (IEC 61800-7-201, drive profile) power state machine, objects and units.
//!
//! - Statusword 0x6041, section 6.2.1 Table 30: the state is read through a mask; bit 7 is a
//!   warning, bit 11 "internal limit active".
//! - Controlword 0x6040, section 6.2.1 Table 28 (commands) and Figure 13 (the state machine):
//!   shutdown 0x06, switch on 0x07, enable operation 0x0F, disable voltage 0x00, quick stop 0x02,
//!   fault reset on the rising edge of bit 7.
//! - Modes of operation 0x6060 / display 0x6061 (i8): 8 = cyclic synchronous position (CSP).
//! - Interpolation time period 0x60C2: sub 1 value (u8), sub 2 index (i8): period = value * 10^index s.

use crate::frame::ObjectIndex;

/// Controlword (u16, rw, mappable).
pub const CONTROLWORD: ObjectIndex = ObjectIndex::new(0x6040, 0);
/// Statusword (u16, ro, mappable).
pub const STATUSWORD: ObjectIndex = ObjectIndex::new(0x6041, 0);
/// Abort connection option code (i16, section 6.3): the reaction to a communication error
/// (heartbeat or life guarding event, bus off): 0 none, 1 fault signal, 2 disable voltage,
/// 3 quick stop.
pub const ABORT_CONNECTION_OPTION: ObjectIndex = ObjectIndex::new(0x6007, 0);
/// Quick stop option code (i16).
pub const QUICK_STOP_OPTION: ObjectIndex = ObjectIndex::new(0x605A, 0);
/// Modes of operation (i8).
pub const MODES_OF_OPERATION: ObjectIndex = ObjectIndex::new(0x6060, 0);
/// Modes of operation display (i8, ro).
pub const MODES_OF_OPERATION_DISPLAY: ObjectIndex = ObjectIndex::new(0x6061, 0);
/// Position actual value (i32, counts).
pub const POSITION_ACTUAL: ObjectIndex = ObjectIndex::new(0x6064, 0);
/// Velocity actual value (i32, counts/s).
pub const VELOCITY_ACTUAL: ObjectIndex = ObjectIndex::new(0x606C, 0);
/// Target torque (i16, per mille of rated torque).
pub const TARGET_TORQUE: ObjectIndex = ObjectIndex::new(0x6071, 0);
/// Rated current (u32, mA).
pub const RATED_CURRENT: ObjectIndex = ObjectIndex::new(0x6075, 0);
/// Rated torque (u32, mN m).
pub const RATED_TORQUE: ObjectIndex = ObjectIndex::new(0x6076, 0);
/// Torque actual value (i16, per mille of rated torque).
pub const TORQUE_ACTUAL: ObjectIndex = ObjectIndex::new(0x6077, 0);
/// Current actual value (i16, per mille of rated current).
pub const CURRENT_ACTUAL: ObjectIndex = ObjectIndex::new(0x6078, 0);
/// Target position (i32, counts).
pub const TARGET_POSITION: ObjectIndex = ObjectIndex::new(0x607A, 0);
/// Interpolation time period value (u8).
pub const INTERPOLATION_PERIOD_VALUE: ObjectIndex = ObjectIndex::new(0x60C2, 1);
/// Interpolation time index (i8, power of ten of seconds).
pub const INTERPOLATION_PERIOD_INDEX: ObjectIndex = ObjectIndex::new(0x60C2, 2);
/// Velocity offset (i32, velocity units: counts/s with the factor group at 1): in CSP the
/// velocity feed-forward added to the position loop's output (CiA 402 section 9.3).
pub const VELOCITY_OFFSET: ObjectIndex = ObjectIndex::new(0x60B1, 0);
/// Target velocity (i32, counts/s).
pub const TARGET_VELOCITY: ObjectIndex = ObjectIndex::new(0x60FF, 0);

/// Mode of operation: cyclic synchronous position.
pub const MODE_CSP: i8 = 8;
/// Mode of operation: cyclic synchronous velocity.
pub const MODE_CSV: i8 = 9;
/// Mode of operation: cyclic synchronous torque.
pub const MODE_CST: i8 = 10;

/// Controlword commands (CiA 402 Table 28), bits 0..3 and 7.
pub mod controlword {
    /// Shutdown: transitions 2, 6, 8.
    pub const SHUTDOWN: u16 = 0x0006;
    /// Switch on: transition 3 (and 5 from Operation Enabled).
    pub const SWITCH_ON: u16 = 0x0007;
    /// Enable operation: transitions 4 and 16.
    pub const ENABLE_OPERATION: u16 = 0x000F;
    /// Disable voltage: transitions 7, 9, 10, 12.
    pub const DISABLE_VOLTAGE: u16 = 0x0000;
    /// Quick stop: transitions 7, 10, 11.
    pub const QUICK_STOP: u16 = 0x0002;
    /// Fault reset, bit 7: acts on its rising edge (transition 15).
    pub const FAULT_RESET: u16 = 0x0080;
}

/// Statusword bit 7: warning.
pub const STATUS_WARNING: u16 = 1 << 7;
/// Statusword bit 11: internal limit active.
pub const STATUS_INTERNAL_LIMIT: u16 = 1 << 11;

/// The CiA 402 power states (Figure 13).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DriveState {
    /// Not ready to switch on.
    NotReadyToSwitchOn,
    /// Switch on disabled.
    SwitchOnDisabled,
    /// Ready to switch on.
    ReadyToSwitchOn,
    /// Switched on.
    SwitchedOn,
    /// Operation enabled.
    OperationEnabled,
    /// Quick stop active.
    QuickStopActive,
    /// Fault reaction active.
    FaultReactionActive,
    /// Fault.
    Fault,
}

impl DriveState {
    /// Decodes the statusword (CiA 402 Table 30: mask / value).
    pub fn from_statusword(sw: u16) -> Option<Self> {
        Some(match (sw & 0x4F, sw & 0x6F) {
            (0x00, _) => Self::NotReadyToSwitchOn,
            (0x40, _) => Self::SwitchOnDisabled,
            (0x0F, _) => Self::FaultReactionActive,
            (0x08, _) => Self::Fault,
            (_, 0x21) => Self::ReadyToSwitchOn,
            (_, 0x23) => Self::SwitchedOn,
            (_, 0x27) => Self::OperationEnabled,
            (_, 0x07) => Self::QuickStopActive,
            _ => return None,
        })
    }
    /// The statusword bits 0..6 of this state, as a drive reports it (Table 30), with bit 4
    /// "voltage enabled" set where the power stage is on and bit 5 "quick stop" high unless a
    /// quick stop is in progress.
    pub const fn statusword_bits(self) -> u16 {
        match self {
            Self::NotReadyToSwitchOn => 0x0000,
            Self::SwitchOnDisabled => 0x0040,
            Self::ReadyToSwitchOn => 0x0031,
            Self::SwitchedOn => 0x0033,
            Self::OperationEnabled => 0x0037,
            Self::QuickStopActive => 0x0017,
            Self::FaultReactionActive => 0x001F,
            Self::Fault => 0x0008,
        }
    }
    /// Name as in the standard.
    pub const fn name(self) -> &'static str {
        match self {
            Self::NotReadyToSwitchOn => "Not Ready to Switch On",
            Self::SwitchOnDisabled => "Switch On Disabled",
            Self::ReadyToSwitchOn => "Ready to Switch On",
            Self::SwitchedOn => "Switched On",
            Self::OperationEnabled => "Operation Enabled",
            Self::QuickStopActive => "Quick Stop Active",
            Self::FaultReactionActive => "Fault Reaction Active",
            Self::Fault => "Fault",
        }
    }
    /// Fault or Fault Reaction Active.
    pub const fn is_fault(self) -> bool {
        matches!(self, Self::Fault | Self::FaultReactionActive)
    }
}

/// The controlword that moves a drive in `state` one transition towards Operation Enabled
/// (Figure 13: 2, 3, 4; from Quick Stop Active transition 16). `None` in Fault (a fault reset
/// is a two-cycle edge, see [`controlword::FAULT_RESET`]) and in the automatic states.
pub const fn controlword_towards_enabled(state: DriveState) -> Option<u16> {
    match state {
        DriveState::SwitchOnDisabled => Some(controlword::SHUTDOWN),
        DriveState::ReadyToSwitchOn => Some(controlword::SWITCH_ON),
        DriveState::SwitchedOn | DriveState::OperationEnabled | DriveState::QuickStopActive => {
            Some(controlword::ENABLE_OPERATION)
        }
        DriveState::NotReadyToSwitchOn | DriveState::FaultReactionActive | DriveState::Fault => {
            None
        }
    }
}

/// The interpolation period 0x60C2 (value, index) for a cycle of `period_us`: the largest
/// exactly in a u8 value, preferring ms (ELMO's documented unit), then finer, then coarser units.
pub fn interpolation_period(period_us: u32) -> Option<(u8, i8)> {
    for (unit_us, index) in [
        (1000u32, -3i8),
        (100, -4),
        (10, -5),
        (1, -6),
        (10_000, -2),
        (100_000, -1),
    ] {
        if period_us.is_multiple_of(unit_us) {
            let v = period_us / unit_us;
            if (1..=255).contains(&v) {
                return Some((v as u8, index));
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_state_reads_back_from_its_own_statusword() {
        for s in [
            DriveState::NotReadyToSwitchOn,
            DriveState::SwitchOnDisabled,
            DriveState::ReadyToSwitchOn,
            DriveState::SwitchedOn,
            DriveState::OperationEnabled,
            DriveState::QuickStopActive,
            DriveState::FaultReactionActive,
            DriveState::Fault,
        ] {
            // Manufacturer bits and bit 9 (remote) must not change the decoded state.
            assert_eq!(
                DriveState::from_statusword(s.statusword_bits() | 0x0200 | 0x8000),
                Some(s)
            );
        }
    }

    #[test]
    fn statusword_table_30_values() {
        // CiA 402 Table 30 with bits outside the mask set at random.
        assert_eq!(
            DriveState::from_statusword(0x0250),
            Some(DriveState::SwitchOnDisabled)
        );
        assert_eq!(
            DriveState::from_statusword(0x1237),
            Some(DriveState::OperationEnabled)
        );
        assert_eq!(DriveState::from_statusword(0x0218), Some(DriveState::Fault));
        assert_eq!(
            DriveState::from_statusword(0x0007),
            Some(DriveState::QuickStopActive)
        );
        assert_eq!(DriveState::from_statusword(0x0001), None);
    }

    #[test]
    fn interpolation_period_for_common_cycles() {
        assert_eq!(interpolation_period(2000), Some((2, -3)));
        assert_eq!(interpolation_period(1000), Some((1, -3)));
        assert_eq!(interpolation_period(250), Some((25, -5)));
        assert_eq!(interpolation_period(400_000), Some((40, -2)));
        assert_eq!(interpolation_period(1001), None);
        assert_eq!(interpolation_period(0), None);
    }
}
