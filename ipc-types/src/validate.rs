//! Allocation-free validation of received samples.
//!
//! A [`ValidationError`] is `Copy` and holds only `&'static str` field paths and numbers, so a
//! receiver inside the 2 kHz tick can reject and count a sample without touching the heap; the
//! text is formatted later, by whoever logs it.

use core::fmt;

/// Tolerance on |q| - 1 for a quaternion to count as unit (f64 sensors renormalise far better).
pub const UNIT_QUAT_TOLERANCE: f64 = 1.0e-6;

/// Why a sample was rejected: the field (with the array index where there is one) and the value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ValidationError {
    /// NaN or infinite.
    NotFinite {
        /// Field path, e.g. `joint_state.position`.
        field: &'static str,
        /// Array index, if the field is an array.
        index: Option<u8>,
        /// The offending value.
        value: f64,
    },
    /// Finite but outside its physical range.
    OutOfRange {
        /// Field path.
        field: &'static str,
        /// Array index, if the field is an array.
        index: Option<u8>,
        /// The offending value.
        value: f64,
        /// Smallest accepted value.
        min: f64,
        /// Largest accepted value.
        max: f64,
    },
    /// A quaternion whose norm is not 1.
    NotUnitQuaternion {
        /// Field path.
        field: &'static str,
        /// Its norm.
        norm: f64,
    },
    /// An enumeration or flag word with an undefined value.
    UnknownEnum {
        /// Field path.
        field: &'static str,
        /// Array index, if the field is an array.
        index: Option<u8>,
        /// The raw value.
        value: u64,
    },
}

impl ValidationError {
    /// The field path the error is about.
    pub fn field(&self) -> &'static str {
        match self {
            Self::NotFinite { field, .. }
            | Self::OutOfRange { field, .. }
            | Self::NotUnitQuaternion { field, .. }
            | Self::UnknownEnum { field, .. } => field,
        }
    }
}

struct Idx(Option<u8>);
impl fmt::Display for Idx {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.0 {
            Some(i) => write!(f, "[{i}]"),
            None => Ok(()),
        }
    }
}

impl fmt::Display for ValidationError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::NotFinite {
                field,
                index,
                value,
            } => write!(f, "{field}{} = {value}: not finite", Idx(index)),
            Self::OutOfRange {
                field,
                index,
                value,
                min,
                max,
            } => write!(f, "{field}{} = {value}: outside [{min}, {max}]", Idx(index)),
            Self::NotUnitQuaternion { field, norm } => {
                write!(f, "{field} has norm {norm}: not a unit quaternion")
            }
            Self::UnknownEnum {
                field,
                index,
                value,
            } => write!(f, "{field}{} = {value}: unknown value", Idx(index)),
        }
    }
}

impl std::error::Error for ValidationError {}

pub(crate) fn check_finite(field: &'static str, v: &[f64]) -> Result<(), ValidationError> {
    for (i, x) in v.iter().enumerate() {
        if !x.is_finite() {
            return Err(ValidationError::NotFinite {
                field,
                index: Some(i as u8),
                value: *x,
            });
        }
    }
    Ok(())
}

pub(crate) fn check_range(
    field: &'static str,
    index: Option<usize>,
    x: f64,
    min: f64,
    max: f64,
) -> Result<(), ValidationError> {
    let index = index.map(|i| i as u8);
    if !x.is_finite() {
        return Err(ValidationError::NotFinite {
            field,
            index,
            value: x,
        });
    }
    if x < min || x > max {
        return Err(ValidationError::OutOfRange {
            field,
            index,
            value: x,
            min,
            max,
        });
    }
    Ok(())
}

/// Every element finite and within [-limit, limit].
pub(crate) fn check_range_arr(
    field: &'static str,
    v: &[f64],
    limit: f64,
) -> Result<(), ValidationError> {
    for (i, x) in v.iter().enumerate() {
        check_range(field, Some(i), *x, -limit, limit)?;
    }
    Ok(())
}

pub(crate) fn check_unit_quat(field: &'static str, q: &[f64; 4]) -> Result<(), ValidationError> {
    check_finite(field, q)?;
    let norm = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if (norm - 1.0).abs() > UNIT_QUAT_TOLERANCE {
        return Err(ValidationError::NotUnitQuaternion { field, norm });
    }
    Ok(())
}

pub(crate) fn check_enum(
    field: &'static str,
    raw: u32,
    known: bool,
) -> Result<(), ValidationError> {
    if known {
        Ok(())
    } else {
        Err(ValidationError::UnknownEnum {
            field,
            index: None,
            value: u64::from(raw),
        })
    }
}

/// A NUL-padded text field must be UTF-8 (it is read as a string).
pub(crate) fn check_text(field: &'static str, bytes: &[u8]) -> Result<(), ValidationError> {
    if core::str::from_utf8(bytes).is_ok() {
        Ok(())
    } else {
        Err(ValidationError::UnknownEnum {
            field,
            index: None,
            value: 0,
        })
    }
}
