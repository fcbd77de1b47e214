//! The payloads of the channel table in docs/architecture.md.
//!
//! Layout rules: `#[repr(C)]`, fixed-size arrays only, explicit padding so that the size is a
//! multiple of 8 and identical on every target, enumerations as raw `u32` with checked accessors.
//! Sizes are asserted at compile time at the bottom of this file: changing one is a new `.vN`.
//!
//! One module per group of channels; each payload's [`Message`] implementation sits beside it.
//! [`Header`], the [`Message`] trait, the validation limits and the size assertions are here.

use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

use crate::raw_enum;
use crate::validate::{ValidationError, check_enum};

/// The [`Message`] items that read the same in every payload: its channel's service name, its
/// short name, and the accessors of its `header` (every payload's first field).
macro_rules! message_header {
    ($(#[$doc:meta])* service: $service:literal, name: $name:literal $(,)?) => {
        $(#[$doc])*
        const SERVICE: &'static str = $service;
        const NAME: &'static str = $name;
        fn header(&self) -> &$crate::Header {
            &self.header
        }
        fn header_mut(&mut self) -> &mut $crate::Header {
            &mut self.header
        }
    };
}

mod commands;
mod log;
mod plant;
mod safety;
mod status;
mod telemetry;

pub use commands::*;
pub use log::*;
pub use plant::*;
pub use safety::*;
pub use status::*;
pub use telemetry::*;

raw_enum! {
    /// Who produced the data on a plant channel. Raw value in [`Header::source`].
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
    pub enum Source: u32 {
        /// The simulated plant (`husky plant-sim`).
        Sim = 1 => "sim",
        /// The real robot (CAN driver, MAVLink bridge).
        Hardware = 2 => "hardware",
        /// A process that is neither a plant nor a driver (controller, CLI, recorder).
        Software = 3 => "software",
    }
}

/// The header every message starts with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("husky.Header.v1")]
pub struct Header {
    /// Per-publisher sequence number, +1 per sample.
    pub seq: u64,
    /// `CLOCK_MONOTONIC` time of the data, ns.
    pub stamp_ns: u64,
    /// New for every start of the publishing process: a change is a swap or a restart.
    pub epoch: u64,
    /// Raw [`Source`].
    pub source: u32,
    /// Padding, always 0.
    pub reserved: u32,
}

impl Header {
    /// A header for `source` with the given sequence, stamp and epoch.
    pub fn new(source: Source, epoch: u64, seq: u64, stamp_ns: u64) -> Self {
        Self {
            seq,
            stamp_ns,
            epoch,
            source: source as u32,
            reserved: 0,
        }
    }
    /// The decoded source, `None` when the raw value is unknown.
    pub fn source(&self) -> Option<Source> {
        Source::from_raw(self.source)
    }
    fn validate(&self) -> Result<(), ValidationError> {
        check_enum(
            "header.source",
            self.source,
            Source::from_raw(self.source).is_some(),
        )
    }
}

/// Common interface of every payload.
pub trait Message:
    Copy + core::fmt::Debug + ZeroCopySend + Serialize + serde::de::DeserializeOwned + 'static
{
    /// The iceoryx2 service name of the channel that carries this message.
    const SERVICE: &'static str;
    /// Short name for logs, status and recordings.
    const NAME: &'static str;
    /// The header.
    fn header(&self) -> &Header;
    /// The header, mutable (publishers fill it in).
    fn header_mut(&mut self) -> &mut Header;
    /// Checks everything a receiver relies on. Never allocates.
    fn validate(&self) -> Result<(), ValidationError>;
    /// An all-zero value (a valid bit pattern for every payload), used as the initial sample.
    fn zeroed() -> Self;
}

fn write_name(dst: &mut [u8], s: &str) {
    dst.fill(0);
    // Truncate on a char boundary so the stored bytes stay valid UTF-8.
    let mut n = s.len().min(dst.len());
    while !s.is_char_boundary(n) {
        n -= 1;
    }
    dst[..n].copy_from_slice(&s.as_bytes()[..n]);
}

fn read_name(src: &[u8]) -> &str {
    let n = src.iter().position(|&b| b == 0).unwrap_or(src.len());
    core::str::from_utf8(&src[..n]).unwrap_or("?")
}

// ---- limits used by validation (physical ranges, not tuning) ----

/// Largest joint angle magnitude accepted, rad (a full turn either way).
pub const MAX_JOINT_ANGLE: f64 = 2.0 * core::f64::consts::PI;
/// Largest joint rate accepted, rad/s.
pub const MAX_JOINT_RATE: f64 = 200.0;
/// Largest joint torque accepted, N m.
pub const MAX_JOINT_TORQUE: f64 = 500.0;
/// Largest body rate accepted, rad/s (a 2000 deg/s gyro saturates at 34.9 rad/s).
pub const MAX_BODY_RATE: f64 = 40.0;
/// Largest specific force accepted, m/s^2 (a 16 g accelerometer).
pub const MAX_SPECIFIC_FORCE: f64 = 16.0 * 9.81;
/// Largest position magnitude accepted, m.
pub const MAX_POSITION: f64 = 1.0e4;
/// Largest body speed accepted, m/s.
pub const MAX_SPEED: f64 = 50.0;
/// Largest thrust per EDF accepted, N (each EDF makes 2 kgf; 5x margin for other fans).
pub const MAX_THRUST_N: f64 = 100.0;
/// Largest operator speed accepted, m/s.
pub const MAX_OPERATOR_SPEED: f64 = 2.0;
/// Largest ground force accepted per foot, N.
pub const MAX_FOOT_FORCE: f64 = 1.0e5;

// Sizes are part of the contract: a change here must bump the type_name version.
const _: () = assert!(core::mem::size_of::<Header>() == 32);
const _: () = assert!(core::mem::size_of::<JointState>() == 32 + 3 * 96 + 48);
const _: () = assert!(core::mem::size_of::<BodyState>() == 32 + 16 * 8 + 8);
const _: () = assert!(core::mem::size_of::<JointCommand>() == 32 + 3 * 96 + 8);
const _: () = assert!(core::mem::size_of::<ThrustCommand>() == 32 + 32 + 8);
const _: () = assert!(core::mem::size_of::<OperatorCommand>() == 32 + 16 + 8);
const _: () = assert!(core::mem::size_of::<GrfEstimate>() == 32 + 48 + 96 + 96 + 8);
const _: () = assert!(core::mem::size_of::<ControllerTelemetry>() == 32 + 8 * 35);
const _: () = assert!(core::mem::size_of::<SimTruth>() == 32 + 8 * 54 + 8);
const _: () = assert!(core::mem::size_of::<SafetyCommand>() == 32 + 8 + 24);
const _: () = assert!(core::mem::size_of::<RecordProgress>() == 32 + 16);
const _: () = assert!(core::mem::size_of::<Counter>() == 32);
const _: () = assert!(core::mem::size_of::<NodeStatus>() == 32 + 120 + 8 + 64 + 16 + 32 * 12);
const _: () = assert!(core::mem::size_of::<LogRecord>() == 32 + 16 + 24 + 64 + 96 + 512);
const _: () = assert!(core::mem::align_of::<JointState>() == 8);

/// Serde for the NUL-padded text fields: a JSON string (the recorder's encoding), not an array
/// of bytes. Deserializing a string longer than the field is an error, never a truncation.
mod text {
    use serde::{Deserialize, Deserializer, Serializer, de::Error};

    pub fn serialize<S: Serializer, const N: usize>(v: &[u8; N], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(super::read_name(v))
    }

    pub fn deserialize<'de, D: Deserializer<'de>, const N: usize>(
        d: D,
    ) -> Result<[u8; N], D::Error> {
        let s = <std::borrow::Cow<'de, str>>::deserialize(d)?;
        if s.len() > N {
            return Err(D::Error::custom(format_args!(
                "text of {} bytes does not fit a {N}-byte field",
                s.len()
            )));
        }
        let mut out = [0u8; N];
        out[..s.len()].copy_from_slice(s.as_bytes());
        Ok(out)
    }
}

/// Serde for a margin that is `+inf` when nothing constrains it: JSON `null` stands for `+inf`
/// (serde_json would write `null` for any non-finite number and then refuse to read it back).
mod margin {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        // A binary format (the recorder's protobuf) carries +inf as it is.
        if *v == f64::INFINITY && s.is_human_readable() {
            s.serialize_none()
        } else {
            s.serialize_f64(*v)
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        if !d.is_human_readable() {
            return f64::deserialize(d);
        }
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::INFINITY))
    }
}
