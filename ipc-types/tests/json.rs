//! The JSON form of every message (the recorder's MCAP encoding): field names as in the structs,
//! the header as a nested object, arrays as arrays, text fields as strings; and back, exactly.

use ipc_types::*;
use serde_json::Value;

fn round_trip<T: Message + PartialEq>(msg: T) -> Value {
    let v = serde_json::to_value(msg).expect("serialize");
    let back: T = serde_json::from_value(v.clone()).expect("deserialize");
    assert_eq!(back, msg, "{} does not survive JSON", T::NAME);
    v
}

#[test]
fn every_message_round_trips_through_json() {
    let mut js = JointState::zeroed();
    js.header = Header {
        seq: 7,
        stamp_ns: 1_500_000,
        epoch: 42,
        source: Source::Sim as u32,
        reserved: 0,
    };
    js.position[11] = -0.25;
    let v = round_trip(js);
    assert_eq!(v["header"]["seq"], 7);
    assert_eq!(v["header"]["epoch"], 42);
    assert_eq!(v["position"].as_array().unwrap().len(), JOINTS);
    assert_eq!(v["position"][11], -0.25);

    let mut bs = BodyState::zeroed();
    bs.velocity = [0.2, -0.1, 0.0];
    let v = round_trip(bs);
    assert_eq!(v["orientation"][0], 1.0);
    assert_eq!(v["velocity"][1], -0.1);

    round_trip(JointCommand::zeroed());
    round_trip(ThrustCommand::zeroed());
    round_trip(OperatorCommand::zeroed());
    let mut g = GrfEstimate::zeroed();
    g.observer_force[3] = [1.0, 2.0, 3.0];
    let v = round_trip(g);
    assert_eq!(v["observer_force"][3][2], 3.0, "nested arrays stay nested");
    let mut t = ControllerTelemetry::zeroed();
    t.erg_margin = f64::INFINITY;
    let v = round_trip(t);
    assert!(
        v["erg_margin"].is_null(),
        "no active constraint: null in JSON"
    );
    t.erg_margin = -2.5;
    assert_eq!(round_trip(t)["erg_margin"], -2.5);
    round_trip(SimTruth::zeroed());
}

#[test]
fn text_fields_are_strings_and_refuse_overlong_input() {
    let mut s = NodeStatus::zeroed();
    s.set_node("controller");
    s.set_detail("stale body_state");
    s.counters[0] = Counter::new("rejected", 3);
    let v = round_trip(s);
    assert_eq!(v["node"], "controller");
    assert_eq!(v["detail"], "stale body_state");
    assert_eq!(v["counters"][0]["name"], "rejected");
    assert_eq!(v["counters"][1]["name"], "");

    let mut bad = v.clone();
    bad["node"] = Value::from("x".repeat(25));
    let err = serde_json::from_value::<NodeStatus>(bad)
        .unwrap_err()
        .to_string();
    assert!(err.contains("does not fit a 24-byte field"), "{err}");
}
