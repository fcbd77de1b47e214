//! MAVLink bridge: EDF thrust setpoints to a PX4 or ArduPilot Pixhawk, attitude and IMU back.
//!
//! On the robot this is half of the "real plant" (docs/architecture.md): it turns
//! the controller's [`ThrustCommand`](ipc_types::ThrustCommand) into what the autopilot obeys and
//! publishes the autopilot's attitude as [`BodyState`](ipc_types::BodyState) with source Hardware.
//! Protocol facts: docs/drivers.md (MAVLink section).
//!
//! Layers, pure first (STYLE.md, "pure core, I/O at the edge"):
//! - [`calibration`]: thrust in N -> actuator command or PWM, monotone piecewise-linear.
//! - [`frames`]: PX4's NED/FRD conventions -> ours (x forward, y left, z up, world and body).
//! - [`signing`]: the 32-byte key file, MAVLink 2 signatures out, verification and replay checks in.
//! - [`codec`]: bytes <-> MAVLink 2 frames; every dropped byte or frame is counted, nothing panics.
//! - [`params`]: the autopilot's failsafe parameters (PARAM_SET / PARAM_VALUE), confirmed before arming.
//! - [`bridge`]: the sans-I/O [`Bridge`]: thrust schedule and back-ends, heartbeat, arming,
//!   COMMAND_ACK tracking, failsafes, BodyState, counters for NodeStatus.
//! - [`link`]: the I/O edge, a non-blocking UDP or serial [`Link`] built from the configured url.
//! - [`runner`]: [`run_link_loop`], the loop a process wraps around a link and a bridge.
//! - [`sim_pixhawk`]: a simulated Pixhawk (PX4 or ArduPilot) behind the same protocol, sans-I/O,
//!   and [`sim_pixhawk::SimPixhawkLink`] on UDP: the other end of the link for the robot simulation.
//!
//! The `husky mavlink-bridge` process (iceoryx2, systemd, signals) is in the `husky` binary
//! (`src/node/mavlink_bridge.rs`): this crate has no iceoryx2, tracing or runtime in its
//! dependencies.
//!
//! The codec is ours rather than `mavlink::connect`'s reader, on purpose: that reader drops frames
//! with a bad CRC, MAVLink 1 frames and badly signed frames silently, so they could not be
//! counted; it also replies on `udpin` only after a first packet, overwrites sequence numbers and
//! takes the signing clock from inside. The mavlink crate still provides every message
//! definition, the payload (de)serialisation, the CRC and the signature hash.

#![warn(missing_docs)]

pub mod bridge;
pub mod calibration;
pub mod codec;
pub mod frames;
pub mod link;
pub mod params;
pub mod runner;
pub mod signing;
pub mod sim_pixhawk;

pub use bridge::{Bridge, BridgeConfig, BridgeCounters, BridgeError, Outbox};
pub use codec::{DecodeCounters, Decoder, Encoder};
pub use link::{Link, LinkAddress, LinkError, monotonic_ns};
pub use mavlink::MavHeader;
pub use mavlink::dialects::common::MavMessage;
pub use runner::{LoopExit, run_link_loop};
pub use signing::{SigningError, SigningKey};

/// The component id of an onboard computer (MAVLink `MAV_COMP_ID_ONBOARD_COMPUTER`).
pub const ONBOARD_COMPUTER_COMPONENT: u8 = 191;
