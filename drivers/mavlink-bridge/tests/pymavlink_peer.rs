//! The bridge against pymavlink, an independent MAVLink implementation, over UDP loopback.
//!
//! Each test starts `tests/peer/fake_pixhawk.py` (a fake Pixhawk: heartbeat, COMMAND_ACKs, arming,
//! attitude and IMU on command) on its own OS-chosen port, runs the real `run_link_loop` with a
//! real `Link` (udpout to the peer) in a thread, and checks what the peer received and what the
//! bridge published. Python comes from `HUSKY_PYTHON`, else `.venv/bin/python` at the workspace
//! root (`scripts/setup-python-peers` creates it); without either the tests fail and say so.
//!
//! Timing: the peer stamps every frame with CLOCK_MONOTONIC, the bridge's clock, so latencies are
//! measured across the two processes. Tolerances are generous and stated where used (two shared
//! cores, other builds running); no test asserts how long it runs.

mod peer;

use std::os::unix::fs::PermissionsExt;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use husky_config::{Config, MavBackend, Mavlink};
use husky_mavlink_bridge::runner::run_link_loop_with_status;
use husky_mavlink_bridge::{Bridge, BridgeConfig, Link, LoopExit, monotonic_ns};
use ipc_types::{
    BodyState, Header, Health, Message, NodeStatus, Source, ThrustCommand, body_valid,
};
use peer::*;
use serde_json::Value;

/// The bridge running against a peer.
struct Rig {
    peer: Peer,
    thrust: Sender<ThrustCommand>,
    bodies: Receiver<(u64, BodyState)>,
    status: Arc<Mutex<Option<NodeStatus>>>,
    shutdown: Arc<AtomicBool>,
    handle: Option<JoinHandle<(Link, Bridge, LoopExit)>>,
}

fn section(port: u16, change: impl FnOnce(&mut Mavlink)) -> Mavlink {
    let mut m = Config::defaults().mavlink;
    m.url = format!("udpout:127.0.0.1:{port}");
    m.heartbeat_timeout_ms = 1000.0; // the peer beats at 5 Hz
    change(&mut m);
    m
}

impl Rig {
    fn start(peer_args: &[&str], change: impl FnOnce(&mut Mavlink)) -> Self {
        let peer = Peer::start(peer_args);
        let m = section(peer.port, change);
        let mut link = Link::open(&m).expect("open the link");
        let mut bridge = Bridge::new(BridgeConfig::from_config(&m).unwrap(), 42, monotonic_ns());
        let (thrust, thrust_rx) = channel::<ThrustCommand>();
        let (body_tx, bodies) = channel();
        let status = Arc::new(Mutex::new(None));
        let shutdown = Arc::new(AtomicBool::new(false));
        let (st, sd) = (status.clone(), shutdown.clone());
        let handle = std::thread::spawn(move || {
            let exit = run_link_loop_with_status(
                &mut link,
                &mut bridge,
                || thrust_rx.try_recv().ok(),
                |b| {
                    let _ = body_tx.send((monotonic_ns(), b));
                },
                |s| *st.lock().unwrap() = Some(*s),
                50 * MS,
                &sd,
            );
            (link, bridge, exit)
        });
        Self {
            peer,
            thrust,
            bodies,
            status,
            shutdown,
            handle: Some(handle),
        }
    }

    /// Feeds the same ThrustCommand every 5 ms for `d`; returns the monotonic time of the last one.
    fn feed(&mut self, thrust: [f64; 4], armed: bool, d: Duration) -> u64 {
        let end = monotonic_ns() + d.as_nanos() as u64;
        let mut last = monotonic_ns();
        while monotonic_ns() < end {
            let mut c = ThrustCommand::zeroed();
            c.header = Header::new(Source::Software, 1, 0, monotonic_ns());
            c.thrust_n = thrust;
            c.armed = u32::from(armed);
            last = monotonic_ns();
            self.thrust.send(c).unwrap();
            self.peer.pump(Duration::from_millis(5));
        }
        last
    }

    fn status(&self) -> NodeStatus {
        self.status
            .lock()
            .unwrap()
            .expect("a NodeStatus was published")
    }

    fn stop(mut self) -> (Vec<Value>, Value, Link, Bridge, Vec<(u64, BodyState)>) {
        self.shutdown.store(true, Ordering::Relaxed);
        let (link, bridge, exit) = self.handle.take().unwrap().join().unwrap();
        assert!(matches!(exit, LoopExit::Shutdown), "{exit:?}");
        let bodies: Vec<_> = self.bodies.try_iter().collect();
        let (seen, stats) = self.peer.finish();
        (seen, stats, link, bridge, bodies)
    }
}

fn counter(s: &NodeStatus, name: &str) -> u64 {
    s.counters
        .iter()
        .find(|c| c.name() == name)
        .map(|c| c.value)
        .unwrap_or_else(|| panic!("no counter {name}"))
}

#[test]
fn peer_receives_1_hz_heartbeats_from_191_and_the_interval_requests() {
    let mut rig = Rig::start(&[], |_| {});
    rig.peer.pump(Duration::from_millis(3500));
    let (seen, stats, ..) = rig.stop();
    let hb: Vec<_> = frames(&seen, "HEARTBEAT");
    assert!(hb.len() >= 3, "{} heartbeats in 3.5 s", hb.len());
    for h in &hb {
        assert_eq!(h["src"], serde_json::json!([1, 191]));
        assert_eq!(
            h["fields"]["type"], 6,
            "MAV_TYPE_GCS (mavlink.heartbeat_mav_type)"
        );
        assert_eq!(h["fields"]["base_mode"], 0);
    }
    // 1 Hz; tolerance +-400 ms per interval for scheduling on a loaded machine.
    for w in hb.windows(2) {
        let dt = (t_ns(w[1]) - t_ns(w[0])) as f64 / 1e9;
        assert!((0.6..=1.4).contains(&dt), "heartbeat interval {dt} s");
    }
    let iv = commands(&seen, SET_MESSAGE_INTERVAL);
    let asked: Vec<(f64, f64)> = iv
        .iter()
        .map(|c| (f(c, "param1"), f(c, "param2")))
        .collect();
    assert!(asked.contains(&(31.0, 4000.0)), "{asked:?}");
    assert!(asked.contains(&(105.0, 4000.0)), "{asked:?}");
    // Both were acknowledged (the peer ACKs everything): each asked exactly once.
    assert_eq!(asked.len(), 2, "{asked:?}");
    assert_eq!(stats["bad_data"], 0);
}

/// (thrust N, normalised command) hand-computed from the shipped table
/// `[0, 2, 5, 10, 15, 19.61] N -> [0, 0.2, 0.35, 0.55, 0.77, 1.0]` (PWM = 1000 + 1000 * command).
const TABLE: [(f64, f64); 9] = [
    (0.0, 0.0),
    (1.0, 0.1),
    (3.5, 0.275),
    (7.5, 0.45),
    (12.0, 0.638),
    (15.0, 0.77),
    (17.305, 0.885),
    (19.61, 1.0),
    (25.0, 1.0),
];

/// Runs steps of four different thrusts and returns (step, expected commands per EDF, window).
fn thrust_steps(rig: &mut Rig) -> Vec<([f64; 4], u64, u64)> {
    rig.peer.pump(Duration::from_millis(300));
    let mut steps = vec![];
    for k in 0..TABLE.len() {
        let pick = |i: usize| TABLE[(k + 2 * i) % TABLE.len()];
        let thrust = [pick(0).0, pick(1).0, pick(2).0, pick(3).0];
        let expect = [pick(0).1, pick(1).1, pick(2).1, pick(3).1];
        let from = monotonic_ns();
        let to = rig.feed(thrust, true, Duration::from_millis(150));
        // Frames from 50 ms into the step on carry it (one thrust period + scheduling slack).
        steps.push((expect, from + 50 * MS, to));
    }
    steps
}

#[test]
fn px4_set_actuator_params_match_the_calibration_table() {
    let mut rig = Rig::start(&[], |m| m.actuator_index = [2, 4, 1, 3]);
    let steps = thrust_steps(&mut rig);
    let (seen, ..) = rig.stop();
    let act = commands(&seen, DO_SET_ACTUATOR);
    for (expect, from, to) in steps {
        let window: Vec<_> = act
            .iter()
            .filter(|c| (from..to).contains(&t_ns(c)))
            .collect();
        assert!(
            window.len() >= 5,
            "only {} setpoints in a 100 ms window",
            window.len()
        );
        for c in window {
            for (edf, param) in [(0, "param2"), (1, "param4"), (2, "param1"), (3, "param3")] {
                let want = 2.0 * expect[edf] - 1.0;
                assert!(
                    (f(c, param) - want).abs() < 1e-6,
                    "EDF {edf}: {param} = {} want {want}",
                    f(c, param)
                );
            }
            assert!(f(c, "param5").is_nan() && f(c, "param6").is_nan(), "{c}");
            assert_eq!(f(c, "param7"), 0.0);
            assert_eq!(c["fields"]["target_system"], 1);
        }
    }
}

#[test]
fn ardupilot_rc_override_pwms_match_the_calibration_table() {
    let mut rig = Rig::start(&["--autopilot", "ardupilot"], |m| {
        m.backend = MavBackend::Ardupilot;
        m.rc_channel = [3, 9, 14, 1];
    });
    let steps = thrust_steps(&mut rig);
    let (seen, ..) = rig.stop();
    let rc = frames(&seen, "RC_CHANNELS_OVERRIDE");
    for (expect, from, to) in steps {
        let window: Vec<_> = rc
            .iter()
            .filter(|c| (from..to).contains(&t_ns(c)))
            .collect();
        assert!(
            window.len() >= 5,
            "only {} overrides in a 100 ms window",
            window.len()
        );
        for c in window {
            for (edf, chan) in [
                (0, "chan3_raw"),
                (1, "chan9_raw"),
                (2, "chan14_raw"),
                (3, "chan1_raw"),
            ] {
                let want = (1000.0 + 1000.0 * expect[edf]).round();
                assert_eq!(f(c, chan), want, "EDF {edf} on {chan}");
            }
            for other in [2, 4, 5, 6, 7, 8, 10, 11, 12, 13, 15, 16, 17, 18] {
                assert_eq!(
                    f(c, &format!("chan{other}_raw")),
                    65535.0,
                    "chan{other} must be ignored"
                );
            }
        }
    }
}

#[test]
fn arm_and_disarm_reach_the_peer_and_are_acknowledged() {
    let mut rig = Rig::start(&[], |_| {});
    rig.peer.pump(Duration::from_millis(300));
    rig.feed([1.0; 4], true, Duration::from_millis(400));
    rig.feed([0.0; 4], false, Duration::from_millis(400));
    rig.peer.pump(Duration::from_millis(200));
    let s = rig.status();
    let (seen, _, _, bridge, _) = rig.stop();
    let arm: Vec<f64> = commands(&seen, ARM_DISARM)
        .iter()
        .map(|c| f(c, "param1"))
        .collect();
    assert_eq!(arm, [1.0, 0.0], "one arm, one disarm, no retransmissions");
    assert_eq!(counter(&s, "cmd_failed"), 0);
    assert_eq!(
        bridge.counters().cmd_refused + bridge.counters().cmd_timeout,
        0
    );
    // The peer's heartbeat reports the state it was commanded into.
    assert_eq!(bridge.autopilot_armed(), Some(false));
}

#[test]
fn refused_arm_ack_is_reported_by_the_bridge() {
    let mut rig = Rig::start(&["--arm-result", "DENIED"], |_| {});
    rig.peer.pump(Duration::from_millis(300));
    rig.feed([1.0; 4], true, Duration::from_millis(500));
    let s = rig.status();
    let (seen, _, _, bridge, _) = rig.stop();
    assert_eq!(commands(&seen, ARM_DISARM).len(), 1);
    assert_eq!(counter(&s, "cmd_failed"), 1);
    assert_eq!(s.health(), Some(Health::Warning));
    assert!(
        s.detail().contains("ARM_DISARM(arm) refused") && s.detail().contains("DENIED"),
        "{}",
        s.detail()
    );
    assert_eq!(bridge.autopilot_armed(), Some(false));
}

/// PX4's quaternion (FRD -> NED) for roll 10, pitch -20, yaw 135 deg (ZYX), computed here.
fn px4_quaternion() -> [f64; 4] {
    let (r, p, y) = (
        10f64.to_radians() / 2.0,
        -20f64.to_radians() / 2.0,
        135f64.to_radians() / 2.0,
    );
    [
        r.cos() * p.cos() * y.cos() + r.sin() * p.sin() * y.sin(),
        r.sin() * p.cos() * y.cos() - r.cos() * p.sin() * y.sin(),
        r.cos() * p.sin() * y.cos() + r.sin() * p.cos() * y.sin(),
        r.cos() * p.cos() * y.sin() - r.sin() * p.sin() * y.cos(),
    ]
}

fn attitude_line(cmd: &str, q: [f64; 4]) -> String {
    format!("{cmd} {} {} {} {} 0.1 0.2 0.3", q[0], q[1], q[2], q[3])
}

#[test]
fn attitude_and_imu_from_the_peer_become_matching_body_state() {
    let mut rig = Rig::start(&[], |_| {});
    rig.peer.pump(Duration::from_millis(300));
    let q = px4_quaternion();
    rig.peer.say(&attitude_line("attitude", q));
    rig.peer.say("imu 0.5 0.25 -9.81");
    rig.peer.pump(Duration::from_millis(300));
    let (_, _, _, _, bodies) = rig.stop();
    let last = bodies.last().expect("a BodyState").1;
    assert_eq!(last.valid, body_valid::IMU);
    assert_eq!(last.header.source(), Some(Source::Hardware));
    assert!(last.validate().is_ok());
    // q_ours = (w, x, -y, -z); f32 on the wire.
    let want = [q[0], q[1], -q[2], -q[3]];
    for i in 0..4 {
        assert!(
            (last.orientation[i] - want[i]).abs() < 1e-6,
            "{:?} vs {want:?}",
            last.orientation
        );
    }
    // Physics: the nose points at yaw 135 deg (north-east-ish, east = our -y) and 20 deg down.
    let [w, x, y, z] = last.orientation;
    let nose = [
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y + w * z),
        2.0 * (x * z - w * y),
    ];
    let (cp, sp) = (20f64.to_radians().cos(), 20f64.to_radians().sin());
    let (cy, sy) = (135f64.to_radians().cos(), 135f64.to_radians().sin());
    for (a, e) in nose.iter().zip([cp * cy, -cp * sy, -sp]) {
        assert!((a - e).abs() < 1e-6, "nose {nose:?}");
    }
    for (a, e) in last.angular_velocity.iter().zip([0.1, -0.2, -0.3]) {
        assert!((a - e).abs() < 1e-6);
    }
    for (a, e) in last.specific_force.iter().zip([0.5, -0.25, 9.81]) {
        assert!((a - e).abs() < 1e-5);
    }
}

fn key_file(tag: &str, bytes: &[u8; 32]) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("husky-mavlink-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("signing.key");
    std::fs::write(&p, bytes).unwrap();
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
    p
}

#[test]
fn signed_frames_pass_both_ways_and_unsigned_or_forged_ones_are_dropped() {
    let key = key_file("sign", &[0x3C; 32]);
    let key_s = key.to_str().unwrap().to_string();
    let mut rig = Rig::start(&["--key", &key_s], |m| m.signing_key_file = key_s.clone());
    rig.peer.pump(Duration::from_millis(500));
    let signed_q = [1.0, 0.0, 0.0, 0.0];
    let h = std::f64::consts::FRAC_1_SQRT_2;
    rig.peer.say(&attitude_line("attitude", signed_q));
    rig.peer.pump(Duration::from_millis(200));
    for bad in ["unsigned_attitude", "forged_attitude"] {
        rig.peer.say(&attitude_line(bad, [h, h, 0.0, 0.0]));
    }
    rig.peer.pump(Duration::from_millis(300));
    let s = rig.status();
    let (seen, stats, _, _, bodies) = rig.stop();
    // Ours -> pymavlink: every frame signed and verified (pymavlink rejects unsigned/bad ones).
    let hb = frames(&seen, "HEARTBEAT");
    assert!(
        !hb.is_empty() && hb.iter().all(|h| h["signed"] == true),
        "{hb:?}"
    );
    assert_eq!(stats["bad_data"], 0, "{stats}");
    assert_eq!(stats["badsig"], 0, "{stats}");
    // pymavlink -> ours: the signed attitude arrived, the unsigned and forged ones did not.
    assert!(
        bodies
            .iter()
            .any(|(_, b)| (b.orientation[0] - 1.0).abs() < 1e-9)
    );
    assert!(
        bodies
            .iter()
            .all(|(_, b)| (b.orientation[0] - 1.0).abs() < 1e-9),
        "a dropped frame got through"
    );
    assert_eq!(counter(&s, "rx_unsigned"), 1);
    assert_eq!(counter(&s, "rx_bad_signature"), 1);
    assert!(counter(&s, "rx_frames") > 0);
    let _ = std::fs::remove_file(&key);
}

#[test]
fn thrust_goes_to_zero_within_100_ms_and_disarm_follows_after_1_s() {
    let mut rig = Rig::start(&[], |_| {});
    rig.peer.pump(Duration::from_millis(300));
    let last = rig.feed([10.0; 4], true, Duration::from_millis(500));
    rig.peer.pump(Duration::from_millis(1800));
    let s = rig.status();
    let (seen, ..) = rig.stop();
    assert_failsafe_timing(&seen, last);
    assert_eq!(counter(&s, "failsafes"), 2, "zero thrust + disarm");
}

#[test]
fn lost_heartbeat_faults_the_bridge_and_stops_body_state() {
    let mut rig = Rig::start(&[], |_| {});
    rig.peer.say("stream 50");
    rig.peer.pump(Duration::from_millis(800));
    rig.peer.say("hb_rate 0");
    let stopped = monotonic_ns();
    rig.peer.pump(Duration::from_millis(2000));
    let s = rig.status();
    let (_, _, _, _, bodies) = rig.stop();
    assert!(
        bodies.iter().any(|(t, _)| *t < stopped),
        "BodyState while the heartbeat was there"
    );
    // The last heartbeat came at most 200 ms (5 Hz) before `stopped`; the timeout is 1000 ms.
    // Tolerance 300 ms for the peer's and the loop's scheduling.
    let late: Vec<u64> = bodies
        .iter()
        .map(|b| b.0)
        .filter(|t| *t > stopped + 1300 * MS)
        .collect();
    assert!(
        late.is_empty(),
        "{} BodyStates after the heartbeat was lost",
        late.len()
    );
    assert_eq!(s.health(), Some(Health::Fault));
    assert!(
        s.detail().contains("no autopilot heartbeat"),
        "{}",
        s.detail()
    );
    assert_eq!(counter(&s, "failsafes"), 1, "one link loss");
}

#[test]
fn wrong_system_mavlink1_garbage_and_truncated_frames_are_dropped_and_counted() {
    let mut rig = Rig::start(&[], |_| {});
    rig.peer.pump(Duration::from_millis(300));
    let tilted = [0.0, 1.0, 0.0, 0.0];
    for _ in 0..3 {
        rig.peer
            .say(&attitude_line("wrong_system_attitude", tilted));
        rig.peer.say("mavlink1_heartbeat");
        rig.peer.say("garbage 100");
        rig.peer.say(&attitude_line("truncated_attitude", tilted));
    }
    rig.peer.pump(Duration::from_millis(300));
    rig.peer
        .say(&attitude_line("attitude", [1.0, 0.0, 0.0, 0.0]));
    rig.peer.pump(Duration::from_millis(300));
    let s = rig.status();
    let (_, _, link, _, bodies) = rig.stop();
    // 3 from another system, 3 in MAVLink 1.
    assert_eq!(counter(&s, "rx_ignored"), 6);
    assert!(
        counter(&s, "rx_garbage_bytes") >= 200,
        "{}",
        counter(&s, "rx_garbage_bytes")
    );
    assert!(
        link.decode_counters().truncated >= 3,
        "{:?}",
        link.decode_counters()
    );
    // Only the good attitude became a BodyState; the link still works after all that.
    assert!(!bodies.is_empty());
    assert!(
        bodies
            .iter()
            .all(|(_, b)| b.orientation == [1.0, 0.0, 0.0, 0.0])
    );
}

#[test]
fn failsafe_parameters_are_set_on_pymavlink_and_arming_waits_for_their_echo() {
    for (autopilot, backend) in [
        ("px4", MavBackend::Px4),
        ("ardupilot", MavBackend::Ardupilot),
    ] {
        let mut rig = Rig::start(&["--autopilot", autopilot], |m| m.backend = backend);
        rig.peer.pump(Duration::from_millis(300));
        rig.feed([1.0; 4], true, Duration::from_millis(400));
        let s = rig.status();
        let (seen, stats, _, bridge, _) = rig.stop();
        // The peer decoded our PARAM_SETs (bytewise on PX4, C-cast on ArduPilot) into the values
        // of the shipped config: its own table says so.
        let want: Vec<(&str, f64)> = match backend {
            MavBackend::Px4 => vec![
                ("NAV_DLL_ACT", 6.0),
                ("COM_DL_LOSS_T", 5.0),
                ("COM_DLL_EXCEPT", 0.0),
                ("COM_FAIL_ACT_T", 0.0),
                ("COM_PREARM_MODE", 0.0),
            ],
            MavBackend::Ardupilot => vec![
                ("SYSID_MYGCS", 1.0),
                ("RC_OVERRIDE_TIME", 0.5),
                ("FS_THR_ENABLE", 1.0),
                ("SERVO_RC_FS_MSK", 15.0),
            ],
        };
        for (name, v) in &want {
            let got = stats["params"][name].as_f64();
            assert!(
                got.is_some_and(|g| (g - v).abs() < 1e-6),
                "{autopilot}: {name} = {got:?}, want {v}"
            );
        }
        assert_eq!(
            frames(&seen, "PARAM_SET").len(),
            want.len(),
            "{autopilot}: each once"
        );
        // The arm went out after the last PARAM_SET (the echo confirmed it), exactly once.
        let last_set = frames(&seen, "PARAM_SET")
            .iter()
            .map(|v| t_ns(v))
            .max()
            .unwrap();
        let arm = commands(&seen, ARM_DISARM);
        assert_eq!(arm.len(), 1, "{autopilot}");
        assert!(
            t_ns(arm[0]) > last_set,
            "{autopilot}: armed before the last parameter"
        );
        assert_eq!(bridge.autopilot_armed(), Some(true), "{autopilot}");
        assert_eq!(s.health(), Some(Health::Ok), "{autopilot}: {}", s.detail());
    }
}

#[test]
fn an_autopilot_that_does_not_confirm_its_failsafe_parameters_is_never_armed() {
    for (mode, detail) in [
        // Never answers: PX4 ignores a PARAM_SET for a name it does not have.
        (
            "ignore",
            "arm refused: autopilot did not confirm NAV_DLL_ACT=6 (no PARAM_VALUE to 2 requests)",
        ),
        // Answers with its own value: a refused PARAM_SET.
        (
            "readonly",
            "arm refused: autopilot has NAV_DLL_ACT = 0, needs 6",
        ),
    ] {
        let mut rig = Rig::start(&["--params", mode], |m| {
            m.ack_timeout_ms = 100.0;
            m.command_retries = 1;
        });
        rig.peer.pump(Duration::from_millis(300));
        rig.feed([10.0; 4], true, Duration::from_millis(600));
        let s = rig.status();
        let (seen, stats, _, bridge, _) = rig.stop();
        assert!(
            commands(&seen, ARM_DISARM).is_empty(),
            "{mode}: an arm was sent"
        );
        assert_eq!(stats["armed"], false);
        // Every setpoint was zero thrust.
        assert!(
            commands(&seen, DO_SET_ACTUATOR)
                .iter()
                .all(|c| f(c, "param1") == -1.0)
        );
        assert_eq!(s.health(), Some(Health::Fault), "{mode}");
        assert_eq!(s.detail(), detail, "{mode}");
        assert!(bridge.counters().arm_refused >= 1);
    }
}
