//! The robot for Foxglove's 3D panel (issue 20): a lockstep run's recording has the world ->
//! body transform and the robot's scene, decoded by the Python `mcap` reader with the file's
//! schemas (Foxglove's), each transform a BodyState's pose, at most 50 Hz, the feet on the
//! ground while it stands.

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
}
