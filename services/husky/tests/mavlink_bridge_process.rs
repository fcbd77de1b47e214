//! `husky mavlink-bridge` as a process, against pymavlink (an independent MAVLink implementation).
//!
//! Each test starts the real binary with an iceoryx2 prefix of its own (`husky_mb<pid>_<n>_`)
//! and its link udpout to a fake Pixhawk (`drivers/mavlink-bridge/tests/peer/fake_pixhawk.py`,
//! udpin on an OS-chosen port of its own), then talks to the bridge the way the controller and
//! `husky status` do: ThrustCommands published on iceoryx2, BodyState and NodeStatus subscribed.
//! Python comes from `HUSKY_PYTHON`, else `.venv/bin/python` at the workspace root
//! (`scripts/setup-python-peers` creates it); without either the tests fail and say so.
//!
//! Timing: the peer stamps every frame with CLOCK_MONOTONIC, the clock of the test and of the
//! bridge, so failsafe delays are measured across the processes. Tolerances are generous and
//! stated where used (two shared cores, other builds running); no test asserts how long it runs.

#[path = "../../../drivers/mavlink-bridge/tests/peer/mod.rs"]
mod peer;

use std::io::Read;
use std::os::unix::fs::PermissionsExt;
use std::os::unix::net::UnixDatagram;
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

use husky_mavlink_bridge::monotonic_ns;
use ipc_types::{
    BodyState, Header, Message, NodeStatus, Pub, Source, Sub, ThrustCommand, body_valid,
};
use peer::*;

/// `husky_mb<pid>_<n>_`: no other test, here or in another process, shares it.
fn unique_prefix() -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "husky_mb{}_{}_",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

fn config(prefix: &str) -> husky_config::Config {
    let mut c = husky_config::Config::defaults();
    c.ipc.prefix = prefix.to_string();
    c
}

fn temp_dir_path(tag: &str) -> PathBuf {
    std::env::temp_dir().join(format!("husky-mb-{}-{tag}", std::process::id()))
}

fn temp_dir(tag: &str) -> PathBuf {
    let d = temp_dir_path(tag);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Releases the prefix's iceoryx2 resources and the test's files.
fn clean_up(prefix: &str) {
    let _ = husky_runtime::release_prefix(&config(prefix));
    let _ = std::fs::remove_dir_all(temp_dir_path(prefix));
}

/// The `husky mavlink-bridge` child, with a notify socket standing in for systemd.
struct BridgeProcess {
    child: Child,
    /// What the bridge sent to its notify socket, read by a thread as it arrives (the socket's
    /// queue is short: unread watchdog pings would crowd out STOPPING=1).
    notify: Receiver<String>,
    notify_path: PathBuf,
}

fn husky() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_husky"));
    cmd.env_remove("NOTIFY_SOCKET")
        .env_remove("WATCHDOG_USEC")
        .env_remove("WATCHDOG_PID")
        .env_remove("JOURNAL_STREAM")
        .env_remove("INVOCATION_ID")
        .env_remove("RUST_LOG");
    cmd
}

impl BridgeProcess {
    fn start(prefix: &str, url: &str) -> Self {
        let notify_path = temp_dir(prefix).join("notify.sock");
        let _ = std::fs::remove_file(&notify_path);
        let socket = UnixDatagram::bind(&notify_path).unwrap();
        let (tx, notify) = channel();
        std::thread::spawn(move || {
            let mut buf = [0u8; 256];
            while let Ok(n) = socket.recv(&mut buf) {
                if tx
                    .send(String::from_utf8_lossy(&buf[..n]).into_owned())
                    .is_err()
                {
                    break;
                }
            }
        });
        let child = husky()
            .args(["mavlink-bridge", "--prefix", prefix, "--url", url])
            .env("NOTIFY_SOCKET", &notify_path)
            // Pings every 100 ms while the loop ticks.
            .env("WATCHDOG_USEC", "200000")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start husky mavlink-bridge");
        Self {
            child,
            notify,
            notify_path,
        }
    }

    /// Waits for a notify message equal to `want` (skipping others); returns those skipped.
    fn wait_notify(&self, want: &str) -> Vec<String> {
        let mut skipped = vec![];
        loop {
            // A bound on a hang, not on speed.
            let m = self
                .notify
                .recv_timeout(Duration::from_secs(60))
                .unwrap_or_else(|e| panic!("no {want} from the bridge ({skipped:?}): {e}"));
            if m == want {
                return skipped;
            }
            skipped.push(m);
        }
    }

    fn signal(&self, sig: i32) {
        // SAFETY: a plain system call on our own child's pid.
        let r = unsafe { libc::kill(self.child.id() as libc::pid_t, sig) };
        assert_eq!(r, 0);
    }

    /// Waits for the exit (a bound on a hang of 60 s, then SIGKILL and a failure).
    fn wait(mut self) -> ExitStatus {
        let end = Instant::now() + Duration::from_secs(60);
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                let _ = std::fs::remove_file(&self.notify_path);
                return s;
            }
            if Instant::now() > end {
                let _ = self.child.kill();
                panic!("husky mavlink-bridge did not exit within 60 s of the signal");
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

/// The test's side of iceoryx2: the controller's publisher, the subscribers of `husky status`.
struct Ipc {
    thrust: Pub<ThrustCommand>,
    body: Sub<BodyState>,
    status: Sub<NodeStatus>,
    seq: u64,
    newest_status: Option<NodeStatus>,
    // Dropped last: the ports above belong to it.
    _node: iceoryx2::prelude::Node<ipc_types::Ipc>,
}

impl Ipc {
    fn open(prefix: &str) -> Self {
        let node = husky_runtime::create_node(&config(prefix), "test").unwrap();
        let thrust = ipc_types::publisher(&ipc_types::thrust_command(&node).unwrap()).unwrap();
        let body = ipc_types::subscriber(&ipc_types::body_state(&node).unwrap(), 1024).unwrap();
        let status = ipc_types::subscriber(
            &ipc_types::node_status(&node, "mavlink-bridge").unwrap(),
            1024,
        )
        .unwrap();
        Self {
            thrust,
            body,
            status,
            seq: 0,
            newest_status: None,
            _node: node,
        }
    }

    fn publish(&mut self, thrust: [f64; 4], armed: bool) -> u64 {
        let mut c = ThrustCommand::zeroed();
        let now = monotonic_ns();
        c.header = Header::new(Source::Software, 7, self.seq, now);
        self.seq += 1;
        c.thrust_n = thrust;
        c.armed = u32::from(armed);
        ipc_types::send(&self.thrust, &c).unwrap();
        now
    }

    /// Publishes the same command every 5 ms for `d` while collecting the peer's frames;
    /// returns the time of the last publish.
    fn feed(&mut self, peer: &mut Peer, thrust: [f64; 4], armed: bool, d: Duration) -> u64 {
        let end = monotonic_ns() + d.as_nanos() as u64;
        let mut last = monotonic_ns();
        while monotonic_ns() < end {
            last = self.publish(thrust, armed);
            peer.pump(Duration::from_millis(5));
        }
        last
    }

    fn bodies(&self) -> Vec<BodyState> {
        let mut v = vec![];
        while let Ok(Some(s)) = self.body.receive() {
            v.push(*s.payload());
        }
        v
    }

    fn status(&mut self) -> NodeStatus {
        while let Ok(Some(s)) = self.status.receive() {
            self.newest_status = Some(*s.payload());
        }
        self.newest_status.expect("a NodeStatus from the bridge")
    }

    fn counter(&mut self, name: &str) -> u64 {
        let s = self.status();
        s.counters
            .iter()
            .find(|c| c.name() == name)
            .map(|c| c.value)
            .unwrap_or_else(|| panic!("no counter {name} in {s:?}"))
    }
}

/// Peer, bridge process and the test's iceoryx2 ports, up and talking.
fn rig() -> (Peer, BridgeProcess, Ipc, String) {
    let prefix = unique_prefix();
    let peer = Peer::start(&[]);
    let ipc = Ipc::open(&prefix);
    let bridge = BridgeProcess::start(&prefix, &format!("udpout:127.0.0.1:{}", peer.port));
    bridge.wait_notify("READY=1");
    (peer, bridge, ipc, prefix)
}

fn stop_and_release(bridge: BridgeProcess, sig: i32, ipc: Ipc, prefix: &str) {
    bridge.signal(sig);
    let skipped = bridge.wait_notify("STOPPING=1");
    assert!(
        skipped.iter().any(|m| m == "WATCHDOG=1"),
        "no watchdog ping while running: {skipped:?}"
    );
    let status = bridge.wait();
    assert_eq!(
        status.code(),
        Some(0),
        "exit after signal {sig}: {status:?}"
    );
    drop(ipc);
    clean_up(prefix);
}

/// (thrust N, normalised command) hand-computed from the shipped table
/// `[0, 2, 5, 10, 15, 19.61] N -> [0, 0.2, 0.35, 0.55, 0.77, 1.0]`.
const TABLE: [(f64, f64); 5] = [
    (1.0, 0.1),
    (3.5, 0.275),
    (7.5, 0.45),
    (12.0, 0.638),
    (25.0, 1.0),
];

#[test]
fn bridge_process_carries_thrust_out_attitude_back_counts_drops_and_exits_0_on_sigterm() {
    let (mut peer, bridge, mut ipc, prefix) = rig();
    peer.pump(Duration::from_millis(300));

    // ThrustCommands over iceoryx2 -> DO_SET_ACTUATOR on the wire, through the calibration.
    let mut steps = vec![];
    for k in 0..TABLE.len() {
        let pick = |i: usize| TABLE[(k + i) % TABLE.len()];
        let thrust = [pick(0).0, pick(1).0, pick(2).0, pick(3).0];
        let expect = [pick(0).1, pick(1).1, pick(2).1, pick(3).1];
        let from = monotonic_ns();
        let to = ipc.feed(&mut peer, thrust, true, Duration::from_millis(200));
        // Frames from 50 ms into the step on carry it (one thrust period + scheduling slack).
        steps.push((expect, from + 50 * MS, to));
    }

    // A NaN thrust is dropped and counted; the valid commands around it keep flowing.
    let mut bad = ThrustCommand::zeroed();
    bad.header = Header::new(Source::Software, 7, 9999, monotonic_ns());
    bad.thrust_n = [f64::NAN, 1.0, 1.0, 1.0];
    bad.armed = 1;
    ipc_types::send(&ipc.thrust, &bad).unwrap();

    // The peer's attitude and IMU -> BodyState (source Hardware) on iceoryx2.
    let h = std::f64::consts::FRAC_1_SQRT_2;
    // PX4 FRD -> NED, 90 deg of yaw: ours is (w, x, -y, -z).
    peer.say(&format!("attitude {h} 0 0 {h} 0.1 0.2 0.3"));
    peer.say("imu 0.5 0.25 -9.81");
    // Garbage on the link: counted in NodeStatus, the link goes on.
    for _ in 0..3 {
        peer.say("garbage 100");
    }
    ipc.feed(&mut peer, [1.0; 4], true, Duration::from_millis(400));

    let bodies = ipc.bodies();
    let last = bodies.last().expect("a BodyState from the bridge");
    assert_eq!(last.header.source(), Some(Source::Hardware));
    assert_ne!(last.header.epoch, 0);
    assert_eq!(last.valid, body_valid::IMU);
    assert!(last.validate().is_ok());
    for (a, e) in last.orientation.iter().zip([h, 0.0, 0.0, -h]) {
        assert!((a - e).abs() < 1e-6, "{:?}", last.orientation);
    }
    for (a, e) in last.angular_velocity.iter().zip([0.1, -0.2, -0.3]) {
        assert!((a - e).abs() < 1e-6, "{:?}", last.angular_velocity);
    }
    for (a, e) in last.specific_force.iter().zip([0.5, -0.25, 9.81]) {
        assert!((a - e).abs() < 1e-5, "{:?}", last.specific_force);
    }

    let garbage = ipc.counter("rx_garbage_bytes");
    assert!(garbage >= 200, "rx_garbage_bytes = {garbage}");
    assert_eq!(ipc.counter("thrust_invalid"), 1);
    assert!(ipc.counter("rx_frames") > 0);
    let s = ipc.status();
    assert_eq!(s.node(), "mavlink-bridge");
    assert_eq!(s.header.source(), Some(Source::Hardware));

    stop_and_release(bridge, libc::SIGTERM, ipc, &prefix);
    let (seen, _) = peer.finish();
    let act = commands(&seen, DO_SET_ACTUATOR);
    for (expect, from, to) in steps {
        let window: Vec<_> = act
            .iter()
            .filter(|c| (from..to).contains(&t_ns(c)))
            .collect();
        assert!(
            window.len() >= 5,
            "only {} setpoints in a 150 ms window",
            window.len()
        );
        for c in window {
            for (edf, param) in ["param1", "param2", "param3", "param4"].iter().enumerate() {
                let want = 2.0 * expect[edf] - 1.0;
                assert!(
                    (f(c, param) - want).abs() < 1e-6,
                    "EDF {edf}: {param} = {} want {want}",
                    f(c, param)
                );
            }
        }
    }
    let arm: Vec<f64> = commands(&seen, ARM_DISARM)
        .iter()
        .map(|c| f(c, "param1"))
        .collect();
    // Armed by the first command; disarmed on the way out (SIGTERM), with a zero setpoint.
    assert_eq!(arm, [1.0, 0.0], "arm, then the disarm of the clean stop");
    let last_act = act.last().expect("setpoints");
    assert_eq!(
        f(last_act, "param1"),
        -1.0,
        "the last setpoint is zero thrust"
    );
}

#[test]
fn bridge_process_zeroes_thrust_within_100_ms_and_disarms_after_1_s_when_commands_stop() {
    let (mut peer, bridge, mut ipc, prefix) = rig();
    peer.pump(Duration::from_millis(300));
    let last = ipc.feed(&mut peer, [10.0; 4], true, Duration::from_millis(500));
    peer.pump(Duration::from_millis(1800));
    let failsafes = ipc.counter("failsafes");
    stop_and_release(bridge, libc::SIGINT, ipc, &prefix);
    let (seen, _) = peer.finish();
    let act = commands(&seen, DO_SET_ACTUATOR);
    assert!(
        act.iter()
            .any(|c| t_ns(c) < last && (f(c, "param1") - 0.1).abs() < 1e-6),
        "10 N (command 0.55 -> 0.1) went out while commands flowed"
    );
    // Measured from the publish: the bridge takes the command up to one 10 ms loop period later,
    // inside the tolerance of `assert_failsafe_timing`.
    assert_failsafe_timing(&seen, last);
    assert_eq!(failsafes, 2, "zero thrust + disarm in NodeStatus");
}

/// Runs `husky mavlink-bridge` to completion (bounded at 60 s) with `args`; (exit code, stderr).
fn run_to_exit(args: &[&str]) -> (Option<i32>, String) {
    let mut child = husky()
        .arg("mavlink-bridge")
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let end = Instant::now() + Duration::from_secs(60);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > end {
            let _ = child.kill();
            panic!("husky mavlink-bridge {args:?} did not exit");
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    let mut err = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    (status.code(), err)
}

/// The last line of stderr (the one `main` prints; log lines may come before it).
fn last_line(s: &str) -> &str {
    s.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("")
}

#[test]
fn bridge_process_refuses_a_world_readable_signing_key_file() {
    let prefix = unique_prefix();
    let dir = temp_dir(&prefix);
    let key = dir.join("signing.key");
    std::fs::write(&key, [0x3Cu8; 32]).unwrap();
    std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o644)).unwrap();
    let cfg = dir.join("husky.toml");
    std::fs::write(
        &cfg,
        format!(
            "[mavlink]\nsigning_key_file = {:?}\n",
            key.display().to_string()
        ),
    )
    .unwrap();
    let (code, err) = run_to_exit(&[
        "--config",
        cfg.to_str().unwrap(),
        "--prefix",
        &prefix,
        "--url",
        "udpout:127.0.0.1:9",
    ]);
    let line = last_line(&err);
    assert_ne!(code, Some(0), "{err}");
    assert!(code.is_some(), "killed by a signal: {err}");
    assert!(
        line.starts_with("husky mavlink-bridge: ")
            && line.contains(key.to_str().unwrap())
            && line.contains("0644")
            && line.contains("chmod 600"),
        "{line}"
    );
    // With the mode fixed the same configuration starts (and stops on SIGTERM).
    std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o600)).unwrap();
    let bridge = BridgeProcess::start(&prefix, "udpout:127.0.0.1:9");
    drop(bridge.wait_notify("READY=1"));
    bridge.signal(libc::SIGTERM);
    assert_eq!(bridge.wait().code(), Some(0));
    clean_up(&prefix);
}

#[test]
fn bridge_process_refuses_to_start_while_a_simulated_plant_publishes_body_state() {
    let prefix = unique_prefix();
    let node = husky_runtime::create_node(&config(&prefix), "plant-sim").unwrap();
    let plant = ipc_types::publisher(&ipc_types::body_state(&node).unwrap()).unwrap();
    let (code, err) = run_to_exit(&["--prefix", &prefix, "--url", "udpout:127.0.0.1:9"]);
    let line = last_line(&err);
    assert_ne!(code, Some(0), "{err}");
    assert!(code.is_some(), "killed by a signal: {err}");
    assert!(
        line.contains("husky/plant/body_state already has a publisher")
            && line.contains("simulated plant"),
        "{line}"
    );
    drop(plant);
    drop(node);
    clean_up(&prefix);
}

#[test]
fn bridge_process_refuses_a_bad_url_naming_it() {
    let prefix = unique_prefix();
    let (code, err) = run_to_exit(&["--prefix", &prefix, "--url", "tcpout:127.0.0.1:5760"]);
    let line = last_line(&err);
    assert_ne!(code, Some(0), "{err}");
    assert!(code.is_some(), "killed by a signal: {err}");
    assert!(
        line.starts_with("husky mavlink-bridge: ") && line.contains("tcpout:127.0.0.1:5760"),
        "{line}"
    );
    clean_up(&prefix);
}
