//! The log lines in the recording (issue 20): every process's lines go to `husky/log`
//! (`husky_runtime::log_forward`), and the recorder writes them as `foxglove.Log`, read back by
//! the Python `mcap` reader with the file's schema. One iceoryx2 prefix per test.

use std::time::{Duration, Instant, SystemTime};

use husky::record::{self, Kind};
use ipc_types::{Header, JointState, LogLevel, LogRecord, Message, Source};
use serde_json::Value;

mod common;
mod record_support;

use common::{assert_released, prefix_config};
use record_support::{
    PATIENCE, Proc, TempDir, assert_every_channel_typed, encoding_arg, prefix,
    read_with_python_args, start_recorder,
};

fn unix_ns() -> u64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .expect("clock")
        .as_nanos() as u64
}

/// The messages of the log channel as the Python reader decoded them, with their enum names.
fn log_messages(read: &Value) -> Vec<(Value, Value)> {
    let c = &read["channels"][LogRecord::SERVICE];
    let msgs = c["messages"].as_array().expect("log messages").clone();
    let names = c["enum_names"].as_array().expect("names").clone();
    msgs.into_iter().zip(names).collect()
}

/// Issue 20's test: a warning the controller logs (it refuses a plant sample with a NaN) is
/// in the recording as a `foxglove.Log` named `controller`, level WARNING, with its file and
/// line, stamped within the run.
#[test]
fn a_warning_of_the_controller_is_a_foxglove_log_named_controller_in_the_recording() {
    let p = prefix();
    let dir = TempDir::new();
    let out = dir.0.join("rec");
    let started = unix_ns();
    let mut rec = Proc::start(&p, &["record", "--out", out.to_str().expect("utf-8")]);
    rec.line_starting(record::READY_LINE);
    let mut ctrl = common::start(&p, &["controller"]);

    let node = husky_runtime::create_node(&prefix_config(&p), "test-plant").expect("node");
    let js = ipc_types::publisher(&ipc_types::joint_state(&node).expect("channel")).expect("pub");
    let logs = ipc_types::subscriber(&ipc_types::log_record(&node).expect("log"), 64).expect("sub");
    let mut bad = JointState::zeroed();
    bad.position[4] = f64::NAN;
    let until = Instant::now() + PATIENCE;
    let mut seen = None;
    let mut seq = 0;
    while seen.is_none() {
        assert!(
            Instant::now() < until,
            "no warning of the controller on husky/log"
        );
        bad.header = Header::new(Source::Sim, 7, seq, husky_runtime::monotonic_ns());
        seq += 1;
        ipc_types::send(&js, &bad).expect("send");
        std::thread::sleep(Duration::from_millis(100));
        while let Ok(Some(s)) = logs.receive() {
            let r: LogRecord = *s.payload();
            if r.node() == "controller" && r.level() == Some(LogLevel::Warn) {
                seen = Some(r);
            }
        }
    }
    let seen = seen.expect("seen");
    assert!(
        seen.message().contains("plant sample refused"),
        "{}",
        seen.message()
    );
    // The recorder polls every millisecond: give it a moment, then stop both.
    std::thread::sleep(Duration::from_millis(300));
    assert!(ctrl.terminate().success(), "controller did not exit 0");
    assert!(rec.stop(libc::SIGTERM).success(), "record did not exit 0");
    let stopped = unix_ns();
    drop((js, logs, node));
    assert_released(&p);

    let read = read_with_python_args(&out.join(record::MCAP_FILE), &["all"]);
    assert_every_channel_typed(&read, record::Encoding::Protobuf, false);
    let c = &read["channels"][LogRecord::SERVICE];
    assert_eq!(c["schema_name"], "foxglove.Log");
    assert_eq!(c["schema_encoding"], "protobuf");
    let all = log_messages(&read);
    let warning = all
        .iter()
        .find(|(m, _)| {
            m["name"] == "controller"
                && m["message"]
                    .as_str()
                    .is_some_and(|s| s.contains("plant sample refused"))
        })
        .unwrap_or_else(|| panic!("no warning of the controller in {all:?}"));
    let (m, names) = warning;
    assert_eq!(m["level"], 3, "{m}");
    assert_eq!(names["level"][1], "WARNING", "{names}");
    assert!(
        m["file"]
            .as_str()
            .is_some_and(|f| f.ends_with("controller.rs")),
        "{m}"
    );
    assert!(m["line"].as_u64().is_some_and(|l| l > 0), "{m}");
    let t = m["timestamp"]["seconds"].as_u64().expect("seconds") * 1_000_000_000
        + m["timestamp"]["nanos"].as_u64().unwrap_or(0);
    assert!(
        t >= started - 1_000_000_000 && t <= stopped,
        "{t} outside the run"
    );
    // Every line is named for its node (the tests log at warn: a few of each process).
    for (m, _) in &all {
        assert!(m["name"] == "controller" || m["name"] == "recorder", "{m}");
    }
}

/// A line published on `husky/log` is one `foxglove.Log` of the file in both encodings: every
/// field (the name is the node, the level Foxglove's, the timestamp the log time), the JSON
/// one valid against its schema.
#[test]
fn a_log_record_is_a_foxglove_log_with_every_field_in_both_encodings() {
    for encoding in [
        record::Encoding::Protobuf,
        record::Encoding::Compact,
        record::Encoding::Json,
    ] {
        let p = prefix();
        let dir = TempDir::new();
        let out = dir.0.join("rec");
        let enc = encoding_arg(encoding);
        let mut rec = start_recorder(&p, encoding, &out);
        let node = husky_runtime::create_node(&prefix_config(&p), "test-log").expect("node");
        let publisher =
            ipc_types::publisher(&ipc_types::log_record(&node).expect("log")).expect("publisher");
        let mut r = LogRecord::zeroed();
        let stamp = husky_runtime::monotonic_ns();
        r.header = Header::new(Source::Software, 9, 0, stamp);
        r.level = LogLevel::Error.raw();
        r.line = 4242;
        r.set_node("test-node");
        r.set_file("a/b/c.rs");
        let text = "a \"quoted\", text: é";
        r.message[..text.len()].copy_from_slice(text.as_bytes());
        ipc_types::send(&publisher, &r).expect("send");
        std::thread::sleep(Duration::from_millis(300));
        assert!(rec.stop(libc::SIGTERM).success(), "record did not exit 0");
        drop((publisher, node));
        assert_released(&p);

        let read = read_with_python_args(&out.join(record::MCAP_FILE), &["all"]);
        assert_every_channel_typed(&read, encoding, false);
        assert_eq!(
            read["channels"][LogRecord::SERVICE]["schema_name"],
            encoding.schema_name(Kind::LogRecord)
        );
        let offset: i128 = read["metadata"][record::METADATA_NAME]["monotonic_to_unix_ns"]
            .as_str()
            .expect("offset")
            .parse()
            .expect("number");
        let log_time = (i128::from(stamp) + offset) as u64;
        let all = log_messages(&read);
        let (m, names) = all
            .iter()
            .find(|(m, _)| m["name"] == "test-node")
            .unwrap_or_else(|| panic!("{enc}: the line is not in {all:?}"));
        assert_eq!(m["level"], 4, "{enc}: {m}");
        assert_eq!(m["message"], text, "{enc}");
        assert_eq!(m["file"], "a/b/c.rs", "{enc}");
        assert_eq!(m["line"], 4242, "{enc}");
        let (sec, nsec) = match encoding {
            record::Encoding::Protobuf | record::Encoding::Compact => {
                assert_eq!(names["level"][1], "ERROR", "{names}");
                ("seconds", "nanos")
            }
            record::Encoding::Json => ("sec", "nsec"),
        };
        assert_eq!(m["timestamp"][sec], log_time / 1_000_000_000, "{enc}: {m}");
        assert_eq!(m["timestamp"][nsec], log_time % 1_000_000_000, "{enc}: {m}");
    }
}
