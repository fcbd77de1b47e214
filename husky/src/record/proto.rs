//! The recorder's protobuf encoding: every ipc-types struct as a proto3 message, with a
//! `FileDescriptorSet` schema built in code (no `protoc`, no `.proto` files to keep in step).
//!
//! The mapping is derived from the struct's serde shape (the same shape the JSON encoding
//! writes), so a field added to ipc-types is in both encodings at once:
//! - a struct is a message `husky.v1.<Rust name>`; its fields are numbered 1, 2, ... in
//!   declaration order, named as in Rust;
//! - `u8`/`u16`/`u32` are `uint32`, `u64` is `uint64` (so an epoch above 2^53 keeps every
//!   bit: protobuf decoders give it as a 64-bit integer), `f64` is `double` (`+inf`, e.g.
//!   `erg_margin` while standing, is carried as it is), text fields are `string`;
//! - a raw enumeration (`mode`, `source`, `health`, `action`: [`super::enums`]) is a protobuf
//!   `enum` nested in its message, with the Rust variant names (the same varint on the wire);
//! - a fixed-length array of numbers is a packed `repeated` field; an array of arrays
//!   (`foot_force: [[f64; 3]; 4]`) is a `repeated husky.v1.Doubles` (one message with a packed
//!   `repeated double values = 1` per row); an array of structs (`counters`) is a `repeated`
//!   message field.
//!
//! The encoder writes proto3's canonical form: a scalar that is zero (a double whose bits are
//! zero: `-0.0` is written) is left out, as every protobuf decoder expects.
//! A field's number is its position, so a struct change is a new `.vN` type (as for the shared
//! memory layout, `ipc_types` asserts the sizes), never a renumbering within a version.

use std::collections::BTreeMap;

use prost::Message as _;
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet};
use serde::Serialize;
use serde::ser::{self, Impossible};

/// The protobuf package of every recorded message.
pub const PACKAGE: &str = "husky.v1";
/// The protobuf package of the compact recordings' messages (`--encoding compact`: every
/// `double` a `float`, [`super::compact`]).
pub const COMPACT_PACKAGE: &str = "husky.v1.compact";
/// The wrapper message of one row of an array of arrays.
pub const DOUBLES: &str = "Doubles";
/// The wrapper message of one row of an array of arrays of `float` (compact recordings).
pub const FLOATS: &str = "Floats";

/// A serde value in the terms protobuf needs: the width of integers, struct names.
#[derive(Debug, Clone, PartialEq)]
pub enum P {
    /// `u8`, `u16`, `u32`.
    U32(u32),
    /// `u64`.
    U64(u64),
    /// `f64` (and `f32`).
    F64(f64),
    /// A `float` of a compact recording ([`super::compact`]: never from serde).
    F32(f32),
    /// A string.
    Str(String),
    /// A bool.
    Bool(bool),
    /// An array.
    Seq(Vec<P>),
    /// A struct: its Rust name and its fields in order.
    Msg(&'static str, Vec<(&'static str, P)>),
}

/// Why a value has no protobuf form (a serde shape ipc-types does not use).
#[derive(Debug)]
pub struct Unsupported(String);

impl std::fmt::Display for Unsupported {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "no protobuf form: {}", self.0)
    }
}
impl std::error::Error for Unsupported {}
impl ser::Error for Unsupported {
    fn custom<T: std::fmt::Display>(msg: T) -> Self {
        Self(msg.to_string())
    }
}

/// The [`P`] of a value.
pub fn to_p<T: Serialize + ?Sized>(v: &T) -> Result<P, Unsupported> {
    v.serialize(Tree)
}

struct Tree;

fn unsupported<T>(what: &str) -> Result<T, Unsupported> {
    Err(Unsupported(what.to_string()))
}

/// Collects the elements of an array.
struct SeqTree(Vec<P>);
/// Collects the fields of a struct.
struct MsgTree(&'static str, Vec<(&'static str, P)>);

impl ser::SerializeSeq for SeqTree {
    type Ok = P;
    type Error = Unsupported;
    fn serialize_element<T: Serialize + ?Sized>(&mut self, v: &T) -> Result<(), Unsupported> {
        self.0.push(to_p(v)?);
        Ok(())
    }
    fn end(self) -> Result<P, Unsupported> {
        Ok(P::Seq(self.0))
    }
}

impl ser::SerializeTuple for SeqTree {
    type Ok = P;
    type Error = Unsupported;
    fn serialize_element<T: Serialize + ?Sized>(&mut self, v: &T) -> Result<(), Unsupported> {
        ser::SerializeSeq::serialize_element(self, v)
    }
    fn end(self) -> Result<P, Unsupported> {
        ser::SerializeSeq::end(self)
    }
}

impl ser::SerializeStruct for MsgTree {
    type Ok = P;
    type Error = Unsupported;
    fn serialize_field<T: Serialize + ?Sized>(
        &mut self,
        key: &'static str,
        v: &T,
    ) -> Result<(), Unsupported> {
        self.1.push((key, to_p(v)?));
        Ok(())
    }
    fn end(self) -> Result<P, Unsupported> {
        Ok(P::Msg(self.0, self.1))
    }
}

impl ser::Serializer for Tree {
    type Ok = P;
    type Error = Unsupported;
    type SerializeSeq = SeqTree;
    type SerializeTuple = SeqTree;
    type SerializeTupleStruct = Impossible<P, Unsupported>;
    type SerializeTupleVariant = Impossible<P, Unsupported>;
    type SerializeMap = Impossible<P, Unsupported>;
    type SerializeStruct = MsgTree;
    type SerializeStructVariant = Impossible<P, Unsupported>;

    fn is_human_readable(&self) -> bool {
        false
    }
    fn serialize_bool(self, v: bool) -> Result<P, Unsupported> {
        Ok(P::Bool(v))
    }
    fn serialize_i8(self, _: i8) -> Result<P, Unsupported> {
        unsupported("i8")
    }
    fn serialize_i16(self, _: i16) -> Result<P, Unsupported> {
        unsupported("i16")
    }
    fn serialize_i32(self, _: i32) -> Result<P, Unsupported> {
        unsupported("i32")
    }
    fn serialize_i64(self, _: i64) -> Result<P, Unsupported> {
        unsupported("i64")
    }
    fn serialize_u8(self, v: u8) -> Result<P, Unsupported> {
        Ok(P::U32(v.into()))
    }
    fn serialize_u16(self, v: u16) -> Result<P, Unsupported> {
        Ok(P::U32(v.into()))
    }
    fn serialize_u32(self, v: u32) -> Result<P, Unsupported> {
        Ok(P::U32(v))
    }
    fn serialize_u64(self, v: u64) -> Result<P, Unsupported> {
        Ok(P::U64(v))
    }
    fn serialize_f32(self, v: f32) -> Result<P, Unsupported> {
        Ok(P::F64(v.into()))
    }
    fn serialize_f64(self, v: f64) -> Result<P, Unsupported> {
        Ok(P::F64(v))
    }
    fn serialize_char(self, v: char) -> Result<P, Unsupported> {
        Ok(P::Str(v.to_string()))
    }
    fn serialize_str(self, v: &str) -> Result<P, Unsupported> {
        Ok(P::Str(v.to_string()))
    }
    fn serialize_bytes(self, _: &[u8]) -> Result<P, Unsupported> {
        unsupported("bytes")
    }
    fn serialize_none(self) -> Result<P, Unsupported> {
        unsupported("an optional value")
    }
    fn serialize_some<T: Serialize + ?Sized>(self, v: &T) -> Result<P, Unsupported> {
        to_p(v)
    }
    fn serialize_unit(self) -> Result<P, Unsupported> {
        unsupported("unit")
    }
    fn serialize_unit_struct(self, _: &'static str) -> Result<P, Unsupported> {
        unsupported("unit struct")
    }
    fn serialize_unit_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
    ) -> Result<P, Unsupported> {
        unsupported("enum")
    }
    fn serialize_newtype_struct<T: Serialize + ?Sized>(
        self,
        _: &'static str,
        v: &T,
    ) -> Result<P, Unsupported> {
        to_p(v)
    }
    fn serialize_newtype_variant<T: Serialize + ?Sized>(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: &T,
    ) -> Result<P, Unsupported> {
        unsupported("enum")
    }
    fn serialize_seq(self, len: Option<usize>) -> Result<SeqTree, Unsupported> {
        Ok(SeqTree(Vec::with_capacity(len.unwrap_or(0))))
    }
    fn serialize_tuple(self, len: usize) -> Result<SeqTree, Unsupported> {
        Ok(SeqTree(Vec::with_capacity(len)))
    }
    fn serialize_tuple_struct(
        self,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeTupleStruct, Unsupported> {
        unsupported("tuple struct")
    }
    fn serialize_tuple_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeTupleVariant, Unsupported> {
        unsupported("enum")
    }
    fn serialize_map(self, _: Option<usize>) -> Result<Self::SerializeMap, Unsupported> {
        unsupported("map")
    }
    fn serialize_struct(self, name: &'static str, len: usize) -> Result<MsgTree, Unsupported> {
        Ok(MsgTree(name, Vec::with_capacity(len)))
    }
    fn serialize_struct_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeStructVariant, Unsupported> {
        unsupported("enum")
    }
}

// ---- the schema ----

fn scalar_type(p: &P) -> Option<Type> {
    Some(match p {
        P::U32(_) => Type::Uint32,
        P::U64(_) => Type::Uint64,
        P::F64(_) => Type::Double,
        P::F32(_) => Type::Float,
        P::Str(_) => Type::String,
        P::Bool(_) => Type::Bool,
        P::Seq(_) | P::Msg(..) => return None,
    })
}

fn field(
    package: &str,
    name: &str,
    number: i32,
    label: Label,
    ty: Type,
    type_name: Option<&str>,
) -> FieldDescriptorProto {
    FieldDescriptorProto {
        name: Some(name.to_string()),
        number: Some(number),
        label: Some(label as i32),
        r#type: Some(ty as i32),
        type_name: type_name.map(|n| format!(".{package}.{n}")),
        json_name: Some(name.to_string()),
        ..Default::default()
    }
}

fn describe(
    package: &str,
    name: &str,
    fields: &[(&'static str, P)],
    out: &mut BTreeMap<String, DescriptorProto>,
) -> Result<(), Unsupported> {
    if out.contains_key(name) {
        return Ok(());
    }
    let mut d = DescriptorProto {
        name: Some(name.to_string()),
        enum_type: super::enums::nested_in(name),
        ..Default::default()
    };
    for (i, (fname, p)) in fields.iter().enumerate() {
        let n = i as i32 + 1;
        let f = match p {
            P::U32(_) if let Some(e) = super::enums::enum_of(name, fname) => field(
                package,
                fname,
                n,
                Label::Optional,
                Type::Enum,
                Some(&e.type_path()),
            ),
            P::Msg(sub, sub_fields) => {
                describe(package, sub, sub_fields, out)?;
                field(package, fname, n, Label::Optional, Type::Message, Some(sub))
            }
            P::Seq(items) => match items.first() {
                Some(P::Msg(sub, sub_fields)) => {
                    describe(package, sub, sub_fields, out)?;
                    field(package, fname, n, Label::Repeated, Type::Message, Some(sub))
                }
                Some(P::Seq(inner)) => {
                    let Some(row) = row_shape(inner) else {
                        return unsupported(&format!(
                            "{name}.{fname}: an array of non-double arrays"
                        ));
                    };
                    let P::Msg(wrapper, wf) = &row else {
                        unreachable!("row_shape gives a message")
                    };
                    describe(package, wrapper, wf, out)?;
                    field(
                        package,
                        fname,
                        n,
                        Label::Repeated,
                        Type::Message,
                        Some(wrapper),
                    )
                }
                Some(x) => field(
                    package,
                    fname,
                    n,
                    Label::Repeated,
                    scalar_type(x).expect("scalar"),
                    None,
                ),
                None => return unsupported(&format!("{name}.{fname}: an empty array")),
            },
            x => field(
                package,
                fname,
                n,
                Label::Optional,
                scalar_type(x).expect("scalar"),
                None,
            ),
        };
        d.field.push(f);
    }
    out.insert(name.to_string(), d);
    Ok(())
}

/// The wrapper message of one row of an array of arrays whose first row is `inner`: `Doubles`
/// (`repeated double values = 1`), `Floats` for a compact recording's; `None` for a row of
/// anything else.
fn row_shape(inner: &[P]) -> Option<P> {
    let (name, item) = match inner.first() {
        Some(P::F32(_)) => (FLOATS, P::F32(0.0)),
        _ => (DOUBLES, P::F64(0.0)),
    };
    let same = |x: &P| std::mem::discriminant(x) == std::mem::discriminant(&item);
    inner
        .iter()
        .all(same)
        .then(|| P::Msg(name, vec![("values", P::Seq(vec![item]))]))
}

/// The fully qualified protobuf name of the message of `shape` in `package`
/// (`husky.v1.BodyState`; a compact recording's `husky.v1.compact.BodyState`).
pub fn full_name(package: &str, shape: &P) -> Option<String> {
    match shape {
        P::Msg(name, _) => Some(format!("{package}.{name}")),
        _ => None,
    }
}

/// The `FileDescriptorSet` of the message of `shape` in `package` (one file holding it and
/// every message it uses), encoded: the MCAP schema data.
pub fn file_descriptor_set(package: &str, shape: &P) -> Result<Vec<u8>, Unsupported> {
    let P::Msg(name, fields) = shape else {
        return unsupported("a top-level value that is not a struct");
    };
    let mut msgs = BTreeMap::new();
    describe(package, name, fields, &mut msgs)?;
    let file = FileDescriptorProto {
        name: Some(format!("{}/{name}.proto", package.replace('.', "/"))),
        package: Some(package.to_string()),
        syntax: Some("proto3".to_string()),
        message_type: msgs.into_values().collect(),
        ..Default::default()
    };
    Ok(FileDescriptorSet { file: vec![file] }.encode_to_vec())
}

// ---- the encoder ----

const VARINT: u32 = 0;
const I64: u32 = 1;
const LEN: u32 = 2;
const I32: u32 = 5;

fn varint(mut v: u64, buf: &mut Vec<u8>) {
    while v >= 0x80 {
        buf.push((v as u8) | 0x80);
        v >>= 7;
    }
    buf.push(v as u8);
}

fn key(number: u32, wire: u32, buf: &mut Vec<u8>) {
    varint(u64::from(number) << 3 | u64::from(wire), buf);
}

fn len_prefixed(number: u32, body: &[u8], buf: &mut Vec<u8>) {
    key(number, LEN, buf);
    varint(body.len() as u64, buf);
    buf.extend_from_slice(body);
}

fn packed(items: &[P], buf: &mut Vec<u8>) {
    for x in items {
        match x {
            P::U32(v) => varint((*v).into(), buf),
            P::U64(v) => varint(*v, buf),
            P::Bool(v) => varint((*v).into(), buf),
            P::F64(v) => buf.extend_from_slice(&v.to_bits().to_le_bytes()),
            P::F32(v) => buf.extend_from_slice(&v.to_bits().to_le_bytes()),
            _ => {}
        }
    }
}

/// Appends the protobuf encoding of the struct `p` to `buf`.
pub fn encode(p: &P, buf: &mut Vec<u8>) -> Result<(), Unsupported> {
    let P::Msg(_, fields) = p else {
        return unsupported("a top-level value that is not a struct");
    };
    let mut scratch = Vec::new();
    for (i, (_, v)) in fields.iter().enumerate() {
        let n = i as u32 + 1;
        match v {
            P::U32(0) | P::U64(0) | P::Bool(false) => {}
            P::U32(x) => {
                key(n, VARINT, buf);
                varint((*x).into(), buf);
            }
            P::U64(x) => {
                key(n, VARINT, buf);
                varint(*x, buf);
            }
            P::Bool(true) => {
                key(n, VARINT, buf);
                varint(1, buf);
            }
            P::F64(x) if x.to_bits() == 0 => {}
            P::F64(x) => {
                key(n, I64, buf);
                buf.extend_from_slice(&x.to_bits().to_le_bytes());
            }
            P::F32(x) if x.to_bits() == 0 => {}
            P::F32(x) => {
                key(n, I32, buf);
                buf.extend_from_slice(&x.to_bits().to_le_bytes());
            }
            P::Str(s) if s.is_empty() => {}
            P::Str(s) => len_prefixed(n, s.as_bytes(), buf),
            P::Msg(..) => {
                scratch.clear();
                encode(v, &mut scratch)?;
                len_prefixed(n, &scratch, buf);
            }
            P::Seq(items) => match items.first() {
                None => {}
                Some(P::Msg(..)) => {
                    for x in items {
                        scratch.clear();
                        encode(x, &mut scratch)?;
                        len_prefixed(n, &scratch, buf);
                    }
                }
                Some(P::Seq(_)) => {
                    for row in items {
                        let P::Seq(inner) = row else {
                            return unsupported("a ragged array");
                        };
                        scratch.clear();
                        if !inner.is_empty() {
                            let mut body = Vec::with_capacity(inner.len() * 8);
                            packed(inner, &mut body);
                            len_prefixed(1, &body, &mut scratch);
                        }
                        len_prefixed(n, &scratch, buf);
                    }
                }
                Some(P::Str(_)) => {
                    for x in items {
                        if let P::Str(s) = x {
                            len_prefixed(n, s.as_bytes(), buf);
                        }
                    }
                }
                Some(_) => {
                    scratch.clear();
                    packed(items, &mut scratch);
                    len_prefixed(n, &scratch, buf);
                }
            },
        }
    }
    Ok(())
}

/// Appends the protobuf encoding of `v` (an ipc-types struct) to `buf`.
pub fn encode_value<T: Serialize>(v: &T, buf: &mut Vec<u8>) -> Result<(), Unsupported> {
    encode(&to_p(v)?, buf)
}

// ---- the decoder (for `husky plot`, `husky echo`: the reverse of `encode`) ----

/// Why a protobuf message could not be read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DecodeError(pub String);

impl std::fmt::Display for DecodeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "protobuf: {}", self.0)
    }
}
impl std::error::Error for DecodeError {}

fn bad<T>(what: &str) -> Result<T, DecodeError> {
    Err(DecodeError(what.to_string()))
}

struct Reader<'a> {
    buf: &'a [u8],
}

impl<'a> Reader<'a> {
    fn varint(&mut self) -> Result<u64, DecodeError> {
        let mut v = 0u64;
        for i in 0..10 {
            let Some((&b, rest)) = self.buf.split_first() else {
                return bad("truncated varint");
            };
            self.buf = rest;
            v |= u64::from(b & 0x7f) << (7 * i);
            if b < 0x80 {
                return Ok(v);
            }
        }
        bad("varint longer than 10 bytes")
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        if self.buf.len() < n {
            return bad("truncated field");
        }
        let (a, b) = self.buf.split_at(n);
        self.buf = b;
        Ok(a)
    }
    fn fixed64(&mut self) -> Result<u64, DecodeError> {
        let b = self.take(8)?;
        Ok(u64::from_le_bytes(b.try_into().expect("8 bytes")))
    }
    fn fixed32(&mut self) -> Result<u32, DecodeError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes(b.try_into().expect("4 bytes")))
    }
}

fn scalar_json(shape: &P, wire: u32, r: &mut Reader) -> Result<serde_json::Value, DecodeError> {
    use serde_json::Value;
    Ok(match (shape, wire) {
        (P::U32(_), VARINT) => Value::from(r.varint()? as u32),
        (P::U64(_), VARINT) => Value::from(r.varint()?),
        (P::Bool(_), VARINT) => Value::from(r.varint()? != 0),
        // A non-finite double has no JSON number: null (`erg_margin`'s +inf reads back so).
        (P::F64(_), I64) => serde_json::Number::from_f64(f64::from_bits(r.fixed64()?))
            .map_or(Value::Null, Value::Number),
        (P::F32(_), I32) => serde_json::Number::from_f64(f32::from_bits(r.fixed32()?).into())
            .map_or(Value::Null, Value::Number),
        (P::Str(_), LEN) => {
            let n = r.varint()? as usize;
            let s = std::str::from_utf8(r.take(n)?)
                .map_err(|_| DecodeError("string not UTF-8".into()))?;
            Value::from(s)
        }
        _ => return bad("wire type does not match the schema"),
    })
}

fn default_json(shape: &P) -> serde_json::Value {
    use serde_json::Value;
    match shape {
        P::U32(_) | P::U64(_) => Value::from(0u64),
        P::F64(_) | P::F32(_) => Value::from(0.0),
        P::Str(_) => Value::from(""),
        P::Bool(_) => Value::from(false),
        P::Seq(_) => Value::Array(Vec::new()),
        P::Msg(_, fields) => Value::Object(
            fields
                .iter()
                .map(|(k, p)| ((*k).to_string(), default_json(p)))
                .collect(),
        ),
    }
}

fn skip(wire: u32, r: &mut Reader) -> Result<(), DecodeError> {
    match wire {
        VARINT => r.varint().map(|_| ()),
        I64 => r.fixed64().map(|_| ()),
        LEN => {
            let n = r.varint()? as usize;
            r.take(n).map(|_| ())
        }
        I32 => r.take(4).map(|_| ()),
        _ => bad("unknown wire type"),
    }
}

/// The message `data` of the struct shaped `shape` as the JSON value serde would write.
pub fn decode_json(shape: &P, data: &[u8]) -> Result<serde_json::Value, DecodeError> {
    use serde_json::Value;
    let P::Msg(_, fields) = shape else {
        return bad("not a message shape");
    };
    let mut out = default_json(shape);
    let obj = out.as_object_mut().expect("object");
    let mut r = Reader { buf: data };
    while !r.buf.is_empty() {
        let k = r.varint()?;
        let (number, wire) = ((k >> 3) as usize, (k & 7) as u32);
        let Some((name, fshape)) = number.checked_sub(1).and_then(|i| fields.get(i)) else {
            skip(wire, &mut r)?;
            continue;
        };
        let slot = obj.get_mut(*name).expect("field");
        match fshape {
            P::Msg(..) => {
                let n = r.varint()? as usize;
                *slot = decode_json(fshape, r.take(n)?)?;
            }
            P::Seq(items) => {
                let Some(item) = items.first() else {
                    skip(wire, &mut r)?;
                    continue;
                };
                let arr = slot.as_array_mut().expect("array");
                match item {
                    P::Msg(..) => {
                        let n = r.varint()? as usize;
                        arr.push(decode_json(item, r.take(n)?)?);
                    }
                    P::Seq(inner) => {
                        let n = r.varint()? as usize;
                        let Some(row_shape) = row_shape(inner) else {
                            return bad("an array of non-number arrays");
                        };
                        let row = decode_json(&row_shape, r.take(n)?)?;
                        arr.push(row["values"].clone());
                    }
                    P::Str(_) => arr.push(scalar_json(item, wire, &mut r)?),
                    _ if wire == LEN => {
                        let n = r.varint()? as usize;
                        let mut sub = Reader { buf: r.take(n)? };
                        let inner = match item {
                            P::F64(_) => I64,
                            P::F32(_) => I32,
                            _ => VARINT,
                        };
                        while !sub.buf.is_empty() {
                            arr.push(scalar_json(item, inner, &mut sub)?);
                        }
                    }
                    _ => arr.push(scalar_json(item, wire, &mut r)?),
                }
            }
            _ => *slot = scalar_json(fshape, wire, &mut r)?,
        }
    }
    Ok(Value::Object(std::mem::take(obj)))
}

/// Decodes the message `data` into `T` (whose zeroed value gave `shape`).
pub fn decode<T: serde::de::DeserializeOwned>(shape: &P, data: &[u8]) -> Result<T, DecodeError> {
    let v = decode_json(shape, data)?;
    serde_json::from_value(v).map_err(|e| DecodeError(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::{ControllerTelemetry, Message, NodeStatus, SimTruth};

    #[test]
    fn encoding_is_protobuf_wire_format() {
        // Field 1 uint64 = 150 is `08 96 01` (the protobuf encoding guide's example).
        let mut buf = Vec::new();
        key(1, VARINT, &mut buf);
        varint(150, &mut buf);
        assert_eq!(buf, [0x08, 0x96, 0x01]);
    }

    #[test]
    fn structs_round_trip_through_their_encoding() {
        let mut t = ControllerTelemetry::zeroed();
        t.header.epoch = (1 << 60) + 1;
        t.erg_margin = f64::INFINITY;
        t.v_w = [-0.0, 1e-300];
        t.est_covariance[5] = 7.0;
        let shape = to_p(&ControllerTelemetry::zeroed()).unwrap();
        let mut buf = Vec::new();
        encode_value(&t, &mut buf).unwrap();
        let back: ControllerTelemetry = decode(&shape, &buf).unwrap();
        assert_eq!(back.header.epoch, t.header.epoch);
        assert_eq!(back.erg_margin, f64::INFINITY);
        assert_eq!(back.v_w[0].to_bits(), (-0.0f64).to_bits());
        assert_eq!(back.v_w[1], 1e-300);
        assert_eq!(back.est_covariance, t.est_covariance);

        let mut s = SimTruth::zeroed();
        s.foot_force[3][2] = 42.5;
        let shape = to_p(&SimTruth::zeroed()).unwrap();
        buf.clear();
        encode_value(&s, &mut buf).unwrap();
        let back: SimTruth = decode(&shape, &buf).unwrap();
        assert_eq!(back.foot_force, s.foot_force);

        let mut n = NodeStatus::zeroed();
        n.set_node("controller");
        n.counters[11] = ipc_types::Counter::new("lost", u64::MAX);
        let shape = to_p(&NodeStatus::zeroed()).unwrap();
        buf.clear();
        encode_value(&n, &mut buf).unwrap();
        let back: NodeStatus = decode(&shape, &buf).unwrap();
        assert_eq!(back, n);
        assert!(file_descriptor_set(PACKAGE, &shape).unwrap().len() > 100);
        assert_eq!(full_name(PACKAGE, &shape).unwrap(), "husky.v1.NodeStatus");
    }
}
