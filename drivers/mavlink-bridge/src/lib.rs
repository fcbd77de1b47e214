//! MAVLink bridge: EDF thrust setpoints to a PX4 or ArduPilot Pixhawk, attitude and IMU back.
//!
//! Not built yet: this crate is a placeholder in the workspace layout.
