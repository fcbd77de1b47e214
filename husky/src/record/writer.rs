//! The writer thread and the MCAP file.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::Receiver;

use anyhow::Context;

use foxglove::Encode;
use foxglove::messages::{FrameTransform, SceneUpdate};
use prost::Message as _;

use super::parts::McapParts;
use super::viz::{SCENE_TOPIC, TF_TOPIC, Viz};
use super::{
    CHUNK_SIZE, COMPACT_CHUNK_SIZE, COMPACT_ZSTD_LEVEL, ChannelSpec, CsvSet, Encoding, Item, Live,
    TimeBase,
};

/// Counters the writer thread shares with the progress line.
#[derive(Debug, Default)]
pub(crate) struct WriterProgress {
    pub written: AtomicU64,
    /// Message bytes before compression.
    pub data_bytes: AtomicU64,
    pub errors: AtomicU64,
    /// Messages a compact recording's channel limits kept out of the file.
    pub decimated: AtomicU64,
}

/// The writer thread: serializes every sample, writes the MCAP parts (and CSV, and the live
/// view), splits the run when a part is due, finishes the last part when the queue closes.
/// Returns the bytes of every part.
pub(crate) fn writer_thread(
    rx: Receiver<Item>,
    mut parts: McapParts,
    encoding: Encoding,
    mut csv: Option<CsvSet>,
    mut live: Option<Live>,
    progress: Arc<WriterProgress>,
) -> anyhow::Result<u64> {
    let mut buf = Vec::with_capacity(4096);
    let mut first_err: Option<anyhow::Error> = None;
    for item in rx {
        buf.clear();
        let r = (|| -> anyhow::Result<bool> {
            let kept = parts.take(&item)?;
            // The live view has its own limits: it may want a message the file does not.
            let live_wants = live
                .as_ref()
                .is_some_and(|l| l.wants(item.channel, item.log_time));
            if kept || live_wants {
                encoding.write(&item.msg, item.log_time, &mut buf)?;
            }
            if kept {
                parts.write(&item, &buf)?;
            }
            if let Some(l) = live.as_mut() {
                if live_wants {
                    l.log(item.channel, &buf, item.log_time);
                }
                l.take(&item);
            }
            if let Some(c) = csv.as_mut() {
                c.write(item.channel, &item.msg)?;
            }
            parts.split_if_due(std::time::Instant::now())?;
            Ok(kept)
        })();
        match r {
            Ok(true) => {
                progress.written.fetch_add(1, Ordering::Relaxed);
                progress
                    .data_bytes
                    .fetch_add(buf.len() as u64, Ordering::Relaxed);
            }
            Ok(false) => {
                progress.decimated.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => {
                // Keep draining the queue (the polling side must not block); report at the end.
                if progress.errors.fetch_add(1, Ordering::Relaxed) == 0 {
                    tracing::error!("recording: {e:#}");
                    first_err = Some(e);
                }
            }
        }
    }
    if let Some(l) = live {
        l.stop();
    }
    let finished = parts.finish();
    let csv_done = csv.as_mut().map_or(Ok(()), CsvSet::finish);
    if let Some(e) = first_err {
        return Err(e.context("writing the recording"));
    }
    let bytes = finished?;
    csv_done.context("writing the CSV files")?;
    Ok(bytes)
}

/// The derived 3D channels ([`super::viz`]) and their MCAP channel ids.
pub(crate) struct VizSink {
    viz: Viz,
    transform: u16,
    scene: u16,
    seq: u32,
    buf: Vec<u8>,
}

impl VizSink {
    /// Adds the two channels (protobuf, Foxglove's schemas) to `w`.
    pub fn add(
        w: &mut mcap::Writer<BufWriter<File>>,
        config: &husky_config::Config,
    ) -> anyhow::Result<Self> {
        let mut channel = |topic: &str, schema: Option<foxglove::Schema>| -> anyhow::Result<u16> {
            let s = schema.context("a foxglove message without its schema")?;
            let sid = w.add_schema(&s.name, &s.encoding, &s.data)?;
            Ok(w.add_channel(sid, topic, "protobuf", &BTreeMap::new())?)
        };
        let transform = channel(TF_TOPIC, FrameTransform::get_schema())?;
        let scene = channel(SCENE_TOPIC, SceneUpdate::get_schema())?;
        Ok(Self {
            viz: Viz::new(config),
            transform,
            scene,
            seq: 0,
            buf: Vec::new(),
        })
    }

    /// Takes `item`; writes a frame when one is due.
    pub fn write(
        &mut self,
        mcap: &mut mcap::Writer<BufWriter<File>>,
        item: &Item,
    ) -> anyhow::Result<()> {
        let Some(f) = self.viz.take(&item.msg, item.log_time) else {
            return Ok(());
        };
        for (channel_id, data) in [
            (self.transform, f.transform.encode_to_vec()),
            (self.scene, f.scene.encode_to_vec()),
        ] {
            self.buf = data;
            let header = mcap::records::MessageHeader {
                channel_id,
                sequence: self.seq,
                log_time: item.log_time,
                publish_time: f.stamp_ns,
            };
            mcap.write_to_known_channel(&header, &self.buf)?;
        }
        self.seq = self.seq.wrapping_add(1);
        Ok(())
    }
}

/// Creates the MCAP file with every channel, its schema and the `husky` metadata record.
pub(crate) fn open_mcap(
    path: &Path,
    specs: &[ChannelSpec],
    encoding: Encoding,
    time: &TimeBase,
    part: u32,
    intervals: &[u64],
) -> anyhow::Result<(mcap::Writer<BufWriter<File>>, Vec<u16>)> {
    let f = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    // Compact: larger chunks and no message index (16 bytes a message, uncompressed: 0.5 GB/h
    // at 2 kHz x 4 channels); readers find messages through the chunk index.
    let compact = encoding == Encoding::Compact;
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .chunk_size(Some(if compact {
            COMPACT_CHUNK_SIZE
        } else {
            CHUNK_SIZE
        }))
        .emit_message_indexes(!compact)
        .compression_level(if compact { COMPACT_ZSTD_LEVEL } else { 0 })
        .profile("")
        .library(concat!("husky record ", env!("CARGO_PKG_VERSION")))
        .create(BufWriter::new(f))
        .with_context(|| format!("cannot write {}", path.display()))?;
    let mut ids = Vec::with_capacity(specs.len());
    let mut schema_ids: BTreeMap<String, u16> = BTreeMap::new();
    for s in specs {
        let name = encoding.schema_name(s.kind);
        let sid = match schema_ids.get(&name) {
            Some(id) => *id,
            None => {
                let data = encoding.schema_data(s.kind);
                let id = w.add_schema(&name, encoding.schema_encoding(), &data)?;
                schema_ids.insert(name, id);
                id
            }
        };
        ids.push(w.add_channel(sid, &s.topic, encoding.message_encoding(), &BTreeMap::new())?);
    }
    let mut meta = metadata(encoding, time, part);
    if compact {
        let limited = super::parts::limit_entries(specs, intervals);
        meta.metadata.insert(
            "compact".into(),
            format!(
                "every number a float, rounded (docs/recording.md \"Compact\"); at most Hz in the file: {}",
                if limited.is_empty() { "none".to_string() } else { limited.join(", ") }
            ),
        );
    }
    w.write_metadata(&meta)?;
    Ok((w, ids))
}

/// The name of the MCAP metadata record that says how the file was made.
pub const METADATA_NAME: &str = "husky";

/// The `husky` metadata record: the encoding, the time base and the part of the run
/// (docs/recording.md).
pub(crate) fn metadata(encoding: Encoding, time: &TimeBase, part: u32) -> mcap::records::Metadata {
    let mut m = BTreeMap::new();
    m.insert("part".into(), part.to_string());
    m.insert("encoding".into(), encoding.name().into());
    m.insert(
        "log_time".into(),
        match time.lockstep_zero_unix_ns {
            Some(_) => "lockstep: Unix ns of the start + simulated time".into(),
            None => "real time: header.stamp_ns (CLOCK_MONOTONIC) + monotonic_to_unix_ns".into(),
        },
    );
    m.insert(
        "monotonic_to_unix_ns".into(),
        time.monotonic_to_unix_ns.to_string(),
    );
    if let Some(z) = time.lockstep_zero_unix_ns {
        m.insert("lockstep_zero_unix_ns".into(), z.to_string());
    }
    m.insert("publish_time".into(), "header.stamp_ns".into());
    m.insert("version".into(), env!("CARGO_PKG_VERSION").into());
    mcap::records::Metadata {
        name: METADATA_NAME.into(),
        metadata: m,
    }
}
