//! A simulated Pixhawk, sans-I/O: datagrams and time in, datagrams and fan thrusts out. With
//! [`SimPixhawkLink`] it stands behind the MAVLink UDP link of `husky mavlink-bridge` the way a
//! Pixhawk stands behind the serial port, so the real bridge closes the loop with the plant's
//! physics (issue 17, docs/sim-pixhawk.md). It speaks MAVLink 2 with the crate's own
//! [`codec`](crate::codec) and models what the bridge relies on from PX4 (v1.14+) or ArduPilot
//! (Copter 4.x), chosen by `mavlink.backend`:
//!
//! - **HEARTBEAT** at 1 Hz from `target_system`/`target_component`, `MAV_AUTOPILOT_PX4` or
//!   `MAV_AUTOPILOT_ARDUPILOTMEGA`, `MAV_MODE_FLAG_SAFETY_ARMED` while armed.
//! - **COMMAND_LONG**, each answered with a COMMAND_ACK to its sender:
//!   `MAV_CMD_COMPONENT_ARM_DISARM` (param1 > 0.5 arms; ArduPilot refuses to arm, FAILED, during
//!   its RC failsafe), `MAV_CMD_SET_MESSAGE_INTERVAL` (ATTITUDE_QUATERNION and HIGHRES_IMU; other
//!   ids UNSUPPORTED; interval -1 or 0 stops the stream, the streams are off until asked for) and,
//!   for px4, `MAV_CMD_DO_SET_ACTUATOR`; every other command is UNSUPPORTED.
//! - **Parameters** (PARAM_SET, PARAM_REQUEST_READ by name or index, PARAM_REQUEST_LIST, each
//!   answered with PARAM_VALUE): the failsafe parameters the bridge sets (`crate::params`), at the
//!   firmware's defaults until set, in the firmware's encoding (PX4 integers bytewise, ArduPilot
//!   C-cast). An unknown name gets no answer, as on both firmwares.
//! - **Telemetry** at the requested intervals from the plant sample of each [`SimPixhawk::tick`]
//!   ([`PlantImu`], our frames: quaternion body -> world with z up, body x forward / y left /
//!   z up), converted to the autopilot's frames with [`crate::frames`] (the inverse of what the
//!   bridge applies, `q_NED/FRD = (w, x, -y, -z)`, `v_FRD = (x, -y, -z)`):
//!   ATTITUDE_QUATERNION (orientation and body rates of the newest sample) and HIGHRES_IMU (the
//!   specific force averaged over the samples since the previous HIGHRES_IMU, as PX4's
//!   delta-velocity IMU integration does; the newest body rate; accelerometer and gyro fields
//!   flagged updated). Noise: the plant's BodyState already carries the `sim.imu` errors when
//!   `sim.imu.noise` is on (`husky-plant-sim`'s `imu.rs`, the one model of them), so the robot
//!   process hands that BodyState over ([`PlantImu::from_body_state`]) and nothing is added here.
//!   The average keeps the noise density: 2 kHz samples of density `N` averaged over 4 ms have
//!   the standard deviation `N / sqrt(4 ms)` of a 250 Hz IMU.
//! - **Thrust**: px4 DO_SET_ACTUATOR param1..6 (actuator set 1..6 when param7 rounds to 0; NaN
//!   leaves an output unchanged; values clamped to -1..1) or ArduPilot RC_CHANNELS_OVERRIDE
//!   (PWM per channel; UINT16_MAX ignores a channel, and so does 0 on channels 9..18). Fan `k`
//!   reads output `actuator_index[k]` (px4, command `c = (v + 1) / 2`) or channel `rc_channel[k]`
//!   (ArduPilot, output n follows RC channel n as with SERVOn_FUNCTION = RCINnScaled), and its
//!   commanded thrust is the inverse of the calibration table
//!   ([`Calibration::thrust`](crate::calibration::Calibration::thrust)): `T* = cal^-1(c)`.
//! - **Fan lag**: each EDF's thrust follows its commanded thrust through a first-order lag with
//!   the time constant `tau = sim.fan_lag_ms`, `dT/dt = (T* - T) / tau`, integrated exactly for a
//!   commanded thrust held between events: `T(t1) = T* + (T(t0) - T*) exp(-(t1 - t0) / tau)`.
//!   Every received datagram and every tick first advances the lag to its own time, so a
//!   command takes effect at the time it was received (`tau = 0`: no lag).
//!
//! Autopilot-side behaviour of the fan outputs (as `tests/peer/fake_pixhawk.py` models it and
//! docs/mavlink-bridge.md explains):
//! - px4: an actuator-set output keeps its last value with no timeout. Disarmed, every output is
//!   at its disarmed value (0 N), unless `COM_PREARM_MODE = 2`, with which outputs keep their
//!   value. The data-link-loss failsafe watches GCS heartbeats (`MAV_TYPE_GCS` only): armed, with
//!   `NAV_DLL_ACT = 6` (Disarm), once a GCS heartbeat has been seen, more than
//!   `COM_DL_LOSS_T + COM_FAIL_ACT_T` s after the last one it disarms.
//! - ArduPilot: RC overrides are taken only from the system `SYSID_MYGCS`, and not at all with
//!   `RC_OVERRIDE_TIME = 0`. With no RC receiver the channels keep their last override after
//!   `RC_OVERRIDE_TIME` (`RC_Channel::update` leaves `radio_in` alone), so its expiry alone
//!   changes nothing at the outputs. The RC failsafe (`FS_THR_ENABLE != 0`) starts while armed
//!   [`RC_FAILSAFE_NS`] (1 s: Copter's `FS_RADIO_RC_OVERRIDE_TIMEOUT_MS`, and the default
//!   `RC_FS_TIMEOUT` once the overrides expired) after the last override: the outputs whose bit
//!   is set in `SERVO_RC_FS_MSK` go to trim (0 N) and it disarms. A new override ends it.
//!   RCIN pass-through outputs do not depend on the armed state on ArduPilot: disarmed, the fans
//!   follow the overrides (the bridge sends zero thrust whenever it is not armed).
//!
//! Not modelled: flight modes and the other failsafe actions (NAV_DLL_ACT other than 6 does
//! nothing here; COM_DLL_EXCEPT is stored, not used), pre-arm checks (arming always succeeds
//! except in ArduPilot's RC failsafe), an RC receiver, PX4's termination and failsafe PWM values,
//! PWM limits and ESC rate limits (beyond the lag), a link bandwidth limit on the streams (an
//! interval shorter than the tick period gives one message per tick), the gyro's low-pass filter
//! and the EKF's dynamics (the orientation is the plant's, plus the `sim.imu` attitude error),
//! magnetometer and barometer (fixed values, flagged not updated), other GCSs, MAVLink routing,
//! mission and parameter storage across restarts. Only frames from the bridge's system id
//! (`mavlink.system_id`) are decoded.
//!
//! Real-time: the tick and the receive path never allocate, block or log (buffers are allocated
//! in [`SimPixhawk::new`]); frames that do not fit the fixed output buffer are dropped and counted.
//! Time is `now_ns`, nanoseconds of any monotonic clock (CLOCK_MONOTONIC in the robot process).

use husky_config::MavBackend;
use ipc_types::{BodyState, THRUSTERS};
use mavlink::MavHeader;
use mavlink::dialects::common::*;

use crate::codec::{Decoder, DecoderConfig, Encoder, MAX_FRAME, MAX_PUSH};
use crate::frames::{quat_ours_to_frd_ned, vec_ours_to_frd};

mod config;
mod link;
mod params;

pub use config::{SimPixhawkConfig, SimPixhawkError};
pub use link::{MAX_DATAGRAMS_PER_POLL, SimPixhawkLink};
use params::{
    AP_FS_THR_ENABLE, AP_RC_OVERRIDE_TIME, AP_SERVO_RC_FS_MSK, AP_SYSID_MYGCS, PX4_COM_DL_LOSS_T,
    PX4_COM_FAIL_ACT_T, PX4_COM_PREARM_MODE, PX4_NAV_DLL_ACT, SimParam, default_params,
};

/// Bytes of the output buffer (frames waiting for [`SimPixhawk::drain`]).
pub const OUT_BYTES: usize = 8192;
/// Frames the output buffer holds.
pub const OUT_FRAMES: usize = 64;
/// ArduPilot: time without an RC override before the RC failsafe (module docs).
pub const RC_FAILSAFE_NS: u64 = 1_000_000_000;
/// PX4 and ArduPilot send their HEARTBEAT at 1 Hz.
pub const HEARTBEAT_PERIOD_NS: u64 = 1_000_000_000;
/// Most parameters a firmware table holds.
pub const MAX_SIM_PARAMS: usize = 8;
/// ATTITUDE_QUATERNION message id.
pub const ATTITUDE_QUATERNION_ID: u32 = 31;
/// HIGHRES_IMU message id.
pub const HIGHRES_IMU_ID: u32 = 105;
/// The outputs of one DO_SET_ACTUATOR (actuator set 1..6).
const ACTUATOR_OUTPUTS: usize = 6;
/// RC channels of RC_CHANNELS_OVERRIDE.
const RC_CHANNELS: usize = 18;
/// PX4's NAV_DLL_ACT value "Disarm".
const NAV_DLL_DISARM: f32 = 6.0;

/// The plant's IMU quantities of one tick, in our frames (docs/model.md section 1): what a
/// BodyState carries (with the `sim.imu` errors when they are on).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantImu {
    /// Orientation, quaternion `[w, x, y, z]`, body -> world (x forward, y left, z up).
    pub orientation: [f64; 4],
    /// Body angular velocity in the body frame, rad/s.
    pub angular_velocity: [f64; 3],
    /// Specific force (acceleration minus gravity) in the body frame, m/s^2: +g along z at rest.
    pub specific_force: [f64; 3],
}

impl PlantImu {
    /// Level and at rest.
    pub const LEVEL_AT_REST: Self = Self {
        orientation: [1.0, 0.0, 0.0, 0.0],
        angular_velocity: [0.0; 3],
        specific_force: [0.0, 0.0, 9.81],
    };

    /// The IMU part of a BodyState (the plant's `sample()`; it carries the `sim.imu` errors).
    pub fn from_body_state(b: &BodyState) -> Self {
        Self {
            orientation: b.orientation,
            angular_velocity: b.angular_velocity,
            specific_force: b.specific_force,
        }
    }
}

/// What the simulated Pixhawk counted since start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SimCounters {
    /// COMMAND_LONGs for us.
    pub commands: u64,
    /// Thrust messages taken (DO_SET_ACTUATOR / RC_CHANNELS_OVERRIDE).
    pub thrust_messages: u64,
    /// RC overrides refused (not from SYSID_MYGCS, or overrides disabled).
    pub overrides_refused: u64,
    /// PARAM_SETs that changed a parameter.
    pub params_set: u64,
    /// Messages not for us or not handled.
    pub ignored: u64,
    /// Disarms by a failsafe (px4 data link loss, ArduPilot RC failsafe).
    pub failsafe_disarms: u64,
    /// Frames dropped because the output buffer was full.
    pub out_overflow: u64,
    /// Frames encoded.
    pub frames_out: u64,
    /// ATTITUDE_QUATERNIONs queued (each carries the orientation of the tick's plant sample).
    pub attitude_messages: u64,
}

/// A telemetry stream: off, or its interval and next due time.
#[derive(Debug, Clone, Copy)]
struct Stream {
    interval_ns: Option<u64>,
    next_ns: u64,
}

/// The simulated Pixhawk. See the module documentation.
pub struct SimPixhawk {
    cfg: SimPixhawkConfig,
    decoder: Decoder,
    encoder: Encoder,
    out: Box<[u8; OUT_BYTES]>,
    out_len: usize,
    out_ends: [u16; OUT_FRAMES],
    out_frames: usize,
    boot_ns: u64,
    signing_at_boot: u64,
    armed: bool,
    params: [SimParam; MAX_SIM_PARAMS],
    n_params: usize,
    next_heartbeat_ns: u64,
    attitude: Stream,
    imu: Stream,
    latest: PlantImu,
    force_sum: [f64; 3],
    force_n: u32,
    actuator: [f32; ACTUATOR_OUTPUTS],
    rc: [u16; RC_CHANNELS],
    last_gcs_heartbeat_ns: Option<u64>,
    last_override_ns: Option<u64>,
    rc_failsafe: bool,
    fans: [f64; THRUSTERS],
    fans_ns: u64,
    counters: SimCounters,
}

impl core::fmt::Debug for SimPixhawk {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("SimPixhawk")
            .field("backend", &self.cfg.backend)
            .field("armed", &self.armed)
            .field("fans", &self.fans)
            .field("counters", &self.counters)
            .finish()
    }
}

impl SimPixhawk {
    /// A Pixhawk booted at `now_ns`, disarmed, fans still, streams off. `signing_clock` is the
    /// MAVLink signing clock at `now_ns` ([`signing_timestamp_now`]; any value with signing off).
    /// Allocates its buffers here, once.
    pub fn new(cfg: SimPixhawkConfig, now_ns: u64, signing_clock: u64) -> Self {
        let (params, n_params) = default_params(cfg.backend);
        let key = cfg.signing.as_ref().map(|(k, _)| k.clone());
        Self {
            decoder: Decoder::new(DecoderConfig {
                expected_system: cfg.gcs_system,
                signing: key,
            }),
            encoder: Encoder::new(cfg.system_id, cfg.component_id, cfg.signing.clone()),
            cfg,
            out: Box::new([0u8; OUT_BYTES]),
            out_len: 0,
            out_ends: [0; OUT_FRAMES],
            out_frames: 0,
            boot_ns: now_ns,
            signing_at_boot: signing_clock,
            armed: false,
            params,
            n_params,
            next_heartbeat_ns: now_ns,
            attitude: Stream {
                interval_ns: None,
                next_ns: now_ns,
            },
            imu: Stream {
                interval_ns: None,
                next_ns: now_ns,
            },
            latest: PlantImu::LEVEL_AT_REST,
            force_sum: [0.0; 3],
            force_n: 0,
            actuator: [f32::NAN; ACTUATOR_OUTPUTS],
            rc: [0; RC_CHANNELS],
            last_gcs_heartbeat_ns: None,
            last_override_ns: None,
            rc_failsafe: false,
            fans: [0.0; THRUSTERS],
            fans_ns: now_ns,
            counters: SimCounters::default(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &SimPixhawkConfig {
        &self.cfg
    }

    /// Whether it is armed.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// Power off (the robot process's way out): disarmed, every fan stopped at once.
    pub fn power_off(&mut self, now_ns: u64) {
        self.advance_fans(now_ns);
        self.armed = false;
        self.fans = [0.0; THRUSTERS];
    }

    /// ArduPilot: whether the RC failsafe is on.
    pub fn rc_failsafe(&self) -> bool {
        self.rc_failsafe
    }

    /// The counters.
    pub fn counters(&self) -> &SimCounters {
        &self.counters
    }

    /// What the decoder passed on and dropped.
    pub fn decode_counters(&self) -> &crate::DecodeCounters {
        self.decoder.counters()
    }

    /// The fan thrusts as of the last tick or datagram, N (EDF order of ThrustCommand).
    pub fn fan_thrust(&self) -> [f64; THRUSTERS] {
        self.fans
    }

    /// The interval of a stream (`ATTITUDE_QUATERNION_ID`, `HIGHRES_IMU_ID`), us; `None`: off.
    pub fn stream_interval_us(&self, message_id: u32) -> Option<u64> {
        match message_id {
            ATTITUDE_QUATERNION_ID => self.attitude.interval_ns.map(|n| n / 1000),
            HIGHRES_IMU_ID => self.imu.interval_ns.map(|n| n / 1000),
            _ => None,
        }
    }

    /// The thrust each fan is commanded to now, N (before the lag): zero where the outputs are
    /// at their disarmed, trim or unset value (module docs).
    pub fn commanded_thrust(&self) -> [f64; THRUSTERS] {
        let cal = &self.cfg.calibration;
        let mut t = [0.0; THRUSTERS];
        match self.cfg.backend {
            MavBackend::Px4 => {
                let live = self.armed || self.p(PX4_COM_PREARM_MODE) == 2.0;
                if !live {
                    return t;
                }
                for k in 0..THRUSTERS {
                    let v = self.actuator[usize::from(self.cfg.actuator_index[k]) - 1];
                    if !v.is_nan() {
                        t[k] = cal.thrust((f64::from(v) + 1.0) / 2.0);
                    }
                }
            }
            MavBackend::Ardupilot => {
                let mask = self.p(AP_SERVO_RC_FS_MSK) as i64;
                for k in 0..THRUSTERS {
                    let ch = usize::from(self.cfg.rc_channel[k]) - 1;
                    let trimmed = self.rc_failsafe && (mask >> ch) & 1 == 1;
                    let pwm = self.rc[ch];
                    if !trimmed && pwm != 0 {
                        t[k] = cal.thrust(f64::from(pwm));
                    }
                }
            }
        }
        t
    }

    /// Advances the fan lag to `now_ns` with the commanded thrust held since the last update.
    fn advance_fans(&mut self, now_ns: u64) {
        if now_ns <= self.fans_ns {
            return;
        }
        let dt = (now_ns - self.fans_ns) as f64 * 1e-9;
        self.fans_ns = now_ns;
        let target = self.commanded_thrust();
        if self.cfg.fan_lag_s <= 0.0 {
            self.fans = target;
            return;
        }
        let keep = (-dt / self.cfg.fan_lag_s).exp();
        for k in 0..THRUSTERS {
            self.fans[k] = target[k] + (self.fans[k] - target[k]) * keep;
        }
    }

    fn signing_clock(&self, now_ns: u64) -> u64 {
        self.signing_at_boot + now_ns.saturating_sub(self.boot_ns) / 10_000
    }

    /// Takes one received UDP datagram (any number of frames) at `now_ns`.
    pub fn receive(&mut self, datagram: &[u8], now_ns: u64) {
        self.advance_fans(now_ns);
        let clock = self.signing_clock(now_ns);
        let mut rest = datagram;
        loop {
            let n = rest.len().min(MAX_PUSH);
            let (chunk, tail) = rest.split_at(n);
            if tail.is_empty() {
                self.decoder.push_datagram(chunk);
            } else {
                self.decoder.push(chunk);
            }
            while let Some((h, m)) = self.decoder.next_message(clock) {
                self.on_message(&h, &m, now_ns);
            }
            if tail.is_empty() {
                break;
            }
            rest = tail;
        }
    }

    fn for_us(&self, target_system: u8, target_component: u8) -> bool {
        (target_system == self.cfg.system_id || target_system == 0)
            && (target_component == self.cfg.component_id || target_component == 0)
    }

    fn on_message(&mut self, h: &MavHeader, msg: &MavMessage, now_ns: u64) {
        match msg {
            MavMessage::HEARTBEAT(hb) => {
                if hb.mavtype == MavType::MAV_TYPE_GCS {
                    self.last_gcs_heartbeat_ns = Some(now_ns);
                }
            }
            MavMessage::COMMAND_LONG(c) if self.for_us(c.target_system, c.target_component) => {
                self.counters.commands += 1;
                let result = self.on_command(c, h, now_ns);
                let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                    command: c.command,
                    result,
                    progress: 0,
                    result_param2: 0,
                    target_system: h.system_id as u8,
                    target_component: h.component_id,
                });
                self.send(&ack, now_ns);
            }
            MavMessage::RC_CHANNELS_OVERRIDE(o)
                if self.cfg.backend == MavBackend::Ardupilot
                    && self.for_us(o.target_system, o.target_component) =>
            {
                self.on_override(o, h, now_ns);
            }
            MavMessage::PARAM_SET(s) if self.for_us(s.target_system, s.target_component) => {
                if let Some(i) = self.find_param(&s.param_id) {
                    let v = self.decode_param(i, s.param_value);
                    if v != self.params[i].value {
                        self.counters.params_set += 1;
                    }
                    self.params[i].value = v;
                    self.send_param(i, now_ns);
                }
            }
            MavMessage::PARAM_REQUEST_READ(r)
                if self.for_us(r.target_system, r.target_component) =>
            {
                let i = if r.param_index >= 0 {
                    let i = r.param_index as usize;
                    (i < self.n_params).then_some(i)
                } else {
                    self.find_param(&r.param_id)
                };
                if let Some(i) = i {
                    self.send_param(i, now_ns);
                }
            }
            MavMessage::PARAM_REQUEST_LIST(r)
                if self.for_us(r.target_system, r.target_component) =>
            {
                for i in 0..self.n_params {
                    self.send_param(i, now_ns);
                }
            }
            _ => self.counters.ignored += 1,
        }
    }

    fn on_command(&mut self, c: &COMMAND_LONG_DATA, _h: &MavHeader, now_ns: u64) -> MavResult {
        match c.command {
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                let arm = c.param1 > 0.5;
                if arm && self.cfg.backend == MavBackend::Ardupilot && self.rc_failsafe {
                    return MavResult::MAV_RESULT_FAILED;
                }
                self.armed = arm;
                MavResult::MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                let id = c.param1;
                let stream = if id == ATTITUDE_QUATERNION_ID as f32 {
                    &mut self.attitude
                } else if id == HIGHRES_IMU_ID as f32 {
                    &mut self.imu
                } else {
                    return MavResult::MAV_RESULT_UNSUPPORTED;
                };
                let us = c.param2;
                if !us.is_finite() {
                    return MavResult::MAV_RESULT_DENIED;
                }
                // -1 disables; 0 asks for the default rate, which is "off" in this model.
                stream.interval_ns = (us >= 1.0).then(|| (f64::from(us) * 1e3) as u64);
                stream.next_ns = now_ns;
                MavResult::MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_DO_SET_ACTUATOR if self.cfg.backend == MavBackend::Px4 => {
                self.counters.thrust_messages += 1;
                // param7 is the set index: 0 = outputs 1..6; other sets drive outputs we do not have.
                if c.param7.round() == 0.0 {
                    let p = [c.param1, c.param2, c.param3, c.param4, c.param5, c.param6];
                    for (out, v) in self.actuator.iter_mut().zip(p) {
                        if !v.is_nan() {
                            *out = v.clamp(-1.0, 1.0);
                        }
                    }
                }
                MavResult::MAV_RESULT_ACCEPTED
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        }
    }

    fn on_override(&mut self, o: &RC_CHANNELS_OVERRIDE_DATA, h: &MavHeader, now_ns: u64) {
        let from_gcs = h.system_id as f32 == self.p(AP_SYSID_MYGCS);
        if !from_gcs || self.p(AP_RC_OVERRIDE_TIME) == 0.0 {
            self.counters.overrides_refused += 1;
            return;
        }
        self.counters.thrust_messages += 1;
        self.last_override_ns = Some(now_ns);
        self.rc_failsafe = false;
        let ch = [
            o.chan1_raw,
            o.chan2_raw,
            o.chan3_raw,
            o.chan4_raw,
            o.chan5_raw,
            o.chan6_raw,
            o.chan7_raw,
            o.chan8_raw,
            o.chan9_raw,
            o.chan10_raw,
            o.chan11_raw,
            o.chan12_raw,
            o.chan13_raw,
            o.chan14_raw,
            o.chan15_raw,
            o.chan16_raw,
            o.chan17_raw,
            o.chan18_raw,
        ];
        for (i, v) in ch.into_iter().enumerate() {
            // common.xml: UINT16_MAX ignores a channel; 0 releases channels 1..8 (with no receiver
            // the channel keeps its value) and ignores 9..18; UINT16_MAX - 1 releases 9..18.
            if v == u16::MAX || v == 0 || v == u16::MAX - 1 {
                continue;
            }
            self.rc[i] = v;
        }
    }

    /// Encodes `msg` into the output buffer (dropped and counted when full).
    fn send(&mut self, msg: &MavMessage, now_ns: u64) {
        let clock = self.signing_clock(now_ns);
        if self.out_frames >= OUT_FRAMES || self.out_len + MAX_FRAME > OUT_BYTES {
            self.counters.out_overflow += 1;
            return;
        }
        let frame = self.encoder.encode(msg, clock);
        let n = frame.len();
        self.out[self.out_len..self.out_len + n].copy_from_slice(frame);
        self.out_len += n;
        self.out_ends[self.out_frames] = self.out_len as u16;
        self.out_frames += 1;
        self.counters.frames_out += 1;
    }

    /// Hands every frame waiting in the output buffer to `send`, one frame per call (one UDP
    /// datagram each), oldest first, and empties the buffer.
    pub fn drain(&mut self, mut send: impl FnMut(&[u8])) {
        let mut start = 0;
        for &end in &self.out_ends[..self.out_frames] {
            let end = usize::from(end);
            send(&self.out[start..end]);
            start = end;
        }
        self.out_len = 0;
        self.out_frames = 0;
    }

    /// Frames waiting in the output buffer.
    pub fn pending_frames(&self) -> usize {
        self.out_frames
    }

    /// One tick of the robot's loop at `now_ns` with the plant's IMU quantities of this tick:
    /// advances the fan lag, runs the autopilot's failsafes, queues the heartbeat and the
    /// streams that are due, and returns the fans' thrust now, N (EDF order of ThrustCommand).
    /// Never allocates.
    pub fn tick(&mut self, now_ns: u64, plant: &PlantImu) -> [f64; THRUSTERS] {
        self.advance_fans(now_ns);
        self.latest = *plant;
        for i in 0..3 {
            self.force_sum[i] += plant.specific_force[i];
        }
        self.force_n += 1;
        self.failsafes(now_ns);
        if now_ns >= self.next_heartbeat_ns {
            let hb = self.heartbeat();
            self.send(&hb, now_ns);
            self.next_heartbeat_ns = advance(self.next_heartbeat_ns, HEARTBEAT_PERIOD_NS, now_ns);
        }
        if let Some(period) = self.attitude.interval_ns
            && now_ns >= self.attitude.next_ns
        {
            let m = self.attitude_message(now_ns);
            self.send(&m, now_ns);
            self.counters.attitude_messages += 1;
            self.attitude.next_ns = advance(self.attitude.next_ns, period, now_ns);
        }
        if let Some(period) = self.imu.interval_ns
            && now_ns >= self.imu.next_ns
        {
            let m = self.imu_message(now_ns);
            self.send(&m, now_ns);
            self.imu.next_ns = advance(self.imu.next_ns, period, now_ns);
            self.force_sum = [0.0; 3];
            self.force_n = 0;
        }
        self.fans
    }

    fn failsafes(&mut self, now_ns: u64) {
        if !self.armed {
            return;
        }
        match self.cfg.backend {
            MavBackend::Px4 => {
                let limit_s =
                    f64::from(self.p(PX4_COM_DL_LOSS_T)) + f64::from(self.p(PX4_COM_FAIL_ACT_T));
                let lost = self
                    .last_gcs_heartbeat_ns
                    .is_some_and(|t| (now_ns.saturating_sub(t) as f64) * 1e-9 > limit_s);
                if lost && self.p(PX4_NAV_DLL_ACT) == NAV_DLL_DISARM {
                    self.armed = false;
                    self.counters.failsafe_disarms += 1;
                }
            }
            MavBackend::Ardupilot => {
                let silent = self
                    .last_override_ns
                    .is_some_and(|t| now_ns.saturating_sub(t) >= RC_FAILSAFE_NS);
                if silent && !self.rc_failsafe && self.p(AP_FS_THR_ENABLE) != 0.0 {
                    self.rc_failsafe = true;
                    self.armed = false;
                    self.counters.failsafe_disarms += 1;
                }
            }
        }
    }

    fn heartbeat(&self) -> MavMessage {
        let autopilot = match self.cfg.backend {
            MavBackend::Px4 => MavAutopilot::MAV_AUTOPILOT_PX4,
            MavBackend::Ardupilot => MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        };
        let mut base_mode = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if self.armed {
            base_mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot,
            base_mode,
            system_status: if self.armed {
                MavState::MAV_STATE_ACTIVE
            } else {
                MavState::MAV_STATE_STANDBY
            },
            mavlink_version: 3,
        })
    }

    fn attitude_message(&self, now_ns: u64) -> MavMessage {
        let q = quat_ours_to_frd_ned(self.latest.orientation).map(|x| x as f32);
        let w = vec_ours_to_frd(self.latest.angular_velocity).map(|x| x as f32);
        MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            time_boot_ms: (now_ns.saturating_sub(self.boot_ns) / 1_000_000) as u32,
            q1: q[0],
            q2: q[1],
            q3: q[2],
            q4: q[3],
            rollspeed: w[0],
            pitchspeed: w[1],
            yawspeed: w[2],
            repr_offset_q: [0.0; 4],
        })
    }

    fn imu_message(&self, now_ns: u64) -> MavMessage {
        let n = f64::from(self.force_n.max(1));
        let mean = if self.force_n == 0 {
            self.latest.specific_force
        } else {
            self.force_sum.map(|s| s / n)
        };
        let a = vec_ours_to_frd(mean).map(|x| x as f32);
        let w = vec_ours_to_frd(self.latest.angular_velocity).map(|x| x as f32);
        use HighresImuUpdatedFlags as F;
        MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
            time_usec: now_ns.saturating_sub(self.boot_ns) / 1000,
            xacc: a[0],
            yacc: a[1],
            zacc: a[2],
            xgyro: w[0],
            ygyro: w[1],
            zgyro: w[2],
            xmag: 0.0,
            ymag: 0.0,
            zmag: 0.0,
            abs_pressure: 1013.25,
            diff_pressure: 0.0,
            pressure_alt: 0.0,
            temperature: 25.0,
            fields_updated: F::HIGHRES_IMU_UPDATED_XACC
                | F::HIGHRES_IMU_UPDATED_YACC
                | F::HIGHRES_IMU_UPDATED_ZACC
                | F::HIGHRES_IMU_UPDATED_XGYRO
                | F::HIGHRES_IMU_UPDATED_YGYRO
                | F::HIGHRES_IMU_UPDATED_ZGYRO,
            id: 0,
        })
    }
}

/// The next deadline of a periodic timer: one period on, or one period from now after an overrun.
fn advance(next: u64, period: u64, now: u64) -> u64 {
    let n = next + period;
    if n <= now { now + period } else { n }
}
