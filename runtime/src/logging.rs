//! tracing for every process: the systemd journal when run by systemd, readable text on a terminal.
//!
//! - `logging.format = "auto"` picks the journal when systemd connected stderr to it
//!   (`JOURNAL_STREAM` names stderr's device and inode, as `systemd.exec(5)` documents), or when
//!   the process is a unit (`INVOCATION_ID`) whose stderr is not a terminal. Otherwise text on stderr.
//! - `RUST_LOG`, when set, replaces `logging.level`.
//! - Colour (ANSI) only on a terminal, and never when `NO_COLOR` is set to anything but the
//!   empty string (<https://no-color.org>).
//! - Every line also goes to the log channel `husky/log` once the process is a node
//!   ([`crate::log_forward`]: never blocking the thread that logs).
//! - iceoryx2's own log (it has its own logger) is forwarded into tracing at the same level,
//!   under the target `iceoryx2`, so it lands in the journal with everything else.

use std::io::IsTerminal;

use husky_config::{LogFormat, Logging};
use tracing_subscriber::EnvFilter;
use tracing_subscriber::filter::LevelFilter;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;

use crate::RuntimeError;
use crate::log_forward::IpcLogLayer;

/// Where log records go.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogOutput {
    /// Human-readable text on stderr.
    Terminal,
    /// The systemd journal (native protocol, structured fields).
    Journald,
}

/// Chooses the output: explicit formats are obeyed; `auto` takes the journal when stderr is the
/// journal stream systemd gave us, or when run as a unit with stderr not on a terminal.
pub fn choose_log_output(
    format: LogFormat,
    stderr_is_journal_stream: bool,
    under_systemd_unit: bool,
    stderr_is_terminal: bool,
) -> LogOutput {
    match format {
        LogFormat::Terminal => LogOutput::Terminal,
        LogFormat::Journald => LogOutput::Journald,
        LogFormat::Auto => {
            if stderr_is_journal_stream || (under_systemd_unit && !stderr_is_terminal) {
                LogOutput::Journald
            } else {
                LogOutput::Terminal
            }
        }
    }
}

/// True when `journal_stream` (`JOURNAL_STREAM`, "DEVICE:INODE") names the file on fd 2.
fn stderr_matches_journal_stream(journal_stream: &str) -> bool {
    let Some((dev, ino)) = journal_stream.split_once(':') else {
        return false;
    };
    let (Ok(dev), Ok(ino)) = (dev.parse::<u64>(), ino.parse::<u64>()) else {
        return false;
    };
    husky_os::fs::stderr_identity() == Some((dev, ino))
}

/// Sets the global tracing subscriber from `[logging]` and the environment, and forwards
/// iceoryx2's log into it. Call once, first thing in `main`.
pub fn init_tracing(logging: &Logging) -> Result<LogOutput, RuntimeError> {
    let (filter, bad_rust_log) = make_filter(logging)?;
    let max_level = filter.max_level_hint().unwrap_or(LevelFilter::TRACE);

    let journal_stream = std::env::var("JOURNAL_STREAM")
        .ok()
        .is_some_and(|v| stderr_matches_journal_stream(&v));
    let unit = std::env::var_os("INVOCATION_ID").is_some();
    let tty = std::io::stderr().is_terminal();
    let ansi = tty && !no_color();
    let mut output = choose_log_output(logging.format, journal_stream, unit, tty);

    let mut journald_error = None;
    if output == LogOutput::Journald {
        match tracing_journald::layer() {
            Ok(layer) => tracing_subscriber::registry()
                .with(filter)
                .with(layer)
                .with(IpcLogLayer::new())
                .try_init()
                .map_err(|e| RuntimeError::Tracing {
                    reason: e.to_string(),
                })?,
            Err(e) => {
                journald_error = Some(e.to_string());
                output = LogOutput::Terminal;
                // The first filter went into the failed attempt's builder: make it again.
                init_terminal(make_filter(logging)?.0, ansi)?;
            }
        }
    } else {
        init_terminal(filter, ansi)?;
    }

    forward_iceoryx2_log(max_level);
    if let Some(e) = journald_error {
        tracing::warn!("cannot reach the systemd journal ({e}); logging to stderr instead");
    }
    if let Some(e) = bad_rust_log {
        tracing::warn!("ignoring {e}; using logging.level = {:?}", logging.level);
    }
    Ok(output)
}

/// True when `NO_COLOR` asks for no colour (set and not empty).
pub fn no_color() -> bool {
    std::env::var_os("NO_COLOR").is_some_and(|v| !v.is_empty())
}

/// `RUST_LOG` when set and valid, else `logging.level`; plus the complaint about a bad `RUST_LOG`.
fn make_filter(logging: &Logging) -> Result<(EnvFilter, Option<String>), RuntimeError> {
    if let Ok(spec) = std::env::var("RUST_LOG")
        && !spec.trim().is_empty()
    {
        return match EnvFilter::try_new(&spec) {
            Ok(f) => Ok((f, None)),
            Err(e) => Ok((
                config_filter(logging)?,
                Some(format!("RUST_LOG={spec:?}: {e}")),
            )),
        };
    }
    Ok((config_filter(logging)?, None))
}

fn config_filter(logging: &Logging) -> Result<EnvFilter, RuntimeError> {
    EnvFilter::try_new(&logging.level).map_err(|e| RuntimeError::Tracing {
        reason: format!("logging.level = {:?}: {e}", logging.level),
    })
}

fn init_terminal(filter: EnvFilter, ansi: bool) -> Result<(), RuntimeError> {
    tracing_subscriber::registry()
        .with(filter)
        .with(
            tracing_subscriber::fmt::layer()
                .with_writer(std::io::stderr)
                .with_ansi(ansi),
        )
        .with(IpcLogLayer::new())
        .try_init()
        .map_err(|e| RuntimeError::Tracing {
            reason: e.to_string(),
        })
}

/// iceoryx2 logs through its own logger (stderr by default). Route it into tracing.
fn forward_iceoryx2_log(max_level: LevelFilter) {
    static BRIDGE: Iceoryx2ToTracing = Iceoryx2ToTracing;
    use iceoryx2::prelude::LogLevel;
    // iceoryx2 has no "off"; Fatal is its quietest.
    let level = match max_level {
        LevelFilter::TRACE => LogLevel::Trace,
        LevelFilter::DEBUG => LogLevel::Debug,
        LevelFilter::INFO => LogLevel::Info,
        LevelFilter::WARN => LogLevel::Warn,
        LevelFilter::ERROR => LogLevel::Error,
        _ => LogLevel::Fatal,
    };
    // Only the first call in a process takes effect (iceoryx2's rule); a second init is refused
    // by tracing already.
    iceoryx2::prelude::set_logger(&BRIDGE);
    iceoryx2::prelude::set_log_level(level);
}

struct Iceoryx2ToTracing;

impl iceoryx2_log::Log for Iceoryx2ToTracing {
    fn log(
        &self,
        level: iceoryx2_log::LogLevel,
        origin: core::fmt::Arguments,
        message: core::fmt::Arguments,
    ) {
        use iceoryx2_log::LogLevel as L;
        // Origins are long Debug dumps of iceoryx2 objects; keep them as a field.
        let o = origin;
        match level {
            L::Trace => tracing::trace!(target: "iceoryx2", origin = %o, "{message}"),
            L::Debug => tracing::debug!(target: "iceoryx2", origin = %o, "{message}"),
            L::Info => tracing::info!(target: "iceoryx2", origin = %o, "{message}"),
            L::Warn => tracing::warn!(target: "iceoryx2", origin = %o, "{message}"),
            L::Error | L::Fatal => tracing::error!(target: "iceoryx2", origin = %o, "{message}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explicit_formats_are_obeyed() {
        for (js, unit, tty) in [(true, true, false), (false, false, true)] {
            assert_eq!(
                choose_log_output(LogFormat::Terminal, js, unit, tty),
                LogOutput::Terminal
            );
            assert_eq!(
                choose_log_output(LogFormat::Journald, js, unit, tty),
                LogOutput::Journald
            );
        }
    }

    #[test]
    fn auto_takes_the_journal_only_under_systemd() {
        use LogOutput::*;
        let auto = |js, unit, tty| choose_log_output(LogFormat::Auto, js, unit, tty);
        assert_eq!(auto(true, true, false), Journald); // StandardError=journal
        assert_eq!(auto(false, true, false), Journald); // a unit with stderr to a file or null
        assert_eq!(auto(false, true, true), Terminal); // a unit on a TTY (StandardError=tty)
        assert_eq!(auto(false, false, true), Terminal); // a shell
        assert_eq!(auto(false, false, false), Terminal); // a pipe, e.g. `husky run`'s children
    }

    #[test]
    fn journal_stream_must_name_stderr() {
        if let Some((dev, ino)) = husky_os::fs::stderr_identity() {
            let me = format!("{dev}:{ino}");
            assert!(stderr_matches_journal_stream(&me));
            let other = format!("{dev}:{}", ino + 1);
            assert!(!stderr_matches_journal_stream(&other));
        }
        assert!(!stderr_matches_journal_stream(""));
        assert!(!stderr_matches_journal_stream("12"));
        assert!(!stderr_matches_journal_stream("a:b"));
    }
}
