//! The sans-I/O bridge core: ThrustCommands, MAVLink messages and time in; MAVLink messages,
//! BodyState and status out. No sockets, no clock, no allocation after construction.
//!
//! What it does (docs/drivers.md, MAVLink section; issue 6):
//! - Thrust at `thrust_rate_hz` from the newest valid ThrustCommand, through the back-end:
//!   - `px4`: COMMAND_LONG MAV_CMD_DO_SET_ACTUATOR. param1..6 drive the outputs mapped to
//!     "Peripheral via Actuator Set 1..6"; each EDF's value goes to its `actuator_index`, the others
//!     are NaN (leave unchanged). param7 is the actuator *set* index and must be 0 (set 1..6),
//!     not NaN: PX4 rounds it to an int. PX4 maps -1..1 to the output's min..max PWM
//!     (mixer_module `output_limit_calc_single`), so the normalised calibration command c in 0..1
//!     is sent as `2 c - 1`.
//!   - `ardupilot`: RC_CHANNELS_OVERRIDE with one PWM per EDF channel, UINT16_MAX (ignore) elsewhere.
//! - HEARTBEAT at `heartbeat_rate_hz` as `heartbeat_mav_type` (6, MAV_TYPE_GCS, by default: PX4's
//!   data-link-loss failsafe watches GCS heartbeats) from our component (191).
//! - The autopilot's failsafe parameters ([`crate::params`]), once its heartbeat is there: set or
//!   read one by one; the bridge arms only once every one is confirmed, and says why not
//!   (`arm refused: ...`, health Fault) when the autopilot does not confirm one.
//! - An e-stop ([`Bridge::estop`], from the safety channel): zero thrust at once, then a disarm
//!   (acknowledged and retransmitted like any command); ThrustCommands are ignored while it is
//!   latched; after [`Bridge::clear_estop`] the bridge stays disarmed until a ThrustCommand asks
//!   for `armed = 1` again. A ThrustCommand with [`ipc_types::thrust_flags::ESTOP`] (the
//!   controller in EStop) latches the same e-stop, and its fall (the controller's clear) releases
//!   one taken that way: a bridge started under a latched e-stop (a hot swap) is latched too.
//! - At start (and again after the autopilot link comes back) MAV_CMD_SET_MESSAGE_INTERVAL for
//!   ATTITUDE_QUATERNION and HIGHRES_IMU, one at a time (an ACK names the command, not the
//!   message, so two outstanding requests could not be told apart).
//! - MAV_CMD_COMPONENT_ARM_DISARM when the ThrustCommand's armed flag changes.
//! - Commands are retransmitted (confirmation + 1) after `ack_timeout_ms` without a COMMAND_ACK, up
//!   to `command_retries` times; a refused ACK or no ACK at all is counted and named in the detail.
//! - Failsafes: no valid ThrustCommand for `thrust_timeout_ms` -> zero thrust; for
//!   `disarm_timeout_ms` -> disarm. After a failsafe disarm the bridge arms again only once a
//!   ThrustCommand has said `armed = 0` first (a controller that died armed does not re-arm the
//!   fans by coming back). Zero thrust is also sent whenever the newest command is not armed.
//! - The autopilot's HEARTBEAT (from `target_system`/`target_component`) keeps the link alive and
//!   reports its armed flag (`base_mode & MAV_MODE_FLAG_SAFETY_ARMED`); no heartbeat for
//!   `heartbeat_timeout_ms` -> Fault and no BodyState, so the controller holds.
//! - BodyState from ATTITUDE_QUATERNION (orientation, body rates) and HIGHRES_IMU (specific force),
//!   converted to our frames ([`crate::frames`]); position and velocity are marked invalid.
//!
//! Time is `now_ns`, nanoseconds of CLOCK_MONOTONIC (the clock of every message header).

use core::fmt::Write as _;

use husky_config::{MavBackend, Mavlink};
use ipc_types::{
    BodyState, Counter, Header, Health, MAX_BODY_RATE, MAX_SPECIFIC_FORCE, Message, Source,
    THRUSTERS, ThrustCommand, ValidationError, body_valid,
};
use mavlink::MavHeader;
use mavlink::dialects::common::*;
use thiserror::Error;

use crate::calibration::{Calibration, CalibrationError};
use crate::frames::{normalised, quat_frd_ned_to_ours, vec_frd_to_ours};
use crate::params::{ParamCheck, ParamState};

/// How far a received quaternion's norm may be from 1 before it is refused as garbage
/// (float32 from the autopilot is unit to ~1e-7; it is renormalised in f64 either way).
pub const QUAT_NORM_TOLERANCE: f64 = 1e-3;
/// A command failure keeps the node in Warning this long, so that a 1 Hz status reader sees it.
pub const FAILURE_WARNING_NS: u64 = 10_000_000_000;
/// Most messages one [`Bridge::poll`] emits: heartbeat, interval request, arm, thrust, spare.
pub const OUTBOX_CAPACITY: usize = 8;
/// MAVLink protocol version in our HEARTBEAT (common.xml: "set to 3").
const MAVLINK_VERSION: u8 = 3;

/// Why a bridge could not be configured.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum BridgeError {
    /// A configuration value the bridge cannot use.
    #[error("mavlink.{key} = {value}: {reason}")]
    Config {
        /// Key below `mavlink`.
        key: &'static str,
        /// The value.
        value: f64,
        /// What is wrong.
        reason: &'static str,
    },
    /// The calibration table.
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
    /// The autopilot failsafe parameters (`mavlink.px4_params` / `mavlink.ardupilot_params`).
    #[error("{0}")]
    Params(String),
}

/// Everything the bridge needs, in its units (ns, us), from the `mavlink` config section.
#[derive(Debug, Clone, PartialEq)]
pub struct BridgeConfig {
    /// Autopilot back-end.
    pub backend: MavBackend,
    /// Our system id.
    pub system_id: u8,
    /// Our component id.
    pub component_id: u8,
    /// The autopilot's system id.
    pub target_system: u8,
    /// The autopilot's component id.
    pub target_component: u8,
    /// Thrust setpoint period, ns.
    pub thrust_period_ns: u64,
    /// Our heartbeat period, ns.
    pub heartbeat_period_ns: u64,
    /// ATTITUDE_QUATERNION interval requested, us.
    pub attitude_interval_us: f32,
    /// HIGHRES_IMU interval requested, us.
    pub imu_interval_us: f32,
    /// No ThrustCommand for this long: zero thrust, ns.
    pub thrust_timeout_ns: u64,
    /// No ThrustCommand for this long: disarm, ns.
    pub disarm_timeout_ns: u64,
    /// No autopilot heartbeat for this long: fault, ns.
    pub heartbeat_timeout_ns: u64,
    /// Telemetry older than this is invalid, ns.
    pub sample_timeout_ns: u64,
    /// COMMAND_ACK wait before a retransmission, ns.
    pub ack_timeout_ns: u64,
    /// Retransmissions before a command fails.
    pub command_retries: u8,
    /// PX4: DO_SET_ACTUATOR param (1..6) per EDF.
    pub actuator_index: [u8; THRUSTERS],
    /// ArduPilot: RC channel (1..18) per EDF.
    pub rc_channel: [u8; THRUSTERS],
    /// Thrust -> normalised command (px4) or PWM in us (ardupilot).
    pub calibration: Calibration,
    /// MAV_TYPE of our HEARTBEAT.
    pub heartbeat_type: MavType,
    /// The autopilot failsafe parameters to confirm before arming.
    pub params: ParamCheck,
}

fn ns(key: &'static str, ms: f64) -> Result<u64, BridgeError> {
    if ms.is_finite() && ms > 0.0 && ms < 1e9 {
        Ok((ms * 1e6) as u64)
    } else {
        Err(BridgeError::Config {
            key,
            value: ms,
            reason: "must be a positive duration",
        })
    }
}

fn period_ns(key: &'static str, hz: f64) -> Result<u64, BridgeError> {
    if (0.01..=1e5).contains(&hz) {
        Ok((1e9 / hz) as u64)
    } else {
        Err(BridgeError::Config {
            key,
            value: hz,
            reason: "must be a rate within [0.01, 1e5] Hz",
        })
    }
}

fn output_index(
    key: &'static str,
    v: [u8; THRUSTERS],
    max: u8,
) -> Result<[u8; THRUSTERS], BridgeError> {
    for (i, x) in v.iter().enumerate() {
        if *x == 0 || *x > max || v[..i].contains(x) {
            return Err(BridgeError::Config {
                key,
                value: f64::from(*x),
                reason: "outputs must be distinct and within range",
            });
        }
    }
    Ok(v)
}

impl BridgeConfig {
    /// Converts the (validated) config section; refuses what would make the bridge misbehave.
    pub fn from_config(m: &Mavlink) -> Result<Self, BridgeError> {
        let calibration = match m.backend {
            MavBackend::Px4 => Calibration::new(&m.calibration_thrust_n, &m.calibration_command)?,
            MavBackend::Ardupilot => {
                Calibration::new(&m.calibration_thrust_n, &m.calibration_pwm_us)?
            }
        };
        let thrust_timeout_ns = ns("thrust_timeout_ms", m.thrust_timeout_ms)?;
        let disarm_timeout_ns = ns("disarm_timeout_ms", m.disarm_timeout_ms)?;
        if disarm_timeout_ns <= thrust_timeout_ns {
            return Err(BridgeError::Config {
                key: "disarm_timeout_ms",
                value: m.disarm_timeout_ms,
                reason: "must exceed thrust_timeout_ms",
            });
        }
        Ok(Self {
            backend: m.backend,
            system_id: m.system_id,
            component_id: m.component_id,
            target_system: m.target_system,
            target_component: m.target_component,
            thrust_period_ns: period_ns("thrust_rate_hz", m.thrust_rate_hz)?,
            heartbeat_period_ns: period_ns("heartbeat_rate_hz", m.heartbeat_rate_hz)?,
            attitude_interval_us: (period_ns("attitude_rate_hz", m.attitude_rate_hz)? / 1000)
                as f32,
            imu_interval_us: (period_ns("imu_rate_hz", m.imu_rate_hz)? / 1000) as f32,
            thrust_timeout_ns,
            disarm_timeout_ns,
            heartbeat_timeout_ns: ns("heartbeat_timeout_ms", m.heartbeat_timeout_ms)?,
            sample_timeout_ns: ns("sample_timeout_ms", m.sample_timeout_ms)?,
            ack_timeout_ns: ns("ack_timeout_ms", m.ack_timeout_ms)?,
            command_retries: m.command_retries,
            actuator_index: output_index("actuator_index", m.actuator_index, 6)?,
            rc_channel: output_index("rc_channel", m.rc_channel, 18)?,
            calibration,
            heartbeat_type: match m.heartbeat_mav_type {
                6 => MavType::MAV_TYPE_GCS,
                18 => MavType::MAV_TYPE_ONBOARD_CONTROLLER,
                other => {
                    return Err(BridgeError::Config {
                        key: "heartbeat_mav_type",
                        value: f64::from(other),
                        reason: "must be 6 (GCS) or 18 (onboard controller)",
                    });
                }
            },
            params: ParamCheck::from_config(m).map_err(BridgeError::Params)?,
        })
    }
}

/// What the bridge counted since start (the decoder counts the link's drops separately).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BridgeCounters {
    /// Valid ThrustCommands taken.
    pub thrust_commands: u64,
    /// ThrustCommands refused by validation (NaN, negative, too large, bad flag).
    pub thrust_invalid: u64,
    /// Thrust setpoints sent.
    pub thrust_sent: u64,
    /// DO_SET_ACTUATOR ACKs with a result other than accepted.
    pub thrust_refused: u64,
    /// Commands refused by the autopilot (COMMAND_ACK result not accepted).
    pub cmd_refused: u64,
    /// Commands with no COMMAND_ACK after every retransmission.
    pub cmd_timeout: u64,
    /// Retransmissions of unacknowledged commands.
    pub cmd_retransmit: u64,
    /// Entries into the zero-thrust failsafe (ThrustCommands stopped).
    pub failsafe_zero: u64,
    /// Failsafe disarms (ThrustCommands stopped for disarm_timeout_ms).
    pub failsafe_disarm: u64,
    /// Autopilot heartbeat losses.
    pub link_lost: u64,
    /// ATTITUDE_QUATERNION / HIGHRES_IMU with unusable values (NaN, non-unit, out of range).
    pub telemetry_invalid: u64,
    /// Messages from other components of the autopilot's system, or not for us: ignored.
    pub ignored: u64,
    /// E-stops taken ([`Bridge::estop`]).
    pub estops: u64,
    /// Valid ThrustCommands ignored because the e-stop was latched.
    pub thrust_estopped: u64,
    /// ThrustCommands that asked to arm while the autopilot's failsafe parameters were not
    /// (yet) confirmed: not armed.
    pub arm_refused: u64,
}

/// The messages one [`Bridge::poll`] produced, in sending order. Fixed capacity, no allocation.
#[derive(Debug, Clone)]
pub struct Outbox {
    items: [Option<MavMessage>; OUTBOX_CAPACITY],
    len: usize,
}

impl Default for Outbox {
    fn default() -> Self {
        Self {
            items: [const { None }; OUTBOX_CAPACITY],
            len: 0,
        }
    }
}

impl Outbox {
    fn push(&mut self, m: MavMessage) {
        // Capacity covers every message kind once; poll never emits a kind twice.
        if self.len < OUTBOX_CAPACITY {
            self.items[self.len] = Some(m);
            self.len += 1;
        }
    }
    /// The messages.
    pub fn iter(&self) -> impl Iterator<Item = &MavMessage> {
        self.items[..self.len].iter().flatten()
    }
    /// How many.
    pub fn len(&self) -> usize {
        self.len
    }
    /// None at all.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// A command waiting for its COMMAND_ACK.
#[derive(Debug, Clone, Copy)]
struct Pending {
    command: MavCmd,
    params: [f32; 7],
    what: &'static str,
    sent_ns: Option<u64>,
    transmissions: u8,
}

impl Pending {
    fn new(command: MavCmd, params: [f32; 7], what: &'static str) -> Self {
        Self {
            command,
            params,
            what,
            sent_ns: None,
            transmissions: 0,
        }
    }
}

/// A fixed-size, truncating text buffer for the status detail line.
#[derive(Debug, Clone, Copy)]
struct Detail {
    buf: [u8; 96],
    len: usize,
}

impl Detail {
    const fn new() -> Self {
        Self {
            buf: [0; 96],
            len: 0,
        }
    }
    fn as_str(&self) -> &str {
        core::str::from_utf8(&self.buf[..self.len]).unwrap_or("?")
    }
    fn set(&mut self, args: core::fmt::Arguments<'_>) {
        self.len = 0;
        let _ = self.write_fmt(args);
    }
}

impl core::fmt::Write for Detail {
    fn write_str(&mut self, s: &str) -> core::fmt::Result {
        for c in s.chars() {
            let mut b = [0u8; 4];
            let e = c.encode_utf8(&mut b).as_bytes();
            if self.len + e.len() > self.buf.len() {
                break;
            }
            self.buf[self.len..self.len + e.len()].copy_from_slice(e);
            self.len += e.len();
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy)]
struct Attitude {
    q: [f64; 4],
    rates: [f64; 3],
    rx_ns: u64,
}

#[derive(Debug, Clone, Copy)]
struct Imu {
    specific_force: [f64; 3],
    rx_ns: u64,
}

/// State of the thrust failsafe.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Failsafe {
    /// ThrustCommands are arriving.
    None,
    /// No ThrustCommand for `thrust_timeout_ms`: zero thrust.
    ZeroThrust,
    /// No ThrustCommand for `disarm_timeout_ms`: disarmed, zero thrust.
    Disarmed,
}

/// The bridge core. See the module documentation.
#[derive(Debug)]
pub struct Bridge {
    cfg: BridgeConfig,
    epoch: u64,
    started_ns: u64,
    // thrust and arming
    newest: Option<ThrustCommand>,
    last_command_ns: u64,
    next_thrust_ns: u64,
    next_heartbeat_ns: u64,
    want_armed: bool,
    rearm_needs_release: bool,
    failsafe: Failsafe,
    arm: Option<Pending>,
    // message intervals: index of the next request; `intervals.len()` = done
    interval_next: usize,
    interval: Option<Pending>,
    /// A request of the current sequence was refused or never acknowledged.
    intervals_failed: bool,
    // autopilot
    last_heartbeat_ns: Option<u64>,
    link_was_alive: bool,
    autopilot_armed: Option<bool>,
    // telemetry
    attitude: Option<Attitude>,
    imu: Option<Imu>,
    body_fresh: bool,
    body_seq: u64,
    // safety
    params: ParamCheck,
    estop: bool,
    /// The e-stop was taken from the safety channel ([`Bridge::estop`]), not only from the
    /// ThrustCommand's flag: only a clear on the safety channel releases it.
    safety_estop: bool,
    /// The newest valid ThrustCommand's [`ipc_types::thrust_flags::ESTOP`].
    commanded_estop: bool,
    clear_requested: bool,
    // status
    counters: BridgeCounters,
    failure: Detail,
    failure_ns: Option<u64>,
    detail: Detail,
}

impl Bridge {
    /// A bridge starting at `now_ns`; `epoch` goes into every BodyState header (new per process start).
    pub fn new(cfg: BridgeConfig, epoch: u64, now_ns: u64) -> Self {
        Self {
            params: cfg.params.clone(),
            estop: false,
            safety_estop: false,
            commanded_estop: false,
            clear_requested: false,
            cfg,
            epoch,
            started_ns: now_ns,
            newest: None,
            last_command_ns: now_ns,
            next_thrust_ns: now_ns,
            next_heartbeat_ns: now_ns,
            want_armed: false,
            rearm_needs_release: false,
            failsafe: Failsafe::None,
            arm: None,
            interval_next: 0,
            interval: None,
            intervals_failed: false,
            last_heartbeat_ns: None,
            link_was_alive: false,
            autopilot_armed: None,
            attitude: None,
            imu: None,
            body_fresh: false,
            body_seq: 0,
            counters: BridgeCounters::default(),
            failure: Detail::new(),
            failure_ns: None,
            detail: Detail::new(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &BridgeConfig {
        &self.cfg
    }

    /// The epoch of this bridge's headers.
    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    /// The counters.
    pub fn counters(&self) -> &BridgeCounters {
        &self.counters
    }

    /// Takes a ThrustCommand (the newest one wins). Invalid ones (NaN, negative, out of range) are
    /// refused, counted, and do not feed the failsafe timer.
    pub fn on_thrust_command(
        &mut self,
        cmd: &ThrustCommand,
        now_ns: u64,
    ) -> Result<(), ValidationError> {
        if let Err(e) = cmd.validate() {
            self.counters.thrust_invalid += 1;
            return Err(e);
        }
        // The controller is alive either way: its silence, not an e-stop, drives the failsafes.
        self.last_command_ns = now_ns;
        self.failsafe = Failsafe::None;
        if cmd.estop() != self.commanded_estop {
            self.commanded_estop = cmd.estop();
            if self.commanded_estop {
                self.latch_estop(now_ns);
            } else if !self.safety_estop {
                self.release_estop();
            }
        }
        if self.estop {
            self.counters.thrust_estopped += 1;
            return Ok(());
        }
        self.counters.thrust_commands += 1;
        self.newest = Some(*cmd);
        let requested = cmd.armed == 1;
        if self.rearm_needs_release && !requested {
            self.rearm_needs_release = false;
        }
        if requested && !self.rearm_needs_release && !self.params.confirmed() && !self.want_armed {
            self.counters.arm_refused += 1;
        }
        self.update_arm();
        Ok(())
    }

    /// Arms or disarms to follow the newest ThrustCommand, where allowed: not while the e-stop
    /// is latched, not before the autopilot confirmed its failsafe parameters, not again after a
    /// failsafe disarm until a command said `armed = 0`.
    fn update_arm(&mut self) {
        let requested = self.newest.is_some_and(|c| c.armed == 1);
        let want = requested
            && !self.rearm_needs_release
            && !self.estop
            && self.failsafe != Failsafe::Disarmed
            && self.params.confirmed();
        if want != self.want_armed {
            self.request_arm(want);
        }
    }

    /// The e-stop (from the safety channel): zero thrust in the next [`Bridge::poll`], then a
    /// disarm (acknowledged and retransmitted like any command, sent even when the bridge did not
    /// arm but the autopilot says it is armed). Latched until [`Bridge::clear_estop`].
    pub fn estop(&mut self, now_ns: u64) {
        self.counters.estops += 1;
        self.safety_estop = true;
        self.latch_estop(now_ns);
    }

    /// Zero thrust now, then a disarm; latched.
    fn latch_estop(&mut self, now_ns: u64) {
        let newly = !self.estop;
        self.estop = true;
        self.clear_requested = false;
        if self.want_armed || (newly && self.autopilot_armed == Some(true)) {
            self.request_arm(false);
        }
        // The zero setpoint goes out now, not at the next slot of the schedule.
        self.next_thrust_ns = self.next_thrust_ns.min(now_ns);
    }

    /// The process is going (SIGTERM, SIGINT): as [`Bridge::estop`], not counted as one, and
    /// never cleared.
    pub fn stop(&mut self, now_ns: u64) {
        let estops = self.counters.estops;
        self.estop(now_ns);
        self.counters.estops = estops;
    }

    /// Releases the e-stop, once its disarm is answered (or given up after the retries): a clear
    /// right behind an e-stop must not cancel the disarm before it went out. Nothing is armed by
    /// this: the next ThrustCommand with `armed = 1` arms (the controller sends one only after
    /// an operator's Stand).
    pub fn clear_estop(&mut self) {
        self.safety_estop = false;
        self.release_estop();
    }

    fn release_estop(&mut self) {
        if self.estop {
            self.clear_requested = true;
        }
    }

    /// Whether the e-stop is latched.
    pub fn estop_latched(&self) -> bool {
        self.estop
    }

    /// The autopilot failsafe parameter check.
    pub fn params(&self) -> &ParamCheck {
        &self.params
    }

    /// Whether an arm or disarm still waits for its COMMAND_ACK.
    pub fn arm_pending(&self) -> bool {
        self.arm.is_some()
    }

    fn request_arm(&mut self, arm: bool) {
        self.want_armed = arm;
        // A disarm must not wait behind an unanswered arm: it replaces it. An ACK still in flight
        // for the replaced command is then taken for the new one (same command id); the autopilot's
        // heartbeat armed flag tells the truth either way.
        let p1 = if arm { 1.0 } else { 0.0 };
        let what = if arm {
            "ARM_DISARM(arm)"
        } else {
            "ARM_DISARM(disarm)"
        };
        self.arm = Some(Pending::new(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [p1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            what,
        ));
    }

    /// Takes a decoded message (the decoder has already checked CRC, signature and system id).
    pub fn on_mavlink(&mut self, header: &MavHeader, msg: &MavMessage, now_ns: u64) {
        let from_autopilot = header.system_id == u32::from(self.cfg.target_system)
            && header.component_id == self.cfg.target_component;
        if !from_autopilot {
            self.counters.ignored += 1;
            return;
        }
        match msg {
            MavMessage::HEARTBEAT(hb) => self.on_heartbeat(hb, now_ns),
            MavMessage::COMMAND_ACK(ack) => self.on_ack(ack, now_ns),
            MavMessage::ATTITUDE_QUATERNION(a) => self.on_attitude(a, now_ns),
            MavMessage::HIGHRES_IMU(imu) => self.on_imu(imu, now_ns),
            MavMessage::PARAM_VALUE(v) => {
                if self.params.on_param_value(v) && self.params.confirmed() {
                    // A command that asked to arm while the check ran arms now.
                    self.update_arm();
                }
            }
            _ => self.counters.ignored += 1,
        }
    }

    fn on_heartbeat(&mut self, hb: &HEARTBEAT_DATA, now_ns: u64) {
        let was_alive = self.link_alive(now_ns);
        let lost_before = self.last_heartbeat_ns.is_some() && !was_alive;
        self.last_heartbeat_ns = Some(now_ns);
        self.autopilot_armed = Some(
            hb.base_mode
                .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
        );
        // (Re)acquired: ask for the streams again if a request failed (e.g. sent before the
        // autopilot was up), or if the link was lost (it may have rebooted and forgotten them).
        let sequence_idle = self.interval.is_none() && self.interval_next >= 2;
        if !was_alive && sequence_idle && (lost_before || self.intervals_failed) {
            self.interval_next = 0;
            self.intervals_failed = false;
        }
    }

    fn on_ack(&mut self, ack: &COMMAND_ACK_DATA, now_ns: u64) {
        // ACK extension fields: 0 when the autopilot does not fill them.
        let for_other = (ack.target_system != 0 && ack.target_system != self.cfg.system_id)
            || (ack.target_component != 0 && ack.target_component != self.cfg.component_id);
        if for_other {
            self.counters.ignored += 1;
            return;
        }
        let ok = ack.result == MavResult::MAV_RESULT_ACCEPTED;
        let in_progress = ack.result == MavResult::MAV_RESULT_IN_PROGRESS;
        if ack.command == MavCmd::MAV_CMD_DO_SET_ACTUATOR {
            if !ok && !in_progress {
                self.counters.thrust_refused += 1;
                self.fail(
                    now_ns,
                    format_args!("DO_SET_ACTUATOR refused: {:?}", ack.result),
                );
            }
            return;
        }
        let slot = if ack.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM {
            &mut self.arm
        } else if ack.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL {
            &mut self.interval
        } else {
            self.counters.ignored += 1;
            return;
        };
        let Some(p) = slot.as_mut() else {
            // A late ACK for a command already answered or given up.
            return;
        };
        if in_progress {
            // The autopilot is working on it: restart the wait, do not retransmit yet.
            p.sent_ns = Some(now_ns);
            return;
        }
        let what = p.what;
        *slot = None;
        if !ok {
            self.counters.cmd_refused += 1;
            if ack.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL {
                self.intervals_failed = true;
            }
            self.fail(now_ns, format_args!("{what} refused: {:?}", ack.result));
        }
    }

    fn fail(&mut self, now_ns: u64, args: core::fmt::Arguments<'_>) {
        self.failure.set(args);
        self.failure_ns = Some(now_ns);
    }

    fn on_attitude(&mut self, a: &ATTITUDE_QUATERNION_DATA, now_ns: u64) {
        let q = [a.q1, a.q2, a.q3, a.q4].map(f64::from);
        let rates = vec_frd_to_ours([a.rollspeed, a.pitchspeed, a.yawspeed].map(f64::from));
        let rates_ok = rates
            .iter()
            .all(|r| r.is_finite() && r.abs() <= MAX_BODY_RATE);
        match normalised(q, QUAT_NORM_TOLERANCE) {
            Some(q) if rates_ok => {
                self.attitude = Some(Attitude {
                    q: quat_frd_ned_to_ours(q),
                    rates,
                    rx_ns: now_ns,
                });
                self.body_fresh = true;
            }
            _ => self.counters.telemetry_invalid += 1,
        }
    }

    fn on_imu(&mut self, imu: &HIGHRES_IMU_DATA, now_ns: u64) {
        let acc = HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_XACC
            | HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_YACC
            | HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_ZACC;
        if !imu.fields_updated.contains(acc) {
            // Nothing new for us in this one (the flags say which fields were updated).
            return;
        }
        let f = vec_frd_to_ours([imu.xacc, imu.yacc, imu.zacc].map(f64::from));
        if f.iter()
            .all(|x| x.is_finite() && x.abs() <= MAX_SPECIFIC_FORCE)
        {
            self.imu = Some(Imu {
                specific_force: f,
                rx_ns: now_ns,
            });
            self.body_fresh = true;
        } else {
            self.counters.telemetry_invalid += 1;
        }
    }

    /// Whether the autopilot's heartbeat arrived within `heartbeat_timeout_ms`.
    pub fn link_alive(&self, now_ns: u64) -> bool {
        self.last_heartbeat_ns
            .is_some_and(|t| now_ns.saturating_sub(t) < self.cfg.heartbeat_timeout_ns)
    }

    /// The autopilot's armed flag from its last heartbeat (`None` before the first one).
    pub fn autopilot_armed(&self) -> Option<bool> {
        self.autopilot_armed
    }

    /// Whether the bridge currently wants the EDFs armed.
    pub fn wants_armed(&self) -> bool {
        self.want_armed
    }

    /// The thrust failsafe state.
    pub fn failsafe(&self) -> Failsafe {
        self.failsafe
    }

    /// Everything due at `now_ns`: heartbeat, command (re)transmissions, thrust. Never allocates.
    pub fn poll(&mut self, now_ns: u64) -> Outbox {
        let mut out = Outbox::default();
        self.supervise(now_ns);
        if now_ns >= self.next_heartbeat_ns {
            out.push(self.heartbeat());
            self.next_heartbeat_ns =
                advance(self.next_heartbeat_ns, self.cfg.heartbeat_period_ns, now_ns);
        }
        // Thrust before the arm command: an e-stop's or a stop's zero goes out ahead of its
        // disarm (a setpoint ahead of an arm is ignored by the still disarmed autopilot).
        if now_ns >= self.next_thrust_ns {
            out.push(self.thrust_message());
            self.counters.thrust_sent += 1;
            self.next_thrust_ns = advance(self.next_thrust_ns, self.cfg.thrust_period_ns, now_ns);
        }
        if let Some(m) = self.service(now_ns, true) {
            out.push(m);
        }
        if self.clear_requested && self.arm.is_none() {
            self.clear_requested = false;
            self.estop = false;
            // Commands from before the e-stop are stale: the next one decides.
            self.newest = None;
        }
        if self.link_alive(now_ns) {
            let target = (self.cfg.target_system, self.cfg.target_component);
            let (timeout, retries) = (self.cfg.ack_timeout_ns, self.cfg.command_retries);
            if let Some(m) = self.params.poll(now_ns, timeout, retries, target) {
                out.push(m);
            }
        } else {
            self.params.pause();
        }
        let mut interval = self.service(now_ns, false);
        if interval.is_none() && self.interval.is_none() && self.interval_next < 2 {
            // The previous request is answered or given up: the next one goes out now.
            self.start_next_interval();
            interval = self.service(now_ns, false);
        }
        if let Some(m) = interval {
            out.push(m);
        }
        out
    }

    fn start_next_interval(&mut self) {
        let (id, us, what) = if self.interval_next == 0 {
            (
                31.0,
                self.cfg.attitude_interval_us,
                "SET_MESSAGE_INTERVAL(ATTITUDE_QUATERNION)",
            )
        } else {
            (
                105.0,
                self.cfg.imu_interval_us,
                "SET_MESSAGE_INTERVAL(HIGHRES_IMU)",
            )
        };
        self.interval_next += 1;
        // param7 = 0: send the stream to the requester's address (common.xml, response target).
        self.interval = Some(Pending::new(
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            [id, us, 0.0, 0.0, 0.0, 0.0, 0.0],
            what,
        ));
    }

    /// The earliest time at which [`Bridge::poll`] has something to send (a loop sleeps until then
    /// or until bytes arrive). Thrust runs continuously, so this is at most one thrust period away.
    pub fn next_deadline(&self) -> u64 {
        let mut t = self.next_thrust_ns.min(self.next_heartbeat_ns);
        for p in [self.arm.as_ref(), self.interval.as_ref()]
            .into_iter()
            .flatten()
        {
            t = t.min(p.sent_ns.map_or(0, |s| s + self.cfg.ack_timeout_ns));
        }
        if let Some(d) = self.params.deadline(self.cfg.ack_timeout_ns) {
            t = t.min(d);
        }
        t
    }

    /// Failsafes and link supervision.
    fn supervise(&mut self, now_ns: u64) {
        let alive = self.link_alive(now_ns);
        if self.link_was_alive && !alive {
            self.counters.link_lost += 1;
        }
        self.link_was_alive = alive;
        let quiet = now_ns.saturating_sub(self.last_command_ns);
        if quiet >= self.cfg.disarm_timeout_ns {
            if self.failsafe != Failsafe::Disarmed {
                self.failsafe = Failsafe::Disarmed;
                if self.want_armed {
                    self.counters.failsafe_disarm += 1;
                    self.request_arm(false);
                    self.rearm_needs_release = true;
                }
            }
        } else if quiet >= self.cfg.thrust_timeout_ns && self.failsafe == Failsafe::None {
            self.failsafe = Failsafe::ZeroThrust;
            // Only a stop of commands that were flowing is an event; silence from start is not.
            if self.newest.is_some() {
                self.counters.failsafe_zero += 1;
            }
        }
    }

    /// Sends or retransmits the arm (`arm = true`) or interval command, or gives it up.
    fn service(&mut self, now_ns: u64, arm: bool) -> Option<MavMessage> {
        let (retries, ack_timeout) = (self.cfg.command_retries, self.cfg.ack_timeout_ns);
        let slot = if arm {
            &mut self.arm
        } else {
            &mut self.interval
        };
        let p = slot.as_mut()?;
        if let Some(sent) = p.sent_ns {
            if now_ns.saturating_sub(sent) < ack_timeout {
                return None;
            }
            if p.transmissions > retries {
                let (what, n) = (p.what, p.transmissions);
                *slot = None;
                self.counters.cmd_timeout += 1;
                if !arm {
                    self.intervals_failed = true;
                }
                self.fail(
                    now_ns,
                    format_args!("{what}: no COMMAND_ACK after {n} transmissions"),
                );
                return None;
            }
            self.counters.cmd_retransmit += 1;
        }
        let confirmation = p.transmissions;
        p.transmissions = p.transmissions.saturating_add(1);
        p.sent_ns = Some(now_ns);
        let (command, params) = (p.command, p.params);
        Some(self.command_long(command, params, confirmation))
    }

    fn command_long(&self, command: MavCmd, p: [f32; 7], confirmation: u8) -> MavMessage {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            param5: p[4],
            param6: p[5],
            param7: p[6],
            command,
            target_system: self.cfg.target_system,
            target_component: self.cfg.target_component,
            confirmation,
        })
    }

    fn heartbeat(&self) -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: self.cfg.heartbeat_type,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            // Explicitly empty: mavlink 0.21's MavModeFlag::default() is SAFETY_ARMED.
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: MAVLINK_VERSION,
        })
    }

    /// The thrust per EDF to send now: the newest command's, or zero (failsafe, not armed, none yet).
    pub fn thrust_to_send(&self) -> [f64; THRUSTERS] {
        match self.newest {
            Some(c) if self.failsafe == Failsafe::None && self.want_armed => c.thrust_n,
            _ => [0.0; THRUSTERS],
        }
    }

    fn thrust_message(&self) -> MavMessage {
        let thrust = self.thrust_to_send();
        let cal = &self.cfg.calibration;
        match self.cfg.backend {
            MavBackend::Px4 => {
                // NaN = leave that output unchanged; param7 = actuator set 0 (outputs 1..6).
                let mut p = [
                    f32::NAN,
                    f32::NAN,
                    f32::NAN,
                    f32::NAN,
                    f32::NAN,
                    f32::NAN,
                    0.0,
                ];
                for (i, t) in thrust.iter().enumerate() {
                    let c = cal.command(*t).clamp(0.0, 1.0);
                    p[usize::from(self.cfg.actuator_index[i]) - 1] = (2.0 * c - 1.0) as f32;
                }
                self.command_long(MavCmd::MAV_CMD_DO_SET_ACTUATOR, p, 0)
            }
            MavBackend::Ardupilot => {
                let mut ch = [u16::MAX; 18];
                for (i, t) in thrust.iter().enumerate() {
                    // UINT16_MAX means "ignore": a PWM never reaches it.
                    let pwm = cal.command(*t).round().clamp(0.0, f64::from(u16::MAX - 2));
                    ch[usize::from(self.cfg.rc_channel[i]) - 1] = pwm as u16;
                }
                MavMessage::RC_CHANNELS_OVERRIDE(rc_override(
                    ch,
                    self.cfg.target_system,
                    self.cfg.target_component,
                ))
            }
        }
    }

    /// The newest BodyState, when new telemetry arrived since the last call, the autopilot link is
    /// alive and the attitude is fresh; else `None`. Orientation and rates come from
    /// ATTITUDE_QUATERNION, specific force from HIGHRES_IMU (valid only while fresh); position and
    /// velocity are never valid. The stamp is the reception time of the newest sample used.
    pub fn body_state(&mut self, now_ns: u64) -> Option<BodyState> {
        if !self.body_fresh || !self.link_alive(now_ns) {
            return None;
        }
        let fresh = |rx: u64| now_ns.saturating_sub(rx) <= self.cfg.sample_timeout_ns;
        let att = self.attitude.filter(|a| fresh(a.rx_ns))?;
        self.body_fresh = false;
        let imu = self.imu.filter(|i| fresh(i.rx_ns));
        let mut s = BodyState::zeroed();
        s.orientation = att.q;
        s.angular_velocity = att.rates;
        s.valid = body_valid::ORIENTATION | body_valid::ANGULAR_VELOCITY;
        let mut stamp = att.rx_ns;
        if let Some(i) = imu {
            s.specific_force = i.specific_force;
            s.valid |= body_valid::SPECIFIC_FORCE;
            stamp = stamp.max(i.rx_ns);
        }
        s.header = Header::new(Source::Hardware, self.epoch, self.body_seq, stamp);
        if s.validate().is_err() {
            self.counters.telemetry_invalid += 1;
            return None;
        }
        self.body_seq += 1;
        Some(s)
    }

    /// Health now: Starting until the first autopilot heartbeat (Fault if none within
    /// `heartbeat_timeout_ms`), Fault when it is lost, Warning after a command failure (for
    /// [`FAILURE_WARNING_NS`]), during a thrust failsafe, or while the autopilot's armed flag
    /// disagrees with ours for longer than the command retries take.
    pub fn health(&self, now_ns: u64) -> Health {
        self.assess(now_ns).0
    }

    /// Health and the one-line detail (also written into NodeStatus by [`Bridge::fill_status`]).
    pub fn status(&mut self, now_ns: u64) -> (Health, &str) {
        let (h, reason) = self.assess(now_ns);
        match reason {
            Reason::None => self.detail.set(format_args!("")),
            Reason::NoHeartbeat => self.detail.set(format_args!(
                "no autopilot heartbeat from {}/{} for {} ms",
                self.cfg.target_system,
                self.cfg.target_component,
                self.cfg.heartbeat_timeout_ns / 1_000_000
            )),
            Reason::Failure => {
                let f = self.failure;
                self.detail.set(format_args!("{}", f.as_str()));
            }
            Reason::Failsafe(Failsafe::Disarmed) => self.detail.set(format_args!(
                "no ThrustCommand for {} ms: disarmed",
                self.cfg.disarm_timeout_ns / 1_000_000
            )),
            Reason::Failsafe(_) => self.detail.set(format_args!(
                "no ThrustCommand for {} ms: zero thrust",
                self.cfg.thrust_timeout_ns / 1_000_000
            )),
            Reason::EStop => self.detail.set(format_args!(
                "e-stop latched: zero thrust, disarmed; clear, then arm again"
            )),
            Reason::ParamsFailed(f) => self.detail.set(format_args!("arm refused: {f}")),
            Reason::ParamsChecking(n) => self.detail.set(format_args!(
                "arm waits: {n} of {} autopilot failsafe parameters confirmed",
                self.params.len()
            )),
            Reason::ArmMismatch(want) => self.detail.set(format_args!(
                "autopilot {} but the controller asks {}",
                if want { "disarmed" } else { "armed" },
                if want { "armed" } else { "disarmed" }
            )),
        }
        (h, self.detail.as_str())
    }

    fn assess(&self, now_ns: u64) -> (Health, Reason) {
        if !self.link_alive(now_ns) {
            let grace = self.last_heartbeat_ns.is_none()
                && now_ns.saturating_sub(self.started_ns) < self.cfg.heartbeat_timeout_ns;
            return if grace {
                (Health::Starting, Reason::None)
            } else {
                (Health::Fault, Reason::NoHeartbeat)
            };
        }
        if self.estop {
            return (Health::Warning, Reason::EStop);
        }
        let requested = self.newest.is_some_and(|c| c.armed == 1);
        match self.params.state() {
            ParamState::Failed(f) => return (Health::Fault, Reason::ParamsFailed(f)),
            ParamState::Checking { confirmed } if requested => {
                return (Health::Warning, Reason::ParamsChecking(confirmed));
            }
            _ => {}
        }
        if self
            .failure_ns
            .is_some_and(|t| now_ns.saturating_sub(t) < FAILURE_WARNING_NS)
        {
            return (Health::Warning, Reason::Failure);
        }
        if self.failsafe != Failsafe::None && self.newest.is_some() {
            return (Health::Warning, Reason::Failsafe(self.failsafe));
        }
        let settle = self.cfg.ack_timeout_ns * (u64::from(self.cfg.command_retries) + 2);
        let settled = now_ns.saturating_sub(self.last_command_ns.max(self.started_ns)) > settle
            && self.arm.is_none();
        if settled
            && self.autopilot_armed.is_some_and(|a| a != self.want_armed)
            && self.newest.is_some()
        {
            return (Health::Warning, Reason::ArmMismatch(self.want_armed));
        }
        (Health::Ok, Reason::None)
    }
}

#[derive(Debug, Clone, Copy)]
enum Reason {
    None,
    NoHeartbeat,
    Failure,
    Failsafe(Failsafe),
    ArmMismatch(bool),
    EStop,
    ParamsFailed(crate::params::ParamFailure),
    ParamsChecking(usize),
}

fn rc_override(
    ch: [u16; 18],
    target_system: u8,
    target_component: u8,
) -> RC_CHANNELS_OVERRIDE_DATA {
    RC_CHANNELS_OVERRIDE_DATA {
        chan1_raw: ch[0],
        chan2_raw: ch[1],
        chan3_raw: ch[2],
        chan4_raw: ch[3],
        chan5_raw: ch[4],
        chan6_raw: ch[5],
        chan7_raw: ch[6],
        chan8_raw: ch[7],
        target_system,
        target_component,
        chan9_raw: ch[8],
        chan10_raw: ch[9],
        chan11_raw: ch[10],
        chan12_raw: ch[11],
        chan13_raw: ch[12],
        chan14_raw: ch[13],
        chan15_raw: ch[14],
        chan16_raw: ch[15],
        chan17_raw: ch[16],
        chan18_raw: ch[17],
    }
}

/// The next deadline of a periodic timer: one period on, or one period from now after an overrun
/// (resynchronise instead of bursting, docs/architecture.md "Time").
fn advance(next: u64, period: u64, now: u64) -> u64 {
    let n = next + period;
    if n <= now { now + period } else { n }
}

/// The NodeStatus counters of the bridge process: link drops, bridge events, send errors, and
/// `estop` (1 while the e-stop is latched: `husky estop` reads it as the bridge's
/// confirmation). Twelve slots (`ipc_types::STATUS_COUNTERS`); the full sets stay available
/// from [`crate::Decoder::counters`] and [`Bridge::counters`].
pub fn status_counters(
    rx: &crate::DecodeCounters,
    b: &BridgeCounters,
    tx_errors: u64,
    estop: bool,
) -> [Counter; ipc_types::STATUS_COUNTERS] {
    [
        Counter::new("rx_frames", rx.frames),
        Counter::new("rx_bad_crc", rx.bad_crc + rx.truncated),
        Counter::new("rx_garbage_bytes", rx.garbage_bytes + rx.overflow_bytes),
        // Frames dropped as not ours: MAVLink 1, or from another system.
        Counter::new("rx_ignored", rx.mavlink1 + rx.wrong_system),
        Counter::new("estop", u64::from(estop)),
        Counter::new("rx_unsigned", rx.unsigned),
        Counter::new("rx_bad_signature", rx.bad_signature),
        Counter::new("rx_bad_data", rx.bad_payload + b.telemetry_invalid),
        Counter::new("thrust_invalid", b.thrust_invalid),
        Counter::new(
            "cmd_failed",
            b.cmd_refused + b.cmd_timeout + b.thrust_refused,
        ),
        Counter::new(
            "failsafes",
            b.failsafe_zero + b.failsafe_disarm + b.link_lost,
        ),
        Counter::new("tx_errors", tx_errors),
    ]
}

impl Bridge {
    /// Writes health, detail and the counters into `status` (the process adds its loop statistics).
    pub fn fill_status(
        &mut self,
        now_ns: u64,
        rx: &crate::DecodeCounters,
        tx_errors: u64,
        status: &mut ipc_types::NodeStatus,
    ) {
        let counters = status_counters(rx, &self.counters, tx_errors, self.estop);
        let (health, detail) = self.status(now_ns);
        status.health = health as u32;
        status.set_detail(detail);
        status.counters = counters;
    }
}
