//! The simulated Pixhawk on UDP (`SimPixhawkLink`, polled at 2 kHz like the robot's loop) against
//! pymavlink, an independent MAVLink implementation: `tests/peer/sim_pixhawk_gcs.py` is a ground
//! station that sees the heartbeat, sets a failsafe parameter, arms, asks for message intervals
//! and measures the rates it gets, decodes attitude and IMU, and sends a thrust setpoint.
//!
//! Python comes from `HUSKY_PYTHON`, else `.venv/bin/python` at the workspace root; with neither
//! the test says so and passes without running (the peer is not part of the Rust toolchain).
//! Tolerances (rates within 10 %) cover a 2-core machine shared with builds; no test asserts how
//! long it runs.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::channel;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use husky_config::{Config, MavBackend};
use husky_mavlink_bridge::monotonic_ns;
use husky_mavlink_bridge::sim_pixhawk::{PlantImu, SimPixhawkLink};
use serde_json::Value;

fn python() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("HUSKY_PYTHON") {
        return Some(PathBuf::from(p));
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python");
    venv.exists().then_some(venv)
}

#[derive(Debug, Clone, Copy, Default)]
struct Seen {
    armed: bool,
    commanded: [f64; 4],
}

/// Runs the peer against a simulated Pixhawk of `backend`; returns the peer's result line and
/// what the simulated Pixhawk held when the peer reported its thrust setpoint sent (+0.3 s).
fn run(backend: MavBackend) -> Option<(Value, Seen)> {
    let Some(py) = python() else {
        eprintln!("skipped: no Python peer (HUSKY_PYTHON unset, no .venv at the workspace root)");
        return None;
    };
    let mut c = Config::defaults();
    c.mavlink.backend = backend;
    // The bridge's side would be udpout:127.0.0.1:PORT; the OS picks the port here.
    c.mavlink.url = "udpout:127.0.0.1:0".into();
    let mut link = SimPixhawkLink::open(&c, monotonic_ns()).expect("open the simulated Pixhawk");
    let port = link.local_addr().unwrap().port();
    let seen = Arc::new(Mutex::new(Seen::default()));
    let stop = Arc::new(AtomicBool::new(false));
    let (s2, stop2) = (seen.clone(), stop.clone());
    let sim = std::thread::spawn(move || {
        // Nose turned +90 deg about our z up, yawing left at 0.3 rad/s, level.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let plant = PlantImu {
            orientation: [h, 0.0, 0.0, h],
            angular_velocity: [0.0, 0.0, 0.3],
            specific_force: [0.0, 0.0, 9.81],
        };
        while !stop2.load(Ordering::Relaxed) {
            link.poll(monotonic_ns(), &plant);
            *s2.lock().unwrap() = Seen {
                armed: link.sim().armed(),
                commanded: link.sim().commanded_thrust(),
            };
            std::thread::sleep(Duration::from_micros(500));
        }
        link
    });
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/peer/sim_pixhawk_gcs.py");
    let autopilot = match backend {
        MavBackend::Px4 => "px4",
        MavBackend::Ardupilot => "ardupilot",
    };
    let mut child = Command::new(py)
        .arg(&script)
        .args(["--port", &port.to_string(), "--autopilot", autopilot])
        .stdout(Stdio::piped())
        .spawn()
        .expect("start the Python peer");
    let stdout = child.stdout.take().unwrap();
    let (tx, rx) = channel::<Value>();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            let v: Value = serde_json::from_str(&line)
                .unwrap_or_else(|e| panic!("peer printed non-JSON {line:?}: {e}"));
            if tx.send(v).is_err() {
                break;
            }
        }
    });
    let mut result = None;
    let mut at_thrust = None;
    while let Ok(v) = rx.recv_timeout(Duration::from_secs(60)) {
        if v["event"] == "result" {
            // 0.3 s after the setpoint (inside ArduPilot's 1 s RC failsafe).
            at_thrust = Some(*seen.lock().unwrap());
            result = Some(v);
            break;
        }
    }
    let _ = child.wait();
    stop.store(true, Ordering::Relaxed);
    let link = sim.join().unwrap();
    eprintln!(
        "{autopilot}: {:?}, {} datagrams in, {} send errors",
        link.sim(),
        link.rx_datagrams(),
        link.tx_errors()
    );
    let result = result.expect("the peer's result line within 60 s");
    eprintln!("peer: {result}");
    Some((result, at_thrust.unwrap()))
}

fn check_common(r: &Value, autopilot: u64) {
    assert_eq!(r["heartbeat"]["type"], 2, "MAV_TYPE_QUADROTOR: {r}");
    assert_eq!(r["heartbeat"]["autopilot"], autopilot, "{r}");
    assert_eq!(r["heartbeat"]["armed"], false);
    assert_eq!(r["arm_ack"], 0, "MAV_RESULT_ACCEPTED: {r}");
    assert_eq!(r["armed_heartbeat"], true, "{r}");
    assert_eq!(r["interval_acks"], serde_json::json!([0, 0]), "{r}");
    let hz = |k: &str| r[k].as_f64().unwrap();
    assert!((hz("attitude_hz") / 100.0 - 1.0).abs() < 0.1, "{r}");
    assert!((hz("imu_hz") / 50.0 - 1.0).abs() < 0.1, "{r}");
    // pymavlink's decoding of our frames: west is yaw -90 deg in NED, a left yaw rate is negative
    // about down, at rest the FRD z accelerometer reads -g.
    let h = std::f64::consts::FRAC_1_SQRT_2;
    let q: Vec<f64> = r["q"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    for (got, want) in q.iter().zip([h, 0.0, 0.0, -h]) {
        assert!((got - want).abs() < 1e-6, "{r}");
    }
    assert!((r["yawspeed"].as_f64().unwrap() + 0.3).abs() < 1e-6);
    let acc: Vec<f64> = r["acc"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert!(acc[0].abs() < 1e-6 && acc[1].abs() < 1e-6 && (acc[2] + 9.81).abs() < 1e-5);
    assert_eq!(r["fields_updated"].as_u64().unwrap() & 0x3F, 0x3F);
}

#[test]
fn px4_sim_pixhawk_against_a_pymavlink_ground_station() {
    let Some((r, seen)) = run(MavBackend::Px4) else {
        return;
    };
    check_common(&r, 12); // MAV_AUTOPILOT_PX4
    // PX4 answers with the integer's bytes in the float field.
    assert_eq!(r["param"]["int32_bits"], 6, "{r}");
    assert_eq!(r["param"]["type"], 6, "INT32: {r}");
    assert_eq!(r["thrust_ack"], 0, "DO_SET_ACTUATOR accepted: {r}");
    assert!(seen.armed);
    for t in seen.commanded {
        assert!((t - 10.0).abs() < 1e-5, "{seen:?}");
    }
}

#[test]
fn ardupilot_sim_pixhawk_against_a_pymavlink_ground_station() {
    let Some((r, seen)) = run(MavBackend::Ardupilot) else {
        return;
    };
    check_common(&r, 3); // MAV_AUTOPILOT_ARDUPILOTMEGA
    // ArduPilot answers with the integer as a float.
    assert_eq!(r["param"]["value"], 1.0, "{r}");
    assert!(seen.armed);
    // 1550 us is the 10 N table point exactly.
    assert_eq!(seen.commanded, [10.0; 4], "{seen:?}");
}
