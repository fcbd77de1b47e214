//! What the bridge sends: the [`Outbox`] of one poll, and the MAVLink messages it builds
//! (heartbeat, COMMAND_LONG, the thrust setpoint of each back-end).

use husky_config::MavBackend;
use ipc_types::THRUSTERS;
use mavlink::dialects::common::*;

use super::{Bridge, Failsafe, OUTBOX_CAPACITY};

/// MAVLink protocol version in our HEARTBEAT (common.xml: "set to 3").
const MAVLINK_VERSION: u8 = 3;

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
    pub(super) fn push(&mut self, m: MavMessage) {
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

impl Bridge {
    pub(super) fn command_long(
        &self,
        command: MavCmd,
        p: [f32; 7],
        confirmation: u8,
    ) -> MavMessage {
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

    pub(super) fn heartbeat(&self) -> MavMessage {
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

    pub(super) fn thrust_message(&self) -> MavMessage {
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
