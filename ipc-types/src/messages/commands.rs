//! What the controller commands (joints, thrust) and what the operator asks of it.

use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

use super::{
    Header, MAX_JOINT_ANGLE, MAX_JOINT_RATE, MAX_JOINT_TORQUE, MAX_OPERATOR_SPEED, MAX_THRUST_N,
    Message,
};
use crate::validate::{ValidationError, check_enum, check_range, check_range_arr};
use crate::{JOINTS, THRUSTERS, raw_enum};

raw_enum! {
    /// What a command consumer does with a [`JointCommand`]. Raw value in [`JointCommand::mode`].
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum JointMode: u32 {
        /// Track position, velocity and feed-forward torque.
        Track = 1,
        /// Hold the joints where they are (targets ignored).
        Hold = 2,
        /// The controller's e-stop is latched: the drives quick stop, then disable, and stay so for
        /// as long as the commands say EStop (targets ignored). A driver that starts under a latched
        /// e-stop (the hot swap) learns it from this, not only from the safety channel, whose
        /// e-stop sample left with the process that sent it.
        EStop = 3,
    }
}

/// Joint targets for the 12 drives. Channel `husky/cmd/joints`.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("husky.JointCommand.v1")]
pub struct JointCommand {
    /// Header; source Software.
    pub header: Header,
    /// Target motor angles, rad.
    pub position: [f64; JOINTS],
    /// Target motor rates, rad/s.
    pub velocity: [f64; JOINTS],
    /// Feed-forward torque, N m.
    pub torque_ff: [f64; JOINTS],
    /// Raw [`JointMode`].
    pub mode: u32,
    /// Padding, always 0.
    pub reserved: u32,
}

impl JointCommand {
    /// The decoded mode, `None` when unknown.
    pub fn mode(&self) -> Option<JointMode> {
        JointMode::from_raw(self.mode)
    }
}

impl Message for JointCommand {
    message_header! {
        service: "husky/cmd/joints",
        name: "joint_command",
    }
    fn validate(&self) -> Result<(), ValidationError> {
        self.header.validate()?;
        check_enum("joint_command.mode", self.mode, self.mode().is_some())?;
        check_range_arr("joint_command.position", &self.position, MAX_JOINT_ANGLE)?;
        check_range_arr("joint_command.velocity", &self.velocity, MAX_JOINT_RATE)?;
        check_range_arr("joint_command.torque_ff", &self.torque_ff, MAX_JOINT_TORQUE)?;
        Ok(())
    }
    fn zeroed() -> Self {
        Self {
            header: Header::default(),
            position: [0.0; JOINTS],
            velocity: [0.0; JOINTS],
            torque_ff: [0.0; JOINTS],
            mode: JointMode::Hold as u32,
            reserved: 0,
        }
    }
}

/// Bit flags of [`ThrustCommand::flags`].
pub mod thrust_flags {
    /// The controller is in EStop: the fans stay at zero and disarmed, and a bridge that has not
    /// seen the e-stop on the safety channel (one started under a latched e-stop, as in a hot
    /// swap) latches it until the flag falls (the controller's clear). With it `armed` is 0 and
    /// every thrust 0.
    pub const ESTOP: u32 = 1 << 0;
    /// Every defined bit.
    pub const ALL: u32 = ESTOP;
}

/// Thrust setpoints of the four EDFs. Channel `husky/cmd/thrust`.
///
/// v2: the v1 padding word is [`ThrustCommand::flags`] ([`thrust_flags`]).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("husky.ThrustCommand.v2")]
pub struct ThrustCommand {
    /// Header; source Software.
    pub header: Header,
    /// Thrust per EDF along body +z, N, in leg order FR, FL, BR, BL.
    pub thrust_n: [f64; THRUSTERS],
    /// 1 when the EDFs should be armed, 0 otherwise.
    pub armed: u32,
    /// [`thrust_flags`].
    pub flags: u32,
}

impl ThrustCommand {
    /// Whether the controller says the e-stop is latched ([`thrust_flags::ESTOP`]).
    pub fn estop(&self) -> bool {
        self.flags & thrust_flags::ESTOP != 0
    }
}

impl Message for ThrustCommand {
    message_header! {
        service: "husky/cmd/thrust",
        name: "thrust_command",
    }
    fn validate(&self) -> Result<(), ValidationError> {
        self.header.validate()?;
        check_enum("thrust_command.armed", self.armed, self.armed <= 1)?;
        check_enum(
            "thrust_command.flags",
            self.flags,
            self.flags & !thrust_flags::ALL == 0
                && !(self.estop() && (self.armed != 0 || self.thrust_n.iter().any(|&t| t != 0.0))),
        )?;
        for (i, t) in self.thrust_n.iter().enumerate() {
            check_range("thrust_command.thrust_n", Some(i), *t, 0.0, MAX_THRUST_N)?;
        }
        Ok(())
    }
    fn zeroed() -> Self {
        Self {
            header: Header::default(),
            thrust_n: [0.0; THRUSTERS],
            armed: 0,
            flags: 0,
        }
    }
}

raw_enum! {
    /// What the operator asks of the controller. Raw value in [`OperatorCommand::mode`].
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum OperatorMode: u32 {
        /// Keep the current mode; only update the velocity.
        Keep = 0,
        /// Stand (stand up from Idle, or stop walking).
        Stand = 1,
        /// Walk at the commanded velocity.
        Walk = 2,
        /// Stop walking, then stand.
        Stop = 3,
    }
}

/// Bit flags of [`OperatorCommand::flags`].
pub mod operator_flags {
    /// The command carries no velocity: the controller keeps its current r (a mode-only
    /// command such as `husky cmd --mode walk`). Without it `velocity` is the new r.
    pub const KEEP_VELOCITY: u32 = 1 << 0;
    /// Every defined bit.
    pub const ALL: u32 = KEEP_VELOCITY;
}

/// The operator's velocity reference and mode request. Channel `husky/cmd/operator`, which
/// takes up to [`MAX_OPERATOR_PUBLISHERS`](crate::MAX_OPERATOR_PUBLISHERS) publishers
/// (`husky run` and a user's `husky cmd` at once).
///
/// v2: the v1 padding word is [`OperatorCommand::flags`]; a v1 sender's 0 means the same thing
/// in v2 (the velocity is set).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("husky.OperatorCommand.v2")]
pub struct OperatorCommand {
    /// Header; source Software.
    pub header: Header,
    /// Desired body velocity r in the world frame (x, y), m/s (ignored with
    /// [`operator_flags::KEEP_VELOCITY`], but still finite and in range).
    pub velocity: [f64; 2],
    /// Raw [`OperatorMode`].
    pub mode: u32,
    /// [`operator_flags`] bits.
    pub flags: u32,
}

impl OperatorCommand {
    /// The decoded mode, `None` when unknown.
    pub fn mode(&self) -> Option<OperatorMode> {
        OperatorMode::from_raw(self.mode)
    }
    /// Whether the command sets the velocity (no [`operator_flags::KEEP_VELOCITY`]).
    pub fn sets_velocity(&self) -> bool {
        self.flags & operator_flags::KEEP_VELOCITY == 0
    }
}

impl Message for OperatorCommand {
    message_header! {
        service: "husky/cmd/operator",
        name: "operator_command",
    }
    fn validate(&self) -> Result<(), ValidationError> {
        self.header.validate()?;
        check_enum("operator_command.mode", self.mode, self.mode().is_some())?;
        check_enum(
            "operator_command.flags",
            self.flags,
            self.flags & !operator_flags::ALL == 0,
        )?;
        check_range_arr(
            "operator_command.velocity",
            &self.velocity,
            MAX_OPERATOR_SPEED,
        )?;
        Ok(())
    }
    fn zeroed() -> Self {
        Self {
            header: Header::default(),
            velocity: [0.0; 2],
            mode: OperatorMode::Keep as u32,
            flags: 0,
        }
    }
}
