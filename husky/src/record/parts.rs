//! One run in several files (`record.split_mb`, `record.split_minutes`): the writer finishes
//! the current file (summary, index: a complete MCAP) and goes on in the next, each with every
//! channel, schema and the `husky` metadata (and its `part` number).
//!
//! Names: part 1 is `recording.mcap` (what a run is known by: the disk guard, `husky plot`),
//! part k >= 2 is `recording-00k.mcap`. [`run_parts`] lists them in order.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use super::{ChannelSpec, Encoding, Item, MCAP_FILE, TimeBase, VizSink, open_mcap};

/// How often the writer looks at the current file's size (one `stat` of the writer thread;
/// a lockstep run writes ~3 MB a second of wall time, a checked size once a second let a short
/// run end before its first look).
const SIZE_CHECK: Duration = Duration::from_millis(100);

/// The file of part `part` (1-based) of the run in `dir`.
pub fn part_path(dir: &Path, part: u32) -> PathBuf {
    if part <= 1 {
        dir.join(MCAP_FILE)
    } else {
        dir.join(format!("recording-{part:03}.mcap"))
    }
}

/// The parts of the run in `dir` that exist, in order (part 1 first; it stops at the first
/// number missing).
pub fn run_parts(dir: &Path) -> Vec<PathBuf> {
    (1..)
        .map(|k| part_path(dir, k))
        .take_while(|p| p.is_file())
        .collect()
}

/// When a file is finished: size (bytes) or age; `None` for neither.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SplitRule {
    /// Bytes of a file, as the file system has them (chunks are flushed at 1 MiB).
    pub bytes: Option<u64>,
    /// Age of a file.
    pub age: Option<Duration>,
}

impl SplitRule {
    /// The rule of `[record]`.
    pub fn from_config(r: &husky_config::Record) -> Self {
        Self {
            bytes: (r.split_mb > 0.0).then_some((r.split_mb * 1e6) as u64),
            age: (r.split_minutes > 0.0).then(|| Duration::from_secs_f64(r.split_minutes * 60.0)),
        }
    }
}

type Mcap = mcap::Writer<BufWriter<File>>;

/// The run's files: the open one and what it takes to open the next.
pub(crate) struct McapParts {
    dir: PathBuf,
    specs: Vec<ChannelSpec>,
    encoding: Encoding,
    time: TimeBase,
    config: husky_config::Config,
    rule: SplitRule,
    part: u32,
    mcap: Mcap,
    ids: Vec<u16>,
    viz: Option<VizSink>,
    opened: Instant,
    next_check: Instant,
    /// Bytes of the finished parts.
    finished: u64,
    /// Per channel: the file's interval (ns; 0: every message) and the log time of the next
    /// message it takes ([`file_intervals`]).
    limits: Vec<(u64, u64)>,
}

/// The interval, ns, at which the file of `encoding` keeps each channel of `specs` (0: every
/// message): `record.compact_channel_hz` in a compact recording, every message otherwise.
/// A topic there that is not recorded is refused (a typo would keep the channel at full rate).
pub fn file_intervals(
    specs: &[ChannelSpec],
    encoding: Encoding,
    r: &husky_config::Record,
) -> anyhow::Result<Vec<u64>> {
    if encoding != Encoding::Compact {
        return Ok(vec![0; specs.len()]);
    }
    for e in &r.compact_channel_hz {
        let (t, _) = husky_config::parse_live_entry(e)
            .map_err(|why| anyhow::anyhow!("record.compact_channel_hz: {why}"))?;
        if !specs.iter().any(|s| s.topic == t) {
            anyhow::bail!("record.compact_channel_hz: {t:?} is not a recorded channel");
        }
    }
    specs
        .iter()
        .map(|s| {
            let hz = r
                .compact_hz(&s.topic)
                .map_err(|why| anyhow::anyhow!("record.compact_channel_hz: {why}"))?;
            Ok(if hz > 0.0 { (1e9 / hz) as u64 } else { 0 })
        })
        .collect()
}

/// The limited channels of `intervals` (of [`file_intervals`]) as `"topic=Hz"`.
pub fn limit_entries(specs: &[ChannelSpec], intervals: &[u64]) -> Vec<String> {
    specs
        .iter()
        .zip(intervals)
        .filter(|(_, i)| **i > 0)
        .map(|(s, i)| format!("{}={}", s.topic, 1e9 / *i as f64))
        .collect()
}

impl McapParts {
    /// Part 1 of the run in `dir`.
    pub fn open(
        dir: &Path,
        specs: &[ChannelSpec],
        encoding: Encoding,
        time: &TimeBase,
        config: &husky_config::Config,
    ) -> anyhow::Result<Self> {
        let limits = file_intervals(specs, encoding, &config.record)?
            .into_iter()
            .map(|i| (i, 0))
            .collect();
        let (mcap, ids, viz) = open_part(dir, 1, specs, encoding, time, config)?;
        let now = Instant::now();
        Ok(Self {
            dir: dir.to_path_buf(),
            specs: specs.to_vec(),
            encoding,
            time: *time,
            config: config.clone(),
            rule: SplitRule::from_config(&config.record),
            part: 1,
            mcap,
            ids,
            viz,
            opened: now,
            next_check: now + SIZE_CHECK,
            finished: 0,
            limits,
        })
    }

    /// Takes `item` for the 3D channels (writing the frame it makes due); whether the file
    /// keeps `item` itself (`false`: over its channel's rate, a compact recording's limits;
    /// then it is not to be encoded or written).
    pub fn take(&mut self, item: &Item) -> anyhow::Result<bool> {
        if let Some(v) = self.viz.as_mut() {
            v.write(&mut self.mcap, item)?;
        }
        let (interval, next) = &mut self.limits[item.channel];
        Ok(*interval == 0 || super::live::admit(next, *interval, item.log_time))
    }

    /// Writes the message `data` of `item`, which [`Self::take`] kept.
    pub fn write(&mut self, item: &Item, data: &[u8]) -> anyhow::Result<()> {
        let h = *item.msg.header();
        let header = mcap::records::MessageHeader {
            channel_id: self.ids[item.channel],
            // The MCAP field is 32 bits; the full seq is in the message.
            sequence: h.seq as u32,
            log_time: item.log_time,
            publish_time: h.stamp_ns,
        };
        self.mcap.write_to_known_channel(&header, data)?;
        Ok(())
    }

    /// Goes on in the next part when the open one is over its size or age (the size is read
    /// every 0.1 s).
    pub fn split_if_due(&mut self, now: Instant) -> anyhow::Result<()> {
        let old = self
            .rule
            .age
            .is_some_and(|a| now.duration_since(self.opened) >= a);
        let big = match self.rule.bytes {
            Some(limit) if now >= self.next_check => {
                self.next_check = now + SIZE_CHECK;
                self.bytes_now() >= limit
            }
            _ => false,
        };
        if !(old || big) {
            return Ok(());
        }
        let next = self.part + 1;
        let (mcap, ids, viz) = open_part(
            &self.dir,
            next,
            &self.specs,
            self.encoding,
            &self.time,
            &self.config,
        )?;
        let done = std::mem::replace(&mut self.mcap, mcap);
        self.finished += finish(done, &part_path(&self.dir, self.part))?;
        tracing::info!(
            "recording: {} finished ({}), going on in {}",
            part_path(&self.dir, self.part).display(),
            if big {
                "record.split_mb"
            } else {
                "record.split_minutes"
            },
            part_path(&self.dir, next).display()
        );
        self.part = next;
        self.ids = ids;
        self.viz = viz;
        self.opened = now;
        self.next_check = now + SIZE_CHECK;
        Ok(())
    }

    fn bytes_now(&self) -> u64 {
        std::fs::metadata(part_path(&self.dir, self.part)).map_or(0, |m| m.len())
    }

    /// Finishes the open part; the bytes of every part.
    pub fn finish(self) -> anyhow::Result<u64> {
        let path = part_path(&self.dir, self.part);
        Ok(self.finished + finish(self.mcap, &path)?)
    }
}

fn open_part(
    dir: &Path,
    part: u32,
    specs: &[ChannelSpec],
    encoding: Encoding,
    time: &TimeBase,
    config: &husky_config::Config,
) -> anyhow::Result<(Mcap, Vec<u16>, Option<VizSink>)> {
    let intervals = file_intervals(specs, encoding, &config.record)?;
    let (mut mcap, ids) = open_mcap(
        &part_path(dir, part),
        specs,
        encoding,
        time,
        part,
        &intervals,
    )?;
    // The 3D channels are Foxglove's protobuf schemas: protobuf recordings only.
    let viz = match encoding {
        Encoding::Protobuf | Encoding::Compact => Some(VizSink::add(&mut mcap, config)?),
        Encoding::Json => None,
    };
    Ok((mcap, ids, viz))
}

/// Writes the summary and index of `mcap` (at `path`) and flushes it; its size.
fn finish(mut mcap: Mcap, path: &Path) -> anyhow::Result<u64> {
    use anyhow::Context;
    use std::io::Write;
    mcap.finish()
        .map(|_| ())
        .map_err(anyhow::Error::from)
        .and_then(|()| Ok(mcap.into_inner().flush()?))
        .with_context(|| format!("cannot finish {}", path.display()))?;
    Ok(std::fs::metadata(path).map_or(0, |m| m.len()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_are_named_in_order_and_listed_up_to_the_first_gap() {
        let dir = std::env::temp_dir().join(format!("husky-parts-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        assert_eq!(part_path(&dir, 1), dir.join("recording.mcap"));
        assert_eq!(part_path(&dir, 12), dir.join("recording-012.mcap"));
        for k in [1, 2, 4] {
            std::fs::write(part_path(&dir, k), b"x").unwrap();
        }
        assert_eq!(run_parts(&dir), [part_path(&dir, 1), part_path(&dir, 2)]);
        std::fs::remove_dir_all(&dir).unwrap();
        let mut r = husky_config::Config::defaults().record;
        r.split_mb = 0.5;
        r.split_minutes = 0.0;
        let rule = SplitRule::from_config(&r);
        assert_eq!((rule.bytes, rule.age), (Some(500_000), None));
    }

    #[test]
    fn a_run_split_by_age_reads_back_whole_with_husky_plot_s_loader() {
        use ipc_types::{Header, JointState, Message, Source};
        let dir = std::env::temp_dir().join(format!("husky-parts-age-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let mut config = husky_config::Config::defaults();
        config.record.split_minutes = 1.0;
        let specs = super::super::channels();
        let js = specs
            .iter()
            .position(|s| s.kind == super::super::Kind::JointState);
        let time = TimeBase::now(false);
        let mut parts = McapParts::open(&dir, &specs, Encoding::Protobuf, &time, &config).unwrap();
        let start = Instant::now();
        let mut buf = Vec::new();
        for seq in 0..30u64 {
            let mut m = JointState::zeroed();
            m.header = Header::new(Source::Sim, 1, seq, 1_000_000 * (seq + 1));
            let item = Item {
                channel: js.unwrap(),
                log_time: m.header.stamp_ns,
                msg: m.into(),
            };
            buf.clear();
            Encoding::Protobuf
                .write(&item.msg, item.log_time, &mut buf)
                .unwrap();
            parts.write(&item, &buf).unwrap();
            // A minute passes every 10 messages.
            parts
                .split_if_due(start + Duration::from_secs(61 * (seq / 10 + 1) - 60))
                .unwrap();
        }
        assert!(parts.finish().unwrap() > 0);
        let files = run_parts(&dir);
        assert_eq!(files.len(), 3, "{files:?}");
        let data = crate::plot::RunData::from_parts(&files).unwrap();
        let seqs: Vec<u64> = data.joint_state.iter().map(|m| m.header.seq).collect();
        assert_eq!(seqs, (0..30).collect::<Vec<_>>());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
