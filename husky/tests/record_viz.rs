//! The robot for Foxglove's 3D panel (issue 20): a lockstep run's recording has the world ->
//! body transform and the robot's scene, decoded by the Python `mcap` reader with the file's
//! schemas (Foxglove's), each transform a BodyState's pose, at most 50 Hz, the feet on the
//! ground; and the Foxglove layout of the repository names only what such a recording has.

use std::process::{Command, Stdio};

use husky::record::{self, viz};
use ipc_types::Message;
use serde_json::Value;

mod common;
mod record_support;

use common::assert_released;
use record_support::{TempDir, lockstep_run, peer, prefix};

/// Per derived channel: schema, count, log-time gaps; every transform checked against the set
/// of BodyState poses (exact doubles); the scene's primitives and its feet's heights.
const VIZ_READER: &str = r#"
import json, sys
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
tf_topic, scene_topic, body_topic = sys.argv[2:5]
out = {"schemas": {}, "tf": 0, "tf_unmatched": 0, "frames": [], "scene": 0,
       "counts": [], "foot_z": [], "min_gap_ns": None}
poses = set()
transforms = []
last = None
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    for schema, channel, message, m in reader.iter_decoded_messages(log_time_order=True):
        t = channel.topic
        if t == body_topic:
            poses.add(tuple(m.position) + tuple(m.orientation))
        elif t == tf_topic:
            out["schemas"][t] = schema.name
            out["tf"] += 1
            tr, r = m.translation, m.rotation
            transforms.append((tr.x, tr.y, tr.z, r.w, r.x, r.y, r.z))
            if len(out["frames"]) == 0:
                out["frames"] = [m.parent_frame_id, m.child_frame_id]
            if last is not None:
                gap = message.log_time - last
                out["min_gap_ns"] = gap if out["min_gap_ns"] is None else min(out["min_gap_ns"], gap)
            last = message.log_time
        elif t == scene_topic:
            out["schemas"][t] = schema.name
            out["scene"] += 1
            e = m.entities[0]
            out["counts"].append([len(e.cubes), len(e.spheres), len(e.arrows)])
            out["foot_z"].append([s.pose.position.z for s in e.spheres])
out["tf_unmatched"] = sum(1 for p in transforms if p not in poses)
print(json.dumps(out))
"#;

/// Every topic and path of the Foxglove layout (argv[2]) against a recording (argv[1]): a
/// topic must be a channel; a path `topic.field[i].field...` must name fields of the topic's
/// schema, index repeated fields within the first message's length and end at a number; every
/// panel a layout (or a tab's) names must be configured.
const LAYOUT_CHECKER: &str = r#"
import json, re, sys
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
layout = json.load(open(sys.argv[2]))
cfg = layout["configById"]
refs, bad = [], []
def panels(node):
    if isinstance(node, str):
        return [node]
    return panels(node["first"]) + panels(node["second"]) if isinstance(node, dict) else []
ids = panels(layout["layout"])
for pid, c in cfg.items():
    for s in c.get("paths", []):
        refs.append((pid, s["value"], "path"))
    if "topicToRender" in c:
        refs.append((pid, c["topicToRender"], "topic"))
    for t in c.get("topics", {}):
        refs.append((pid, t, "topic"))
    for tab in c.get("tabs", []):
        ids += panels(tab["layout"])
bad += [f"panel {i} is not configured" for i in ids if i not in cfg]
bad += [f"panel {p} is in no layout" for p in cfg if p not in ids]
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    topics = {c.topic for c in reader.get_summary().channels.values()}
    def topic_of(ref):
        return max((t for t in topics if ref.startswith(t + ".")), key=len, default=None)
    wanted = {topic_of(r) for _, r, k in refs if k == "path"} - {None}
    first = {}
    for schema, ch, msg, m in reader.iter_decoded_messages(topics=sorted(wanted)):
        first.setdefault(ch.topic, m)
        if len(first) == len(wanted):
            break
for pid, ref, kind in refs:
    if kind == "topic":
        if ref not in topics:
            bad.append(f"{pid}: no topic {ref}")
        continue
    topic = topic_of(ref)
    if topic is None or topic not in first:
        bad.append(f"{pid}: {ref}: no such topic, or no message on it")
        continue
    v = first[topic]
    for part in ref[len(topic) + 1:].split("."):
        mm = re.fullmatch(r"(\w+)(?:\[(\d+)\])?", part)
        fd = v.DESCRIPTOR.fields_by_name.get(mm.group(1)) if mm and hasattr(v, "DESCRIPTOR") else None
        if fd is None:
            bad.append(f"{pid}: {ref}: no field {part}")
            break
        v = getattr(v, fd.name)
        rep = fd.is_repeated if hasattr(fd, "is_repeated") else fd.label == fd.LABEL_REPEATED
        if mm.group(2) is not None:
            i = int(mm.group(2))
            if not rep or i >= len(v):
                bad.append(f"{pid}: {ref}: {part} is out of range or not repeated")
                break
            v = v[i]
        elif rep:
            bad.append(f"{pid}: {ref}: {part} is a list")
            break
    else:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            bad.append(f"{pid}: {ref}: not a number")
print(json.dumps({"refs": len(refs), "panels": len(ids), "bad": bad}))
"#;

/// The layout file of the repository (docs/recording.md, "Foxglove layout").
const LAYOUT: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../tools/foxglove/husky-layout.json"
);

#[test]
fn a_lockstep_recording_shows_the_robot_in_foxglove_3d() {
    let p = prefix();
    let dir = TempDir::new();
    let run_dir = dir.0.join("run");
    lockstep_run(&p, &run_dir);
    assert_released(&p);

    let py = Command::new(peer::python())
        .arg("-c")
        .arg(VIZ_READER)
        .arg(run_dir.join(record::MCAP_FILE))
        .args([
            viz::TF_TOPIC,
            viz::SCENE_TOPIC,
            ipc_types::BodyState::SERVICE,
        ])
        .stderr(Stdio::inherit())
        .output()
        .expect("python");
    assert!(py.status.success(), "the Python reader failed");
    let r: Value = serde_json::from_slice(&py.stdout).expect("reader JSON");
    assert_eq!(
        r["schemas"][viz::TF_TOPIC],
        "foxglove.FrameTransform",
        "{r}"
    );
    assert_eq!(
        r["schemas"][viz::SCENE_TOPIC],
        "foxglove.SceneUpdate",
        "{r}"
    );
    assert_eq!(
        r["frames"],
        serde_json::json!([viz::WORLD_FRAME, viz::BODY_FRAME])
    );
    // A 2.5 s lockstep run at 50 Hz: about 125 frames, never two within 20 ms of log time.
    let n = r["tf"].as_u64().expect("count");
    assert!(n >= 50, "{n} transforms");
    assert_eq!(r["scene"], n, "one scene per transform");
    assert_eq!(
        r["tf_unmatched"], 0,
        "a transform that is no BodyState's pose: {r}"
    );
    assert!(r["min_gap_ns"].as_u64().expect("gap") >= 1_000_000_000 / viz::VIZ_HZ);
    // The body, four feet, four forces; the feet at the ground's height, not the body's: none
    // below it, none higher than a swing, and at least two on it (standing, then a trot).
    let counts = r["counts"].as_array().expect("counts");
    assert_eq!(counts.last(), Some(&serde_json::json!([1, 4, 4])), "{r}");
    for feet in r["foot_z"].as_array().expect("feet") {
        let z: Vec<f64> = feet
            .as_array()
            .expect("four")
            .iter()
            .map(|z| z.as_f64().expect("z"))
            .collect();
        assert_eq!(z.len(), 4);
        assert!(
            z.iter().all(|z| (-0.03..0.1).contains(z)),
            "feet at {z:?} m"
        );
        assert!(z.iter().filter(|z| z.abs() < 0.03).count() >= 2, "{z:?}");
    }

    // The layout file: its every topic and path is in this recording.
    let py = Command::new(peer::python())
        .arg("-c")
        .arg(LAYOUT_CHECKER)
        .arg(run_dir.join(record::MCAP_FILE))
        .arg(LAYOUT)
        .stderr(Stdio::inherit())
        .output()
        .expect("python");
    assert!(py.status.success(), "the layout checker failed");
    let r: Value = serde_json::from_slice(&py.stdout).expect("checker JSON");
    assert_eq!(r["bad"], serde_json::json!([]), "{r}");
    assert!(r["refs"].as_u64().expect("refs") > 60, "{r}");
}
