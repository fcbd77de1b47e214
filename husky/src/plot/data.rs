//! [`RunData`]: the messages of one run, per channel, sorted by stamp; read from a recording or
//! filled in process.

use std::path::Path;

use ipc_types::{BodyState, ControllerTelemetry, GrfEstimate, JointState, Message, SimTruth};

use crate::record::Kind;
use crate::record::proto::{self, P};

/// Why a recording could not be read at all.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The file could not be opened or read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// Not an MCAP file, or broken before the first message.
    #[error("{path} is not a readable MCAP recording: {reason}")]
    Mcap {
        /// The file.
        path: String,
        /// What the reader said.
        reason: String,
    },
}

/// The channels `husky plot` draws, as recorded. Each vector is sorted by `header.stamp_ns`.
///
/// Build it with [`RunData::from_mcap`] or fill the vectors directly (tests, in-process runs)
/// and call [`RunData::sort`].
#[derive(Debug, Clone, Default)]
pub struct RunData {
    /// `husky/plant/joint_state`.
    pub joint_state: Vec<JointState>,
    /// `husky/plant/body_state`.
    pub body_state: Vec<BodyState>,
    /// `husky/est/grf`.
    pub grf: Vec<GrfEstimate>,
    /// `husky/telemetry/controller`.
    pub telemetry: Vec<ControllerTelemetry>,
    /// `husky/sim/truth` (empty on a hardware run).
    pub truth: Vec<SimTruth>,
    /// What was odd in the recording but did not stop the reading (undecodable messages, a
    /// truncated end).
    pub warnings: Vec<String>,
}

/// The largest recording `husky plot` reads into memory, bytes (4 GiB; the shipped recorder
/// writes about 3 MB/s).
pub const MAX_MCAP_BYTES: u64 = 4 << 30;

impl RunData {
    /// [`RunData::from_mcap`] of every part of a run (`record.split_mb`, `split_minutes`), in
    /// order, as one run.
    pub fn from_parts(paths: &[std::path::PathBuf]) -> Result<RunData, LoadError> {
        let mut data = RunData::default();
        for p in paths {
            let part = RunData::from_mcap(p)?;
            data.joint_state.extend(part.joint_state);
            data.body_state.extend(part.body_state);
            data.grf.extend(part.grf);
            data.telemetry.extend(part.telemetry);
            data.truth.extend(part.truth);
            data.warnings.extend(part.warnings);
        }
        data.sort();
        Ok(data)
    }

    /// Reads every message of the channels above from an MCAP recording (message encoding
    /// `protobuf` or `json`, as `husky record` writes them). Other channels are ignored.
    ///
    /// A file that breaks after some messages (a recorder that was killed) gives the messages
    /// before the break and a warning; undecodable messages are counted in a warning per channel.
    pub fn from_mcap(path: &Path) -> Result<RunData, LoadError> {
        let shown = path.display().to_string();
        // A regular file, opened without blocking, of bounded size (a FIFO or /dev/zero as
        // RUN_DIR/recording.mcap is refused, not waited on or read without end).
        let buf = husky_config::fsio::read_regular(path, MAX_MCAP_BYTES, true).map_err(|e| {
            LoadError::Io {
                path: shown.clone(),
                source: match e {
                    husky_config::fsio::FileError::Io(e) => e,
                    other => std::io::Error::other(other.to_string()),
                },
            }
        })?;
        let stream = mcap::MessageStream::new(&buf).map_err(|e| LoadError::Mcap {
            path: shown.clone(),
            reason: e.to_string(),
        })?;
        let mut data = RunData::default();
        let kinds = [
            Kind::JointState,
            Kind::BodyState,
            Kind::GrfEstimate,
            Kind::ControllerTelemetry,
            Kind::SimTruth,
        ];
        let (full, compact) = (kinds.map(Kind::proto_shape), kinds.map(Kind::compact_shape));
        let compact_package = format!("{}.", proto::COMPACT_PACKAGE);
        let mut bad = std::collections::BTreeMap::<String, (u64, String)>::new();
        for (messages, item) in stream.enumerate() {
            let msg = match item {
                Ok(m) => m,
                Err(e) if messages == 0 => {
                    return Err(LoadError::Mcap {
                        path: shown,
                        reason: e.to_string(),
                    });
                }
                Err(e) => {
                    data.warnings.push(format!(
                        "{shown}: reading stopped after {messages} messages: {e}"
                    ));
                    break;
                }
            };
            let topic = msg.channel.topic.as_str();
            let enc = msg.channel.message_encoding.as_str();
            // A compact recording's schemas are package husky.v1.compact (floats).
            let shapes = match &msg.channel.schema {
                Some(s) if s.name.starts_with(&compact_package) => &compact,
                _ => &full,
            };
            let r = match topic {
                JointState::SERVICE => decode(enc, &shapes[0], &msg.data, &mut data.joint_state),
                BodyState::SERVICE => decode(enc, &shapes[1], &msg.data, &mut data.body_state),
                GrfEstimate::SERVICE => decode(enc, &shapes[2], &msg.data, &mut data.grf),
                ControllerTelemetry::SERVICE => {
                    decode(enc, &shapes[3], &msg.data, &mut data.telemetry)
                }
                SimTruth::SERVICE => decode(enc, &shapes[4], &msg.data, &mut data.truth),
                _ => Ok(()),
            };
            if let Err(e) = r {
                let entry = bad.entry(topic.to_string()).or_insert((0, e.to_string()));
                entry.0 += 1;
            }
        }
        for (topic, (n, first)) in bad {
            data.warnings.push(format!(
                "{topic}: {n} message(s) not decodable and skipped (first: {first})"
            ));
        }
        data.sort();
        Ok(data)
    }

    /// Sorts every channel by stamp (a recording is in log-time order per chunk, not always
    /// overall).
    pub fn sort(&mut self) {
        self.joint_state.sort_by_key(|m| m.header.stamp_ns);
        self.body_state.sort_by_key(|m| m.header.stamp_ns);
        self.grf.sort_by_key(|m| m.header.stamp_ns);
        self.telemetry.sort_by_key(|m| m.header.stamp_ns);
        self.truth.sort_by_key(|m| m.header.stamp_ns);
    }

    /// The first and the last stamp over every channel, ns; `None` when the run is empty.
    pub fn stamp_range(&self) -> Option<(u64, u64)> {
        [
            ends(&self.joint_state),
            ends(&self.body_state),
            ends(&self.grf),
            ends(&self.telemetry),
            ends(&self.truth),
        ]
        .into_iter()
        .flatten()
        .reduce(|a, b| (a.0.min(b.0), a.1.max(b.1)))
    }

    /// True when the run has ground truth (a simulated plant).
    pub fn has_truth(&self) -> bool {
        !self.truth.is_empty()
    }
}

fn ends<T: Message>(v: &[T]) -> Option<(u64, u64)> {
    Some((v.first()?.header().stamp_ns, v.last()?.header().stamp_ns))
}

/// Decodes one message of either encoding of the recorder (`protobuf`, `json`).
fn decode<T: Message>(
    encoding: &str,
    shape: &P,
    data: &[u8],
    out: &mut Vec<T>,
) -> Result<(), String> {
    let m = match encoding {
        "protobuf" => proto::decode::<T>(shape, data).map_err(|e| e.to_string())?,
        "json" => serde_json::from_slice::<T>(data).map_err(|e| e.to_string())?,
        other => return Err(format!("message encoding {other:?} is not the recorder's")),
    };
    out.push(m);
    Ok(())
}

/// The latest message of `v` (sorted by stamp) stamped at or before `stamp_ns`; the first one
/// when all are later. `None` only for an empty `v`.
pub(crate) fn at_or_before<T: Message>(v: &[T], stamp_ns: u64) -> Option<&T> {
    let i = v.partition_point(|m| m.header().stamp_ns <= stamp_ns);
    v.get(i.saturating_sub(1))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tel(stamp: u64) -> ControllerTelemetry {
        let mut t = ControllerTelemetry::zeroed();
        t.header.stamp_ns = stamp;
        t
    }

    #[test]
    fn at_or_before_picks_the_latest_not_after() {
        let v = [tel(10), tel(20), tel(30)];
        assert_eq!(at_or_before(&v, 5).map(|m| m.header.stamp_ns), Some(10));
        assert_eq!(at_or_before(&v, 20).map(|m| m.header.stamp_ns), Some(20));
        assert_eq!(at_or_before(&v, 29).map(|m| m.header.stamp_ns), Some(20));
        assert_eq!(at_or_before(&v, 99).map(|m| m.header.stamp_ns), Some(30));
        assert!(at_or_before::<ControllerTelemetry>(&[], 1).is_none());
    }

    #[test]
    fn a_file_that_is_not_mcap_is_a_clear_error() {
        let dir = std::env::temp_dir().join(format!("husky-plot-data-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("recording.mcap");
        std::fs::write(&p, b"not an mcap file at all").unwrap();
        let e = RunData::from_mcap(&p).unwrap_err().to_string();
        assert!(e.contains("not a readable MCAP"), "{e}");
        let e = RunData::from_mcap(&dir.join("absent.mcap"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("cannot read"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
