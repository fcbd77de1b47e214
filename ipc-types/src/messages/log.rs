//! The log channel: every process's log lines, one fixed-size message per line, for the
//! recorder (which writes them as `foxglove.Log`) and `husky echo husky/log`.

use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

use super::{Header, Message, read_name, text, write_name};
use crate::raw_enum;
use crate::validate::{ValidationError, check_enum, check_text};

raw_enum! {
    /// The level of a log line. Raw value in [`LogRecord::level`]. The values above `Trace` are
    /// those of `foxglove.Log.Level` (DEBUG = 1 ... ERROR = 4).
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
    pub enum LogLevel: u32 {
        /// tracing's TRACE.
        Trace = 0 => "trace",
        /// tracing's DEBUG.
        Debug = 1 => "debug",
        /// tracing's INFO.
        Info = 2 => "info",
        /// tracing's WARN.
        Warn = 3 => "warn",
        /// tracing's ERROR.
        Error = 4 => "error",
    }
}

/// Bytes of [`LogRecord::message`]: a longer line is cut at a character boundary and ends
/// with `...`.
pub const LOG_MESSAGE_BYTES: usize = 512;
/// Bytes of [`LogRecord::file`] (a longer path keeps its end).
pub const LOG_FILE_BYTES: usize = 96;
/// Bytes of [`LogRecord::target`].
pub const LOG_TARGET_BYTES: usize = 64;
/// Publishers of the log channel `husky/log`: one per process of the stack, and spares.
pub const MAX_LOG_PUBLISHERS: usize = 16;

/// One log line of a process. Channel `husky/log`, which takes up to [`MAX_LOG_PUBLISHERS`]
/// publishers (every process's log forwarder, `husky_runtime`'s logging).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("husky.LogRecord.v1")]
pub struct LogRecord {
    /// Header; the source and epoch of the process, its own seq, `stamp_ns` the time of the
    /// line (`CLOCK_MONOTONIC`).
    pub header: Header,
    /// Raw [`LogLevel`].
    pub level: u32,
    /// Line in `file` (0: unknown).
    pub line: u32,
    /// Lines this publisher dropped since it started, before this one (its queue was full).
    pub dropped: u64,
    /// NUL-padded node name of the process (`controller`, `plant-sim`, ...).
    #[serde(with = "text")]
    pub node: [u8; 24],
    /// NUL-padded tracing target (the module path, or `iceoryx2`).
    #[serde(with = "text")]
    pub target: [u8; LOG_TARGET_BYTES],
    /// NUL-padded source file.
    #[serde(with = "text")]
    pub file: [u8; LOG_FILE_BYTES],
    /// NUL-padded message, with the event's other fields as ` name=value`.
    #[serde(with = "text")]
    pub message: [u8; LOG_MESSAGE_BYTES],
}

impl LogRecord {
    /// The decoded level, `None` when unknown.
    pub fn level(&self) -> Option<LogLevel> {
        LogLevel::from_raw(self.level)
    }
    /// The node name.
    pub fn node(&self) -> &str {
        read_name(&self.node)
    }
    /// Sets the node name (truncated to 24 bytes).
    pub fn set_node(&mut self, name: &str) {
        write_name(&mut self.node, name);
    }
    /// The target.
    pub fn target(&self) -> &str {
        read_name(&self.target)
    }
    /// Sets the target (truncated).
    pub fn set_target(&mut self, target: &str) {
        write_name(&mut self.target, target);
    }
    /// The source file.
    pub fn file(&self) -> &str {
        read_name(&self.file)
    }
    /// Sets the source file; a path longer than the field keeps its end (the file name).
    pub fn set_file(&mut self, file: &str) {
        let mut start = file.len().saturating_sub(LOG_FILE_BYTES);
        while !file.is_char_boundary(start) {
            start += 1;
        }
        write_name(&mut self.file, &file[start..]);
    }
    /// The message.
    pub fn message(&self) -> &str {
        read_name(&self.message)
    }
}

impl Message for LogRecord {
    message_header! {
        service: "husky/log",
        name: "log",
    }
    fn validate(&self) -> Result<(), ValidationError> {
        self.header.validate()?;
        check_enum("log.level", self.level, self.level().is_some())?;
        check_text("log.node", &self.node)?;
        check_text("log.target", &self.target)?;
        check_text("log.file", &self.file)?;
        check_text("log.message", &self.message)
    }
    fn zeroed() -> Self {
        Self {
            header: Header::default(),
            level: LogLevel::Info as u32,
            line: 0,
            dropped: 0,
            node: [0; 24],
            target: [0; LOG_TARGET_BYTES],
            file: [0; LOG_FILE_BYTES],
            message: [0; LOG_MESSAGE_BYTES],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_fields_read_back_and_a_long_path_keeps_its_file_name() {
        let mut r = LogRecord::zeroed();
        r.header = Header::new(crate::Source::Software, 1, 0, 5);
        r.set_node("controller");
        r.set_target("husky_controller::stages");
        let long = format!("{}/stages/mod.rs", "x".repeat(200));
        r.set_file(&long);
        assert_eq!(r.node(), "controller");
        assert_eq!(r.target(), "husky_controller::stages");
        assert!(r.file().ends_with("/stages/mod.rs"), "{}", r.file());
        assert_eq!(r.file().len(), LOG_FILE_BYTES);
        assert!(r.validate().is_ok());
        r.level = 9;
        assert!(r.validate().is_err());
    }
}
