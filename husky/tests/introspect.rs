//! `husky echo`, `husky hz` and `husky status --json` against a running stack (controller and
//! plant-sim, one iceoryx2 prefix), and what they say with nothing running.

mod common;

use std::process::Output;

use common::{assert_released, husky, start, text, unique_prefix};

fn prefix() -> String {
    unique_prefix("husky_ti")
}

fn run(prefix: &str, args: &[&str]) -> Output {
    husky(prefix, args).output().expect("run husky")
}

#[test]
fn echo_hz_and_status_json_read_a_running_stack() {
    let p = prefix();
    let mut ctrl = start(&p, &["controller"]);
    let mut plant = start(&p, &["plant-sim"]);

    // Five JointStates as JSON Lines, from the simulated plant, in publication order.
    let o = run(
        &p,
        &[
            "echo",
            "husky/plant/joint_state",
            "--json",
            "-n",
            "5",
            "--timeout",
            "20",
        ],
    );
    assert!(o.status.success(), "{}", text(&o));
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    assert_eq!(lines.len(), 5, "{}", text(&o));
    for l in &lines {
        assert_eq!(l["header"]["source"], 1, "source Sim: {l}");
        assert_eq!(l["position"].as_array().map(Vec::len), Some(12), "{l}");
    }
    let seqs: Vec<u64> = lines
        .iter()
        .map(|l| l["header"]["seq"].as_u64().expect("seq"))
        .collect();
    assert!(seqs.windows(2).all(|w| w[1] > w[0]), "{seqs:?}");

    // The controller's status by the end of its name, pretty JSON between `---`.
    let o = run(
        &p,
        &["echo", "status/controller", "-n", "1", "--timeout", "20"],
    );
    assert!(o.status.success(), "{}", text(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    let body = out
        .trim_end()
        .strip_suffix("---")
        .expect("--- after the sample");
    let v: serde_json::Value = serde_json::from_str(body).expect("pretty JSON");
    assert_eq!(v["node"], "controller", "{v}");

    // The plant's rate from its stamps: 2 kHz by its clock, whatever this reader's scheduling.
    let o = run(&p, &["hz", "joint_state", "--duration", "2.5"]);
    assert!(o.status.success(), "{}", text(&o));
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    let last = out.lines().last().expect("a report");
    let hz: f64 = last
        .split(": ")
        .nth(1)
        .and_then(|r| r.split(" Hz").next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no rate in {out}"));
    assert!(
        (1000.0..3000.0).contains(&hz),
        "a 2 kHz channel measured at {hz} Hz: {out}"
    );
    let received: u64 = last
        .split("received ")
        .nth(1)
        .and_then(|r| r.split(',').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no count in {last}"));
    assert!(received > 1000, "{last}");

    // status --json: both nodes running, enums by name.
    let o = run(&p, &["status", "--json"]);
    assert!(o.status.success(), "{}", text(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("JSON");
    let node = |n: &str| {
        v["nodes"]
            .as_array()
            .expect("nodes")
            .iter()
            .find(|x| x["node"] == n)
            .cloned()
            .unwrap_or_else(|| panic!("no {n}: {v}"))
    };
    let c = node("controller");
    assert_eq!(c["running"], true, "{c}");
    assert!(
        ["Idle", "Hold"].contains(&c["mode"].as_str().unwrap_or("")),
        "passive without a Stand: {c}"
    );
    assert!(c["epoch"].is_string(), "{c}");
    assert_eq!(node("plant-sim")["running"], true, "{v}");
    assert_eq!(node("plant-sim")["source"], "sim", "{v}");
    assert_eq!(node("can-driver")["running"], false, "{v}");

    assert!(plant.terminate().success());
    assert!(ctrl.terminate().success());
    assert_released(&p);
}

#[test]
fn with_nothing_running_they_say_so_and_exit_1() {
    let p = prefix();
    let o = run(&p, &["status", "--json"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("JSON even so");
    assert!(
        v["nodes"]
            .as_array()
            .expect("nodes")
            .iter()
            .all(|n| n["running"] == false),
        "{v}"
    );
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("no node is running"),
        "{}",
        text(&o)
    );
    let o = run(&p, &["echo", "joint_state", "--timeout", "0.3"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("nothing on husky/plant/joint_state"),
        "{}",
        text(&o)
    );
    let o = run(&p, &["echo", "no_such_channel"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("husky/cmd/thrust"),
        "the error lists the channels: {}",
        text(&o)
    );
    let o = run(&p, &["hz", "joint_state", "--window", "1"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let o = run(&p, &["echo", "--list"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("husky.JointState"),
        "{}",
        text(&o)
    );
    assert_released(&p);
}
