//! The recorded channels: their message types, topics, CSV names and schemas (JSON schema and
//! protobuf).

use iceoryx2::prelude::ZeroCopySend;
use ipc_types::{
    BodyState, ControllerTelemetry, GrfEstimate, Header, Ipc, JointCommand, JointState, LogRecord,
    Message, NodeStatus, OperatorCommand, SUBSCRIBER_MAX_BUFFER, SafetyCommand, SimTruth,
    ThrustCommand,
};
use serde_json::Value;

use super::Tap;
use super::proto::{self, P};
use super::wkt;

macro_rules! message_kinds {
    ($($t:ident),* $(,)?) => {
        /// The message type of a recorded channel.
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        pub enum Kind {
            $(
                #[doc = concat!("[`", stringify!($t), "`]")]
                $t,
            )*
        }

        /// An owned copy of one sample of any channel.
        #[derive(Debug, Clone, Copy)]
        pub enum AnyMsg {
            $(
                #[doc = concat!("[`", stringify!($t), "`]")]
                $t($t),
            )*
        }

        $(impl From<$t> for AnyMsg {
            fn from(m: $t) -> Self {
                Self::$t(m)
            }
        })*

        impl AnyMsg {
            /// The header.
            pub fn header(&self) -> &Header {
                match self {
                    $(Self::$t(m) => m.header(),)*
                }
            }
            /// The protobuf form of the message, appended to `buf`.
            pub fn write_proto(&self, buf: &mut Vec<u8>) -> Result<(), proto::Unsupported> {
                match self {
                    $(Self::$t(m) => proto::encode_value(m, buf),)*
                }
            }
            /// The compact protobuf form of the message ([`super::compact`]), appended to `buf`.
            pub fn write_compact(&self, buf: &mut Vec<u8>) -> Result<(), proto::Unsupported> {
                let p = match self {
                    $(Self::$t(m) => proto::to_p(m)?,)*
                };
                proto::encode(&super::compact::message(&p), buf)
            }
            /// The kind of the message.
            pub fn kind(&self) -> Kind {
                match self {
                    $(Self::$t(_) => Kind::$t,)*
                }
            }
            /// The JSON form of the message (the MCAP message data), appended to `buf`.
            pub fn write_json(&self, buf: &mut Vec<u8>) -> serde_json::Result<()> {
                match self {
                    $(Self::$t(m) => serde_json::to_writer(buf, m),)*
                }
            }
            /// The message as a JSON value (for the CSV columns).
            pub fn to_value(&self) -> serde_json::Result<Value> {
                match self {
                    $(Self::$t(m) => serde_json::to_value(m),)*
                }
            }
        }

        impl Kind {
            /// The iceoryx2 type name (`husky.BodyState.v1`), the MCAP schema name.
            pub fn type_name(self) -> &'static str {
                match self {
                    // SAFETY: `type_name` only returns the name given by `#[type_name]`; its
                    // safety contract is on the implementor (the layout), not on the caller.
                    $(Self::$t => unsafe { <$t as ZeroCopySend>::type_name() },)*
                }
            }
            /// The JSON schema of the message, from the serde shape of its zeroed value (the
            /// log channel's: [`wkt::log_json_schema`]).
            pub fn json_schema(self) -> Value {
                if self == Kind::LogRecord {
                    return wkt::log_json_schema();
                }
                let v = match self {
                    $(Self::$t => serde_json::to_value($t::zeroed()),)*
                };
                let mut s = schema_of(&v.unwrap_or(Value::Null));
                if let Value::Object(m) = &mut s {
                    m.insert("$schema".into(), "https://json-schema.org/draft/2020-12/schema".into());
                    m.insert("title".into(), self.type_name().into());
                }
                patch_nullable(self, &mut s);
                patch_enums(&self.proto_shape(), &mut s);
                s
            }
            /// The protobuf shape of the message (its zeroed value's [`P`]).
            pub fn proto_shape(self) -> P {
                let p = match self {
                    $(Self::$t => proto::to_p(&$t::zeroed()),)*
                };
                p.expect("every ipc-types struct has a protobuf form (tested)")
            }
            /// The fully qualified protobuf message name (`husky.v1.BodyState`; the log
            /// channel's `foxglove.Log`), the MCAP schema name of the protobuf encoding.
            pub fn proto_name(self) -> String {
                self.schema_name_in(false)
            }
            /// The encoded `FileDescriptorSet` of the message (the MCAP schema data).
            pub fn proto_schema(self) -> Vec<u8> {
                self.schema_in(false)
            }
            /// The shape of the message in a compact recording (every number a `float`).
            pub fn compact_shape(self) -> P {
                super::compact::message(&self.proto_shape())
            }
            /// The protobuf message name of a compact recording (`husky.v1.compact.BodyState`;
            /// the log channel's `foxglove.Log`).
            pub fn compact_name(self) -> String {
                self.schema_name_in(true)
            }
            /// The encoded `FileDescriptorSet` of the message in a compact recording.
            pub fn compact_schema(self) -> Vec<u8> {
                self.schema_in(true)
            }
            /// The package and the shape of the lossless (`compact` false) or compact form.
            fn form(self, compact: bool) -> (&'static str, P) {
                if compact {
                    (proto::COMPACT_PACKAGE, self.compact_shape())
                } else {
                    (proto::PACKAGE, self.proto_shape())
                }
            }
            fn schema_name_in(self, compact: bool) -> String {
                if self == Kind::LogRecord {
                    return wkt::LOG_SCHEMA.to_string();
                }
                let (package, shape) = self.form(compact);
                proto::full_name(package, &shape).unwrap_or_default()
            }
            fn schema_in(self, compact: bool) -> Vec<u8> {
                if self == Kind::LogRecord {
                    return wkt::log_proto_schema();
                }
                let (package, shape) = self.form(compact);
                proto::file_descriptor_set(package, &shape)
                    .expect("every ipc-types struct has a protobuf schema (tested)")
            }
            pub(crate) fn subscribe(self, node: &iceoryx2::node::Node<Ipc>, service: &str) -> Result<Box<dyn Tap>, ipc_types::ChannelError> {
                match self {
                    $(Self::$t => {
                        let ch = ipc_types::open_channel_as_owned::<$t>(node, service)?;
                        Ok(Box::new(ipc_types::subscriber(&ch, SUBSCRIBER_MAX_BUFFER)?))
                    })*
                }
            }
        }
    };
}

message_kinds!(
    JointState,
    BodyState,
    JointCommand,
    ThrustCommand,
    OperatorCommand,
    GrfEstimate,
    ControllerTelemetry,
    SimTruth,
    SafetyCommand,
    NodeStatus,
    LogRecord,
);

/// Fields whose JSON form may be `null` (a non-finite value JSON has no number for), with what
/// the `null` stands for; the schema says so, so that a schema-checking reader accepts the file.
pub const NULLABLE: &[(Kind, &str, &str)] = &[(
    Kind::ControllerTelemetry,
    "erg_margin",
    "Smallest predicted constraint margin, N; null stands for +infinity (no constraint active: \
     standing, Hold). In the protobuf encoding it is the double +inf.",
)];

fn patch_nullable(kind: Kind, schema: &mut Value) {
    for (k, field, what) in NULLABLE {
        if *k == kind
            && let Some(p) = schema.pointer_mut(&format!("/properties/{field}"))
        {
            *p = serde_json::json!({"type": ["number", "null"], "description": what});
        }
    }
}

/// The enum fields' names in the JSON schema: a title (the protobuf type) and a description
/// of every value (`ControllerMode: 0 Idle, 1 Standing, ...`); the values stay numbers.
fn patch_enums(shape: &P, schema: &mut Value) {
    let P::Msg(name, fields) = shape else { return };
    for e in super::enums::enum_fields() {
        let pointer = if e.message == *name {
            format!("/properties/{}", e.field)
        } else if e.message == "Header" && fields.iter().any(|(f, _)| *f == "header") {
            format!("/properties/header/properties/{}", e.field)
        } else {
            continue;
        };
        if let Some(p) = schema.pointer_mut(&pointer) {
            *p = serde_json::json!({
                "type": "integer",
                "title": format!("{}.{}", proto::PACKAGE, e.type_path()),
                "description": e.describe(),
            });
        }
    }
}

/// One recorded channel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelSpec {
    /// The iceoryx2 service name, also the MCAP topic.
    pub topic: String,
    /// The CSV file stem (`body_state`, `status_controller`).
    pub csv_name: String,
    /// The message type.
    pub kind: Kind,
}

/// Every channel the recorder records: the fixed channels, then the status of every known node.
pub fn channels() -> Vec<ChannelSpec> {
    fn fixed<T: Message>(kind: Kind) -> ChannelSpec {
        ChannelSpec {
            topic: T::SERVICE.to_string(),
            csv_name: T::NAME.to_string(),
            kind,
        }
    }
    let mut v = vec![
        fixed::<JointState>(Kind::JointState),
        fixed::<BodyState>(Kind::BodyState),
        fixed::<JointCommand>(Kind::JointCommand),
        fixed::<ThrustCommand>(Kind::ThrustCommand),
        fixed::<OperatorCommand>(Kind::OperatorCommand),
        fixed::<GrfEstimate>(Kind::GrfEstimate),
        fixed::<ControllerTelemetry>(Kind::ControllerTelemetry),
        fixed::<SimTruth>(Kind::SimTruth),
        fixed::<SafetyCommand>(Kind::SafetyCommand),
        fixed::<LogRecord>(Kind::LogRecord),
    ];
    for node in crate::ops::KNOWN_NODES {
        v.push(ChannelSpec {
            topic: ipc_types::status_service_name(node),
            csv_name: format!("status_{node}"),
            kind: Kind::NodeStatus,
        });
    }
    v
}

/// A JSON schema for the shape of `v`: objects with their properties, fixed-length arrays
/// (`minItems` = `maxItems`), numbers (integers where the value is one), strings, booleans.
pub fn schema_of(v: &Value) -> Value {
    use serde_json::json;
    match v {
        Value::Object(m) => {
            let props: serde_json::Map<String, Value> =
                m.iter().map(|(k, v)| (k.clone(), schema_of(v))).collect();
            let required: Vec<Value> = m.keys().map(|k| Value::String(k.clone())).collect();
            json!({"type": "object", "properties": props, "required": required})
        }
        Value::Array(a) => {
            let items = a.first().map_or(json!({}), schema_of);
            json!({"type": "array", "items": items, "minItems": a.len(), "maxItems": a.len()})
        }
        Value::Number(n) if n.is_f64() => json!({"type": "number"}),
        Value::Number(_) => json!({"type": "integer"}),
        Value::String(_) => json!({"type": "string"}),
        Value::Bool(_) => json!({"type": "boolean"}),
        Value::Null => json!({}),
    }
}
