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

#[path = "../../drivers/mavlink-bridge/tests/peer/mod.rs"]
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
    BodyState, Header, Health, Message, NodeStatus, Pub, SafetyAction, SafetyCommand, Source, Sub,
    ThrustCommand, body_valid,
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
        Self::start_with(prefix, url, &[])
    }

    /// With extra arguments (`--config FILE`).
    fn start_with(prefix: &str, url: &str, extra: &[&str]) -> Self {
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
            .args(extra)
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
    safety: Pub<SafetyCommand>,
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
        let safety = ipc_types::publisher(&ipc_types::safety_command(&node).unwrap()).unwrap();
        let body = ipc_types::subscriber(&ipc_types::body_state(&node).unwrap(), 1024).unwrap();
        let status = ipc_types::subscriber(
            &ipc_types::node_status(&node, "mavlink-bridge").unwrap(),
            1024,
        )
        .unwrap();
        Self {
            thrust,
            safety,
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

    /// Publishes `cmd` on husky/cmd/safety; returns when (CLOCK_MONOTONIC ns).
    fn safety(&self, mut cmd: SafetyCommand) -> u64 {
        let now = monotonic_ns();
        if cmd.header.stamp_ns == 0 {
            cmd.header = Header::new(Source::Software, 7, 1, now);
        }
        ipc_types::send(&self.safety, &cmd).unwrap();
        now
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
    rig_with(&[], "")
}

/// [`rig`] with peer arguments and a `[mavlink]` config overlay (empty: the shipped config).
fn rig_with(peer_args: &[&str], mavlink_toml: &str) -> (Peer, BridgeProcess, Ipc, String) {
    let prefix = unique_prefix();
    let peer = Peer::start(peer_args);
    let ipc = Ipc::open(&prefix);
    let url = format!("udpout:127.0.0.1:{}", peer.port);
    let bridge = if mavlink_toml.is_empty() {
        BridgeProcess::start(&prefix, &url)
    } else {
        let cfg = temp_dir(&prefix).join("husky.toml");
        std::fs::write(&cfg, format!("[mavlink]\n{mavlink_toml}\n")).unwrap();
        BridgeProcess::start_with(&prefix, &url, &["--config", cfg.to_str().unwrap()])
    };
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

/// The fake autopilot's fan reports (`{"event": "fans", "zero": ..}`).
fn fan_reports(seen: &[serde_json::Value]) -> Vec<&serde_json::Value> {
    seen.iter().filter(|v| v["event"] == "fans").collect()
}

/// SIGKILL of the bridge while armed and thrusting: nothing of the bridge runs any more, so only
/// the autopilot can stop the fans, with the parameters the bridge set at start. Returns the
/// time from the kill to the autopilot's fans at zero.
fn sigkill_while_thrusting(peer_args: &[&str], mavlink_toml: &str, wait: Duration) -> Duration {
    let (mut peer, mut bridge, mut ipc, prefix) = rig_with(peer_args, mavlink_toml);
    peer.pump(Duration::from_millis(300));
    ipc.feed(&mut peer, [10.0; 4], true, Duration::from_millis(800));
    let spinning = fan_reports(&peer.seen)
        .last()
        .is_some_and(|f| f["zero"] == false);
    assert!(
        spinning,
        "the fake autopilot's fans never spun: {:?}",
        fan_reports(&peer.seen)
    );
    let killed = monotonic_ns();
    bridge.signal(libc::SIGKILL);
    let _ = bridge.child.wait();
    // The controller goes on publishing: only the bridge is dead.
    ipc.feed(&mut peer, [10.0; 4], true, wait);
    let (seen, _) = peer.finish();
    drop(ipc);
    clean_up(&prefix);
    let zero = fan_reports(&seen)
        .into_iter()
        .find(|f| t_ns(f) > killed && f["zero"] == true)
        .unwrap_or_else(|| {
            panic!(
                "fans still spinning {} ms after the SIGKILL",
                wait.as_millis()
            )
        });
    assert!(
        seen.iter().any(|v| v["event"] == "failsafe"),
        "no failsafe reported by the autopilot"
    );
    Duration::from_nanos(t_ns(zero) - killed)
}

#[test]
fn px4_stops_the_fans_within_5_s_of_a_sigkilled_bridge() {
    // COM_DL_LOSS_T = 5 s after the last GCS heartbeat (1 Hz), COM_FAIL_ACT_T = 0: the autopilot
    // disarms between 4 s (the last heartbeat came up to 1 s before the kill) and 5 s after it;
    // 300 ms tolerance for the scheduling of three processes on two shared cores.
    let dt = sigkill_while_thrusting(&[], "", Duration::from_millis(6500));
    eprintln!("px4: fans at zero {} ms after SIGKILL", dt.as_millis());
    assert!(
        (Duration::from_millis(3900)..=Duration::from_millis(5300)).contains(&dt),
        "{dt:?}"
    );
}

#[test]
fn ardupilot_stops_the_fans_within_1_s_of_a_sigkilled_bridge() {
    // RC overrides at 100 Hz stop with the bridge; the RC failsafe starts 1 s after the last one
    // and puts the SERVO_RC_FS_MSK outputs at trim (fans off); 300 ms tolerance as above.
    let dt = sigkill_while_thrusting(
        &["--autopilot", "ardupilot"],
        "backend = \"ardupilot\"",
        Duration::from_millis(2500),
    );
    eprintln!(
        "ardupilot: fans at zero {} ms after SIGKILL",
        dt.as_millis()
    );
    assert!(
        (Duration::from_millis(900)..=Duration::from_millis(1300)).contains(&dt),
        "{dt:?}"
    );
}

#[test]
fn bridge_process_refuses_to_arm_when_the_autopilot_does_not_confirm_its_failsafe() {
    let (mut peer, bridge, mut ipc, prefix) = rig_with(&["--params", "readonly"], "");
    peer.pump(Duration::from_millis(300));
    ipc.feed(&mut peer, [10.0; 4], true, Duration::from_millis(1500));
    let s = ipc.status();
    stop_and_release(bridge, libc::SIGTERM, ipc, &prefix);
    let (seen, _) = peer.finish();
    assert_eq!(s.health(), Some(Health::Fault));
    assert_eq!(
        s.detail(),
        "arm refused: autopilot has NAV_DLL_ACT = 0, needs 6"
    );
    assert!(
        commands(&seen, ARM_DISARM)
            .iter()
            .all(|c| f(c, "param1") == 0.0),
        "an arm went out"
    );
    assert!(fan_reports(&seen).iter().all(|f| f["zero"] == true));
}

/// Waits (collecting) until `pred` holds for a frame received after `after`; returns it.
fn wait_for(
    peer: &mut Peer,
    after: u64,
    d: Duration,
    pred: impl Fn(&serde_json::Value) -> bool,
) -> Option<serde_json::Value> {
    let end = Instant::now() + d;
    loop {
        if let Some(v) = peer.seen.iter().find(|v| t_ns(v) > after && pred(v)) {
            return Some((*v).clone());
        }
        if Instant::now() > end {
            return None;
        }
        peer.pump(Duration::from_millis(2));
    }
}

fn is_zero_setpoint(v: &serde_json::Value) -> bool {
    v["type"] == "COMMAND_LONG"
        && v["fields"]["command"] == DO_SET_ACTUATOR
        && f(v, "param1") == -1.0
}

fn is_arm(v: &serde_json::Value, p1: f64) -> bool {
    v["type"] == "COMMAND_LONG" && v["fields"]["command"] == ARM_DISARM && f(v, "param1") == p1
}

#[test]
fn estop_zeroes_the_fans_then_disarms_ignores_thrust_and_needs_an_armed_command_after_clear() {
    let (mut peer, bridge, mut ipc, prefix) = rig();
    peer.pump(Duration::from_millis(300));
    let mut latencies = vec![];
    for _ in 0..10 {
        ipc.feed(&mut peer, [10.0; 4], true, Duration::from_millis(300));
        let armed = peer
            .seen
            .iter()
            .rev()
            .find(|v| is_arm(v, 1.0) || is_arm(v, 0.0));
        assert!(
            armed.is_some_and(|v| is_arm(v, 1.0)),
            "not armed before the e-stop"
        );
        let sent = ipc.safety(SafetyCommand::new(SafetyAction::EStop, "test"));
        // The controller goes on asking for thrust: ignored while latched.
        let zero = wait_for(&mut peer, sent, Duration::from_secs(5), is_zero_setpoint)
            .expect("a zero setpoint after the e-stop");
        latencies.push(t_ns(&zero) - sent);
        ipc.feed(&mut peer, [10.0; 4], true, Duration::from_millis(200));
        let disarm = peer.seen.iter().find(|v| t_ns(v) > sent && is_arm(v, 0.0));
        assert!(disarm.is_some(), "no disarm after the e-stop");
        let after_zero = t_ns(&zero);
        let thrust_after = peer
            .seen
            .iter()
            .filter(|v| t_ns(v) > after_zero)
            .filter(|v| v["fields"]["command"] == DO_SET_ACTUATOR && !is_zero_setpoint(v))
            .count();
        assert_eq!(thrust_after, 0, "thrust while the e-stop was latched");
        assert!(
            !peer.seen.iter().any(|v| t_ns(v) > sent && is_arm(v, 1.0)),
            "armed while latched"
        );
        // NodeStatus comes at ipc.status_rate_hz: wait for one from after the e-stop.
        let end = Instant::now() + Duration::from_secs(5);
        while !ipc.status().detail().starts_with("e-stop latched") {
            assert!(Instant::now() < end, "detail {:?}", ipc.status().detail());
            ipc.feed(&mut peer, [10.0; 4], true, Duration::from_millis(50));
        }
        // Clear: still disarmed, nothing spins, until the controller's next armed command.
        let cleared = ipc.safety(SafetyCommand::new(SafetyAction::Clear, "test"));
        peer.pump(Duration::from_millis(300));
        assert!(
            !peer
                .seen
                .iter()
                .any(|v| t_ns(v) > cleared && is_arm(v, 1.0)),
            "armed by a clear"
        );
        assert!(
            peer.seen
                .iter()
                .filter(|v| t_ns(v) > cleared && v["fields"]["command"] == DO_SET_ACTUATOR)
                .all(is_zero_setpoint)
        );
        let again = ipc.publish([10.0; 4], true);
        assert!(
            wait_for(&mut peer, again, Duration::from_secs(5), |v| is_arm(v, 1.0)).is_some(),
            "the armed command after the clear did not arm"
        );
    }
    stop_and_release(bridge, libc::SIGTERM, ipc, &prefix);
    peer.finish();
    latencies.sort_unstable();
    let p50 = latencies[latencies.len() / 2];
    let max = *latencies.last().unwrap();
    eprintln!(
        "e-stop publish -> zero setpoint datagram at the peer, {} tries: p50 {:.2} ms, max {:.2} ms",
        latencies.len(),
        p50 as f64 / 1e6,
        max as f64 / 1e6
    );
    // One 10 ms loop period (the bridge reads the safety channel once per iteration) plus the
    // scheduling of three processes on two shared cores: a bound on a hang, not a benchmark.
    assert!(max < 100 * MS, "max {} ms", max / MS);
}

#[test]
fn malformed_safety_messages_are_estops_to_the_bridge() {
    let (mut peer, bridge, mut ipc, prefix) = rig();
    peer.pump(Duration::from_millis(300));
    let mut unknown = SafetyCommand::new(SafetyAction::Clear, "test");
    unknown.action = 77;
    let mut bad_source = SafetyCommand::new(SafetyAction::Clear, "test");
    bad_source.header = Header::new(Source::Software, 7, 1, monotonic_ns());
    bad_source.header.source = 99;
    let mut zeroed = SafetyCommand::zeroed();
    zeroed.header.stamp_ns = 1; // not re-stamped by `safety`: an all-zero message otherwise
    zeroed.header.source = 0;
    for (what, cmd) in [
        ("unknown action", unknown),
        ("bad source", bad_source),
        ("zeroed", zeroed),
    ] {
        ipc.feed(&mut peer, [10.0; 4], true, Duration::from_millis(300));
        assert!(
            peer.seen
                .iter()
                .rev()
                .find(|v| is_arm(v, 1.0) || is_arm(v, 0.0))
                .is_some_and(|v| is_arm(v, 1.0)),
            "{what}: not armed before"
        );
        let sent = ipc.safety(cmd);
        assert!(
            wait_for(&mut peer, sent, Duration::from_secs(5), is_zero_setpoint).is_some(),
            "{what}: no zero setpoint"
        );
        assert!(
            wait_for(&mut peer, sent, Duration::from_secs(5), |v| is_arm(v, 0.0)).is_some(),
            "{what}: no disarm"
        );
        ipc.safety(SafetyCommand::new(SafetyAction::Clear, "test"));
        peer.pump(Duration::from_millis(100));
    }
    stop_and_release(bridge, libc::SIGTERM, ipc, &prefix);
    peer.finish();
}

#[test]
fn bridge_process_on_sigterm_sends_zero_then_retransmits_the_disarm_until_its_ack() {
    let (mut peer, bridge, mut ipc, prefix) = rig();
    peer.pump(Duration::from_millis(300));
    ipc.feed(&mut peer, [10.0; 4], true, Duration::from_millis(400));
    // The autopilot stops answering: the disarm of the stop must be retransmitted, then given up.
    peer.say("acks 0");
    peer.pump(Duration::from_millis(50));
    let term = monotonic_ns();
    stop_and_release(bridge, libc::SIGTERM, ipc, &prefix);
    let (seen, _) = peer.finish();
    let after: Vec<&serde_json::Value> = seen.iter().filter(|v| t_ns(v) > term).collect();
    let first_zero = after
        .iter()
        .position(|v| is_zero_setpoint(v))
        .expect("a zero setpoint");
    let disarms: Vec<usize> = (0..after.len())
        .filter(|i| is_arm(after[*i], 0.0))
        .collect();
    // Shipped config: ack_timeout_ms 500, command_retries 3: one disarm and three retransmissions.
    assert_eq!(disarms.len(), 4, "disarms after SIGTERM");
    assert!(first_zero <= disarms[0], "zero thrust after the disarm");
    let confirmations: Vec<u64> = disarms
        .iter()
        .map(|i| after[*i]["fields"]["confirmation"].as_u64().unwrap())
        .collect();
    assert_eq!(confirmations, [0, 1, 2, 3]);
    assert!(
        after[first_zero..]
            .iter()
            .filter(|v| v["fields"]["command"] == DO_SET_ACTUATOR)
            .all(|v| is_zero_setpoint(v)),
        "thrust after the zero setpoint of the stop"
    );
}
