//! What a plant publishes: joint and body state (the simulated plant or the drivers), and the
//! simulated plant's ground truth.

use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

use super::{
    Header, MAX_BODY_RATE, MAX_FOOT_FORCE, MAX_JOINT_ANGLE, MAX_JOINT_RATE, MAX_JOINT_TORQUE,
    MAX_POSITION, MAX_SPECIFIC_FORCE, MAX_SPEED, Message,
};
use crate::validate::{
    ValidationError, check_enum, check_finite, check_range_arr, check_unit_quat,
};
use crate::{JOINTS, LEGS};

/// Bit flags of [`JointState::status`], one word per joint.
pub mod drive_status {
    /// The drive is enabled and follows its target (CiA 402 Operation Enabled, or the sim).
    pub const ENABLED: u32 = 1 << 0;
    /// The drive is in Fault (CiA 402 Fault or Fault Reaction Active).
    pub const FAULT: u32 = 1 << 1;
    /// The drive reports a warning (CiA 402 statusword bit 7).
    pub const WARNING: u32 = 1 << 2;
    /// The drive's data is stale (missed TPDOs or heartbeat).
    pub const STALE: u32 = 1 << 3;
    /// The drive is in Quick Stop.
    pub const QUICK_STOP: u32 = 1 << 4;
    /// The joint is at a position limit.
    pub const AT_LIMIT: u32 = 1 << 5;
    /// Every defined bit.
    pub const ALL: u32 = 0x3F;
}

/// Joint positions, velocities and torques of the 12 drives. Channel `husky/plant/joint_state`.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("husky.JointState.v1")]
pub struct JointState {
    /// Header; source Sim or Hardware.
    pub header: Header,
    /// Motor angles, rad.
    pub position: [f64; JOINTS],
    /// Motor rates, rad/s.
    pub velocity: [f64; JOINTS],
    /// Joint torques, N m.
    pub torque: [f64; JOINTS],
    /// Per-joint [`drive_status`] flags.
    pub status: [u32; JOINTS],
}

impl Message for JointState {
    message_header! {
        service: "husky/plant/joint_state",
        name: "joint_state",
    }
    fn validate(&self) -> Result<(), ValidationError> {
        self.header.validate()?;
        check_range_arr("joint_state.position", &self.position, MAX_JOINT_ANGLE)?;
        check_range_arr("joint_state.velocity", &self.velocity, MAX_JOINT_RATE)?;
        check_range_arr("joint_state.torque", &self.torque, MAX_JOINT_TORQUE)?;
        for (i, s) in self.status.iter().enumerate() {
            if s & !drive_status::ALL != 0 {
                return Err(ValidationError::UnknownEnum {
                    field: "joint_state.status",
                    index: Some(i as u8),
                    value: u64::from(*s),
                });
            }
        }
        Ok(())
    }
    fn zeroed() -> Self {
        Self {
            header: Header::default(),
            position: [0.0; JOINTS],
            velocity: [0.0; JOINTS],
            torque: [0.0; JOINTS],
            status: [0; JOINTS],
        }
    }
}

/// Bit flags of [`BodyState::valid`].
pub mod body_valid {
    /// `orientation` is valid.
    pub const ORIENTATION: u32 = 1 << 0;
    /// `angular_velocity` is valid.
    pub const ANGULAR_VELOCITY: u32 = 1 << 1;
    /// `specific_force` is valid.
    pub const SPECIFIC_FORCE: u32 = 1 << 2;
    /// `position` is valid.
    pub const POSITION: u32 = 1 << 3;
    /// `velocity` is valid.
    pub const VELOCITY: u32 = 1 << 4;
    /// Every defined bit.
    pub const ALL: u32 = 0x1F;
    /// What an IMU alone gives (the MAVLink bridge).
    pub const IMU: u32 = ORIENTATION | ANGULAR_VELOCITY | SPECIFIC_FORCE;
}

/// Body attitude, rates and IMU data; position and velocity where known.
/// Channel `husky/plant/body_state`.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("husky.BodyState.v1")]
pub struct BodyState {
    /// Header; source Sim or Hardware.
    pub header: Header,
    /// Unit quaternion `[w, x, y, z]`, body to world.
    pub orientation: [f64; 4],
    /// Body angular velocity in the body frame, rad/s.
    pub angular_velocity: [f64; 3],
    /// Specific force (accelerometer reading) in the body frame, m/s^2.
    pub specific_force: [f64; 3],
    /// CoM position in the world frame, m (valid only with [`body_valid::POSITION`]).
    pub position: [f64; 3],
    /// CoM velocity in the world frame, m/s (valid only with [`body_valid::VELOCITY`]).
    pub velocity: [f64; 3],
    /// [`body_valid`] flags.
    pub valid: u32,
    /// Padding, always 0.
    pub reserved: u32,
}

impl Message for BodyState {
    message_header! {
        service: "husky/plant/body_state",
        name: "body_state",
    }
    fn validate(&self) -> Result<(), ValidationError> {
        self.header.validate()?;
        if self.valid & !body_valid::ALL != 0 {
            return Err(ValidationError::UnknownEnum {
                field: "body_state.valid",
                index: None,
                value: u64::from(self.valid),
            });
        }
        // Every field must be finite whatever its validity flag: NaN in shared memory is a bug.
        check_finite("body_state.orientation", &self.orientation)?;
        if self.valid & body_valid::ORIENTATION != 0 {
            check_unit_quat("body_state.orientation", &self.orientation)?;
        }
        check_range_arr(
            "body_state.angular_velocity",
            &self.angular_velocity,
            MAX_BODY_RATE,
        )?;
        check_range_arr(
            "body_state.specific_force",
            &self.specific_force,
            MAX_SPECIFIC_FORCE,
        )?;
        check_range_arr("body_state.position", &self.position, MAX_POSITION)?;
        check_range_arr("body_state.velocity", &self.velocity, MAX_SPEED)?;
        Ok(())
    }
    fn zeroed() -> Self {
        Self {
            header: Header::default(),
            orientation: [1.0, 0.0, 0.0, 0.0],
            angular_velocity: [0.0; 3],
            specific_force: [0.0; 3],
            position: [0.0; 3],
            velocity: [0.0; 3],
            valid: 0,
            reserved: 0,
        }
    }
}

/// Ground truth from the simulated plant. Channel `husky/sim/truth`.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("husky.SimTruth.v1")]
pub struct SimTruth {
    /// Header; source Sim.
    pub header: Header,
    /// CoM position (world), m.
    pub position: [f64; 3],
    /// Unit quaternion `[w, x, y, z]`, body to world.
    pub orientation: [f64; 4],
    /// CoM velocity (world), m/s.
    pub velocity: [f64; 3],
    /// Angular velocity (body), rad/s.
    pub angular_velocity: [f64; 3],
    /// Foot positions (world), m.
    pub foot_position: [[f64; 3]; LEGS],
    /// Foot velocities (world), m/s.
    pub foot_velocity: [[f64; 3]; LEGS],
    /// Ground force on each foot (world), averaged over the tick's sub-steps (impulse / Ts), N.
    pub foot_force: [[f64; 3]; LEGS],
    /// Tangential foot speed at the end of the tick, m/s.
    pub slip_speed: [f64; LEGS],
    /// Kinetic plus potential energy of the body, J.
    pub energy: f64,
    /// Feet below the ground surface at the end of the tick, bit i = leg i.
    pub contact_mask: u32,
    /// Padding, always 0.
    pub reserved: u32,
}

impl Message for SimTruth {
    message_header! {
        service: "husky/sim/truth",
        name: "sim_truth",
    }
    fn validate(&self) -> Result<(), ValidationError> {
        self.header.validate()?;
        check_range_arr("sim_truth.position", &self.position, MAX_POSITION)?;
        check_unit_quat("sim_truth.orientation", &self.orientation)?;
        check_range_arr("sim_truth.velocity", &self.velocity, MAX_SPEED)?;
        check_finite("sim_truth.angular_velocity", &self.angular_velocity)?;
        for i in 0..LEGS {
            check_finite("sim_truth.foot_position", &self.foot_position[i])?;
            check_finite("sim_truth.foot_velocity", &self.foot_velocity[i])?;
            check_range_arr("sim_truth.foot_force", &self.foot_force[i], MAX_FOOT_FORCE)?;
        }
        check_finite("sim_truth.slip_speed", &self.slip_speed)?;
        check_finite("sim_truth.energy", core::slice::from_ref(&self.energy))?;
        check_enum(
            "sim_truth.contact_mask",
            self.contact_mask,
            self.contact_mask < 16,
        )?;
        Ok(())
    }
    fn zeroed() -> Self {
        Self {
            header: Header::default(),
            position: [0.0; 3],
            orientation: [1.0, 0.0, 0.0, 0.0],
            velocity: [0.0; 3],
            angular_velocity: [0.0; 3],
            foot_position: [[0.0; 3]; LEGS],
            foot_velocity: [[0.0; 3]; LEGS],
            foot_force: [[0.0; 3]; LEGS],
            slip_speed: [0.0; LEGS],
            energy: 0.0,
            contact_mask: 0,
            reserved: 0,
        }
    }
}
