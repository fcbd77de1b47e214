//! The payloads of the channel table in docs/architecture.md.
//!
//! Layout rules: `#[repr(C)]`, fixed-size arrays only, explicit padding so that the size is a
//! multiple of 8 and identical on every target, enumerations as raw `u32` with checked accessors.
//! Sizes are asserted at compile time at the bottom of this file: changing one is a new `.vN`.

use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

use crate::validate::{
    ValidationError, check_enum, check_finite, check_range, check_range_arr, check_unit_quat,
};
use crate::{JOINTS, LEGS, THRUSTERS};

/// Who produced the data on a plant channel. Raw value in [`Header::source`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum Source {
    /// The simulated plant (`husky plant-sim`).
    Sim = 1,
    /// The real robot (CAN driver, MAVLink bridge).
    Hardware = 2,
    /// A process that is neither a plant nor a driver (controller, CLI, recorder).
    Software = 3,
}

impl Source {
    /// Decodes a raw value; `None` for an unknown one.
    pub fn from_raw(v: u32) -> Option<Self> {
        match v {
            1 => Some(Self::Sim),
            2 => Some(Self::Hardware),
            3 => Some(Self::Software),
            _ => None,
        }
    }
    /// Lower-case name for logs and status.
    pub fn name(self) -> &'static str {
        match self {
            Self::Sim => "sim",
            Self::Hardware => "hardware",
            Self::Software => "software",
        }
    }
}

/// The header every message starts with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("husky.Header.v1")]
pub struct Header {
    /// Per-publisher sequence number, +1 per sample.
    pub seq: u64,
    /// `CLOCK_MONOTONIC` time of the data, ns.
    pub stamp_ns: u64,
    /// New for every start of the publishing process: a change is a swap or a restart.
    pub epoch: u64,
    /// Raw [`Source`].
    pub source: u32,
    /// Padding, always 0.
    pub reserved: u32,
}

impl Header {
    /// A header for `source` with the given sequence, stamp and epoch.
    pub fn new(source: Source, epoch: u64, seq: u64, stamp_ns: u64) -> Self {
        Self {
            seq,
            stamp_ns,
            epoch,
            source: source as u32,
            reserved: 0,
        }
    }
    /// The decoded source, `None` when the raw value is unknown.
    pub fn source(&self) -> Option<Source> {
        Source::from_raw(self.source)
    }
    fn validate(&self) -> Result<(), ValidationError> {
        check_enum(
            "header.source",
            self.source,
            Source::from_raw(self.source).is_some(),
        )
    }
}

/// Common interface of every payload.
pub trait Message:
    Copy + core::fmt::Debug + ZeroCopySend + Serialize + serde::de::DeserializeOwned + 'static
{
    /// The iceoryx2 service name of the channel that carries this message.
    const SERVICE: &'static str;
    /// Short name for logs, status and recordings.
    const NAME: &'static str;
    /// The header.
    fn header(&self) -> &Header;
    /// The header, mutable (publishers fill it in).
    fn header_mut(&mut self) -> &mut Header;
    /// Checks everything a receiver relies on. Never allocates.
    fn validate(&self) -> Result<(), ValidationError>;
    /// An all-zero value (a valid bit pattern for every payload), used as the initial sample.
    fn zeroed() -> Self;
}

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

/// What a command consumer does with a [`JointCommand`]. Raw value in [`JointCommand::mode`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum JointMode {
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

impl JointMode {
    /// Decodes a raw value; `None` for an unknown one.
    pub fn from_raw(v: u32) -> Option<Self> {
        match v {
            1 => Some(Self::Track),
            2 => Some(Self::Hold),
            3 => Some(Self::EStop),
            _ => None,
        }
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

/// What the operator asks of the controller. Raw value in [`OperatorCommand::mode`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum OperatorMode {
    /// Keep the current mode; only update the velocity.
    Keep = 0,
    /// Stand (stand up from Idle, or stop walking).
    Stand = 1,
    /// Walk at the commanded velocity.
    Walk = 2,
    /// Stop walking, then stand.
    Stop = 3,
}

impl OperatorMode {
    /// Decodes a raw value; `None` for an unknown one.
    pub fn from_raw(v: u32) -> Option<Self> {
        match v {
            0 => Some(Self::Keep),
            1 => Some(Self::Stand),
            2 => Some(Self::Walk),
            3 => Some(Self::Stop),
            _ => None,
        }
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

/// What a [`SafetyCommand`] asks for. Raw value in [`SafetyCommand::action`].
///
/// Only [`SafetyAction::Clear`] and [`SafetyAction::ResetFaults`] are ever read from a message
/// as such: anything else on the safety channel (an unknown value, a bad header, a message that
/// fails validation) is an e-stop (see [`SafetyCommand::action`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum SafetyAction {
    /// Emergency stop: drives quick stop then disable, fans zero then disarm, the controller
    /// latches it. Latched until [`SafetyAction::Clear`].
    EStop = 1,
    /// Clear a latched e-stop. Nothing moves until an operator's Stand after it.
    Clear = 2,
    /// Ask the drives to leave Fault (CiA 402 fault reset) where the cause is gone. Refused
    /// while an e-stop is latched.
    ResetFaults = 3,
}

impl SafetyAction {
    /// Decodes a raw value; `None` for an unknown one.
    pub fn from_raw(v: u32) -> Option<Self> {
        match v {
            1 => Some(Self::EStop),
            2 => Some(Self::Clear),
            3 => Some(Self::ResetFaults),
            _ => None,
        }
    }
    /// Name for display.
    pub fn name(self) -> &'static str {
        match self {
            Self::EStop => "estop",
            Self::Clear => "clear",
            Self::ResetFaults => "reset-faults",
        }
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

/// Ground-force estimates. Channel `husky/est/grf`.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("husky.GrfEstimate.v1")]
pub struct GrfEstimate {
    /// Header; source Software.
    pub header: Header,
    /// Momentum-observer residual r: the generalised ground wrench (force world, moment body).
    pub observer_wrench: [f64; 6],
    /// Per-foot world-frame forces from the observer (pseudo-inverse over the stance feet), N.
    pub observer_force: [[f64; 3]; LEGS],
    /// Per-foot world-frame forces of the constrained-model baseline, N.
    pub constrained_force: [[f64; 3]; LEGS],
    /// Bit i set when leg i is taken as in contact.
    pub contact_mask: u32,
    /// Padding, always 0.
    pub reserved: u32,
}

/// Controller modes (docs/architecture.md, "Safety and the hot swap").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum ControllerMode {
    /// No plant data yet.
    Idle = 0,
    /// Standing (including the stand-up ramp).
    Standing = 1,
    /// Walking.
    Walking = 2,
    /// Stopping the gait, then Standing.
    Stopping = 3,
    /// Passive after a fault, a new plant epoch, a stall or a cleared e-stop: joints held,
    /// thrust zero, disarmed, until the inputs are fresh and an operator's Stand.
    Hold = 4,
    /// E-stop latched: joints held, thrust zero, disarmed, until an explicit clear (then Hold).
    EStop = 5,
}

impl ControllerMode {
    /// Decodes a raw value; `None` for an unknown one.
    pub fn from_raw(v: u32) -> Option<Self> {
        match v {
            0 => Some(Self::Idle),
            1 => Some(Self::Standing),
            2 => Some(Self::Walking),
            3 => Some(Self::Stopping),
            4 => Some(Self::Hold),
            5 => Some(Self::EStop),
            _ => None,
        }
    }
    /// Name for display.
    pub fn name(self) -> &'static str {
        match self {
            Self::Idle => "Idle",
            Self::Standing => "Standing",
            Self::Walking => "Walking",
            Self::Stopping => "Stopping",
            Self::Hold => "Hold",
            Self::EStop => "EStop",
        }
    }
    /// Every mode, in raw order.
    pub const ALL: [Self; 6] = [
        Self::Idle,
        Self::Standing,
        Self::Walking,
        Self::Stopping,
        Self::Hold,
        Self::EStop,
    ];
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

/// Health of a node. Raw value in [`NodeStatus::health`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Health {
    /// Starting up.
    Starting = 0,
    /// Running normally.
    Ok = 1,
    /// Running, with something to look at.
    Warning = 2,
    /// Not doing its job.
    Fault = 3,
    /// Shutting down.
    Stopping = 4,
}

impl Health {
    /// Decodes a raw value; `None` for an unknown one.
    pub fn from_raw(v: u32) -> Option<Self> {
        match v {
            0 => Some(Self::Starting),
            1 => Some(Self::Ok),
            2 => Some(Self::Warning),
            3 => Some(Self::Fault),
            4 => Some(Self::Stopping),
            _ => None,
        }
    }
    /// Name for display.
    pub fn name(self) -> &'static str {
        match self {
            Self::Starting => "starting",
            Self::Ok => "ok",
            Self::Warning => "warning",
            Self::Fault => "fault",
            Self::Stopping => "stopping",
        }
    }
}

/// A named counter in a [`NodeStatus`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("husky.Counter.v1")]
pub struct Counter {
    /// NUL-padded ASCII name; empty = unused slot.
    #[serde(with = "text")]
    pub name: [u8; 24],
    /// Value.
    pub value: u64,
}

impl Counter {
    /// A counter named `name` (truncated to 24 bytes).
    pub fn new(name: &str, value: u64) -> Self {
        let mut c = Self {
            name: [0; 24],
            value,
        };
        write_name(&mut c.name, name);
        c
    }
    /// The name, up to the first NUL (`"?"` if it is not UTF-8).
    pub fn name(&self) -> &str {
        read_name(&self.name)
    }
}

/// Number of counter slots in a [`NodeStatus`].
pub const STATUS_COUNTERS: usize = 12;

/// Health, loop statistics and counters of one process, at 1-10 Hz. Channel `husky/status/<node>`.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("husky.NodeStatus.v1")]
pub struct NodeStatus {
    /// Header; source of the node.
    pub header: Header,
    /// NUL-padded node name (`controller`, `plant-sim`, ...).
    #[serde(with = "text")]
    pub node: [u8; 24],
    /// NUL-padded one-line detail (the current fault, or empty).
    #[serde(with = "text")]
    pub detail: [u8; 96],
    /// Raw [`Health`].
    pub health: u32,
    /// Node-specific mode (the controller's raw [`ControllerMode`]; 0 elsewhere).
    pub mode: u32,
    /// Loop period percentiles p50, p99, p99.9, max over the last second, ns.
    pub period_ns: [u64; 4],
    /// Compute time percentiles p50, p99, p99.9, max over the last second, ns.
    pub compute_ns: [u64; 4],
    /// Deadline overruns since start.
    pub overruns: u64,
    /// Ticks since start.
    pub ticks: u64,
    /// Node-specific counters (rejected samples, dropped frames, ...).
    pub counters: [Counter; STATUS_COUNTERS],
}

impl NodeStatus {
    /// The node name.
    pub fn node(&self) -> &str {
        read_name(&self.node)
    }
    /// Sets the node name (truncated to 24 bytes).
    pub fn set_node(&mut self, name: &str) {
        write_name(&mut self.node, name);
    }
    /// The detail line.
    pub fn detail(&self) -> &str {
        read_name(&self.detail)
    }
    /// Sets the detail line (truncated to 96 bytes).
    pub fn set_detail(&mut self, detail: &str) {
        write_name(&mut self.detail, detail);
    }
    /// The decoded health, `None` when unknown.
    pub fn health(&self) -> Option<Health> {
        Health::from_raw(self.health)
    }
}

fn write_name(dst: &mut [u8], s: &str) {
    dst.fill(0);
    // Truncate on a char boundary so the stored bytes stay valid UTF-8.
    let mut n = s.len().min(dst.len());
    while !s.is_char_boundary(n) {
        n -= 1;
    }
    dst[..n].copy_from_slice(&s.as_bytes()[..n]);
}

fn read_name(src: &[u8]) -> &str {
    let n = src.iter().position(|&b| b == 0).unwrap_or(src.len());
    core::str::from_utf8(&src[..n]).unwrap_or("?")
}

// ---- limits used by validation (physical ranges, not tuning) ----

/// Largest joint angle magnitude accepted, rad (a full turn either way).
pub const MAX_JOINT_ANGLE: f64 = 2.0 * core::f64::consts::PI;
/// Largest joint rate accepted, rad/s.
pub const MAX_JOINT_RATE: f64 = 200.0;
/// Largest joint torque accepted, N m.
pub const MAX_JOINT_TORQUE: f64 = 500.0;
/// Largest body rate accepted, rad/s (a 2000 deg/s gyro saturates at 34.9 rad/s).
pub const MAX_BODY_RATE: f64 = 40.0;
/// Largest specific force accepted, m/s^2 (a 16 g accelerometer).
pub const MAX_SPECIFIC_FORCE: f64 = 16.0 * 9.81;
/// Largest position magnitude accepted, m.
pub const MAX_POSITION: f64 = 1.0e4;
/// Largest body speed accepted, m/s.
pub const MAX_SPEED: f64 = 50.0;
/// Largest thrust per EDF accepted, N (each EDF makes 2 kgf; 5x margin for other fans).
pub const MAX_THRUST_N: f64 = 100.0;
/// Largest operator speed accepted, m/s.
pub const MAX_OPERATOR_SPEED: f64 = 2.0;
/// Largest ground force accepted per foot, N.
pub const MAX_FOOT_FORCE: f64 = 1.0e5;

impl Message for JointState {
    const SERVICE: &'static str = "husky/plant/joint_state";
    const NAME: &'static str = "joint_state";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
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

impl Message for BodyState {
    const SERVICE: &'static str = "husky/plant/body_state";
    const NAME: &'static str = "body_state";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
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

impl Message for JointCommand {
    const SERVICE: &'static str = "husky/cmd/joints";
    const NAME: &'static str = "joint_command";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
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

impl Message for ThrustCommand {
    const SERVICE: &'static str = "husky/cmd/thrust";
    const NAME: &'static str = "thrust_command";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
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

impl Message for OperatorCommand {
    const SERVICE: &'static str = "husky/cmd/operator";
    const NAME: &'static str = "operator_command";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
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

impl Message for GrfEstimate {
    const SERVICE: &'static str = "husky/est/grf";
    const NAME: &'static str = "grf_estimate";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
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

impl Message for ControllerTelemetry {
    const SERVICE: &'static str = "husky/telemetry/controller";
    const NAME: &'static str = "controller_telemetry";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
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

impl Message for SimTruth {
    const SERVICE: &'static str = "husky/sim/truth";
    const NAME: &'static str = "sim_truth";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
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

impl Message for SafetyCommand {
    const SERVICE: &'static str = "husky/cmd/safety";
    const NAME: &'static str = "safety_command";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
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
        if core::str::from_utf8(&self.origin).is_err() {
            return Err(ValidationError::UnknownEnum {
                field: "safety_command.origin",
                index: None,
                value: 0,
            });
        }
        Ok(())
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

impl Message for RecordProgress {
    const SERVICE: &'static str = "husky/record/progress";
    const NAME: &'static str = "record_progress";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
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

impl Message for NodeStatus {
    /// Prefix: the channel of a node is `husky/status/<node>` (see [`crate::status_service_name`]).
    const SERVICE: &'static str = "husky/status/";
    const NAME: &'static str = "node_status";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    fn validate(&self) -> Result<(), ValidationError> {
        self.header.validate()?;
        check_enum("node_status.health", self.health, self.health().is_some())?;
        if core::str::from_utf8(&self.node).is_err() {
            return Err(ValidationError::UnknownEnum {
                field: "node_status.node",
                index: None,
                value: 0,
            });
        }
        Ok(())
    }
    fn zeroed() -> Self {
        Self {
            header: Header::default(),
            node: [0; 24],
            detail: [0; 96],
            health: Health::Starting as u32,
            mode: 0,
            period_ns: [0; 4],
            compute_ns: [0; 4],
            overruns: 0,
            ticks: 0,
            counters: [Counter::default(); STATUS_COUNTERS],
        }
    }
}

// Sizes are part of the contract: a change here must bump the type_name version.
const _: () = assert!(core::mem::size_of::<Header>() == 32);
const _: () = assert!(core::mem::size_of::<JointState>() == 32 + 3 * 96 + 48);
const _: () = assert!(core::mem::size_of::<BodyState>() == 32 + 16 * 8 + 8);
const _: () = assert!(core::mem::size_of::<JointCommand>() == 32 + 3 * 96 + 8);
const _: () = assert!(core::mem::size_of::<ThrustCommand>() == 32 + 32 + 8);
const _: () = assert!(core::mem::size_of::<OperatorCommand>() == 32 + 16 + 8);
const _: () = assert!(core::mem::size_of::<GrfEstimate>() == 32 + 48 + 96 + 96 + 8);
const _: () = assert!(core::mem::size_of::<ControllerTelemetry>() == 32 + 8 * 35);
const _: () = assert!(core::mem::size_of::<SimTruth>() == 32 + 8 * 54 + 8);
const _: () = assert!(core::mem::size_of::<SafetyCommand>() == 32 + 8 + 24);
const _: () = assert!(core::mem::size_of::<RecordProgress>() == 32 + 16);
const _: () = assert!(core::mem::size_of::<Counter>() == 32);
const _: () = assert!(core::mem::size_of::<NodeStatus>() == 32 + 120 + 8 + 64 + 16 + 32 * 12);
const _: () = assert!(core::mem::align_of::<JointState>() == 8);

/// Serde for the NUL-padded text fields: a JSON string (the recorder's encoding), not an array
/// of bytes. Deserializing a string longer than the field is an error, never a truncation.
mod text {
    use serde::{Deserialize, Deserializer, Serializer, de::Error};

    pub fn serialize<S: Serializer, const N: usize>(v: &[u8; N], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(super::read_name(v))
    }

    pub fn deserialize<'de, D: Deserializer<'de>, const N: usize>(
        d: D,
    ) -> Result<[u8; N], D::Error> {
        let s = <std::borrow::Cow<'de, str>>::deserialize(d)?;
        if s.len() > N {
            return Err(D::Error::custom(format_args!(
                "text of {} bytes does not fit a {N}-byte field",
                s.len()
            )));
        }
        let mut out = [0u8; N];
        out[..s.len()].copy_from_slice(s.as_bytes());
        Ok(out)
    }
}

/// Serde for a margin that is `+inf` when nothing constrains it: JSON `null` stands for `+inf`
/// (serde_json would write `null` for any non-finite number and then refuse to read it back).
mod margin {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        // A binary format (the recorder's protobuf) carries +inf as it is.
        if *v == f64::INFINITY && s.is_human_readable() {
            s.serialize_none()
        } else {
            s.serialize_f64(*v)
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        if !d.is_human_readable() {
            return f64::deserialize(d);
        }
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::INFINITY))
    }
}
