//! Channels written in Foxglove's well-known schemas instead of the husky ones: the log lines
//! as `foxglove.Log` (protobuf: the `foxglove` crate's message and `FileDescriptorSet`; JSON:
//! the same fields, with the JSON schema below).

use foxglove::Encode;
use foxglove::messages::{Log, Timestamp};
use ipc_types::{LogLevel, LogRecord};
use serde_json::{Value, json};

/// The schema name of the log channel, in both encodings.
pub const LOG_SCHEMA: &str = "foxglove.Log";

/// `foxglove.Log.Level` of a [`LogLevel`] (Foxglove has no TRACE: it is DEBUG).
pub fn foxglove_level(raw: u32) -> i32 {
    match LogLevel::from_raw(raw) {
        Some(LogLevel::Trace | LogLevel::Debug) => 1,
        Some(LogLevel::Info) => 2,
        Some(LogLevel::Warn) => 3,
        Some(LogLevel::Error) => 4,
        None => 0,
    }
}

/// The names of `foxglove.Log.Level`, by value.
pub const FOXGLOVE_LEVELS: [&str; 6] = ["UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"];

fn timestamp(unix_ns: u64) -> Timestamp {
    let sec = u32::try_from(unix_ns / 1_000_000_000).unwrap_or(u32::MAX);
    Timestamp::new(sec, (unix_ns % 1_000_000_000) as u32)
}

/// The `foxglove.Log` of a log line logged (in the file's time base) at `log_time`: the name is
/// the node's.
pub fn log_message(r: &LogRecord, log_time: u64) -> Log {
    Log {
        timestamp: Some(timestamp(log_time)),
        level: foxglove_level(r.level),
        message: r.message().to_string(),
        name: r.node().to_string(),
        file: r.file().to_string(),
        line: r.line,
    }
}

/// The protobuf `FileDescriptorSet` of `foxglove.Log`.
pub fn log_proto_schema() -> Vec<u8> {
    Log::get_schema()
        .map(|s| s.data.into_owned())
        .unwrap_or_default()
}

/// Appends the protobuf `foxglove.Log` of `r` to `buf`.
pub fn write_log_proto(r: &LogRecord, log_time: u64, buf: &mut Vec<u8>) -> anyhow::Result<()> {
    log_message(r, log_time).encode(buf)?;
    Ok(())
}

/// Appends the JSON `foxglove.Log` of `r` to `buf` (`timestamp` as `{sec, nsec}`, `level` the
/// number, as Foxglove's JSON schema has it).
pub fn write_log_json(r: &LogRecord, log_time: u64, buf: &mut Vec<u8>) -> anyhow::Result<()> {
    let v = json!({
        "timestamp": {"sec": log_time / 1_000_000_000, "nsec": log_time % 1_000_000_000},
        "level": foxglove_level(r.level),
        "message": r.message(),
        "name": r.node(),
        "file": r.file(),
        "line": r.line,
    });
    serde_json::to_writer(buf, &v)?;
    Ok(())
}

/// The JSON schema of the JSON `foxglove.Log`; `level` names its values (`oneOf` of `const`s
/// with their titles, as Foxglove's own JSON schemas do).
pub fn log_json_schema() -> Value {
    let levels: Vec<Value> = FOXGLOVE_LEVELS
        .iter()
        .enumerate()
        .map(|(i, n)| json!({"title": n, "const": i}))
        .collect();
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": LOG_SCHEMA,
        "description": "A log message (one line of a process of the stack)",
        "type": "object",
        "properties": {
            "timestamp": {
                "type": "object",
                "title": "time",
                "properties": {
                    "sec": {"type": "integer", "minimum": 0},
                    "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
                },
                "required": ["sec", "nsec"],
            },
            "level": {"type": "integer", "title": "foxglove.LogLevel", "oneOf": levels},
            "message": {"type": "string"},
            "name": {"type": "string", "description": "The node"},
            "file": {"type": "string"},
            "line": {"type": "integer", "minimum": 0},
        },
        "required": ["timestamp", "level", "message", "name", "file", "line"],
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::Message;
    use prost::Message as _;

    #[test]
    fn a_log_line_is_a_foxglove_log_that_decodes_back() {
        let mut r = LogRecord::zeroed();
        r.level = LogLevel::Warn.raw();
        r.line = 42;
        r.set_node("controller");
        r.set_file("services/controller/src/lib.rs");
        r.message[..5].copy_from_slice(b"stale");
        let mut buf = Vec::new();
        write_log_proto(&r, 1_700_000_000_123_456_789, &mut buf).unwrap();
        let back = Log::decode(buf.as_slice()).unwrap();
        assert_eq!(back.level, 3);
        assert_eq!(back.name, "controller");
        assert_eq!(back.message, "stale");
        assert_eq!(back.line, 42);
        assert_eq!(
            back.timestamp,
            Some(Timestamp::new(1_700_000_000, 123_456_789))
        );
        assert!(log_proto_schema().len() > 100);
        buf.clear();
        write_log_json(&r, 1_700_000_000_123_456_789, &mut buf).unwrap();
        let v: Value = serde_json::from_slice(&buf).unwrap();
        assert_eq!(v["timestamp"]["nsec"], 123_456_789);
        assert_eq!(v["level"], 3);
        assert_eq!(
            log_json_schema()["properties"]["level"]["oneOf"][3]["title"],
            "WARNING"
        );
    }
}
