//! The compact recording (issue 20: at most 1 GB an hour at the service's config, every control
//! channel at full rate): a lockstep run recorded with `--encoding compact` keeps every message
//! of the control channels and at most `record.compact_channel_hz` of the others, says so in
//! its metadata, reads back in Python and in `husky plot`, and is several times smaller than
//! the lossless file of the same run. One iceoryx2 prefix per run.

use husky::record;
use serde_json::Value;
use std::path::Path;

mod common;
mod record_support;

use record_support::{TempDir, assert_every_channel_typed, prefix, read_with_python};

/// `husky run --lockstep --duration 2 --encoding E --out DIR`, which must succeed.
fn lockstep_run(encoding: record::Encoding, dir: &Path) {
    let args = ["--duration", "2", "--encoding", encoding.name()];
    record_support::lockstep_run_with(&prefix(), dir, &args);
}

fn count(read: &Value, topic: &str) -> u64 {
    read["channels"][topic]["count"].as_u64().unwrap_or(0)
}

/// Seconds between the first and the last log time of `topic`.
fn span_s(read: &Value, topic: &str) -> f64 {
    let r = &read["channels"][topic]["log_range"];
    (r[1].as_u64().expect("range") - r[0].as_u64().expect("range")) as f64 / 1e9
}

#[test]
fn a_compact_recording_keeps_the_control_channels_whole_and_limits_the_others() {
    let dir = TempDir::new();
    let (full_dir, compact_dir) = (dir.0.join("full"), dir.0.join("compact"));
    lockstep_run(record::Encoding::Protobuf, &full_dir);
    lockstep_run(record::Encoding::Compact, &compact_dir);
    let full = read_with_python(&full_dir.join(record::MCAP_FILE));
    let compact = read_with_python(&compact_dir.join(record::MCAP_FILE));
    assert_every_channel_typed(&compact, record::Encoding::Compact, true);

    let config = husky_config::Config::defaults();
    let limited: Vec<(String, f64)> = config
        .record
        .compact_channel_hz
        .iter()
        .map(|e| {
            let (t, hz) = husky_config::parse_live_entry(e).expect("entry");
            (t.to_string(), hz)
        })
        .collect();
    assert!(!limited.is_empty(), "the shipped config limits channels");
    for (topic, hz) in &limited {
        let n = count(&compact, topic);
        let span = span_s(&compact, topic);
        // At most one message per interval (and the first), and not far fewer.
        assert!(
            n as f64 <= span * hz + 1.0,
            "{topic}: {n} in {span} s at {hz} Hz"
        );
        assert!(
            n as f64 >= 0.9 * span * hz,
            "{topic}: {n} in {span} s at {hz} Hz"
        );
        assert!(
            count(&full, topic) > 10 * n,
            "{topic}: full {}",
            count(&full, topic)
        );
    }
    // The run's summary says what was decimated.
    let summary: Value = serde_json::from_slice(
        &std::fs::read(compact_dir.join("summary.json")).expect("summary.json"),
    )
    .expect("summary JSON");
    assert_eq!(summary["recording_encoding"], "compact");
    assert_eq!(
        summary["recording_decimated"],
        serde_json::json!(config.record.compact_channel_hz)
    );
    let md = compact["metadata"][record::METADATA_NAME]["compact"]
        .as_str()
        .expect("the compact metadata");
    for (topic, hz) in &limited {
        assert!(md.contains(&format!("{topic}={hz}")), "{md}");
    }
    // The control channels keep every message: no gap in any seq, one every tick.
    for topic in [
        "husky/plant/joint_state",
        "husky/plant/body_state",
        "husky/cmd/joints",
        "husky/cmd/thrust",
    ] {
        assert!(
            !limited.iter().any(|(t, _)| t == topic),
            "{topic} is a control channel"
        );
        let n = count(&compact, topic);
        let span = span_s(&compact, topic);
        assert!(n > 4000, "{topic}: {n}");
        // Lockstep log times are simulated time: one message every 0.5 ms, none left out.
        assert!(
            (n - 1) as f64 >= 0.999 * span * 2000.0,
            "{topic}: {n} in {span} s"
        );
        assert_eq!(compact["channels"][topic]["gaps"], 0, "{topic}");
    }
    let size = |d: &Path| {
        std::fs::metadata(d.join(record::MCAP_FILE))
            .expect("file")
            .len()
    };
    let (f, c) = (size(&full_dir), size(&compact_dir));
    assert!(c * 4 < f, "compact {c} B against lossless {f} B");

    // husky plot reads it (the figures from floats; `husky run` drew them once already).
    let plots = compact_dir.join("plots");
    std::fs::remove_dir_all(&plots).expect("the run's figures");
    let plotted = std::process::Command::new(env!("CARGO_BIN_EXE_husky"))
        .args(["plot", compact_dir.to_str().expect("utf-8")])
        .output()
        .expect("husky plot");
    let err = String::from_utf8_lossy(&plotted.stderr);
    assert!(plotted.status.success(), "husky plot failed: {err}");
    assert!(!err.contains("not decodable"), "{err}");
    for fig in ["fig5_body.png", "fig9_grf.png", "fig10_erg.png"] {
        assert!(plots.join(fig).is_file(), "{fig}: {err}");
    }
}
