//! One run in several files (issue 20): `record.split_mb` and `record.split_minutes` finish the
//! current file and go on in the next; every part is a complete MCAP (summary, every channel,
//! its part number), the parts together hold every tick once, and `husky plot` reads the
//! split run. One iceoryx2 prefix per test.

use std::path::Path;
use std::process::{Command, Stdio};

use husky::record::{self, parts};
use ipc_types::{JointState, Message};
use serde_json::Value;

mod common;
mod record_support;

use common::{assert_released, husky};
use record_support::{TempDir, peer, prefix};

/// Per part (argv[1:]): finished (summary), its channels, the `husky` metadata's part, and the
/// JointState seqs in it.
const PARTS_READER: &str = r#"
import json, sys
from mcap.reader import make_reader
out = []
for path in sys.argv[2:]:
    with open(path, "rb") as f:
        r = make_reader(f)
        s = r.get_summary()
        md = {m.name: dict(m.metadata) for m in r.iter_metadata()}
        seqs = [m.sequence for _, ch, m in r.iter_messages(topics=[sys.argv[1]])]
        out.append({"summary": s is not None,
                    "channels": sorted(c.topic for c in s.channels.values()) if s else [],
                    "part": md.get("husky", {}).get("part"), "seqs": seqs})
print(json.dumps(out))
"#;

fn read_parts(parts: &[std::path::PathBuf]) -> Vec<Value> {
    let out = Command::new(peer::python())
        .arg("-c")
        .arg(PARTS_READER)
        .arg(JointState::SERVICE)
        .args(parts)
        .stderr(Stdio::inherit())
        .output()
        .expect("python");
    assert!(out.status.success(), "the Python reader failed");
    serde_json::from_slice::<Value>(&out.stdout)
        .expect("reader JSON")
        .as_array()
        .expect("parts")
        .clone()
}

fn config(dir: &Path, record: &str) -> String {
    let p = dir.join("husky.toml");
    std::fs::write(&p, format!("[record]\n{record}")).expect("config");
    p.to_str().expect("utf-8").to_string()
}

/// Every part is finished, has every channel of the first and its own number.
fn assert_complete(read: &[Value]) {
    for (k, p) in read.iter().enumerate() {
        assert_eq!(p["summary"], true, "part {} not finished", k + 1);
        assert_eq!(p["channels"], read[0]["channels"], "part {}", k + 1);
        assert_eq!(p["part"], (k + 1).to_string(), "part {}", k + 1);
    }
}

#[test]
fn a_run_split_by_size_has_every_tick_once_across_complete_parts_and_plots() {
    let p = prefix();
    let dir = TempDir::new();
    let run_dir = dir.0.join("run");
    // 0.2 MB: a lockstep run writes about 3 MB a second of wall time, the size is looked at
    // every 0.1 s.
    let cfg = config(&dir.0, "split_mb = 0.2\nsplit_minutes = 0.0\n");
    let out = husky(
        &p,
        &[
            "run",
            "--lockstep",
            "--duration",
            "1",
            "--config",
            &cfg,
            "--out",
            run_dir.to_str().expect("utf-8"),
        ],
    )
    .stderr(Stdio::inherit())
    .output()
    .expect("husky run");
    assert!(out.status.success(), "husky run failed: {:?}", out.status);
    assert_released(&p);
    let files = parts::run_parts(&run_dir);
    assert!(files.len() >= 2, "{} part(s): {files:?}", files.len());
    assert_eq!(files[0], run_dir.join(record::MCAP_FILE));
    let read = read_parts(&files);
    assert_complete(&read);
    // One plant: the seqs of all parts in order are one contiguous run, each tick once.
    let seqs: Vec<u64> = read
        .iter()
        .flat_map(|p| p["seqs"].as_array().expect("seqs").clone())
        .map(|s| s.as_u64().expect("seq"))
        .collect();
    assert!(seqs.len() > 4000, "{} JointStates", seqs.len());
    for w in seqs.windows(2) {
        assert_eq!(w[1], w[0] + 1, "a tick lost or repeated at a split");
    }
    // Every part but the last holds ticks (the last may hold only the status and log lines of
    // the run's tail, after the plant stopped, when the split before it came late in the run).
    for (k, p) in read.iter().enumerate().take(read.len() - 1) {
        assert!(
            !p["seqs"].as_array().expect("seqs").is_empty(),
            "part {} has no JointState",
            k + 1
        );
    }
    // `husky plot` reads the split run.
    let plots = dir.0.join("plots");
    let o = Command::new(common::EXE)
        .args(["plot", run_dir.to_str().expect("utf-8"), "--out"])
        .arg(&plots)
        .stderr(Stdio::inherit())
        .output()
        .expect("husky plot");
    assert!(o.status.success(), "husky plot of a split run failed");
    for fig in common::FIGURES {
        let len = std::fs::metadata(plots.join(fig)).map_or(0, |m| m.len());
        assert!(len > 10_000, "{fig}: {len} bytes");
    }
}

#[test]
fn a_recording_split_by_time_goes_on_in_a_new_complete_part() {
    let p = prefix();
    let dir = TempDir::new();
    let out = dir.0.join("rec");
    // 0.005 min = 0.3 s: a 1.5 s recording is 5 or 6 parts.
    let cfg = config(&dir.0, "split_mb = 0.0\nsplit_minutes = 0.005\n");
    let o = husky(
        &p,
        &[
            "record",
            "--config",
            &cfg,
            "--duration",
            "1.5",
            "--out",
            out.to_str().expect("utf-8"),
        ],
    )
    .stderr(Stdio::inherit())
    .output()
    .expect("husky record");
    assert!(o.status.success(), "husky record failed");
    assert_released(&p);
    let files = parts::run_parts(&out);
    assert!(
        (3..=7).contains(&files.len()),
        "{} parts for 1.5 s at 0.3 s",
        files.len()
    );
    assert_complete(&read_parts(&files));
}
