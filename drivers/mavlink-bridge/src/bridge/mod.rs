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

use ipc_types::{
    BodyState, Header, MAX_BODY_RATE, MAX_SPECIFIC_FORCE, Message, Source, ThrustCommand,
    ValidationError, body_valid,
};
use mavlink::MavHeader;
use mavlink::dialects::common::*;

use crate::frames::{normalised, quat_frd_ned_to_ours, vec_frd_to_ours};
use crate::params::ParamCheck;

mod config;
mod messages;
mod status;

pub use config::{BridgeConfig, BridgeError};
pub use messages::Outbox;
pub use status::status_counters;

/// How far a received quaternion's norm may be from 1 before it is refused as garbage
/// (float32 from the autopilot is unit to ~1e-7; it is renormalised in f64 either way).
pub const QUAT_NORM_TOLERANCE: f64 = 1e-3;
/// A command failure keeps the node in Warning this long, so that a 1 Hz status reader sees it.
pub const FAILURE_WARNING_NS: u64 = 10_000_000_000;
/// Most messages one [`Bridge::poll`] emits: heartbeat, interval request, arm, thrust, spare.
pub const OUTBOX_CAPACITY: usize = 8;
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
}

/// The next deadline of a periodic timer: one period on, or one period from now after an overrun
/// (resynchronise instead of bursting, docs/architecture.md "Time").
fn advance(next: u64, period: u64, now: u64) -> u64 {
    let n = next + period;
    if n <= now { now + period } else { n }
}
