//! The autopilot's failsafe parameters: set (or only read) at start through the MAVLink
//! parameter protocol, and confirmed one by one before the bridge may arm the fans.
//!
//! Why (issue 14, `docs/mavlink-bridge.md`): the bridge's own failsafes (`thrust_timeout_ms`,
//! `disarm_timeout_ms`) only run while the bridge runs. If the bridge, the Jetson or the TELEM
//! cable dies, only the autopilot can stop the fans: PX4 keeps the last MAV_CMD_DO_SET_ACTUATOR
//! value forever, and ArduPilot keeps the last RC override when no RC receiver is connected
//! (`RC_Channel::update` leaves `radio_in` unchanged once the override times out). So the
//! autopilot must be configured to react to our silence, and we check that it is.
//!
//! Protocol (MAVLink parameter protocol, <https://mavlink.io/en/services/parameter.html>):
//! - `set`: PARAM_SET(id, value, type); the autopilot answers with PARAM_VALUE carrying the value
//!   it now holds (the new one if accepted, the old one if refused).
//! - `check`: PARAM_REQUEST_READ(id, index -1); the answer is the same PARAM_VALUE.
//! - No answer within `ack_timeout_ms`: sent again, up to `command_retries` times.
//!
//! One parameter at a time (an answer names the parameter, so it could be matched anyway, but
//! one at a time keeps the link budget and the state trivial), in the configured order.
//!
//! Value encoding differs between the firmwares (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_*):
//! - PX4 is *bytewise*: an INT32 parameter travels as the four bytes of the integer in the
//!   float field (`f32::from_bits(i as u32)`); 6 is the denormal 8.4e-45, not 6.0.
//! - ArduPilot is *C-cast*: the integer converted to float (6 -> 6.0), whatever its type.
//!
//! Sans-I/O and allocation-free: the bridge calls [`ParamCheck::poll`] for what to send and
//! [`ParamCheck::on_param_value`] with what came back.

use husky_config::{AutopilotParam, MAX_AUTOPILOT_PARAMS, MavBackend, MavParamsMode, Mavlink};
use mavlink::dialects::common::*;
use mavlink::types::CharArray;

/// Where the check stands.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ParamState {
    /// Not all confirmed yet (`confirmed` of them are).
    Checking {
        /// How many are confirmed.
        confirmed: usize,
    },
    /// Every parameter holds its value: the autopilot stops the fans without us.
    Confirmed,
    /// The autopilot did not confirm one: the bridge refuses to arm.
    Failed(ParamFailure),
}

/// Why a parameter was not confirmed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ParamFailure {
    /// No PARAM_VALUE for it after this many requests.
    NoAnswer {
        /// The parameter.
        param: AutopilotParam,
        /// Requests sent.
        requests: u8,
    },
    /// The autopilot holds another value (after our PARAM_SET, in `set` mode).
    Mismatch {
        /// The parameter (with the value we need).
        param: AutopilotParam,
        /// The value it reported.
        got: f32,
    },
}

impl core::fmt::Display for ParamFailure {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::NoAnswer { param, requests } => write!(
                f,
                "autopilot did not confirm {}={} (no PARAM_VALUE to {requests} requests)",
                param.name(),
                param.value
            ),
            Self::Mismatch { param, got } => write!(
                f,
                "autopilot has {} = {got}, needs {}",
                param.name(),
                param.value
            ),
        }
    }
}

/// The parameter check.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamCheck {
    params: [Option<AutopilotParam>; MAX_AUTOPILOT_PARAMS],
    len: usize,
    mode: MavParamsMode,
    backend: MavBackend,
    next: usize,
    sent_ns: Option<u64>,
    transmissions: u8,
    failure: Option<ParamFailure>,
}

impl ParamCheck {
    /// From the config section (the entries of its back-end). Entries that do not parse are
    /// refused by the config's validation; here they are an error naming the key.
    pub fn from_config(m: &Mavlink) -> Result<Self, String> {
        let (key, entries) = m.autopilot_param_entries();
        if entries.is_empty() || entries.len() > MAX_AUTOPILOT_PARAMS {
            return Err(format!(
                "{key}: 1 to {MAX_AUTOPILOT_PARAMS} entries needed, got {}",
                entries.len()
            ));
        }
        let mut params = [None; MAX_AUTOPILOT_PARAMS];
        for (i, e) in entries.iter().enumerate() {
            params[i] = Some(AutopilotParam::parse(e).map_err(|why| format!("{key}[{i}]: {why}"))?);
        }
        Ok(Self {
            params,
            len: entries.len(),
            mode: m.autopilot_params,
            backend: m.backend,
            next: 0,
            sent_ns: None,
            transmissions: 0,
            failure: None,
        })
    }

    /// The state.
    pub fn state(&self) -> ParamState {
        if let Some(f) = self.failure {
            ParamState::Failed(f)
        } else if self.next >= self.len {
            ParamState::Confirmed
        } else {
            ParamState::Checking {
                confirmed: self.next,
            }
        }
    }

    /// Whether every parameter is confirmed.
    pub fn confirmed(&self) -> bool {
        self.state() == ParamState::Confirmed
    }

    /// How many parameters are checked.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Never: the configuration needs at least one.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// When the request in flight times out (`None`: none in flight; the first request of each
    /// parameter goes out in the poll right after the message that made it due).
    pub fn deadline(&self, ack_timeout_ns: u64) -> Option<u64> {
        match self.state() {
            ParamState::Checking { .. } => self.sent_ns.map(|s| s + ack_timeout_ns),
            _ => None,
        }
    }

    fn current(&self) -> Option<AutopilotParam> {
        self.params.get(self.next).copied().flatten()
    }

    /// The request to send now, if any: the first one, or a retransmission after
    /// `ack_timeout_ns` without an answer; after `retries` retransmissions the check fails.
    /// Call only while the autopilot's heartbeat is there (over `udpin` nothing could be sent
    /// before it, and a request into silence would only use up the retries).
    pub fn poll(
        &mut self,
        now_ns: u64,
        ack_timeout_ns: u64,
        retries: u8,
        target: (u8, u8),
    ) -> Option<MavMessage> {
        if self.failure.is_some() {
            return None;
        }
        let p = self.current()?;
        if let Some(sent) = self.sent_ns {
            if now_ns.saturating_sub(sent) < ack_timeout_ns {
                return None;
            }
            if self.transmissions > retries {
                self.failure = Some(ParamFailure::NoAnswer {
                    param: p,
                    requests: self.transmissions,
                });
                return None;
            }
        }
        self.sent_ns = Some(now_ns);
        self.transmissions = self.transmissions.saturating_add(1);
        let (target_system, target_component) = target;
        Some(match self.mode {
            MavParamsMode::Set => MavMessage::PARAM_SET(PARAM_SET_DATA {
                param_value: encode(self.backend, &p),
                target_system,
                target_component,
                param_id: CharArray::new(p.id),
                param_type: if p.integer {
                    MavParamType::MAV_PARAM_TYPE_INT32
                } else {
                    MavParamType::MAV_PARAM_TYPE_REAL32
                },
            }),
            MavParamsMode::Check => MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
                param_index: -1,
                target_system,
                target_component,
                param_id: CharArray::new(p.id),
            }),
        })
    }

    /// The autopilot's heartbeat is gone: the request in flight is forgotten, and asked again
    /// with fresh retries once it is back (requests into silence do not use them up).
    pub fn pause(&mut self) {
        self.sent_ns = None;
        self.transmissions = 0;
    }

    /// Takes a PARAM_VALUE from the autopilot. Returns true when it answered the pending request
    /// (confirmed, or failed on a wrong value); values of other parameters are ignored.
    pub fn on_param_value(&mut self, v: &PARAM_VALUE_DATA) -> bool {
        if self.failure.is_some() || self.sent_ns.is_none() {
            return false;
        }
        let Some(p) = self.current() else {
            return false;
        };
        let id: [u8; 16] = *v.param_id;
        if !same_id(&id, &p.id) {
            return false;
        }
        let got = decode(self.backend, v.param_value, v.param_type);
        if matches(&p, got) {
            self.next += 1;
            self.sent_ns = None;
            self.transmissions = 0;
        } else {
            self.failure = Some(ParamFailure::Mismatch { param: p, got });
        }
        true
    }
}

/// Ids compare up to the first NUL (a 16-character id has none).
fn same_id(a: &[u8; 16], b: &[u8; 16]) -> bool {
    let len = |x: &[u8; 16]| x.iter().position(|c| *c == 0).unwrap_or(16);
    a[..len(a)] == b[..len(b)]
}

/// The float field of PARAM_SET for `p` (see the module docs for the two encodings).
pub fn encode(backend: MavBackend, p: &AutopilotParam) -> f32 {
    match (backend, p.integer) {
        (MavBackend::Px4, true) => f32::from_bits((p.value as i32) as u32),
        _ => p.value,
    }
}

/// The value a PARAM_VALUE carries, as a number.
pub fn decode(backend: MavBackend, raw: f32, ty: MavParamType) -> f32 {
    use MavParamType::*;
    let bits = raw.to_bits();
    match (backend, ty) {
        (MavBackend::Px4, MAV_PARAM_TYPE_INT32) => bits as i32 as f32,
        (MavBackend::Px4, MAV_PARAM_TYPE_UINT32) => bits as f32,
        (MavBackend::Px4, MAV_PARAM_TYPE_INT16) => bits as u16 as i16 as f32,
        (MavBackend::Px4, MAV_PARAM_TYPE_UINT16) => (bits as u16) as f32,
        (MavBackend::Px4, MAV_PARAM_TYPE_INT8) => bits as u8 as i8 as f32,
        (MavBackend::Px4, MAV_PARAM_TYPE_UINT8) => (bits as u8) as f32,
        _ => raw,
    }
}

fn matches(p: &AutopilotParam, got: f32) -> bool {
    if !got.is_finite() {
        return false;
    }
    if p.integer {
        got.round() == p.value && (got - p.value).abs() < 1e-3
    } else {
        (got - p.value).abs() <= 1e-6 * p.value.abs().max(1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn section(backend: MavBackend, mode: MavParamsMode, entries: &[&str]) -> Mavlink {
        let mut m = husky_config::Config::defaults().mavlink;
        m.backend = backend;
        m.autopilot_params = mode;
        let list: Vec<String> = entries.iter().map(|s| s.to_string()).collect();
        match backend {
            MavBackend::Px4 => m.px4_params = list,
            MavBackend::Ardupilot => m.ardupilot_params = list,
        }
        m
    }

    fn value(id: &str, raw: f32, ty: MavParamType) -> PARAM_VALUE_DATA {
        PARAM_VALUE_DATA {
            param_value: raw,
            param_count: 1000,
            param_index: 3,
            param_id: CharArray::from(id),
            param_type: ty,
        }
    }

    #[test]
    fn px4_integers_travel_bytewise_and_ardupilot_ones_c_cast() {
        let p = AutopilotParam::parse("NAV_DLL_ACT=6").unwrap();
        // Written out: the little-endian bytes 06 00 00 00 read as an IEEE 754 float.
        assert_eq!(
            encode(MavBackend::Px4, &p).to_le_bytes(),
            [6, 0, 0, 0],
            "PX4 bytewise"
        );
        assert_eq!(encode(MavBackend::Ardupilot, &p), 6.0);
        let neg = AutopilotParam::parse("X=-1").unwrap();
        assert_eq!(encode(MavBackend::Px4, &neg).to_bits(), 0xFFFF_FFFF);
        let int32 = MavParamType::MAV_PARAM_TYPE_INT32;
        assert_eq!(
            decode(MavBackend::Px4, f32::from_bits(0xFFFF_FFFF), int32),
            -1.0
        );
        assert_eq!(
            decode(
                MavBackend::Ardupilot,
                6.0,
                MavParamType::MAV_PARAM_TYPE_INT8
            ),
            6.0
        );
        let f = AutopilotParam::parse("COM_FAIL_ACT_T=0.5").unwrap();
        assert_eq!(encode(MavBackend::Px4, &f), 0.5);
    }

    #[test]
    fn each_parameter_is_set_then_confirmed_in_order() {
        let m = section(
            MavBackend::Px4,
            MavParamsMode::Set,
            &["NAV_DLL_ACT=6", "COM_FAIL_ACT_T=0.0"],
        );
        let mut c = ParamCheck::from_config(&m).unwrap();
        assert_eq!(c.state(), ParamState::Checking { confirmed: 0 });
        let Some(MavMessage::PARAM_SET(s)) = c.poll(0, 100, 3, (1, 1)) else {
            panic!("a PARAM_SET first")
        };
        assert_eq!(s.param_id.to_str().unwrap(), "NAV_DLL_ACT");
        assert_eq!(s.param_type, MavParamType::MAV_PARAM_TYPE_INT32);
        // Nothing more until it is answered or times out.
        assert!(c.poll(50, 100, 3, (1, 1)).is_none());
        // Another parameter's value (a GCS reading the list) is not an answer.
        assert!(!c.on_param_value(&value(
            "COM_DL_LOSS_T",
            f32::from_bits(5),
            MavParamType::MAV_PARAM_TYPE_INT32
        )));
        assert!(c.on_param_value(&value(
            "NAV_DLL_ACT",
            f32::from_bits(6),
            MavParamType::MAV_PARAM_TYPE_INT32
        )));
        assert_eq!(c.state(), ParamState::Checking { confirmed: 1 });
        let Some(MavMessage::PARAM_SET(s)) = c.poll(60, 100, 3, (1, 1)) else {
            panic!("the second PARAM_SET")
        };
        assert_eq!(s.param_type, MavParamType::MAV_PARAM_TYPE_REAL32);
        assert!(c.on_param_value(&value(
            "COM_FAIL_ACT_T",
            0.0,
            MavParamType::MAV_PARAM_TYPE_REAL32
        )));
        assert!(c.confirmed());
        assert!(c.poll(1000, 100, 3, (1, 1)).is_none());
    }

    #[test]
    fn no_answer_after_the_retries_fails_naming_the_parameter() {
        let m = section(
            MavBackend::Ardupilot,
            MavParamsMode::Check,
            &["FS_THR_ENABLE=1"],
        );
        let mut c = ParamCheck::from_config(&m).unwrap();
        let mut sent = 0;
        for t in (0..2000).step_by(10) {
            if let Some(msg) = c.poll(t, 100, 3, (1, 1)) {
                assert!(matches!(msg, MavMessage::PARAM_REQUEST_READ(_)));
                sent += 1;
            }
        }
        assert_eq!(sent, 4, "one request and three retransmissions");
        let ParamState::Failed(f) = c.state() else {
            panic!("{:?}", c.state())
        };
        assert_eq!(
            f.to_string(),
            "autopilot did not confirm FS_THR_ENABLE=1 (no PARAM_VALUE to 4 requests)"
        );
    }

    #[test]
    fn a_wrong_value_fails_and_says_both_values() {
        let m = section(
            MavBackend::Ardupilot,
            MavParamsMode::Check,
            &["RC_OVERRIDE_TIME=0.5"],
        );
        let mut c = ParamCheck::from_config(&m).unwrap();
        c.poll(0, 100, 3, (1, 1)).unwrap();
        assert!(c.on_param_value(&value(
            "RC_OVERRIDE_TIME",
            3.0,
            MavParamType::MAV_PARAM_TYPE_REAL32
        )));
        let ParamState::Failed(f) = c.state() else {
            panic!()
        };
        assert_eq!(
            f.to_string(),
            "autopilot has RC_OVERRIDE_TIME = 3, needs 0.5"
        );
        assert!(
            c.poll(10_000, 100, 3, (1, 1)).is_none(),
            "a failure is final"
        );
    }
}
