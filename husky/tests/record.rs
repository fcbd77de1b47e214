//! `husky record` as a process (issue 5): its MCAP read back by an independent reader (the
//! Python `mcap` package), its CSV against its MCAP, SIGTERM mid-recording, a new publisher
//! (a swap) mid-recording, and the Foxglove live view with a WebSocket client (Python
//! `websockets`). One iceoryx2 prefix per test; each checks at the end that nothing is left.
//!
//! Python comes from `HUSKY_PYTHON`, else `.venv/bin/python` at the workspace root (created by
//! `scripts/setup-python-peers`).

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use husky::record::{self, Kind};
use ipc_types::{BodyState, Header, JointState, Message, NodeStatus, Source};
use serde_json::Value;

mod common;
mod record_support;

use common::{assert_released, prefix_config};
use record_support::{
    PATIENCE, Proc, TempDir, assert_every_channel_typed, peer, prefix, read_with_python,
    read_with_python_args, start_recorder,
};
use record_support::{assert_enum_names, enum_values, lockstep_run};

#[test]
fn lockstep_run_recording_has_every_channel_with_schemas_and_every_tick() {
    let p = prefix();
    let dir = TempDir::new();
    let run_dir = dir.0.join("run");
    let stdout = lockstep_run(&p, &run_dir);
    let printed: Value = serde_json::from_slice(&stdout).expect("JSON summary");
    let ticks = printed["summary"]["ticks"].as_u64().expect("ticks");
    assert!(ticks >= 4000, "{ticks} ticks for 2.5 s at 2 kHz");
    assert_released(&p);

    let read = read_with_python(&run_dir.join(record::MCAP_FILE));
    assert_every_channel_typed(&read, record::Encoding::Protobuf, true);
    assert_one_lockstep_time_base(&read);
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
    // `scripts/stalls` reads the recording independently of the summary: in lockstep every
    // loop steps 0.5 ms of simulated time (no stall), and it counts the summary's loaded feet
    // of the walk (the recording may hold a few ticks beyond the summary's end).
    let out = Command::new(peer::python())
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/../scripts/stalls"))
        .arg(&run_dir)
        .arg("--json")
        .output()
        .expect("python runs scripts/stalls");
    assert!(
        out.status.success(),
        "scripts/stalls: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let st: Value = serde_json::from_slice(&out.stdout).expect("scripts/stalls --json");
    assert_eq!(st["stalls_controller"], 0, "{st}");
    assert_eq!(st["stalls_plant"], 0, "{st}");
    assert_eq!(st["loops"]["controller"]["max_ms"], 0.5, "{st}");
    let (loaded, counted) = (
        st["loaded_samples"].as_f64().unwrap(),
        summary["summary"]["cone_samples"].as_f64().unwrap(),
    );
    assert!(
        counted > 1000.0 && (loaded - counted).abs() <= 0.01 * counted,
        "scripts/stalls counts {loaded} loaded samples, the summary {counted}"
    );
    // And the figures of `husky plot` (their pixels are checked in tests/plot.rs).
    for fig in common::FIGURES {
        let p = run_dir.join("plots").join(fig);
        let len = std::fs::metadata(&p).map(|m| m.len()).unwrap_or(0);
        assert!(len > 10_000, "{}: {len} bytes", p.display());
    }
}

/// Lockstep: one time base, the simulated clock from the recorder's start. The plant's and the
/// controller's channels log at zero + their simulated stamp, the processes' status channels
/// within the simulated span (where the simulation was when they arrived), not at uptime.
fn assert_one_lockstep_time_base(read: &Value) {
    let md = &read["metadata"][record::METADATA_NAME];
    let zero: u64 = md["lockstep_zero_unix_ns"]
        .as_str()
        .unwrap_or_else(|| panic!("no lockstep zero in {md}"))
        .parse()
        .expect("number");
    let js = &read["channels"][JointState::SERVICE];
    let span = js["log_range"].as_array().expect("JointState log times");
    let (lo, hi) = (span[0].as_u64().unwrap(), span[1].as_u64().unwrap());
    assert!(lo >= zero && hi > lo, "{span:?} vs zero {zero}");
    for spec in record::channels() {
        let c = &read["channels"][&spec.topic];
        if c["count"] == 0 {
            continue;
        }
        let range = c["log_range"].as_array().expect("range");
        if spec.kind.on_plant_clock() {
            let d = c["log_minus_stamp"].as_array().expect("times");
            assert_eq!(d[0].as_u64(), Some(zero), "{}", spec.topic);
            assert_eq!(d[1].as_u64(), Some(zero), "{}", spec.topic);
        } else {
            for t in range {
                let t = t.as_u64().unwrap();
                assert!(
                    t >= zero && t <= hi,
                    "{}: {t} outside [{zero}, {hi}]",
                    spec.topic
                );
            }
        }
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
            out.push(match m.channel.message_encoding.as_str() {
                "json" => serde_json::from_slice::<T>(&m.data).expect("message JSON"),
                _ => {
                    let shape = record::proto::to_p(&T::zeroed()).expect("shape");
                    record::proto::decode::<T>(&shape, &m.data).expect("message protobuf")
                }
            });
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
    let node = husky_runtime::create_node(&prefix_config(&p), "test-publisher").expect("node");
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
    assert_released(&p);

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
        let node = husky_runtime::create_node(&prefix_config(&p), "probe").expect("node");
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
    assert_released(&p);
    let read = read_with_python(&out.join(record::MCAP_FILE));
    assert_every_channel_typed(&read, record::Encoding::Protobuf, false);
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
        assert_eq!(c["encoding"], "protobuf");
        assert_eq!(c["schemaName"], s.kind.proto_name());
        assert_eq!(c["schemaEncoding"], "protobuf");
    }
    assert!(specs.iter().any(|s| s.kind == Kind::NodeStatus));
    assert!(rec.stop(libc::SIGTERM).success(), "record did not exit 0");
    assert_released(&p);
}

/// A message of `T` whose every field is set and distinct (non-integer doubles of both signs,
/// an epoch above 2^53, text), the nullable fields (`erg_margin`) at +inf, the enum fields at
/// a named value.
fn distinct<T: Message>(k: u64, kind: Kind) -> T {
    fn fill(v: &mut Value, i: &mut u64) {
        match v {
            Value::Object(m) => m.values_mut().for_each(|x| fill(x, i)),
            Value::Array(a) => a.iter_mut().for_each(|x| fill(x, i)),
            Value::Number(n) if n.is_f64() => {
                *i += 1;
                let sign = if (*i).is_multiple_of(2) { -1.0 } else { 1.0 };
                *v = serde_json::json!(sign * (*i as f64 * 0.731 + 1.0 / 3.0));
            }
            Value::Number(_) => {
                *i += 1;
                *v = serde_json::json!(1000 + *i);
            }
            Value::String(_) => {
                *i += 1;
                *v = Value::String(format!("text {i}"));
            }
            _ => {}
        }
    }
    let mut v = serde_json::to_value(T::zeroed()).expect("json");
    let mut i = k * 1000;
    fill(&mut v, &mut i);
    v["header"]["epoch"] = serde_json::json!((1u64 << 60) + k);
    v["header"]["seq"] = serde_json::json!(k);
    for e in enum_values(kind) {
        *v.pointer_mut(&format!("/{}", e.path.replace('.', "/")))
            .expect("enum field") = serde_json::json!(e.raw);
    }
    for (nk, field, _) in record::NULLABLE {
        if *nk == kind {
            v[*field] = Value::Null;
        }
    }
    serde_json::from_value(v).expect("filled message")
}

/// What the Python reader prints for `msg` (its `walk`/`jwalk`): doubles as their IEEE bits,
/// null as +inf; in protobuf an array of arrays is a list of `{"values": row}`.
fn expected<T: Message>(msg: &T, encoding: record::Encoding) -> Value {
    use record::Encoding::{Compact, Protobuf};
    // `field`: the name of the field `v` is (a row of an array of arrays: its parent's).
    fn conv(v: &Value, e: record::Encoding, field: &str) -> Value {
        let proto = matches!(e, Protobuf | Compact);
        match v {
            Value::Object(m) => {
                Value::Object(m.iter().map(|(k, x)| (k.clone(), conv(x, e, k))).collect())
            }
            Value::Array(a) => Value::Array(
                a.iter()
                    .map(|x| match x {
                        Value::Array(_) if proto => {
                            serde_json::json!({"values": conv(x, e, field)})
                        }
                        _ => conv(x, e, field),
                    })
                    .collect(),
            ),
            Value::Number(n) if n.is_f64() => {
                let x = n.as_f64().expect("f64");
                let x = match e {
                    // The compact rounding (record::compact), independent of the encoder's
                    // tree: the field's resolution, then 12 significant bits, as a float.
                    Compact => f64::from(record::compact::round(
                        x,
                        record::compact::resolution(field),
                    )),
                    _ => x,
                };
                serde_json::json!(x.to_bits())
            }
            Value::Null => serde_json::json!(f64::INFINITY.to_bits()),
            x => x.clone(),
        }
    }
    conv(&serde_json::to_value(msg).expect("json"), encoding, "")
}

/// Sends one distinct message on `topic` as `T`; returns what the reader must print for it.
fn send_distinct<T: Message>(
    node: &iceoryx2::node::Node<ipc_types::Ipc>,
    topic: &str,
    k: u64,
    kind: Kind,
    encoding: record::Encoding,
) -> (Value, Box<dyn std::any::Any>) {
    use iceoryx2::port::update_connections::UpdateConnections;
    let ch = ipc_types::open_channel_as_owned::<T>(node, topic).expect("channel");
    let publisher = ipc_types::publisher(&ch).expect("publisher");
    publisher.update_connections().expect("connections");
    let m: T = distinct(k, kind);
    ipc_types::send(&publisher, &m).expect("send");
    (expected(&m, encoding), Box::new((publisher, ch)))
}

/// Every channel in `encoding`: one distinct message each, recorded, decoded by the Python
/// reader with the file's schema, compared field by field (every bit) with the sent struct.
fn every_field_round_trips(encoding: record::Encoding) {
    let p = prefix();
    let dir = TempDir::new();
    let out = dir.0.join("rec");
    let mut rec = start_recorder(&p, encoding, &out);
    let node = husky_runtime::create_node(&prefix_config(&p), "test-publisher").expect("node");
    let mut want = BTreeMap::new();
    let mut keep = Vec::new();
    for (k, spec) in record::channels().iter().enumerate() {
        if spec.topic == ipc_types::status_service_name(record::NODE_NAME) {
            continue; // the recorder's own
        }
        if spec.kind == Kind::LogRecord {
            // A foxglove.Log, not a husky struct, and the recorder's own lines are there too:
            // tests/record_log.rs checks its every field.
            continue;
        }
        let k = k as u64 + 1;
        let t = spec.topic.as_str();
        let (v, held) = match spec.kind {
            Kind::JointState => send_distinct::<JointState>(&node, t, k, spec.kind, encoding),
            Kind::BodyState => send_distinct::<BodyState>(&node, t, k, spec.kind, encoding),
            Kind::JointCommand => {
                send_distinct::<ipc_types::JointCommand>(&node, t, k, spec.kind, encoding)
            }
            Kind::ThrustCommand => {
                send_distinct::<ipc_types::ThrustCommand>(&node, t, k, spec.kind, encoding)
            }
            Kind::OperatorCommand => {
                send_distinct::<ipc_types::OperatorCommand>(&node, t, k, spec.kind, encoding)
            }
            Kind::GrfEstimate => {
                send_distinct::<ipc_types::GrfEstimate>(&node, t, k, spec.kind, encoding)
            }
            Kind::ControllerTelemetry => {
                send_distinct::<ipc_types::ControllerTelemetry>(&node, t, k, spec.kind, encoding)
            }
            Kind::SimTruth => {
                send_distinct::<ipc_types::SimTruth>(&node, t, k, spec.kind, encoding)
            }
            Kind::SafetyCommand => {
                send_distinct::<ipc_types::SafetyCommand>(&node, t, k, spec.kind, encoding)
            }
            Kind::NodeStatus => send_distinct::<NodeStatus>(&node, t, k, spec.kind, encoding),
            Kind::LogRecord => unreachable!("skipped above"),
        };
        want.insert(spec.topic.clone(), v);
        keep.push(held);
    }
    std::thread::sleep(Duration::from_millis(200));
    assert!(rec.stop(libc::SIGTERM).success(), "record did not exit 0");
    drop(keep);
    drop(node);
    assert_released(&p);
    let read = read_with_python_args(&out.join(record::MCAP_FILE), &["all"]);
    assert_every_channel_typed(&read, encoding, false);
    for (topic, v) in &want {
        let got = &read["channels"][topic]["messages"];
        assert_eq!(got.as_array().map(Vec::len), Some(1), "{topic}: {got}");
        assert_eq!(&got[0], v, "{topic}");
    }
    for spec in record::channels() {
        if want.contains_key(&spec.topic) {
            assert_enum_names(&read, &spec.topic, spec.kind, encoding);
        }
    }
}

#[test]
fn every_field_of_every_channel_round_trips_through_python_protobuf() {
    every_field_round_trips(record::Encoding::Protobuf);
}

/// The compact encoding: every number decoded by Python as the float the rounding gives (and
/// schemas of package husky.v1.compact with `float` fields: record::compact's unit tests).
#[test]
fn every_field_of_every_channel_round_trips_through_python_protobuf_compact() {
    every_field_round_trips(record::Encoding::Compact);
}

#[test]
fn every_json_message_matches_its_schema_and_round_trips_an_infinite_margin_too() {
    every_field_round_trips(record::Encoding::Json);
}

/// Issue 15 item 6: in lockstep the recording has every tick, with two busy loops beside it
/// and the recorder stopped (SIGSTOP) for longer than its buffers hold: the plant waits for it.
#[test]
fn lockstep_recording_has_every_tick_with_the_recorder_starved() {
    let p = prefix();
    let dir = TempDir::new();
    let out = dir.0.join("rec");
    let mut rec = Proc::start(
        &p,
        &[
            "record",
            "--lockstep",
            "--out",
            out.to_str().expect("utf-8"),
        ],
    );
    rec.line_starting(record::READY_LINE);
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let spinners: Vec<_> = (0..2)
        .map(|_| {
            let stop = std::sync::Arc::clone(&stop);
            std::thread::spawn(move || {
                let mut x = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                }
            })
        })
        .collect();
    let mut ctrl = Proc::start(&p, &["controller", "--lockstep"]);
    let mut plant = Proc::start(&p, &["plant-sim", "--lockstep"]);
    let node = husky_runtime::create_node(&prefix_config(&p), "probe").expect("node");
    let js = ipc_types::subscriber(&ipc_types::joint_state(&node).unwrap(), 4).unwrap();
    let wait_seq = |at_least: u64| {
        let until = Instant::now() + PATIENCE;
        while Instant::now() < until {
            while let Ok(Some(s)) = js.receive() {
                if s.payload().header.seq >= at_least {
                    return s.payload().header.seq;
                }
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        panic!("the lockstep plant did not reach tick {at_least}");
    };
    let before = wait_seq(2000);
    // The recorder stopped until the plant has run a buffer (1024 ticks) past it, or for 4.5 s
    // (less than RECORD_WAIT_TIMEOUT): the plant must hold within RECORD_LAG_TICKS of it.
    rec.signal(libc::SIGSTOP);
    let stopped = Instant::now();
    let mut newest = before;
    while stopped.elapsed() < Duration::from_millis(4500)
        && newest < before + ipc_types::SUBSCRIBER_MAX_BUFFER as u64 + 100
    {
        while let Ok(Some(s)) = js.receive() {
            newest = newest.max(s.payload().header.seq);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    rec.signal(libc::SIGCONT);
    assert!(
        newest <= before + ipc_types::RECORD_LAG_TICKS + 50,
        "the plant ran {} ticks past the stopped recorder",
        newest - before
    );
    let after = wait_seq(newest + 2000);
    drop(js);
    drop(node);
    assert!(plant.stop(libc::SIGTERM).success());
    assert!(ctrl.stop(libc::SIGTERM).success());
    stop.store(true, Ordering::Relaxed);
    spinners.into_iter().for_each(|t| t.join().unwrap());
    assert!(rec.stop(libc::SIGTERM).success(), "record did not exit 0");
    assert_released(&p);
    let read = read_with_python(&out.join(record::MCAP_FILE));
    assert_every_channel_typed(&read, record::Encoding::Protobuf, true);
    assert_one_lockstep_time_base(&read);
    let js = &read["channels"][JointState::SERVICE];
    assert_eq!(js["first_seq"], 0, "{js}");
    let n = js["count"].as_u64().unwrap();
    assert!(n > after, "{n} JointStates for {after} ticks");
    for t in [
        ipc_types::JointCommand::SERVICE,
        ipc_types::ControllerTelemetry::SERVICE,
        ipc_types::SimTruth::SERVICE,
    ] {
        let c = read["channels"][t]["count"].as_u64().unwrap();
        assert!(c + 1 >= n, "{t}: {c} of {n}");
    }
}

const WS_RATES: &str = r#"
import json, struct, sys, time
from websockets.sync.client import connect
url, subprotocol, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
topics = sys.argv[4:]
with connect(url, subprotocols=[subprotocol], max_size=None) as ws:
    ids = {}
    while len(ids) < len(topics):
        m = ws.recv(timeout=60)
        if isinstance(m, bytes):
            continue
        j = json.loads(m)
        if j.get("op") == "advertise":
            for c in j["channels"]:
                if c["topic"] in topics:
                    ids[c["topic"]] = c["id"]
    subs = [{"id": k, "channelId": ids[t]} for k, t in enumerate(topics)]
    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
    stamps = {t: [] for t in topics}
    nbytes = 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            m = ws.recv(timeout=1)
        except TimeoutError:
            continue
        if isinstance(m, bytes) and m[0] == 1:
            sub, t = struct.unpack_from("<IQ", m, 1)
            stamps[topics[sub]].append(t)
            nbytes += len(m)
    out = {}
    for t, s in stamps.items():
        d = [b - a for a, b in zip(s, s[1:])]
        out[t] = {"n": len(s), "min_dt_ns": min(d) if d else None}
    print(json.dumps({"topics": out, "bytes_per_s": nbytes / seconds}))
"#;

/// The live view under its limits: a 2 kHz channel at `record.live_max_hz` (50), one with an
/// exception at its own (`live_channel_hz`, 100), judged by the log times the client receives:
/// never two messages of a channel closer than the limit's interval.
#[test]
fn live_view_sends_each_channel_at_most_at_its_limit() {
    let p = prefix();
    let dir = TempDir::new();
    let cfg = dir.0.join("live.toml");
    std::fs::write(
        &cfg,
        "[record]\nlive_max_hz = 50.0\nlive_channel_hz = [\"husky/plant/body_state=100\"]\n",
    )
    .expect("config");
    let cfg_s = cfg.to_str().expect("utf-8");
    let mut plant = Proc::start(&p, &["plant-sim", "--config", cfg_s]);
    let out = dir.0.join("rec");
    let mut rec = Proc::start(
        &p,
        &[
            "record",
            "--config",
            cfg_s,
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
        .trim()
        .to_string();
    rec.line_starting(record::READY_LINE);
    let o = Command::new(peer::python())
        .arg("-c")
        .arg(WS_RATES)
        .arg(format!("ws://{addr}"))
        .arg(record::FOXGLOVE_SUBPROTOCOL)
        .arg("4")
        .args([
            "husky/plant/joint_state",
            "husky/plant/body_state",
            "husky/viz/transform",
            "husky/viz/scene",
        ])
        .stderr(Stdio::inherit())
        .output()
        .expect("python");
    assert!(o.status.success(), "the WebSocket client failed");
    let got: Value = serde_json::from_slice(&o.stdout).expect("client JSON");
    eprintln!("live view at the limits: {got}");
    // The 3D channels too, at the file's 50 Hz (record::viz).
    for (topic, hz) in [
        ("husky/plant/joint_state", 50.0),
        ("husky/plant/body_state", 100.0),
        ("husky/viz/transform", 50.0),
        ("husky/viz/scene", 50.0),
    ] {
        let t = &got["topics"][topic];
        let n = t["n"].as_u64().expect("n");
        // 4 s at the limit is 4 * hz; the plant at 2 kHz keeps the channel full.
        assert!(n as f64 >= 2.0 * hz, "{topic}: {n} messages in 4 s: {got}");
        assert!(
            n as f64 <= 4.0 * hz + 2.0,
            "{topic}: {n} messages in 4 s: {got}"
        );
        let min_dt = t["min_dt_ns"].as_u64().expect("min_dt_ns");
        assert!(
            min_dt as f64 >= 1e9 / hz - 1.0,
            "{topic}: two messages {min_dt} ns apart under a {hz} Hz limit"
        );
    }
    assert!(rec.stop(libc::SIGTERM).success(), "record did not exit 0");
    assert!(plant.stop(libc::SIGTERM).success());
    // The file keeps every message.
    let bytes = std::fs::read(out.join(record::MCAP_FILE)).expect("mcap");
    let summary = mcap::Summary::read(&bytes)
        .expect("summary")
        .expect("finished");
    let js = summary
        .channels
        .values()
        .find(|c| c.topic == "husky/plant/joint_state")
        .expect("joint_state");
    let n = summary
        .stats
        .as_ref()
        .expect("stats")
        .channel_message_counts[&js.id];
    assert!(n > 4000, "{n} JointStates in the file");
    assert_released(&p);
}
