//! The harness of the recorder's process tests (`tests/record.rs`, `tests/record_log.rs`):
//! temporary directories, the `husky record` child with its stderr lines, and the independent
//! reader of a recording (the Python `mcap` package) with the checks every channel must pass.
// Each test binary uses a subset of these.
#![allow(dead_code)]

// The Python of the test peers (`HUSKY_PYTHON` or `.venv`), shared with the MAVLink tests.
#[path = "../../../drivers/mavlink-bridge/tests/peer/mod.rs"]
pub mod peer;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

use husky::record;
use serde_json::Value;

use crate::common::husky;

/// Generous: only to stop a hung test, never a performance bound.
pub const PATIENCE: Duration = Duration::from_secs(120);

pub fn unique() -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "{}_{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

pub fn prefix() -> String {
    format!("husky_r{}_", unique())
}

/// A fresh directory under the system temp dir, removed when dropped.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new() -> Self {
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

/// A child that is SIGKILLed if the test panics; its stderr lines are echoed and kept.
pub struct Proc {
    child: Child,
    lines: Option<Receiver<String>>,
}

impl Proc {
    pub fn start(prefix: &str, args: &[&str]) -> Self {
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
    pub fn line_starting(&mut self, start: &str) -> String {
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
    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own, unreaped child.
        assert_eq!(unsafe { libc::kill(self.child.id() as i32, sig) }, 0);
    }
    pub fn stop(&mut self, sig: i32) -> std::process::ExitStatus {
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

/// The independent reader: the Python `mcap` package (with `mcap-protobuf-support` and Google's
/// `protobuf` for the protobuf encoding), summary and every message, decoded with its schema.
/// Per channel: counts, seq gaps per publisher, times against the header, and (argv[2] = "all")
/// every message as a dict (doubles as their IEEE bits, so every bit is compared) and the names
/// of its enum fields (`{"header.source": [enum type, value name]}`). JSON messages
/// are checked against their JSON schema by a validator of the keywords the recorder writes.
pub const MCAP_READER: &str = r#"
import json, struct, sys
from mcap.reader import make_reader
from mcap.decoder import DecoderFactory as Factory
from mcap_protobuf.decoder import DecoderFactory

class JsonFactory(Factory):
    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None

def bits(x):
    return struct.unpack("<Q", struct.pack("<d", x))[0]

def walk(m, names, path=""):
    out = {}
    for f in m.DESCRIPTOR.fields:
        v = getattr(m, f.name)
        rep = f.is_repeated if hasattr(f, "is_repeated") else f.label == f.LABEL_REPEATED
        def one(x):
            if f.type == f.TYPE_MESSAGE:
                return walk(x, names, path + f.name + ".")
            if f.type in (f.TYPE_DOUBLE, f.TYPE_FLOAT):
                return bits(x)
            if f.type == f.TYPE_ENUM:
                ev = f.enum_type.values_by_number.get(x)
                names[path + f.name] = [f.enum_type.full_name, ev.name if ev else None]
            return x
        out[f.name] = [one(x) for x in v] if rep else one(v)
    return out

def jwalk(v):
    if isinstance(v, dict):
        return {k: jwalk(x) for k, x in v.items()}
    if isinstance(v, list):
        return [jwalk(x) for x in v]
    if isinstance(v, float):
        return bits(v)
    if v is None:
        return bits(float("inf"))
    return v

def check(schema, v, path, errs):
    t = schema.get("type")
    types = t if isinstance(t, list) else ([t] if t else [])
    ok = not types
    for ty in types:
        ok = ok or (ty == "object" and isinstance(v, dict)) \
            or (ty == "array" and isinstance(v, list)) \
            or (ty == "number" and isinstance(v, (int, float)) and not isinstance(v, bool)) \
            or (ty == "integer" and isinstance(v, int) and not isinstance(v, bool)) \
            or (ty == "string" and isinstance(v, str)) \
            or (ty == "boolean" and isinstance(v, bool)) \
            or (ty == "null" and v is None)
    if not ok:
        errs.append(f"{path}: {v!r} is not {t}")
        return
    if isinstance(v, dict):
        for k in schema.get("required", []):
            if k not in v:
                errs.append(f"{path}.{k} missing")
        for k, s in schema.get("properties", {}).items():
            if k in v:
                check(s, v[k], f"{path}.{k}", errs)
    if isinstance(v, list):
        if "minItems" in schema and len(v) < schema["minItems"] or \
           "maxItems" in schema and len(v) > schema["maxItems"]:
            errs.append(f"{path}: {len(v)} items")
        for i, x in enumerate(v):
            check(schema.get("items", {}), x, f"{path}[{i}]", errs)

with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonFactory()])
    summary = reader.get_summary()
    out = {"summary": summary is not None, "channels": {}, "metadata": {}}
    for md in reader.iter_metadata():
        out["metadata"][md.name] = dict(md.metadata)
    if summary is not None:
        for ch in summary.channels.values():
            sc = summary.schemas.get(ch.schema_id)
            out["channels"][ch.topic] = {
                "message_encoding": ch.message_encoding,
                "schema_name": sc.name if sc else None,
                "schema_encoding": sc.encoding if sc else None,
                "schema": json.loads(sc.data) if sc and sc.encoding == "jsonschema" else None,
                "count": 0, "gaps": 0, "epochs": [], "first_seq": None,
                "bad_publish_time": 0, "bad_sequence": 0, "schema_errors": [],
                "log_minus_stamp": None, "log_range": None, "messages": [],
                "enum_names": [],
            }
    last = {}
    for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
        c = out["channels"][channel.topic]
        names = {}
        if channel.message_encoding == "json":
            d = json.loads(message.data)
            errs = []
            check(c["schema"], d, "$", errs)
            c["schema_errors"].extend(errs[:5])
            full = jwalk(d)
        else:
            full = walk(decoded, names)
        c["count"] += 1
        if len(sys.argv) > 2 and sys.argv[2] == "all":
            c["messages"].append(full)
            c["enum_names"].append(names)
        h = full.get("header")
        if h is None:
            continue  # a Foxglove well-known schema (foxglove.Log): no husky header
        if c["first_seq"] is None:
            c["first_seq"] = h["seq"]
        if h["epoch"] not in c["epochs"]:
            c["epochs"].append(h["epoch"])
        key = (channel.topic, h["source"], h["epoch"])
        prev = last.get(key)
        if prev is not None and h["seq"] != prev + 1:
            c["gaps"] += 1
        last[key] = h["seq"]
        if message.publish_time != h["stamp_ns"]:
            c["bad_publish_time"] += 1
        if message.sequence != h["seq"] % (1 << 32):
            c["bad_sequence"] += 1
        d = message.log_time - h["stamp_ns"]
        r = c["log_minus_stamp"]
        c["log_minus_stamp"] = [d, d] if r is None else [min(r[0], d), max(r[1], d)]
        r = c["log_range"]
        t = message.log_time
        c["log_range"] = [t, t] if r is None else [min(r[0], t), max(r[1], t)]
print(json.dumps(out))
"#;

pub fn read_with_python(mcap: &Path) -> Value {
    read_with_python_args(mcap, &[])
}

pub fn read_with_python_args(mcap: &Path, args: &[&str]) -> Value {
    let out = Command::new(peer::python())
        .arg("-c")
        .arg(MCAP_READER)
        .arg(mcap)
        .args(args)
        .stderr(Stdio::inherit())
        .output()
        .expect("python");
    assert!(out.status.success(), "the Python mcap reader failed");
    serde_json::from_slice(&out.stdout).expect("reader JSON")
}

/// Every recorded channel is in the file, typed: messages in `encoding` with the schema of
/// their type, every message's publish time and sequence from its header, every JSON message
/// valid against its schema, and one time base: real time (`lockstep` false) puts every log
/// time at the header's stamp plus the file's one monotonic-to-Unix offset.
pub fn assert_every_channel_typed(read: &Value, encoding: record::Encoding, lockstep: bool) {
    assert_eq!(read["summary"], true, "no MCAP summary");
    let md = &read["metadata"][record::METADATA_NAME];
    assert_eq!(md["encoding"], encoding.name(), "{md}");
    let offset: i128 = md["monotonic_to_unix_ns"]
        .as_str()
        .expect("offset")
        .parse()
        .expect("offset number");
    for spec in record::channels() {
        let c = &read["channels"][&spec.topic];
        assert!(c.is_object(), "channel {} missing", spec.topic);
        assert_eq!(
            c["message_encoding"],
            encoding.message_encoding(),
            "{}",
            spec.topic
        );
        assert_eq!(
            c["schema_encoding"],
            encoding.schema_encoding(),
            "{}",
            spec.topic
        );
        assert_eq!(
            c["schema_name"],
            encoding.schema_name(spec.kind),
            "{}",
            spec.topic
        );
        if encoding == record::Encoding::Json {
            assert_eq!(c["schema"]["type"], "object", "{}", spec.topic);
            let first = if spec.kind == record::Kind::LogRecord {
                "timestamp"
            } else {
                "header"
            };
            assert!(
                c["schema"]["properties"][first].is_object(),
                "{}",
                spec.topic
            );
        }
        assert_eq!(c["schema_errors"], serde_json::json!([]), "{}", spec.topic);
        assert_eq!(c["bad_publish_time"], 0, "{}", spec.topic);
        assert_eq!(c["bad_sequence"], 0, "{}", spec.topic);
        // A compact recording's limited channels have gaps by design (record_compact.rs
        // checks their rate).
        let limited = encoding == record::Encoding::Compact
            && husky_config::Config::defaults()
                .record
                .compact_hz(&spec.topic)
                .is_ok_and(|hz| hz > 0.0);
        if !limited {
            assert_eq!(c["gaps"], 0, "{}: samples lost", spec.topic);
        }
        if !lockstep && let Some(d) = c["log_minus_stamp"].as_array() {
            for x in d {
                assert_eq!(x.as_i64().map(i128::from), Some(offset), "{}", spec.topic);
            }
        }
    }
}

/// The `--encoding` value of `encoding`.
pub fn encoding_arg(encoding: record::Encoding) -> &'static str {
    encoding.name()
}

/// `husky record --encoding E --out OUT` under `prefix`, once it has said it is ready.
pub fn start_recorder(prefix: &str, encoding: record::Encoding, out: &Path) -> Proc {
    let mut rec = Proc::start(
        prefix,
        &[
            "record",
            "--encoding",
            encoding_arg(encoding),
            "--out",
            out.to_str().expect("utf-8"),
        ],
    );
    rec.line_starting(record::READY_LINE);
    rec
}

/// An enum field of a message, at the value the test sets it to (a valid, non-zero one: its
/// last), with its protobuf type and the name of that value.
pub struct EnumValue {
    /// `mode`, `header.source`.
    pub path: String,
    pub raw: u32,
    /// `husky.v1.Header.Source`.
    pub ty: String,
    pub name: String,
}

/// The enum fields of the message of `kind` (record::enums).
pub fn enum_values(kind: record::Kind) -> Vec<EnumValue> {
    let record::proto::P::Msg(message, _) = kind.proto_shape() else {
        panic!("{kind:?} is not a message");
    };
    record::enums::enum_fields()
        .into_iter()
        .filter_map(|e| {
            let path = if e.message == message {
                e.field.to_string()
            } else if e.message == "Header" {
                format!("header.{}", e.field)
            } else {
                return None;
            };
            let (name, raw) = *e.values.last().expect("values");
            Some(EnumValue {
                path,
                raw,
                ty: format!("{}.{}", record::proto::PACKAGE, e.type_path()),
                name: name.to_string(),
            })
        })
        .collect()
}

/// The enum fields as the file names them: in protobuf the reader's names of the message's
/// values, in JSON the schema's title and description (the values stay numbers).
pub fn assert_enum_names(
    read: &Value,
    topic: &str,
    kind: record::Kind,
    encoding: record::Encoding,
) {
    let c = &read["channels"][topic];
    let want = enum_values(kind);
    assert!(!want.is_empty(), "{topic}: every message has header.source");
    for e in &want {
        match encoding {
            record::Encoding::Protobuf | record::Encoding::Compact => {
                let got = &c["enum_names"][0][&e.path];
                let ty = match encoding {
                    record::Encoding::Compact => {
                        e.ty.replacen(record::proto::PACKAGE, record::proto::COMPACT_PACKAGE, 1)
                    }
                    _ => e.ty.clone(),
                };
                assert_eq!(got, &serde_json::json!([ty, e.name]), "{topic} {}", e.path);
            }
            record::Encoding::Json => {
                let p = format!("/properties/{}", e.path.replace('.', "/properties/"));
                let s = c["schema"].pointer(&p).expect("schema of the field");
                assert_eq!(s["title"], e.ty.as_str(), "{topic} {}", e.path);
                let d = s["description"].as_str().unwrap_or("");
                assert!(d.contains(&format!("{} {}", e.raw, e.name)), "{topic}: {d}");
            }
        }
    }
}

/// `husky run --lockstep --duration 1 --json --out RUN_DIR` under `prefix`, which must succeed;
/// its stdout (the JSON summary).
pub fn lockstep_run(prefix: &str, run_dir: &Path) -> Vec<u8> {
    lockstep_run_with(prefix, run_dir, &["--duration", "1"])
}

/// `husky run --lockstep --json --out RUN_DIR` and `args` under `prefix`, which must succeed;
/// its stdout.
pub fn lockstep_run_with(prefix: &str, run_dir: &Path, args: &[&str]) -> Vec<u8> {
    let dir = run_dir.to_str().expect("utf-8 path");
    let mut all = vec!["run", "--lockstep", "--json", "--out", dir];
    all.extend_from_slice(args);
    let out = husky(prefix, &all)
        .stderr(Stdio::inherit())
        .output()
        .expect("husky run");
    assert!(out.status.success(), "husky run failed: {:?}", out.status);
    out.stdout
}
