//! The fake Pixhawk (`fake_pixhawk.py`, pymavlink) driven from Rust, shared by the bridge's tests
//! (`tests/pymavlink_peer.rs`, in-process loop) and the process tests of the `husky` binary
//! (`husky/tests/mavlink_bridge_process.rs`, which include this file by path).
//!
//! Python comes from `HUSKY_PYTHON`, else `.venv/bin/python` at the workspace root
//! (`scripts/setup-python-peers` creates it); without either the tests fail and say so.
// Each test binary uses a subset of these.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

use serde_json::Value;

/// One millisecond in ns.
pub const MS: u64 = 1_000_000;
/// MAV_CMD_DO_SET_ACTUATOR.
pub const DO_SET_ACTUATOR: u64 = 187;
/// MAV_CMD_COMPONENT_ARM_DISARM.
pub const ARM_DISARM: u64 = 400;
/// MAV_CMD_SET_MESSAGE_INTERVAL.
pub const SET_MESSAGE_INTERVAL: u64 = 511;

/// The workspace root: the nearest folder above the including crate with the workspace's
/// Cargo.lock (the crates including this file sit at different depths).
pub fn workspace_root() -> PathBuf {
    let here = Path::new(env!("CARGO_MANIFEST_DIR"));
    here.ancestors()
        .find(|d| d.join("Cargo.lock").is_file())
        .unwrap_or(here)
        .to_path_buf()
}

/// The Python with pymavlink.
pub fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("HUSKY_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = workspace_root().join(".venv/bin/python");
    assert!(
        venv.exists(),
        "no Python peer: HUSKY_PYTHON is unset and {} does not exist; run scripts/setup-python-peers",
        venv.display()
    );
    venv
}

/// The fake Pixhawk process and what it reported (one JSON line per frame received).
pub struct Peer {
    child: Child,
    stdin: ChildStdin,
    lines: Receiver<Value>,
    /// Everything reported so far.
    pub seen: Vec<Value>,
    /// Its UDP port (udpin on 127.0.0.1, chosen by the OS).
    pub port: u16,
}

impl Peer {
    /// Starts the peer with `args` and waits for its port.
    pub fn start(args: &[&str]) -> Self {
        let script = workspace_root().join("drivers/mavlink-bridge/tests/peer/fake_pixhawk.py");
        let mut child = Command::new(python())
            .arg(&script)
            .args(args)
            .env("MAVLINK20", "1")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .expect("start the Python peer (run scripts/setup-python-peers)");
        let stdin = child.stdin.take().unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, lines) = channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                let v: Value = serde_json::from_str(&line)
                    .unwrap_or_else(|e| panic!("peer printed non-JSON {line:?}: {e}"));
                if tx.send(v).is_err() {
                    break;
                }
            }
        });
        let ready = lines
            .recv_timeout(Duration::from_secs(60))
            .expect("peer did not start (is pymavlink installed? run scripts/setup-python-peers)");
        assert_eq!(ready["event"], "ready", "{ready}");
        let port = ready["port"].as_u64().unwrap() as u16;
        Self {
            child,
            stdin,
            lines,
            seen: Vec::new(),
            port,
        }
    }

    /// One command line to the peer (see `fake_pixhawk.py`).
    pub fn say(&mut self, line: &str) {
        writeln!(self.stdin, "{line}").unwrap();
        self.stdin.flush().unwrap();
    }

    /// Collects what arrives for `d`.
    pub fn pump(&mut self, d: Duration) {
        let end = Instant::now() + d;
        while let Some(left) = end.checked_duration_since(Instant::now()) {
            match self.lines.recv_timeout(left) {
                Ok(v) => self.seen.push(v),
                Err(_) => break,
            }
        }
    }

    /// Tells the peer to quit; returns everything it reported and its final statistics line.
    pub fn finish(mut self) -> (Vec<Value>, Value) {
        self.say("quit");
        let mut stats = Value::Null;
        while let Ok(v) = self.lines.recv_timeout(Duration::from_secs(30)) {
            if v["event"] == "stats" {
                stats = v;
                break;
            }
            self.seen.push(v);
        }
        let _ = self.child.wait();
        (self.seen, stats)
    }
}

/// Frames of `kind` the peer received.
pub fn frames<'a>(seen: &'a [Value], kind: &str) -> Vec<&'a Value> {
    seen.iter().filter(|v| v["type"] == kind).collect()
}

/// COMMAND_LONGs of `command` the peer received.
pub fn commands(seen: &[Value], command: u64) -> Vec<&Value> {
    frames(seen, "COMMAND_LONG")
        .into_iter()
        .filter(|v| v["fields"]["command"] == command)
        .collect()
}

/// When the peer received a frame (CLOCK_MONOTONIC ns).
pub fn t_ns(v: &Value) -> u64 {
    v["t_ns"].as_u64().unwrap()
}

/// A numeric field (NaN for null: NaN is not JSON).
pub fn f(v: &Value, field: &str) -> f64 {
    v["fields"][field].as_f64().unwrap_or(f64::NAN)
}

/// Checks the ThrustCommand failsafes in what the peer saw (px4 back-end, shipped calibration),
/// `last` being when the last ThrustCommand was handed over (CLOCK_MONOTONIC ns).
///
/// Zero thrust no earlier than 100 ms after it and at most 100 ms + 150 ms (tolerance: one loop
/// period for the command to be taken, one thrust slot, scheduling of several processes on two
/// shared cores); no thrust afterwards; the disarm no earlier than 1 s and at most 1 s + 300 ms
/// (the same reasons, plus the ACK round trip).
pub fn assert_failsafe_timing(seen: &[Value], last: u64) {
    let act = commands(seen, DO_SET_ACTUATOR);
    let zero = -1.0; // 0 N -> command 0 -> 2 * 0 - 1
    let first_zero = act
        .iter()
        .find(|c| t_ns(c) > last && f(c, "param1") == zero)
        .map(|c| t_ns(c) - last)
        .expect("zero thrust after the commands stopped");
    let nonzero_after = act
        .iter()
        .filter(|c| t_ns(c) > last + first_zero && f(c, "param1") != zero)
        .count();
    let disarm = commands(seen, ARM_DISARM)
        .iter()
        .find(|c| f(c, "param1") == 0.0)
        .map(|c| t_ns(c) - last)
        .expect("a disarm");
    eprintln!(
        "zero thrust {} ms, disarm {} ms after the last ThrustCommand",
        first_zero / MS,
        disarm / MS
    );
    assert!(
        (100 * MS..=250 * MS).contains(&first_zero),
        "zero thrust after {} ms",
        first_zero / MS
    );
    assert_eq!(nonzero_after, 0, "thrust came back without a command");
    assert!(
        (1000 * MS..=1300 * MS).contains(&disarm),
        "disarm after {} ms",
        disarm / MS
    );
}
