//! The fields of ipc-types that hold a raw enumeration ([`ipc_types::raw_enum!`]), for the
//! recording: protobuf `enum` types in the `FileDescriptorSet` (so Foxglove, PlotJuggler and
//! the Python decoder show `Walking`, not 2), and the names in the JSON schema's description.
//!
//! An enum type is nested in the message that declares its field (`husky.v1.Header.Source`,
//! `husky.v1.ControllerTelemetry.ControllerMode`): protobuf scopes enum value names like
//! siblings of the type, and `Hold`, `EStop` or `Stopping` name values of several enums. The
//! values are the Rust variant names with their raw values; proto3 wants a first value of 0,
//! so an enumeration without one gets [`UNSET`] = 0 (raw 0 is no valid value of it: `plant_source`
//! 0 is "no plant"). On the wire an enum is the same varint as the `uint32` it replaces, so the
//! messages are unchanged; a raw value outside the enumeration still decodes (proto3 enums are
//! open), as its number.
//!
//! `NodeStatus.mode` stays a `uint32`: it is the controller's `ControllerMode` only in the
//! controller's status, 0 elsewhere.

use ipc_types::{ControllerMode, Health, JointMode, OperatorMode, SafetyAction, Source};
use prost_types::{EnumDescriptorProto, EnumValueDescriptorProto};

/// The name of the 0 value added to an enumeration that has none.
pub const UNSET: &str = "Unset";

/// One field of a message that holds a raw enumeration.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EnumField {
    /// The message (the Rust struct name: `ControllerTelemetry`).
    pub message: &'static str,
    /// The field (`mode`).
    pub field: &'static str,
    /// The message the enum type is nested in (`Header` for `Source`).
    pub scope: &'static str,
    /// The enum type's name (`ControllerMode`).
    pub name: &'static str,
    /// Its values, 0 first: `(name, raw value)`.
    pub values: Vec<(&'static str, u32)>,
}

impl EnumField {
    /// The type name relative to the package (`Header.Source`).
    pub fn type_path(&self) -> String {
        format!("{}.{}", self.scope, self.name)
    }
    /// The protobuf enum type.
    pub fn descriptor(&self) -> EnumDescriptorProto {
        EnumDescriptorProto {
            name: Some(self.name.to_string()),
            value: self
                .values
                .iter()
                .map(|(n, v)| EnumValueDescriptorProto {
                    name: Some((*n).to_string()),
                    number: Some(*v as i32),
                    ..Default::default()
                })
                .collect(),
            ..Default::default()
        }
    }
    /// "0 Idle, 1 Standing, ..." (the JSON schema's description).
    pub fn describe(&self) -> String {
        let v: Vec<String> = self
            .values
            .iter()
            .map(|(n, raw)| format!("{raw} {n}"))
            .collect();
        format!("{}: {}", self.name, v.join(", "))
    }
}

fn values<E: Copy>(
    all: &[E],
    names: &[&'static str],
    raw: fn(E) -> u32,
) -> Vec<(&'static str, u32)> {
    let mut v: Vec<(&'static str, u32)> =
        all.iter().zip(names).map(|(e, n)| (*n, raw(*e))).collect();
    if !v.iter().any(|(_, r)| *r == 0) {
        v.insert(0, (UNSET, 0));
    }
    v
}

/// Every enum field of the recorded messages.
pub fn enum_fields() -> Vec<EnumField> {
    let source = values(&Source::ALL, &Source::VARIANT_NAMES, Source::raw);
    let f = |message, field, scope, name, values| EnumField {
        message,
        field,
        scope,
        name,
        values,
    };
    vec![
        f("Header", "source", "Header", "Source", source.clone()),
        f(
            "ControllerTelemetry",
            "plant_source",
            "Header",
            "Source",
            source,
        ),
        f(
            "ControllerTelemetry",
            "mode",
            "ControllerTelemetry",
            "ControllerMode",
            values(
                &ControllerMode::ALL,
                &ControllerMode::VARIANT_NAMES,
                ControllerMode::raw,
            ),
        ),
        f(
            "JointCommand",
            "mode",
            "JointCommand",
            "JointMode",
            values(&JointMode::ALL, &JointMode::VARIANT_NAMES, JointMode::raw),
        ),
        f(
            "OperatorCommand",
            "mode",
            "OperatorCommand",
            "OperatorMode",
            values(
                &OperatorMode::ALL,
                &OperatorMode::VARIANT_NAMES,
                OperatorMode::raw,
            ),
        ),
        f(
            "NodeStatus",
            "health",
            "NodeStatus",
            "Health",
            values(&Health::ALL, &Health::VARIANT_NAMES, Health::raw),
        ),
        f(
            "SafetyCommand",
            "action",
            "SafetyCommand",
            "SafetyAction",
            values(
                &SafetyAction::ALL,
                &SafetyAction::VARIANT_NAMES,
                SafetyAction::raw,
            ),
        ),
    ]
}

/// The enum of field `field` of message `message`, if it holds one.
pub fn enum_of(message: &str, field: &str) -> Option<EnumField> {
    enum_fields()
        .into_iter()
        .find(|e| e.message == message && e.field == field)
}

/// The enum types nested in message `message`, each once.
pub fn nested_in(message: &str) -> Vec<EnumDescriptorProto> {
    let mut out: Vec<EnumDescriptorProto> = Vec::new();
    for e in enum_fields().into_iter().filter(|e| e.scope == message) {
        if !out.iter().any(|d| d.name.as_deref() == Some(e.name)) {
            out.push(e.descriptor());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_enumeration_starts_at_zero_and_keeps_its_raw_values() {
        for e in enum_fields() {
            assert_eq!(e.values[0].1, 0, "{}", e.name);
        }
        let src = enum_of("Header", "source").unwrap();
        assert_eq!(
            src.values,
            [(UNSET, 0), ("Sim", 1), ("Hardware", 2), ("Software", 3)]
        );
        let mode = enum_of("ControllerTelemetry", "mode").unwrap();
        assert_eq!(mode.values[2], ("Walking", ControllerMode::Walking.raw()));
        assert_eq!(mode.type_path(), "ControllerTelemetry.ControllerMode");
        assert!(enum_of("NodeStatus", "mode").is_none());
        assert_eq!(nested_in("Header").len(), 1);
        assert!(nested_in("BodyState").is_empty());
    }
}
