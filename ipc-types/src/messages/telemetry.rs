//! What the controller and the recorder report: ground-force estimates, the controller's
//! telemetry (mode, hold reasons, ERG, estimate) and the recorder's progress.

use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

use super::{Header, MAX_FOOT_FORCE, Message, Source, margin};
use crate::validate::{ValidationError, check_enum, check_finite, check_range, check_range_arr};
use crate::{LEGS, raw_enum};

/// Ground-force estimates. Channel `husky/est/grf`.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("husky.GrfEstimate.v1")]
pub struct GrfEstimate {
    /// Header; source Software.
    pub header: Header,
    /// Momentum-observer residual r: the generalised ground wrench (force world, moment body).
    pub observer_wrench: [f64; 6],
    /// Per-foot world-frame forces from the observer (pseudo-inverse over the feet of
    /// `contact_mask`), N.
    pub observer_force: [[f64; 3]; LEGS],
    /// Per-foot world-frame forces of the constrained-model baseline, N.
    pub constrained_force: [[f64; 3]; LEGS],
    /// Bit i set when leg i is taken as in contact: loaded by its joint torques
    /// (`husky_controller::contact`), or in the gait's stance when no torques are reported.
    pub contact_mask: u32,
    /// Padding, always 0.
    pub reserved: u32,
}

impl Message for GrfEstimate {
    message_header! {
        service: "husky/est/grf",
        name: "grf_estimate",
    }
    fn validate(&self) -> Result<(), ValidationError> {
        self.header.validate()?;
        check_finite("grf_estimate.observer_wrench", &self.observer_wrench)?;
        for f in &self.observer_force {
            check_range_arr("grf_estimate.observer_force", f, MAX_FOOT_FORCE)?;
        }
        for f in &self.constrained_force {
            check_finite("grf_estimate.constrained_force", f)?;
        }
        check_enum(
            "grf_estimate.contact_mask",
            self.contact_mask,
            self.contact_mask < 16,
        )?;
        Ok(())
    }
    fn zeroed() -> Self {
        Self {
            header: Header::default(),
            observer_wrench: [0.0; 6],
            observer_force: [[0.0; 3]; LEGS],
            constrained_force: [[0.0; 3]; LEGS],
            contact_mask: 0,
            reserved: 0,
        }
    }
}

raw_enum! {
    /// Controller modes (docs/architecture.md, "Safety and the hot swap").
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
    pub enum ControllerMode: u32 {
        /// No plant data yet.
        Idle = 0 => "Idle",
        /// Standing (including the stand-up ramp).
        Standing = 1 => "Standing",
        /// Walking.
        Walking = 2 => "Walking",
        /// Stopping the gait, then Standing.
        Stopping = 3 => "Stopping",
        /// Passive after a fault, a new plant epoch, a stall or a cleared e-stop: joints held,
        /// thrust zero, disarmed, until the inputs are fresh and an operator's Stand.
        Hold = 4 => "Hold",
        /// E-stop latched: joints held, thrust zero, disarmed, until an explicit clear (then Hold).
        EStop = 5 => "EStop",
    }
}

impl ControllerMode {
    /// True in the modes that command nothing that moves (Idle, Hold, EStop): joints
    /// [`JointMode::Hold`] (EStop: [`JointMode::EStop`]), thrust zero, disarmed.
    pub fn is_passive(self) -> bool {
        matches!(self, Self::Idle | Self::Hold | Self::EStop)
    }
}

/// Why the controller is in Hold: bit flags of [`ControllerTelemetry::hold_reason`].
pub mod hold_reason {
    /// JointState older than `stale_after`.
    pub const JOINT_STATE_STALE: u32 = 1 << 0;
    /// BodyState older than `body_stale_after`.
    pub const BODY_STATE_STALE: u32 = 1 << 1;
    /// An invalid sample was received.
    pub const INVALID_INPUT: u32 = 1 << 2;
    /// The joint and body channels disagree on the source.
    pub const SOURCE_MISMATCH: u32 = 1 << 3;
    /// A drive reports a fault.
    pub const DRIVE_FAULT: u32 = 1 << 4;
    /// Waiting for N fresh ticks after data came back.
    pub const RECOVERING: u32 = 1 << 5;
    /// The body state lacks what the configured state source needs (e.g. no position and
    /// velocity for `state_source = "truth"`, or `truth` on hardware).
    pub const ESTIMATOR: u32 = 1 << 6;
    /// Roll or pitch beyond `max_tilt_rad`.
    pub const TILT: u32 = 1 << 7;
    /// The e-stop is latched (mode EStop; cleared only by an explicit clear).
    pub const ESTOP: u32 = 1 << 8;
    /// The controller's own tick clock jumped by more than `stale_after_ms`: it missed its
    /// deadlines (a stalled core, SIGSTOP).
    pub const STALLED: u32 = 1 << 9;
    /// Passive: the inputs are fresh, and the controller waits for an operator's Stand.
    pub const AWAITING_STAND: u32 = 1 << 10;
    /// Every defined bit.
    pub const ALL: u32 = 0x7FF;

    /// Each bit's name, lowest bit first.
    pub const NAMES: [(u32, &str); 11] = [
        (JOINT_STATE_STALE, "JOINT_STATE_STALE"),
        (BODY_STATE_STALE, "BODY_STATE_STALE"),
        (INVALID_INPUT, "INVALID_INPUT"),
        (SOURCE_MISMATCH, "SOURCE_MISMATCH"),
        (DRIVE_FAULT, "DRIVE_FAULT"),
        (RECOVERING, "RECOVERING"),
        (ESTIMATOR, "ESTIMATOR"),
        (TILT, "TILT"),
        (ESTOP, "ESTOP"),
        (STALLED, "STALLED"),
        (AWAITING_STAND, "AWAITING_STAND"),
    ];

    /// The names of the bits set in `bits`, `|`-separated (`"none"` for 0, unknown bits as hex).
    pub fn describe(bits: u32) -> String {
        let mut parts: Vec<String> = NAMES
            .iter()
            .filter(|(b, _)| bits & b != 0)
            .map(|(_, n)| (*n).to_string())
            .collect();
        if bits & !ALL != 0 {
            parts.push(format!("{:#x}", bits & !ALL));
        }
        if parts.is_empty() {
            "none".into()
        } else {
            parts.join("|")
        }
    }
}

/// What the controller did this tick. Channel `husky/telemetry/controller`.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("husky.ControllerTelemetry.v2")]
pub struct ControllerTelemetry {
    /// Header; source Software.
    pub header: Header,
    /// Tick counter since the controller started.
    pub tick: u64,
    /// Time spent in `Controller::step`, ns.
    pub compute_ns: u64,
    /// Source of the plant data the controller is locked on (raw [`Source`], 0 = none).
    pub plant_source: u32,
    /// Raw [`ControllerMode`].
    pub mode: u32,
    /// Epoch of the plant data the controller is locked on (0 = none).
    pub plant_epoch: u64,
    /// [`hold_reason`] flags (0 unless in Hold or EStop).
    pub hold_reason: u32,
    /// Stance legs, bit i = leg i.
    pub stance_mask: u32,
    /// Gait phase in [0, 1).
    pub gait_phase: f64,
    /// ERG applied velocity reference v_w (x, y), m/s.
    pub v_w: [f64; 2],
    /// Desired velocity reference r (x, y), m/s.
    pub r: [f64; 2],
    /// Smallest predicted constraint margin over the horizon, N (the ERG's min h); `+inf` when
    /// no constraint is active (standing, Hold). JSON has no infinity: it is `null` there.
    #[serde(with = "margin")]
    pub erg_margin: f64,
    /// The ERG's dynamic safety margin Delta.
    pub erg_delta: f64,
    /// Roll, pitch, yaw errors (reference minus measured), rad.
    pub attitude_error: [f64; 3],
    /// Thruster wrench request [F_z, M_x, M_y] (body frame), N and N m.
    pub wrench: [f64; 3],
    /// Body position reference (world), m.
    pub body_ref: [f64; 3],
    /// Estimated body position (world), m.
    pub est_position: [f64; 3],
    /// Estimated body velocity (world), m/s.
    pub est_velocity: [f64; 3],
    /// Diagonal of the estimator covariance for position and velocity.
    pub est_covariance: [f64; 6],
    /// Inputs rejected by validation since start.
    pub rejected_inputs: u64,
    /// Header stamp of the BodyState this tick stepped on (0: none): which sample the tick
    /// used, for the latency of the attitude path (docs/hil.md).
    pub body_stamp_ns: u64,
}

impl ControllerTelemetry {
    /// The decoded mode, `None` when unknown.
    pub fn mode(&self) -> Option<ControllerMode> {
        ControllerMode::from_raw(self.mode)
    }
}

impl Message for ControllerTelemetry {
    message_header! {
        service: "husky/telemetry/controller",
        name: "controller_telemetry",
    }
    fn validate(&self) -> Result<(), ValidationError> {
        self.header.validate()?;
        check_enum(
            "controller_telemetry.mode",
            self.mode,
            self.mode().is_some(),
        )?;
        check_enum(
            "controller_telemetry.plant_source",
            self.plant_source,
            self.plant_source == 0 || Source::from_raw(self.plant_source).is_some(),
        )?;
        check_enum(
            "controller_telemetry.hold_reason",
            self.hold_reason,
            self.hold_reason & !hold_reason::ALL == 0,
        )?;
        check_enum(
            "controller_telemetry.stance_mask",
            self.stance_mask,
            self.stance_mask < 16,
        )?;
        check_range(
            "controller_telemetry.gait_phase",
            None,
            self.gait_phase,
            0.0,
            1.0,
        )?;
        check_finite("controller_telemetry.v_w", &self.v_w)?;
        check_finite("controller_telemetry.r", &self.r)?;
        // The margin may be +inf when no constraint is active (no stance foot predicted).
        if self.erg_margin.is_nan() {
            return Err(ValidationError::NotFinite {
                field: "controller_telemetry.erg_margin",
                index: None,
                value: self.erg_margin,
            });
        }
        check_finite(
            "controller_telemetry.erg_delta",
            core::slice::from_ref(&self.erg_delta),
        )?;
        check_finite("controller_telemetry.attitude_error", &self.attitude_error)?;
        check_finite("controller_telemetry.wrench", &self.wrench)?;
        check_finite("controller_telemetry.body_ref", &self.body_ref)?;
        check_finite("controller_telemetry.est_position", &self.est_position)?;
        check_finite("controller_telemetry.est_velocity", &self.est_velocity)?;
        check_finite("controller_telemetry.est_covariance", &self.est_covariance)?;
        Ok(())
    }
    fn zeroed() -> Self {
        Self {
            header: Header::default(),
            tick: 0,
            compute_ns: 0,
            plant_source: 0,
            mode: ControllerMode::Idle as u32,
            plant_epoch: 0,
            hold_reason: 0,
            stance_mask: 0,
            gait_phase: 0.0,
            v_w: [0.0; 2],
            r: [0.0; 2],
            erg_margin: 0.0,
            erg_delta: 0.0,
            attitude_error: [0.0; 3],
            wrench: [0.0; 3],
            body_ref: [0.0; 3],
            est_position: [0.0; 3],
            est_velocity: [0.0; 3],
            est_covariance: [0.0; 6],
            rejected_inputs: 0,
            body_stamp_ns: 0,
        }
    }
}

/// How far the recorder has taken the plant's samples. Channel `husky/record/progress`,
/// published by `husky record` after every pass over its subscribers that took a JointState.
///
/// A plant in lockstep (which runs as fast as the CPU lets it) reads it and waits while the
/// recorder is more than [`RECORD_LAG_TICKS`](crate::RECORD_LAG_TICKS) ticks behind, so that
/// no subscriber buffer of the recorder overflows: the recording has every tick even when the
/// recorder is starved of CPU time. In real time nobody waits for it.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("husky.RecordProgress.v1")]
pub struct RecordProgress {
    /// Header; source Software (the recorder's own seq and epoch).
    pub header: Header,
    /// `header.epoch` of the newest JointState taken (0 = none yet).
    pub joint_state_epoch: u64,
    /// `header.seq` of the newest JointState taken. Every other channel is taken up to at
    /// least the command answering JointState `joint_state_seq - 1`.
    pub joint_state_seq: u64,
}

impl Message for RecordProgress {
    message_header! {
        service: "husky/record/progress",
        name: "record_progress",
    }
    fn validate(&self) -> Result<(), ValidationError> {
        self.header.validate()
    }
    fn zeroed() -> Self {
        Self {
            header: Header::default(),
            joint_state_epoch: 0,
            joint_state_seq: 0,
        }
    }
}
