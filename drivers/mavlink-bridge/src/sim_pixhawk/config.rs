//! [`SimPixhawkConfig`]: what the simulated Pixhawk takes from the config (the bridge's view of
//! the link, turned around).

use husky_config::{Config, MavBackend};
use ipc_types::THRUSTERS;
use thiserror::Error;

use crate::bridge::{BridgeConfig, BridgeError};
use crate::calibration::Calibration;
use crate::link::{LinkError, LinkSettings};
use crate::signing::SigningKey;

/// Why a simulated Pixhawk could not be built or opened.
#[derive(Debug, Error)]
pub enum SimPixhawkError {
    /// The `mavlink` section (calibration, outputs) as the bridge would refuse it.
    #[error(transparent)]
    Config(#[from] BridgeError),
    /// `sim.fan_lag_ms`.
    #[error("sim.fan_lag_ms = {0}: must be within [0, 1000]")]
    FanLag(f64),
    /// The url, the signing key file or the socket.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// A url the simulated Pixhawk cannot stand behind.
    #[error(
        "mavlink.url = {0}: the simulated Pixhawk speaks UDP only (use udpout:127.0.0.1:14540 for the bridge)"
    )]
    NotUdp(String),
}

/// Everything the simulated Pixhawk needs.
#[derive(Debug, Clone)]
pub struct SimPixhawkConfig {
    /// The firmware modelled.
    pub backend: MavBackend,
    /// Our (the autopilot's) system id: `mavlink.target_system`.
    pub system_id: u8,
    /// Our component id: `mavlink.target_component`.
    pub component_id: u8,
    /// The bridge's system id (`mavlink.system_id`): only its frames are decoded.
    pub gcs_system: u8,
    /// px4: DO_SET_ACTUATOR param (1..6) per EDF.
    pub actuator_index: [u8; THRUSTERS],
    /// ArduPilot: RC channel (1..18) per EDF.
    pub rc_channel: [u8; THRUSTERS],
    /// Thrust -> normalised command (px4) or PWM (ArduPilot): the bridge's table, inverted.
    pub calibration: Calibration,
    /// First-order fan lag time constant, s (0: none).
    pub fan_lag_s: f64,
    /// Signing key and link id of our frames; `None` = signing off.
    pub signing: Option<(SigningKey, u8)>,
}

impl SimPixhawkConfig {
    /// From the configuration: the `mavlink` section the bridge reads (validated the same way)
    /// and `sim.fan_lag_ms`. Reads the signing key file when `mavlink.signing_key_file` is set.
    pub fn from_config(c: &Config) -> Result<Self, SimPixhawkError> {
        let m = &c.mavlink;
        let b = BridgeConfig::from_config(m)?;
        let lag = c.sim.fan_lag_ms;
        if !(lag.is_finite() && (0.0..=1000.0).contains(&lag)) {
            return Err(SimPixhawkError::FanLag(lag));
        }
        let signing = LinkSettings::from_config(m)?.signing;
        Ok(Self {
            backend: b.backend,
            system_id: b.target_system,
            component_id: b.target_component,
            gcs_system: b.system_id,
            actuator_index: b.actuator_index,
            rc_channel: b.rc_channel,
            calibration: b.calibration,
            fan_lag_s: lag * 1e-3,
            signing,
        })
    }
}
