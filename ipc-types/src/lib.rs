//! The message contract of the Husky Carbon stack.
//!
//! Every process (controller, simulated plant, CAN driver, MAVLink bridge, recorder, the CLI)
//! exchanges exactly these `#[repr(C)]` payloads over iceoryx2 shared memory. Each message starts
//! with a [`Header`]; each has a stable `#[type_name("husky.<Name>.v1")]` so that two processes
//! built from different versions of this crate refuse each other instead of misreading memory.
//!
//! Shared memory is written by another process, so nothing in a payload is trusted: enumerations
//! are stored as raw integers and decoded with a checked accessor, and [`Message::validate`]
//! rejects non-finite numbers, non-unit quaternions, unknown enumeration values and values outside
//! their physical range. `validate` never allocates: it is called inside the 2 kHz tick. The
//! enumerations are declared with [`raw_enum!`], which the CAN driver uses for its own too.
//!
//! Conventions (docs/model.md section 1): SI units, world frame x forward, y left,
//! z up; legs in the order FR, FL, BR, BL; joints per leg hip-frontal, hip-sagittal, knee;
//! quaternions as `[w, x, y, z]`, body to world; time stamps in ns of `CLOCK_MONOTONIC`.

#![warn(missing_docs)]

mod channels;
mod messages;
mod raw_enum;
mod validate;

pub use channels::*;
pub use messages::*;
pub use validate::ValidationError;

/// Number of legs (FR, FL, BR, BL).
pub const LEGS: usize = 4;
/// Number of actuated joints (3 per leg: hip frontal, hip sagittal, knee).
pub const JOINTS: usize = 12;
/// Number of electric ducted fans.
pub const THRUSTERS: usize = 4;
