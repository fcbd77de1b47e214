//! `husky record` as a process (issue 5): its MCAP read back by an independent reader (the
//! Python `mcap` package), its CSV against its MCAP, SIGTERM mid-recording, a new publisher
//! (a swap) mid-recording, and the Foxglove live view with a WebSocket client (Python
//! `websockets`). One iceoryx2 prefix per test; each checks at the end that nothing is left.
//!
//! Python comes from `HUSKY_PYTHON`, else `.venv/bin/python` at the workspace root (created by
//! `scripts/setup-python-peers`).

// The Python of the test peers (`HUSKY_PYTHON` or `.venv`), shared with the MAVLink tests.
#[path = "../../../drivers/mavlink-bridge/tests/peer/mod.rs"]
mod peer;

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

use husky::record::{self, Kind};
use ipc_types::{BodyState, Header, JointState, Message, NodeStatus, Source};
use serde_json::Value;

mod common;

const EXE: &str = env!("CARGO_BIN_EXE_husky");
/// Generous: only to stop a hung test, never a performance bound.
const PATIENCE: Duration = Duration::from_secs(120);

fn unique() -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "{}_{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

fn prefix() -> String {
    format!("husky_r{}_", unique())
}

/// A fresh directory under the system temp dir, removed when dropped.
struct TempDir(PathBuf);

impl TempDir {
    fn new() -> Self {
        let p = std::env::temp_dir().join(format!("husky-record-test-{}", unique()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).expect("temp dir");
        Self(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn config(prefix: &str) -> husky_config::Config {
    let mut c = husky_config::Config::defaults();
    c.ipc.prefix = prefix.into();
    c
}

fn assert_clean(prefix: &str) {
    if let Err(left) = husky_runtime::release_prefix(&config(prefix)) {
        panic!("left behind under {prefix}: {left:#?}");
    }
}

fn husky(prefix: &str, args: &[&str]) -> Command {
    let mut c = Command::new(EXE);
    c.args(args)
        .args(["--prefix", prefix])
        .env_remove("NOTIFY_SOCKET")
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null());
    c
}

/// A child that is SIGKILLed if the test panics; its stderr lines are echoed and kept.
struct Proc {
    child: Child,
    lines: Option<Receiver<String>>,
}

impl Proc {
    fn start(prefix: &str, args: &[&str]) -> Self {
        let mut child = husky(prefix, args)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn husky");
        let err = child.stderr.take().expect("stderr");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                eprintln!("{line}");
                let _ = tx.send(line);
            }
        });
        Self {
            child,
            lines: Some(rx),
        }
    }
    /// The first stderr line that starts with `start`.
    fn line_starting(&mut self, start: &str) -> String {
        let rx = self.lines.as_ref().expect("lines");
        let until = Instant::now() + PATIENCE;
        while Instant::now() < until {
            match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(l) if l.starts_with(start) => return l,
                Ok(_) => {}
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                    if let Some(s) = self.child.try_wait().expect("try_wait") {
                        panic!("husky exited ({s}) before printing {start:?}");
                    }
                }
                Err(_) => panic!("husky closed stderr before printing {start:?}"),
            }
        }
        panic!("no line {start:?}");
    }
    fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own, unreaped child.
        assert_eq!(unsafe { libc::kill(self.child.id() as i32, sig) }, 0);
    }
    fn stop(&mut self, sig: i32) -> std::process::ExitStatus {
        self.signal(sig);
        let until = Instant::now() + PATIENCE;
        while Instant::now() < until {
            if let Some(s) = self.child.try_wait().expect("try_wait") {
                return s;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        panic!("child {} did not exit", self.child.id());
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// The independent reader: the Python `mcap` package, summary and every message.
const MCAP_READER: &str = r#"
import json, sys
from mcap.reader import make_reader
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f)
    summary = reader.get_summary()
    out = {"summary": summary is not None, "channels": {}}
    if summary is not None:
        for ch in summary.channels.values():
            sc = summary.schemas.get(ch.schema_id)
            out["channels"][ch.topic] = {
                "message_encoding": ch.message_encoding,
                "schema_name": sc.name if sc else None,
                "schema_encoding": sc.encoding if sc else None,
                "schema": json.loads(sc.data) if sc else None,
                "count": 0, "gaps": 0, "epochs": [], "first_seq": None,
                "bad_times": 0, "bad_sequence": 0,
            }
    last = {}
    for schema, channel, message in reader.iter_messages():
        c = out["channels"][channel.topic]
        h = json.loads(message.data)["header"]
        c["count"] += 1
        if c["first_seq"] is None:
            c["first_seq"] = h["seq"]
        if h["epoch"] not in c["epochs"]:
            c["epochs"].append(h["epoch"])
        prev = last.get(channel.topic)
        if prev is not None and prev[0] == h["epoch"] and h["seq"] != prev[1] + 1:
            c["gaps"] += 1
        last[channel.topic] = (h["epoch"], h["seq"])
        if message.log_time != h["stamp_ns"] or message.publish_time != h["stamp_ns"]:
            c["bad_times"] += 1
        if message.sequence != h["seq"] % (1 << 32):
            c["bad_sequence"] += 1
print(json.dumps(out))
"#;

fn read_with_python(mcap: &Path) -> Value {
    let out = Command::new(peer::python())
        .arg("-c")
        .arg(MCAP_READER)
        .arg(mcap)
        .stderr(Stdio::inherit())
        .output()
        .expect("python");
    assert!(out.status.success(), "the Python mcap reader failed");
    serde_json::from_slice(&out.stdout).expect("reader JSON")
}

/// Every recorded channel is in the file, typed: JSON messages with a JSON schema named for the
/// iceoryx2 type, every message's times and sequence from its header.
fn assert_every_channel_typed(read: &Value) {
    assert_eq!(read["summary"], true, "no MCAP summary");
    for spec in record::channels() {
        let c = &read["channels"][&spec.topic];
        assert!(c.is_object(), "channel {} missing", spec.topic);
        assert_eq!(c["message_encoding"], "json", "{}", spec.topic);
        assert_eq!(c["schema_encoding"], "jsonschema", "{}", spec.topic);
        assert_eq!(c["schema_name"], spec.kind.type_name(), "{}", spec.topic);
        assert_eq!(c["schema"]["type"], "object", "{}", spec.topic);
        assert!(c["schema"]["properties"]["header"].is_object());
        assert_eq!(c["bad_times"], 0, "{}", spec.topic);
        assert_eq!(c["bad_sequence"], 0, "{}", spec.topic);
        assert_eq!(c["gaps"], 0, "{}: samples lost", spec.topic);
    }
}

#[test]
fn lockstep_run_recording_has_every_channel_with_schemas_and_every_tick() {
    let p = prefix();
    let dir = TempDir::new();
    let run_dir = dir.0.join("run");
    let out = husky(
        &p,
        &[
            "run",
            "--lockstep",
            "--duration",
            "1",
            "--json",
            "--out",
            run_dir.to_str().expect("utf-8 path"),
        ],
    )
    .stderr(Stdio::inherit())
    .output()
    .expect("husky run");
    assert!(out.status.success(), "husky run failed: {:?}", out.status);
    let printed: Value = serde_json::from_slice(&out.stdout).expect("JSON summary");
    let ticks = printed["summary"]["ticks"].as_u64().expect("ticks");
    assert!(ticks >= 4000, "{ticks} ticks for 2.5 s at 2 kHz");
    assert_clean(&p);

    let read = read_with_python(&run_dir.join(record::MCAP_FILE));
    assert_every_channel_typed(&read);
    let ch = |t: &str| &read["channels"][t];
    let count = |t: &str| ch(t)["count"].as_u64().unwrap();
    let plant = [
        JointState::SERVICE,
        BodyState::SERVICE,
        ipc_types::SimTruth::SERVICE,
    ];
    let controller = [
        ipc_types::JointCommand::SERVICE,
        ipc_types::ThrustCommand::SERVICE,
        ipc_types::GrfEstimate::SERVICE,
        ipc_types::ControllerTelemetry::SERVICE,
    ];
    // One message per tick per 2 kHz channel from the publisher's first sample on: one
    // publisher, seq contiguous (checked above), the same count on every channel of a process.
    for t in plant.iter().chain(&controller) {
        assert_eq!(ch(t)["epochs"].as_array().unwrap().len(), 1, "{t}");
        assert!(
            count(t) >= ticks,
            "{t}: {} messages, {ticks} ticks",
            count(t)
        );
    }
    for t in &plant {
        assert_eq!(count(t), count(plant[0]), "{t} vs {}", plant[0]);
        assert_eq!(ch(t)["first_seq"], ch(plant[0])["first_seq"], "{t}");
    }
    for t in &controller {
        assert_eq!(count(t), count(controller[0]), "{t} vs {}", controller[0]);
    }
    // The plant's state k and the controller's command k: at the stop one side may be one ahead.
    assert!(count(plant[0]).abs_diff(count(controller[0])) <= 1);
    assert!(count(ipc_types::OperatorCommand::SERVICE) >= 1);
    for node in ["controller", "plant-sim"] {
        assert!(count(&ipc_types::status_service_name(node)) >= 1, "{node}");
    }

    let summary: Value =
        serde_json::from_slice(&std::fs::read(run_dir.join("summary.json")).expect("summary.json"))
            .expect("summary.json is JSON");
    assert_eq!(summary["summary"]["ticks"], ticks);
    assert_eq!(summary["version"], env!("CARGO_PKG_VERSION"));
    assert!(summary["config"]["controller"].is_object(), "{summary}");
    for field in [
        "distance_m",
        "mean_speed_last_5s_m_s",
        "max_roll_deg",
        "max_pitch_deg",
        "slip_pct",
        "cone_pct",
        "observer_rmse_z_pct_mg",
        "constrained_rmse_z_pct_mg",
        "velocity_rmse_m_s",
    ] {
        assert!(
            !summary["summary"][field].is_null(),
            "summary.json lacks summary.{field}: {summary}"
        );
    }
    // And the figures of `husky plot` (their pixels are checked in tests/plot.rs).
    for fig in common::FIGURES {
        let p = run_dir.join("plots").join(fig);
        let len = std::fs::metadata(&p).map(|m| m.len()).unwrap_or(0);
        assert!(len > 10_000, "{}: {len} bytes", p.display());
    }
}

fn body_state(epoch: u64, seq: u64) -> BodyState {
    let mut m = BodyState::zeroed();
    m.header = Header::new(
        Source::Sim,
        epoch,
        seq,
        1_000_000 + epoch * 1000 + seq * 500_000,
    );
    let x = seq as f64;
    m.position = [
        x * 0.1,
        -1e-300 * (x + 1.0),
        std::f64::consts::PI / (x + 1.0),
    ];
    m.velocity = [1.0 / 3.0, x.sqrt(), -x];
    m
}

/// The MCAP messages of `topic`, decoded into `T` (the Rust reader, serde back to the struct).
fn mcap_messages<T: Message>(path: &Path, topic: &str) -> Vec<T> {
    let bytes = std::fs::read(path).expect("mcap");
    let mut out = Vec::new();
    for m in mcap::MessageStream::new(&bytes).expect("mcap stream") {
        let m = m.expect("mcap message");
        if m.channel.topic == topic {
            out.push(serde_json::from_slice::<T>(&m.data).expect("message JSON"));
        }
    }
    out
}

fn csv_rows(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(path).expect("csv");
    let mut lines = text.lines();
    let header = lines
        .next()
        .expect("header row")
        .split(',')
        .map(String::from)
        .collect();
    let rows = lines
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    (header, rows)
}

#[test]
fn csv_and_mcap_agree_and_a_new_publisher_epoch_is_recorded_too() {
    let p = prefix();
    let dir = TempDir::new();
    let out = dir.0.join("rec");
    let mut rec = Proc::start(
        &p,
        &["record", "--csv", "--out", out.to_str().expect("utf-8")],
    );
    rec.line_starting(record::READY_LINE);
    let node = husky_runtime::create_node(&config(&p), "test-publisher").expect("node");
    let channel = ipc_types::body_state(&node).expect("channel");
    let mut sent = Vec::new();
    // Two publishers one after the other, as after a plant swap: new epoch, seq from 0 again.
    for epoch in [11u64, 22] {
        let publisher = ipc_types::publisher(&channel).expect("publisher");
        use iceoryx2::port::update_connections::UpdateConnections;
        publisher.update_connections().expect("connections");
        for seq in 0..300 {
            let m = body_state(epoch, seq);
            ipc_types::send(&publisher, &m).expect("send");
            sent.push(m);
            if seq % 50 == 0 {
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    drop((channel, node));
    assert!(rec.stop(libc::SIGINT).success(), "record did not exit 0");
    assert_clean(&p);

    let mcap_path = out.join(record::MCAP_FILE);
    let got: Vec<BodyState> = mcap_messages(&mcap_path, BodyState::SERVICE);
    assert_eq!(got.len(), sent.len(), "messages lost");
    for (g, s) in got.iter().zip(&sent) {
        assert_eq!(g.header, s.header);
        assert_eq!(g.position.map(f64::to_bits), s.position.map(f64::to_bits));
        assert_eq!(g.velocity.map(f64::to_bits), s.velocity.map(f64::to_bits));
    }
    let (header, rows) = csv_rows(&out.join("csv").join("body_state.csv"));
    assert_eq!(rows.len(), got.len());
    let col = |name: &str| {
        header
            .iter()
            .position(|h| h == name)
            .unwrap_or_else(|| panic!("no column {name} in {header:?}"))
    };
    for (row, m) in rows.iter().zip(&got) {
        assert_eq!(row.len(), header.len());
        assert_eq!(row[col("header.seq")], m.header.seq.to_string());
        assert_eq!(row[col("header.epoch")], m.header.epoch.to_string());
        for i in 0..3 {
            let x: f64 = row[col(&format!("position.{i}"))].parse().expect("number");
            assert_eq!(x.to_bits(), m.position[i].to_bits(), "position.{i}");
            let v: f64 = row[col(&format!("velocity.{i}"))].parse().expect("number");
            assert_eq!(v.to_bits(), m.velocity[i].to_bits(), "velocity.{i}");
        }
    }
    // The recorder's own status is recorded, with its counters; its CSV name is status_<node>.
    let statuses: Vec<NodeStatus> = mcap_messages(
        &mcap_path,
        &ipc_types::status_service_name(record::NODE_NAME),
    );
    assert!(!statuses.is_empty());
    assert!(out.join("csv").join("status_recorder.csv").exists());
}

#[test]
fn sigterm_mid_recording_leaves_a_readable_mcap_with_its_summary() {
    let p = prefix();
    let dir = TempDir::new();
    let out = dir.0.join("rec");
    let mut rec = Proc::start(&p, &["record", "--out", out.to_str().expect("utf-8")]);
    rec.line_starting(record::READY_LINE);
    let mut plant = Proc::start(&p, &["plant-sim"]);
    {
        let node = husky_runtime::create_node(&config(&p), "probe").expect("node");
        let sub =
            ipc_types::subscriber(&ipc_types::node_status(&node, "plant-sim").unwrap(), 4).unwrap();
        let until = Instant::now() + PATIENCE;
        'wait: while Instant::now() < until {
            while let Ok(Some(s)) = sub.receive() {
                if s.payload().ticks > 2000 {
                    break 'wait;
                }
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    // The plant goes on publishing at 2 kHz while the recorder stops.
    assert!(rec.stop(libc::SIGTERM).success(), "record did not exit 0");
    assert!(plant.stop(libc::SIGTERM).success());
    assert_clean(&p);
    let read = read_with_python(&out.join(record::MCAP_FILE));
    assert_every_channel_typed(&read);
    let n = read["channels"][BodyState::SERVICE]["count"]
        .as_u64()
        .unwrap();
    assert!(n > 1000, "{n} body states recorded");
}

const WS_CLIENT: &str = r#"
import json, sys
from websockets.sync.client import connect
with connect(sys.argv[1], subprotocols=[sys.argv[3]], max_size=None) as ws:
    out = {"subprotocol": ws.subprotocol, "server_info": None, "channels": {}}
    while out["server_info"] is None or len(out["channels"]) < int(sys.argv[2]):
        m = ws.recv(timeout=60)
        if isinstance(m, bytes):
            continue
        j = json.loads(m)
        if j.get("op") == "serverInfo":
            out["server_info"] = j
        elif j.get("op") == "advertise":
            for c in j["channels"]:
                out["channels"][c["topic"]] = {
                    "encoding": c["encoding"],
                    "schemaName": c["schemaName"],
                    "schemaEncoding": c.get("schemaEncoding"),
                }
    print(json.dumps(out))
"#;

#[test]
fn live_view_accepts_a_websocket_client_and_advertises_every_channel() {
    let p = prefix();
    let dir = TempDir::new();
    let out = dir.0.join("rec");
    let mut rec = Proc::start(
        &p,
        &[
            "record",
            "--live",
            "127.0.0.1:0",
            "--out",
            out.to_str().expect("utf-8"),
        ],
    );
    let line = rec.line_starting(record::LIVE_LINE);
    let addr = line
        .strip_prefix(record::LIVE_LINE)
        .expect("address")
        .trim();
    rec.line_starting(record::READY_LINE);
    let specs = record::channels();
    let out_py = Command::new(peer::python())
        .arg("-c")
        .arg(WS_CLIENT)
        .arg(format!("ws://{addr}"))
        .arg(specs.len().to_string())
        .arg(record::FOXGLOVE_SUBPROTOCOL)
        .stderr(Stdio::inherit())
        .output()
        .expect("python");
    assert!(out_py.status.success(), "the WebSocket client failed");
    let got: Value = serde_json::from_slice(&out_py.stdout).expect("client JSON");
    assert_eq!(got["subprotocol"], record::FOXGLOVE_SUBPROTOCOL);
    assert!(got["server_info"]["name"].is_string(), "{got}");
    let by_topic: BTreeMap<String, Value> = got["channels"]
        .as_object()
        .expect("channels")
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    for s in &specs {
        let c = by_topic
            .get(&s.topic)
            .unwrap_or_else(|| panic!("{} not advertised: {got}", s.topic));
        assert_eq!(c["encoding"], "json");
        assert_eq!(c["schemaName"], s.kind.type_name());
        assert_eq!(c["schemaEncoding"], "jsonschema");
    }
    assert!(specs.iter().any(|s| s.kind == Kind::NodeStatus));
    assert!(rec.stop(libc::SIGTERM).success(), "record did not exit 0");
    assert_clean(&p);
}
