//! The safety channel: e-stop, clear and fault reset, and the latch every consumer keeps.

use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

use super::{Header, Message, read_name, text, write_name};
use crate::raw_enum;
use crate::validate::{ValidationError, check_enum, check_text};

raw_enum! {
    /// What a [`SafetyCommand`] asks for. Raw value in [`SafetyCommand::action`].
    ///
    /// Only [`SafetyAction::Clear`] and [`SafetyAction::ResetFaults`] are ever read from a message
    /// as such: anything else on the safety channel (an unknown value, a bad header, a message that
    /// fails validation) is an e-stop (see [`SafetyCommand::action`]).
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
    pub enum SafetyAction: u32 {
        /// Emergency stop: drives quick stop then disable, fans zero then disarm, the controller
        /// latches it. Latched until [`SafetyAction::Clear`].
        EStop = 1 => "estop",
        /// Clear a latched e-stop. Nothing moves until an operator's Stand after it.
        Clear = 2 => "clear",
        /// Ask the drives to leave Fault (CiA 402 fault reset) where the cause is gone. Refused
        /// while an e-stop is latched.
        ResetFaults = 3 => "reset-faults",
    }
}

/// An e-stop, its clear, or a fault-reset request. Channel `husky/cmd/safety`, the one channel
/// with more than one publisher ([`MAX_SAFETY_PUBLISHERS`](crate::MAX_SAFETY_PUBLISHERS)):
/// any process or operator may stop the robot.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("husky.SafetyCommand.v1")]
pub struct SafetyCommand {
    /// Header; source of the sender.
    pub header: Header,
    /// Raw [`SafetyAction`].
    pub action: u32,
    /// Padding, always 0.
    pub reserved: u32,
    /// NUL-padded name of who sent it (`husky estop`, a node name, a user), for the logs.
    #[serde(with = "text")]
    pub origin: [u8; 24],
}

impl SafetyCommand {
    /// A command of `action` from `origin` (truncated to 24 bytes).
    pub fn new(action: SafetyAction, origin: &str) -> Self {
        let mut c = Self::zeroed();
        c.action = action as u32;
        write_name(&mut c.origin, origin);
        c
    }
    /// What a receiver must do with this message: the action it names if the message is
    /// valid and names [`SafetyAction::Clear`] or [`SafetyAction::ResetFaults`]; otherwise
    /// (unknown action, bad header, anything malformed) [`SafetyAction::EStop`]. A safety
    /// message is never ignored.
    pub fn action(&self) -> SafetyAction {
        if self.validate().is_err() {
            return SafetyAction::EStop;
        }
        match SafetyAction::from_raw(self.action) {
            Some(a @ (SafetyAction::Clear | SafetyAction::ResetFaults)) => a,
            _ => SafetyAction::EStop,
        }
    }
    /// The sender's name.
    pub fn origin(&self) -> &str {
        read_name(&self.origin)
    }
}

impl Message for SafetyCommand {
    message_header! {
        service: "husky/cmd/safety",
        name: "safety_command",
    }
    /// Strict: a message that fails this is still an e-stop to its receivers
    /// ([`SafetyCommand::action`]); the check says what was wrong with it.
    fn validate(&self) -> Result<(), ValidationError> {
        self.header.validate()?;
        check_enum(
            "safety_command.action",
            self.action,
            SafetyAction::from_raw(self.action).is_some(),
        )?;
        check_text("safety_command.origin", &self.origin)
    }
    fn zeroed() -> Self {
        Self {
            header: Header::default(),
            action: SafetyAction::EStop as u32,
            reserved: 0,
            origin: [0; 24],
        }
    }
}

/// The e-stop latch every consumer of the safety channel keeps (controller, CAN driver, MAVLink
/// bridge, simulated plant): set by any e-stop, cleared only by an explicit clear. Pure and
/// allocation-free, so it runs inside a tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct EStopLatch {
    latched: bool,
    /// Set by a clear that was applied; taken (and reset) by [`EStopLatch::take_cleared`].
    cleared: bool,
    /// A fault reset asked for while not latched; taken by [`EStopLatch::take_reset_request`].
    reset_requested: bool,
    /// Fault resets refused because the e-stop was latched.
    refused_resets: u64,
    /// E-stops received (every message that reads as one).
    estops: u64,
}

impl EStopLatch {
    /// A latch that starts released.
    pub const fn new() -> Self {
        Self {
            latched: false,
            cleared: false,
            reset_requested: false,
            refused_resets: 0,
            estops: 0,
        }
    }
    /// Applies one received message, in order of arrival; returns the action it was read as.
    pub fn apply(&mut self, cmd: &SafetyCommand) -> SafetyAction {
        let a = cmd.action();
        match a {
            SafetyAction::EStop => {
                self.latched = true;
                self.estops += 1;
                // A clear or reset earlier in the same batch does not survive a later e-stop.
                self.cleared = false;
                self.reset_requested = false;
            }
            SafetyAction::Clear => {
                if self.latched {
                    self.latched = false;
                    self.cleared = true;
                }
            }
            SafetyAction::ResetFaults => {
                if self.latched {
                    self.refused_resets += 1;
                } else {
                    self.reset_requested = true;
                }
            }
        }
        a
    }
    /// Latches an e-stop that did not come from a message (a consumer's own decision).
    pub fn engage(&mut self) {
        self.latched = true;
        self.estops += 1;
        self.cleared = false;
        self.reset_requested = false;
    }
    /// True while an e-stop is latched.
    pub fn latched(&self) -> bool {
        self.latched
    }
    /// True once after a clear released the latch.
    pub fn take_cleared(&mut self) -> bool {
        core::mem::take(&mut self.cleared)
    }
    /// True once after a fault reset was asked for (and not refused).
    pub fn take_reset_request(&mut self) -> bool {
        core::mem::take(&mut self.reset_requested)
    }
    /// Fault resets refused while latched.
    pub fn refused_resets(&self) -> u64 {
        self.refused_resets
    }
    /// E-stops received or engaged.
    pub fn estops(&self) -> u64 {
        self.estops
    }
}
