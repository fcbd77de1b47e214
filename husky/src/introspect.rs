//! Introspection from the shell, as `ros2 topic echo` / `ros2 topic hz` do it for ROS:
//!
//! - `husky echo CHANNEL`: every sample of one channel as it arrives, as pretty JSON between
//!   `---` lines, or with `--json` one compact JSON object per line (JSON Lines, for `jq`). The
//!   fields are the ipc-types structs' own, as the recorder's JSON encoding writes them.
//!   `--count N` stops after N samples; `--timeout S` gives up (exit 1) when nothing came for S
//!   seconds.
//! - `husky hz CHANNEL`: the channel's rate, once a second, from the publishers' header stamps
//!   (CLOCK_MONOTONIC at the source, so the reader's own scheduling does not enter): samples
//!   per second, the mean, min, max and standard deviation of the interval, and samples lost
//!   (gaps in `header.seq` within one publisher epoch). `--window N`: the statistics over the last
//!   N samples (default 2000, a second at 2 kHz). `--duration S` stops after S seconds.
//! - `husky status --json` ([`status_json`]): the rows of `husky status` as one JSON document;
//!   enums by name, epochs as strings (JavaScript numbers hold 53 bits).
//!
//! CHANNEL is an iceoryx2 service name (`husky/plant/joint_state`), its CSV name in a
//! recording (`joint_state`, `status_controller`), or the end of its name after a `/`
//! (`plant/joint_state`, `status/controller`; one that fits several channels is refused, naming
//! them); `husky echo --list` prints them. Channels are opened with
//! their owners' settings (`ipc_types::open_channel_as_owned`), so a reader started before the
//! stack does not lock its publishers out. A new subscriber gets the newest sample at once
//! (history 1): `echo` prints it, `hz` leaves it out of the timing.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use ipc_types::{ControllerMode, Health, NodeStatus};

use crate::outln;
use crate::procs::Common;
use crate::record::{AnyMsg, ChannelSpec, Tap, channels};

/// Arguments of `husky echo`.
#[derive(Debug, Clone, clap::Args)]
pub struct EchoArgs {
    #[command(flatten)]
    /// `--config` and `--prefix`.
    pub common: Common,
    /// The channel: `husky/plant/joint_state`, `joint_state`, `status_controller`, ...
    #[arg(required_unless_present = "list")]
    pub channel: Option<String>,
    /// One compact JSON object per line (JSON Lines) instead of pretty JSON between `---`.
    #[arg(long)]
    pub json: bool,
    /// Stop after this many samples.
    #[arg(long, short = 'n', value_name = "N")]
    pub count: Option<u64>,
    /// Exit 1 when no sample came for this long, s (default: wait until Ctrl-C).
    #[arg(long, value_name = "S")]
    pub timeout: Option<f64>,
    /// Print the channels (service name, CSV name, message type) and exit.
    #[arg(long)]
    pub list: bool,
}

/// Arguments of `husky hz`.
#[derive(Debug, Clone, clap::Args)]
pub struct HzArgs {
    #[command(flatten)]
    /// `--config` and `--prefix`.
    pub common: Common,
    /// The channel: `husky/plant/joint_state`, `joint_state`, `status_controller`, ...
    pub channel: String,
    /// Statistics over the last N samples.
    #[arg(long, default_value_t = 2000, value_name = "N")]
    pub window: usize,
    /// Stop after this long, s (default: until Ctrl-C).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
}

/// The channel that `name` names (module docs), or an error listing them all (or the ones an
/// ambiguous name fits).
pub fn resolve(name: &str) -> anyhow::Result<ChannelSpec> {
    let all = channels();
    if let Some(c) = all.iter().find(|c| c.topic == name || c.csv_name == name) {
        return Ok(c.clone());
    }
    let suffix = format!("/{name}");
    let fits: Vec<&ChannelSpec> = all.iter().filter(|c| c.topic.ends_with(&suffix)).collect();
    match fits.as_slice() {
        [c] => Ok((*c).clone()),
        [] => bail!(
            "no channel {name:?}; the channels are: {}",
            all.iter()
                .map(|c| c.topic.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ),
        many => bail!(
            "{name:?} fits several channels: {}",
            many.iter()
                .map(|c| c.topic.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

fn open(
    common: &Common,
    who: &str,
    spec: &ChannelSpec,
) -> anyhow::Result<(iceoryx2::node::Node<ipc_types::Ipc>, Box<dyn Tap>)> {
    let config = common.load().map_err(anyhow::Error::msg)?;
    let node = husky_runtime::create_node(&config, who).context("iceoryx2 node")?;
    let tap = spec
        .kind
        .subscribe(&node, &spec.topic)
        .with_context(|| format!("subscribe to {}", spec.topic))?;
    Ok((node, tap))
}

fn seconds(name: &str, v: Option<f64>) -> anyhow::Result<Option<Duration>> {
    match v {
        None => Ok(None),
        Some(s) if s.is_finite() && s > 0.0 && s < 1e9 => Ok(Some(Duration::from_secs_f64(s))),
        Some(s) => bail!("{name} {s}: a positive number of seconds"),
    }
}

/// `husky echo`.
pub fn echo(a: &EchoArgs) -> anyhow::Result<()> {
    if a.list {
        for c in channels() {
            outln!("{:<32} {:<22} {}", c.topic, c.csv_name, c.kind.type_name());
        }
        return Ok(());
    }
    let spec = resolve(a.channel.as_deref().unwrap_or_default())?;
    let timeout = seconds("--timeout", a.timeout)?;
    let shutdown = husky_runtime::install_shutdown_handler()?;
    let (_node, mut tap) = open(&a.common, "echo", &spec)?;
    let mut printed = 0u64;
    let mut last = Instant::now();
    let mut line = Vec::with_capacity(4096);
    while !shutdown.requested() && a.count.is_none_or(|n| printed < n) {
        let mut batch: Vec<AnyMsg> = Vec::new();
        tap.poll(256, &mut |m| batch.push(m))
            .map_err(|e| anyhow::anyhow!("receive from {}: {e}", spec.topic))?;
        if batch.is_empty() {
            if let Some(t) = timeout
                && last.elapsed() >= t
            {
                bail!(
                    "nothing on {} for {t:?}: is its publisher running?",
                    spec.topic
                );
            }
            std::thread::sleep(Duration::from_millis(1));
            continue;
        }
        last = Instant::now();
        for m in batch {
            if a.count.is_some_and(|n| printed >= n) {
                break;
            }
            line.clear();
            m.write_json(&mut line)?;
            let text = if a.json {
                String::from_utf8_lossy(&line).into_owned()
            } else {
                let v: serde_json::Value = serde_json::from_slice(&line)?;
                format!("{}\n---", serde_json::to_string_pretty(&v)?)
            };
            // A closed pipe (`husky echo ... | head`): done.
            if !crate::out::print_stdout(format_args!("{text}\n")) {
                return Ok(());
            }
            printed += 1;
        }
    }
    Ok(())
}

/// Interval statistics of a window of stamps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rate {
    /// Samples in the window.
    pub samples: usize,
    /// Samples per second over the window.
    pub hz: f64,
    /// Mean interval, s.
    pub mean_s: f64,
    /// Smallest interval, s.
    pub min_s: f64,
    /// Largest interval, s.
    pub max_s: f64,
    /// Standard deviation of the interval, s.
    pub std_s: f64,
}

/// The rate of `stamps_ns` (in order of arrival); `None` below two samples or with no time
/// between the first and the last.
pub fn rate(stamps_ns: &VecDeque<u64>) -> Option<Rate> {
    let n = stamps_ns.len();
    if n < 2 {
        return None;
    }
    let span = stamps_ns[n - 1].checked_sub(stamps_ns[0])?;
    if span == 0 {
        return None;
    }
    let dts: Vec<f64> = stamps_ns
        .iter()
        .zip(stamps_ns.iter().skip(1))
        .map(|(a, b)| b.saturating_sub(*a) as f64 * 1e-9)
        .collect();
    let mean = dts.iter().sum::<f64>() / dts.len() as f64;
    let var = dts.iter().map(|d| (d - mean) * (d - mean)).sum::<f64>() / dts.len() as f64;
    Some(Rate {
        samples: n,
        hz: (n - 1) as f64 / (span as f64 * 1e-9),
        mean_s: mean,
        min_s: dts.iter().copied().fold(f64::INFINITY, f64::min),
        max_s: dts.iter().copied().fold(0.0, f64::max),
        std_s: var.sqrt(),
    })
}

/// Samples lost between two consecutive samples of one publisher: the gap in `header.seq`
/// within an epoch (0 across epochs: a new publisher starts its own count).
pub fn lost(prev: Option<(u64, u64)>, epoch: u64, seq: u64) -> u64 {
    match prev {
        Some((e, s)) if e == epoch && seq > s => seq - s - 1,
        _ => 0,
    }
}

/// `husky hz`.
pub fn hz(a: &HzArgs) -> anyhow::Result<()> {
    if a.window < 2 {
        bail!("--window {}: at least 2 samples", a.window);
    }
    let spec = resolve(&a.channel)?;
    let duration = seconds("--duration", a.duration)?;
    let shutdown = husky_runtime::install_shutdown_handler()?;
    let (_node, mut tap) = open(&a.common, "hz", &spec)?;
    let started = Instant::now();
    // The history sample is older than the subscription: not part of the timing.
    tap.poll(usize::MAX, &mut |_| {})
        .map_err(|e| anyhow::anyhow!("receive from {}: {e}", spec.topic))?;
    let mut stamps: VecDeque<u64> = VecDeque::with_capacity(a.window + 1);
    let mut prev: Option<(u64, u64)> = None;
    let (mut total, mut lost_total) = (0u64, 0u64);
    let mut next_report = started + Duration::from_secs(1);
    loop {
        tap.poll(usize::MAX, &mut |m| {
            let h = m.header();
            lost_total += lost(prev, h.epoch, h.seq);
            prev = Some((h.epoch, h.seq));
            total += 1;
            if stamps.len() == a.window {
                stamps.pop_front();
            }
            stamps.push_back(h.stamp_ns);
        })
        .map_err(|e| anyhow::anyhow!("receive from {}: {e}", spec.topic))?;
        let now = Instant::now();
        let done = shutdown.requested() || duration.is_some_and(|d| now - started >= d);
        if now >= next_report || done {
            next_report += Duration::from_secs(1);
            let text = match rate(&stamps) {
                Some(r) => format!(
                    "{}: {:.1} Hz  interval mean {:.3} ms, min {:.3} ms, max {:.3} ms, std {:.3} ms  (window {}, received {}, lost {})",
                    spec.topic,
                    r.hz,
                    r.mean_s * 1e3,
                    r.min_s * 1e3,
                    r.max_s * 1e3,
                    r.std_s * 1e3,
                    r.samples,
                    total,
                    lost_total
                ),
                None => format!("{}: no samples yet (received {total})", spec.topic),
            };
            if !crate::out::print_stdout(format_args!("{text}\n")) {
                return Ok(());
            }
        }
        if done {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// The rows of `husky status` as JSON (module docs); `now_ns` for the ages.
pub fn status_json(rows: &[(&'static str, Option<NodeStatus>)], now_ns: u64) -> serde_json::Value {
    use serde_json::json;
    let nodes: Vec<serde_json::Value> = rows
        .iter()
        .map(|(name, st)| {
            let Some(s) = st else {
                return json!({"node": name, "running": false});
            };
            let age_ms = now_ns.saturating_sub(s.header.stamp_ns) as f64 / 1e6;
            let gone = age_ms > 2000.0 || s.health() == Some(Health::Stopping);
            let us = |v: &[u64; 4]| {
                json!({"p50": v[0] as f64 / 1e3, "p99": v[1] as f64 / 1e3,
                       "p999": v[2] as f64 / 1e3, "max": v[3] as f64 / 1e3})
            };
            let counters: serde_json::Map<String, serde_json::Value> = s
                .counters
                .iter()
                .filter(|c| !c.name().is_empty())
                .map(|c| (c.name().to_string(), json!(c.value)))
                .collect();
            json!({
                "node": name,
                "running": !gone,
                "health": s.health().map_or("?", |h| h.name()),
                "mode": if *name == "controller" {
                    ControllerMode::from_raw(s.mode).map_or("?", |m| m.name())
                } else {
                    "-"
                },
                "detail": s.detail(),
                "source": s.header.source().map_or("?", |x| x.name()),
                "epoch": s.header.epoch.to_string(),
                "age_ms": age_ms,
                "ticks": s.ticks,
                "overruns": s.overruns,
                "period_us": us(&s.period_ns),
                "compute_us": us(&s.compute_ns),
                "counters": counters,
            })
        })
        .collect();
    json!({ "nodes": nodes })
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::Message;

    #[test]
    fn rate_of_a_regular_stream_with_one_late_sample() {
        // 0.5 ms apart, one 1.0 ms gap: 5 samples over 2.5 ms.
        let s: VecDeque<u64> = [0, 500_000, 1_000_000, 2_000_000, 2_500_000].into();
        let r = rate(&s).unwrap();
        assert_eq!(r.samples, 5);
        assert!((r.hz - 4.0 / 2.5e-3).abs() < 1e-6, "{r:?}");
        assert!((r.mean_s - 0.625e-3).abs() < 1e-12);
        assert!((r.min_s - 0.5e-3).abs() < 1e-12);
        assert!((r.max_s - 1.0e-3).abs() < 1e-12);
        // Intervals 0.5, 0.5, 1.0, 0.5 ms: deviations -0.125, -0.125, 0.375, -0.125.
        let std = ((3.0 * 0.125f64.powi(2) + 0.375f64.powi(2)) / 4.0).sqrt() * 1e-3;
        assert!((r.std_s - std).abs() < 1e-12, "{} vs {std}", r.std_s);
        assert_eq!(rate(&[7u64].into()), None);
        assert_eq!(rate(&[7u64, 7].into()), None);
    }

    #[test]
    fn lost_counts_seq_gaps_within_an_epoch_only() {
        assert_eq!(lost(None, 1, 10), 0);
        assert_eq!(lost(Some((1, 10)), 1, 11), 0);
        assert_eq!(lost(Some((1, 10)), 1, 14), 3);
        assert_eq!(lost(Some((1, 10)), 2, 0), 0, "a new publisher");
        assert_eq!(lost(Some((1, 10)), 1, 10), 0, "a repeat is not a loss");
    }

    #[test]
    fn every_channel_resolves_by_topic_csv_name_and_end_of_name() {
        for c in channels() {
            assert_eq!(resolve(&c.topic).unwrap(), c);
            assert_eq!(resolve(&c.csv_name).unwrap(), c);
        }
        assert_eq!(
            resolve("status/controller").unwrap().csv_name,
            "status_controller"
        );
        let e = resolve("controller").unwrap_err().to_string();
        assert!(
            e.contains("several") && e.contains("husky/telemetry/controller"),
            "{e}"
        );
        assert_eq!(
            resolve("plant/joint_state").unwrap().topic,
            "husky/plant/joint_state"
        );
        // Only whole segments at the end.
        assert!(resolve("state").is_err());
        let e = resolve("nope").unwrap_err().to_string();
        assert!(e.contains("husky/plant/joint_state"), "{e}");
    }

    #[test]
    fn status_json_names_enums_and_writes_epochs_as_strings() {
        let mut s = NodeStatus::zeroed();
        s.header.epoch = (1 << 60) + 1;
        s.header.stamp_ns = 1_000_000_000;
        s.health = Health::Warning as u32;
        s.mode = ControllerMode::Walking as u32;
        s.counters[0] = ipc_types::Counter::new("estop", 1);
        s.set_detail("hold: stale");
        let v = status_json(
            &[("controller", Some(s)), ("plant-sim", None)],
            1_500_000_000,
        );
        let c = &v["nodes"][0];
        assert_eq!(c["running"], true);
        assert_eq!(c["health"], "warning");
        assert_eq!(c["mode"], "Walking");
        assert_eq!(c["epoch"], ((1u64 << 60) + 1).to_string());
        assert_eq!(c["counters"]["estop"], 1);
        assert_eq!(c["detail"], "hold: stale");
        assert!((c["age_ms"].as_f64().unwrap() - 500.0).abs() < 1e-9);
        assert_eq!(v["nodes"][1]["running"], false);
    }
}
