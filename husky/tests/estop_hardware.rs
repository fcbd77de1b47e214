//! The e-stop on the hardware path, end to end (issue 14): the built `husky` binary as the
//! controller, `husky can-driver` on `husky can-sim` (twelve simulated ELMO drives resting at a
//! standing leg's angles, python-can's `udp_multicast` buses) and `husky mavlink-bridge` on the
//! fake Pixhawk (pymavlink, `drivers/mavlink-bridge/tests/peer/fake_pixhawk.py`, px4 with the
//! failsafe parameters the bridge sets), with `husky estop` as the operator.
//!
//! From the start (Idle, or Hold), Standing and Hold, the e-stop is confirmed by the controller, the CAN driver and
//! the bridge; every drive leaves Operation Enabled (quick stop, then disable) and the fake
//! autopilot's fans are at zero and disarmed. Across a swap: the drivers stop, the e-stop is
//! sent while no driver runs, the drivers start again under it, and they never enable a drive
//! or arm the fans (the controller's EStop command carries the latch to them). Only the clear,
//! then a Stand, brings it back. Walking is not on this path yet (no physics behind the
//! simulated drives): the e-stop from Walking is tested on the simulated plant (tests/estop.rs).
//!
//! One iceoryx2 prefix (`husky_th<pid>_<n>_`) and four UDP ports per test; nothing left behind.

#[path = "../../drivers/mavlink-bridge/tests/peer/mod.rs"]
mod peer;

mod common;

use std::path::PathBuf;
use std::process::{Command, Output, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use common::{Proc, counter, text};
use ipc_types::{
    ControllerMode, ControllerTelemetry, JointState, NodeStatus, Source, Sub, drive_status,
};
use peer::Peer;

const EXE: &str = env!("CARGO_BIN_EXE_husky");
/// Generous: only to stop a hung test (five processes on two shared cores), never a bound on
/// speed.
const PATIENCE: Duration = Duration::from_secs(60);

struct Setup {
    prefix: String,
    dir: PathBuf,
    config: PathBuf,
}

impl Setup {
    fn new(peer_port: u16) -> Self {
        static N: AtomicU32 = AtomicU32::new(0);
        let n = N.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        assert!(n < 4, "more tests than ports in this binary");
        let prefix = format!("husky_th{pid}_{n}_");
        let dir = std::env::temp_dir().join(format!("husky_th{pid}_{n}"));
        std::fs::create_dir_all(&dir).expect("temp dir");
        // 16 ports per binary (4 per test): 30000..36400, clear of can_safety.rs' 10000..19600,
        // the CAN process tests' 20000.. and the ephemeral range (the peer's port).
        let base = 30000 + (pid % 400) * 16 + n * 4;
        // The drives' own heartbeat at 500 ms, as in can_safety.rs: this shared machine stalls
        // processes for 200 ms at times; the master's heartbeat and the drives' consumer keep
        // their shipped values. The controller's staleness limits at 100/200 ms: without
        // SCHED_FIFO, beside the rest of the suite on two cores, its loop misses 5 ms often,
        // and each is a stall (Hold); this file tests the e-stop, not the stall detection
        // (tests/processes.rs does).
        let toml = format!(
            "[ipc]\nprefix = \"{prefix}\"\n\
             [realtime]\nlock_memory = false\ncan = {{ priority = 0, cpus = [] }}\n\
             [controller.safety]\nstale_after_ms = 100.0\nbody_stale_after_ms = 200.0\n\
             [mavlink]\nurl = \"udpout:127.0.0.1:{peer_port}\"\n\
             [can]\nheartbeat_period_ms = 500\n{}",
            common::udp_can_buses(base)
        );
        let config = dir.join("husky.toml");
        std::fs::write(&config, toml).expect("write config");
        Self {
            prefix,
            dir,
            config,
        }
    }

    fn husky(&self, args: &[&str]) -> Command {
        let mut c = Command::new(EXE);
        c.args(args)
            .args(["--config", self.config.to_str().expect("utf-8")])
            .env_remove("NOTIFY_SOCKET")
            .env_remove("WATCHDOG_USEC")
            .env_remove("JOURNAL_STREAM")
            .env_remove("INVOCATION_ID")
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null());
        c
    }

    fn start(&self, args: &[&str]) -> Proc {
        let mut all = args.to_vec();
        if args[0] != "can-sim" {
            all.extend(["--prefix", &self.prefix]);
        }
        Proc(
            self.husky(&all)
                .stdout(Stdio::null())
                .stderr(Stdio::inherit())
                .spawn()
                .expect("spawn husky"),
        )
    }

    /// An operator command (`husky estop`, `husky cmd`) to its end.
    fn run(&self, args: &[&str]) -> Output {
        let mut all = args.to_vec();
        all.extend(["--prefix", &self.prefix]);
        self.husky(&all).output().expect("run husky")
    }
}

impl Drop for Setup {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn all_drives(s: &JointState, flag: u32) -> bool {
    s.status.iter().all(|st| st & flag != 0)
}

fn no_drive(s: &JointState, flag: u32) -> bool {
    s.status.iter().all(|st| st & flag == 0)
}

/// The test's iceoryx2 side: the controller's telemetry, the CAN driver's JointState, the
/// drivers' NodeStatus.
struct Probe {
    tel: Sub<ControllerTelemetry>,
    joints: Sub<JointState>,
    can_status: Sub<NodeStatus>,
    bridge_status: Sub<NodeStatus>,
    _node: iceoryx2::node::Node<ipc_types::Ipc>,
}

impl Probe {
    fn new(prefix: &str) -> Self {
        let mut c = husky_config::Config::defaults();
        c.ipc.prefix = prefix.into();
        let node = husky_runtime::create_node(&c, "probe").expect("node");
        let big = ipc_types::SUBSCRIBER_MAX_BUFFER;
        let status = |name| {
            ipc_types::subscriber(&ipc_types::node_status(&node, name).unwrap(), 16).unwrap()
        };
        Self {
            tel: ipc_types::subscriber(&ipc_types::controller_telemetry(&node).unwrap(), big)
                .unwrap(),
            joints: ipc_types::subscriber(&ipc_types::joint_state(&node).unwrap(), big).unwrap(),
            can_status: status("can-driver"),
            bridge_status: status("mavlink-bridge"),
            _node: node,
        }
    }

    fn telemetry_until(
        &self,
        what: &str,
        mut pred: impl FnMut(&ControllerTelemetry) -> bool,
    ) -> ControllerTelemetry {
        let until = Instant::now() + PATIENCE;
        let mut newest = None;
        // (tick, mode, hold reason) at every change, for the message.
        let mut changes: Vec<(u64, Option<ControllerMode>, u32)> = Vec::new();
        while Instant::now() < until {
            while let Ok(Some(s)) = self.tel.receive() {
                let t = *s.payload();
                if changes
                    .last()
                    .is_none_or(|c| (c.1, c.2) != (t.mode(), t.hold_reason))
                {
                    changes.push((t.tick, t.mode(), t.hold_reason));
                }
                newest = Some(t);
                if pred(&t) {
                    return t;
                }
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        panic!(
            "no {what}; (tick, mode, hold reason) changes {changes:?}; newest telemetry {newest:?}"
        );
    }

    /// JointStates (from the CAN driver) until one satisfies `pred`; `each` sees every one.
    fn joints_until(
        &self,
        what: &str,
        mut each: impl FnMut(&JointState),
        mut pred: impl FnMut(&JointState) -> bool,
    ) -> JointState {
        let until = Instant::now() + PATIENCE;
        let mut newest = None;
        while Instant::now() < until {
            while let Ok(Some(s)) = self.joints.receive() {
                let j = *s.payload();
                assert_eq!(j.header.source(), Some(Source::Hardware), "{what}");
                each(&j);
                if pred(&j) {
                    return j;
                }
                newest = Some(j);
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        panic!("no JointState where {what}; newest {newest:?}");
    }

    /// Both drivers' NodeStatus `estop` counter at `want` (0 or 1), from a status published
    /// after `after_ns`.
    fn drivers_estop(&self, want: u64, after_ns: u64, what: &str) {
        for (name, sub) in [
            ("can-driver", &self.can_status),
            ("mavlink-bridge", &self.bridge_status),
        ] {
            let until = Instant::now() + PATIENCE;
            'wait: loop {
                while let Ok(Some(s)) = sub.receive() {
                    let st = s.payload();
                    if st.header.stamp_ns > after_ns && counter(st, "estop") == Some(want) {
                        break 'wait;
                    }
                }
                assert!(
                    Instant::now() < until,
                    "{what}: {name} never reported estop = {want}"
                );
                std::thread::sleep(Duration::from_millis(5));
            }
        }
    }
}

/// The fake autopilot's newest fan report: (zero, armed).
fn fans(peer: &mut Peer) -> Option<(bool, bool)> {
    peer.pump(Duration::from_millis(20));
    peer.seen
        .iter()
        .rev()
        .find(|v| v["event"] == "fans")
        .map(|v| (v["zero"] == true, v["armed"] == true))
}

fn wait_fans(peer: &mut Peer, want: (bool, bool), what: &str) {
    let until = Instant::now() + PATIENCE;
    while fans(peer) != Some(want) {
        if Instant::now() > until {
            let history: Vec<String> = peer
                .seen
                .iter()
                .filter(|v| v["event"] == "fans" || v["fields"]["command"] == peer::ARM_DISARM)
                .map(|v| v.to_string())
                .collect();
            panic!(
                "{what}: fans {:?}, want (zero, armed) = {want:?}; fans and arming so far:\n{}",
                fans(peer),
                history.join("\n")
            );
        }
    }
}

/// `husky estop`: confirmed by the controller and both drivers; every drive leaves Operation
/// Enabled, the fans are at zero and disarmed, and a Stand while latched moves nothing. Then
/// `husky estop --clear`: the drives are enabled again and hold, the controller is in Hold,
/// passive. Returns the command-to-EStop time the CLI printed, ms.
fn estop_and_clear(s: &Setup, probe: &Probe, peer: &mut Peer, state: &str) -> f64 {
    let o = s.run(&["estop"]);
    assert!(o.status.success(), "{state}: {}", text(&o));
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    for who in ["controller (EStop", "can-driver", "mavlink-bridge"] {
        assert!(out.contains(who), "{state}: {who} did not confirm: {out}");
    }
    let ms: f64 = out
        .split("(EStop ")
        .nth(1)
        .and_then(|r| r.split(" ms").next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("{state}: no time in {out}"));
    let now = husky_runtime::monotonic_ns();
    probe.joints_until(
        &format!("{state}: no drive enabled"),
        |_| {},
        |j| j.header.stamp_ns > now && no_drive(j, drive_status::ENABLED),
    );
    wait_fans(peer, (true, false), state);
    let o = s.run(&["cmd", "--mode", "stand"]);
    assert!(o.status.success(), "{}", text(&o));
    let t0 = husky_runtime::monotonic_ns();
    probe.joints_until(
        &format!("{state}: 300 ms latched after a Stand"),
        |j| {
            if j.header.stamp_ns > t0 {
                assert!(
                    no_drive(j, drive_status::ENABLED),
                    "{state}: enabled while latched"
                );
            }
        },
        |j| j.header.stamp_ns > t0 + 300_000_000,
    );
    assert_eq!(
        fans(peer),
        Some((true, false)),
        "{state}: fans while latched"
    );
    let o = s.run(&["estop", "--clear"]);
    assert!(o.status.success(), "{state}: clear: {}", text(&o));
    let held = probe.telemetry_until("Hold after the clear", |t| {
        t.mode() == Some(ControllerMode::Hold)
    });
    probe.joints_until(
        &format!("{state}: re-enabled after the clear"),
        |_| {},
        |j| all_drives(j, drive_status::ENABLED),
    );
    probe.drivers_estop(0, held.header.stamp_ns, state);
    // Passive after the clear: no stand-up, no arming without a Stand given after it.
    probe.telemetry_until("passive after the clear", |t| {
        assert_eq!(
            t.mode(),
            Some(ControllerMode::Hold),
            "{state}: stood up on its own"
        );
        t.header.stamp_ns > held.header.stamp_ns + 300_000_000
    });
    assert_eq!(
        fans(peer),
        Some((true, false)),
        "{state}: fans after the clear"
    );
    ms
}

fn stand(s: &Setup, probe: &Probe, peer: &mut Peer) {
    let o = s.run(&["cmd", "--mode", "stand"]);
    assert!(o.status.success(), "{}", text(&o));
    let st = probe.telemetry_until("Standing", |t| t.mode() == Some(ControllerMode::Standing));
    probe.telemetry_until("half a second of Standing", |t| {
        assert_eq!(
            t.mode(),
            Some(ControllerMode::Standing),
            "left Standing: {t:?}"
        );
        t.header.stamp_ns > st.header.stamp_ns + 500_000_000
    });
    // Standing arms the fans and spins them (the attitude PD's thrust).
    wait_fans(peer, (false, true), "Standing");
}

#[test]
fn the_estop_reaches_drives_and_fans_from_every_state_and_across_a_swap() {
    let mut peer = Peer::start(&[]);
    let s = Setup::new(peer.port);
    // Attitude and IMU at 250 Hz (level, at rest): the bridge's BodyState.
    peer.say("stream 250");
    // A standing leg: hip frontal +-0.05 (mirrored per side), hip sagittal -0.4, knee 0.63 rad
    // (every knee bends forward: `robot.knee_range_rad`).
    let rest: Vec<String> = (0..12)
        .map(|j| {
            let side = if j / 3 % 2 == 0 { 1.0 } else { -1.0 };
            let r = [0.05 * side, -0.4, 0.63][j % 3];
            format!("{j}={r}")
        })
        .collect();
    let probe = Probe::new(&s.prefix);
    let _sim = s.start(&["can-sim", "--initial-position", &rest.join(",")]);
    let mut ctrl = s.start(&["controller"]);
    let mut can = s.start(&["can-driver"]);
    let mut bridge = s.start(&["mavlink-bridge"]);
    let mut times = Vec::new();

    // After the start: drives enabled and holding, fans disarmed, nobody has said Stand. The
    // controller is passive: Idle, or Hold when it saw the drives before they were enabled
    // (a drive not enabled is a fault).
    probe.joints_until(
        "all enabled",
        |_| {},
        |j| all_drives(j, drive_status::ENABLED),
    );
    let passive = probe.telemetry_until("passive on the hardware path", |t| {
        t.plant_epoch != 0
            && (t.mode() == Some(ControllerMode::Idle)
                || t.hold_reason == ipc_types::hold_reason::AWAITING_STAND)
    });
    let start = if passive.mode() == Some(ControllerMode::Idle) {
        "Idle"
    } else {
        "Hold at the start"
    };
    times.push(estop_and_clear(&s, &probe, &mut peer, start));
    // Standing (the fans spin).
    stand(&s, &probe, &mut peer);
    times.push(estop_and_clear(&s, &probe, &mut peer, "Standing"));
    // Hold: where the clear left it.
    times.push(estop_and_clear(&s, &probe, &mut peer, "Hold"));

    // Across a swap: the drivers go, the e-stop comes while none runs, they start under it.
    stand(&s, &probe, &mut peer);
    assert!(can.terminate().success());
    assert!(bridge.terminate().success());
    probe.telemetry_until("Hold without drivers", |t| {
        t.mode() == Some(ControllerMode::Hold)
    });
    let o = s.run(&["estop"]);
    assert!(o.status.success(), "swap: {}", text(&o));
    probe.telemetry_until("EStop without drivers", |t| {
        t.mode() == Some(ControllerMode::EStop)
    });
    let swapped = husky_runtime::monotonic_ns();
    let mut can = s.start(&["can-driver"]);
    let mut bridge = s.start(&["mavlink-bridge"]);
    // Two seconds of the new drivers: no drive ever enabled, the fans never armed.
    let mut states = 0;
    probe.joints_until(
        "two seconds of the new driver",
        |j| {
            if j.header.stamp_ns > swapped {
                states += 1;
                assert!(
                    no_drive(j, drive_status::ENABLED),
                    "swap: a drive enabled under the e-stop: {j:?}"
                );
            }
        },
        |j| j.header.stamp_ns > swapped + 2_000_000_000,
    );
    assert!(
        states > 100,
        "swap: {states} JointStates from the new driver"
    );
    probe.drivers_estop(1, swapped, "swap");
    peer.pump(Duration::from_millis(50));
    assert!(
        !peer
            .seen
            .iter()
            .any(|v| v["t_ns"].as_u64().is_some_and(|t| t > swapped)
                && v["event"] == "fans"
                && v["armed"] == true),
        "swap: the fans armed under the e-stop"
    );
    // The clear, then a Stand: it all comes back.
    let o = s.run(&["estop", "--clear"]);
    assert!(o.status.success(), "swap: clear: {}", text(&o));
    probe.joints_until(
        "re-enabled after the swap's clear",
        |_| {},
        |j| all_drives(j, drive_status::ENABLED),
    );
    stand(&s, &probe, &mut peer);

    eprintln!(
        "husky estop to the controller's first EStop tick on the hardware path, ms (start, Standing, Hold): {times:?}"
    );
    assert!(bridge.terminate().success());
    assert!(can.terminate().success());
    assert!(ctrl.terminate().success());
    drop(probe);
    peer.finish();
    let mut c = husky_config::Config::defaults();
    c.ipc.prefix = s.prefix.clone();
    if let Err(left) = husky_runtime::release_prefix(&c) {
        panic!("left behind under {}: {left:#?}", s.prefix);
    }
}
