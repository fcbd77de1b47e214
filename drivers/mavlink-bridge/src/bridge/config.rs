//! [`BridgeConfig`]: the `mavlink` config section in the bridge's units, checked.

use husky_config::{MavBackend, Mavlink};
use ipc_types::THRUSTERS;
use mavlink::dialects::common::MavType;
use thiserror::Error;

use crate::calibration::{Calibration, CalibrationError};
use crate::params::ParamCheck;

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
