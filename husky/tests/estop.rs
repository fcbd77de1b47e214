//! The e-stop and the operator commands through the processes (issue 14, issue 15 item 10): the
//! built `husky` binary as the controller, the simulated plant and the operator's CLI, one
//! iceoryx2 prefix per test, nothing of it left behind.
//!
//! - `husky estop` from every controller state (Idle, Standing, Walking, Hold) reaches the
//!   controller's outputs (mode EStop, joints EStop, thrust zero, disarmed) and the simulated
//!   plant (its latch, in its NodeStatus); `husky estop --clear` leaves the controller passive
//!   until a Stand. The time from the command to the controller's first EStop tick is printed.
//! - `husky cmd` and `husky estop` with nobody subscribed exit 1; two `husky cmd` 20 ms apart
//!   both work; a mode-only command keeps the velocity; non-finite values are refused (exit 2).

mod common;

use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use ipc_types::{
    ControllerMode, ControllerTelemetry, JointMode, NodeStatus, Sub, ThrustCommand, hold_reason,
};

use common::{
    Proc, assert_released, expect_counter, prefix_config, receive_until, text, unique_prefix,
};

const EXE: &str = env!("CARGO_BIN_EXE_husky");
/// Generous: only to stop a hung test, never a performance bound.
const PATIENCE: Duration = Duration::from_secs(60);

fn prefix() -> String {
    unique_prefix("husky_te")
}

/// The configuration of every process here: the defaults with staleness limits that a loaded
/// 2-core machine's stalls do not reach (these tests are about operator commands and the
/// e-stop, not about the 5 ms limit; the stall test below stalls the controller for longer).
fn config_file() -> &'static str {
    static PATH: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    PATH.get_or_init(|| {
        let path = format!(
            "{}/estop_{}.toml",
            env!("CARGO_TARGET_TMPDIR"),
            std::process::id()
        );
        std::fs::write(
            &path,
            "[controller.safety]\nstale_after_ms = 100.0\nbody_stale_after_ms = 200.0\n",
        )
        .expect("test config");
        path
    })
}

fn husky(prefix: &str, args: &[&str]) -> Command {
    let mut c = Command::new(EXE);
    c.args(args)
        .args(["--config", config_file(), "--prefix", prefix])
        .env_remove("NOTIFY_SOCKET")
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null());
    c
}

/// Runs a `husky` operator command to its end.
fn run(prefix: &str, args: &[&str]) -> Output {
    husky(prefix, args).output().expect("run husky")
}

/// A `husky` process of this test (its stderr shown with the test's).
fn start(prefix: &str, args: &[&str]) -> Proc {
    Proc::spawn(husky(prefix, args))
}

struct Probe {
    tel: Sub<ControllerTelemetry>,
    thrust: Sub<ThrustCommand>,
    jc: Sub<ipc_types::JointCommand>,
    plant_status: Sub<NodeStatus>,
    _node: iceoryx2::node::Node<ipc_types::Ipc>,
}

impl Probe {
    fn new(prefix: &str) -> Self {
        let node = husky_runtime::create_node(&prefix_config(prefix), "probe").expect("node");
        let big = ipc_types::SUBSCRIBER_MAX_BUFFER;
        Self {
            tel: ipc_types::subscriber(&ipc_types::controller_telemetry(&node).unwrap(), big)
                .unwrap(),
            thrust: ipc_types::subscriber(&ipc_types::thrust_command(&node).unwrap(), big).unwrap(),
            jc: ipc_types::subscriber(&ipc_types::joint_command(&node).unwrap(), big).unwrap(),
            plant_status: ipc_types::subscriber(
                &ipc_types::node_status(&node, "plant-sim").unwrap(),
                4,
            )
            .unwrap(),
            _node: node,
        }
    }

    fn telemetry_until(
        &self,
        what: &str,
        pred: impl FnMut(&ControllerTelemetry) -> bool,
    ) -> ControllerTelemetry {
        receive_until(&self.tel, PATIENCE, Duration::from_millis(1), pred)
            .unwrap_or_else(|newest| panic!("no {what}; newest telemetry {newest:?}"))
    }

    fn plant_until(&self, pred: impl FnMut(&NodeStatus) -> bool) -> NodeStatus {
        receive_until(&self.plant_status, PATIENCE, Duration::from_millis(5), pred)
            .unwrap_or_else(|_| panic!("plant status never satisfied the condition"))
    }

    /// Every joint and thrust command stamped at or after `from_ns`, for the next 50 ticks,
    /// has joint mode `joints` (Hold, or EStop while e-stopped) and is zero and disarmed.
    fn assert_commands_passive(&self, from_ns: u64, joints_mode: JointMode, what: &str) {
        let (mut joints, mut thrusts) = (0, 0);
        let until = Instant::now() + PATIENCE;
        while (joints < 50 || thrusts < 50) && Instant::now() < until {
            while let Ok(Some(s)) = self.jc.receive() {
                let j = s.payload();
                if j.header.stamp_ns >= from_ns {
                    assert_eq!(j.mode, joints_mode as u32, "{what}: joints");
                    joints += 1;
                }
            }
            while let Ok(Some(s)) = self.thrust.receive() {
                let t = s.payload();
                if t.header.stamp_ns >= from_ns {
                    assert_eq!(t.thrust_n, [0.0; 4], "{what}: thrust");
                    assert_eq!(t.armed, 0, "{what}: armed");
                    thrusts += 1;
                }
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        assert!(joints >= 50 && thrusts >= 50, "{what}: commands stopped");
    }
}

/// `husky cmd --mode stand`, then telemetry until Standing past the stand-up ramp.
fn stand(p: &str, probe: &Probe) -> ControllerTelemetry {
    let o = run(p, &["cmd", "--mode", "stand"]);
    assert!(o.status.success(), "{}", text(&o));
    let s = probe.telemetry_until("Standing", |t| t.mode() == Some(ControllerMode::Standing));
    probe.telemetry_until("the end of the stand-up", |t| {
        t.header.stamp_ns > s.header.stamp_ns + 1_200_000_000
    })
}

/// `husky estop` in the state the stack is in: confirmed by the controller and the plant, the
/// controller's outputs passive from its first EStop tick, the plant's latch set; then
/// `--clear`: passive Hold until a Stand. Returns the command-to-EStop time the CLI printed, ms.
fn estop_and_clear(p: &str, probe: &Probe, state: &str) -> f64 {
    let o = run(p, &["estop"]);
    assert!(o.status.success(), "{state}: {}", text(&o));
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        out.contains("confirmed by controller (EStop"),
        "{state}: {out}"
    );
    assert!(out.contains("plant-sim"), "{state}: {out}");
    let ms: f64 = out
        .split("(EStop ")
        .nth(1)
        .and_then(|r| r.split(" ms").next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("{state}: no time in {out}"));
    let first = probe.telemetry_until("EStop", |t| t.mode() == Some(ControllerMode::EStop));
    assert_ne!(first.hold_reason & hold_reason::ESTOP, 0);
    probe.assert_commands_passive(first.header.stamp_ns, JointMode::EStop, state);
    let st = probe.plant_until(|s| expect_counter(s, "estop") == 1);
    assert!(st.detail().contains("e-stop"), "{}", st.detail());
    // Latched: a Stand does nothing.
    let o = run(p, &["cmd", "--mode", "stand"]);
    assert!(o.status.success(), "{}", text(&o));
    let t = probe.telemetry_until("200 ms of EStop", |t| {
        assert_eq!(t.mode(), Some(ControllerMode::EStop), "{state}: left EStop");
        t.header.stamp_ns > first.header.stamp_ns + 200_000_000
    });
    let o = run(p, &["estop", "--clear"]);
    assert!(o.status.success(), "{state}: clear: {}", text(&o));
    // The telemetry read so far is all EStop: the first Hold is the clear's.
    let held = probe.telemetry_until("Hold after the clear", |t| {
        t.mode() == Some(ControllerMode::Hold)
    });
    assert!(held.tick > t.tick);
    probe.plant_until(|s| expect_counter(s, "estop") == 0);
    // Passive after the clear: no stand-up without a Stand given after it.
    probe.telemetry_until("passive after the clear", |t| {
        assert_eq!(
            t.mode(),
            Some(ControllerMode::Hold),
            "{state}: stood up on its own"
        );
        t.header.stamp_ns > held.header.stamp_ns + 300_000_000
    });
    probe.assert_commands_passive(held.header.stamp_ns, JointMode::Hold, state);
    ms
}

#[test]
fn the_estop_from_every_state_reaches_the_controller_and_the_plant() {
    let p = prefix();
    let probe = Probe::new(&p);
    let mut ctrl = start(&p, &["controller"]);
    let mut plant = start(&p, &["plant-sim"]);
    let mut times = Vec::new();
    // Idle: the plant is up, nobody has said Stand.
    probe.telemetry_until("Idle with a plant", |t| {
        t.mode() == Some(ControllerMode::Idle) && t.plant_epoch != 0
    });
    times.push(estop_and_clear(&p, &probe, "Idle"));
    // Standing.
    stand(&p, &probe);
    times.push(estop_and_clear(&p, &probe, "Standing"));
    // Walking.
    stand(&p, &probe);
    let o = run(&p, &["cmd", "--mode", "walk", "--vx", "0.2"]);
    assert!(o.status.success(), "{}", text(&o));
    let w = probe.telemetry_until("Walking", |t| t.mode() == Some(ControllerMode::Walking));
    probe.telemetry_until("walking on", |t| {
        t.header.stamp_ns > w.header.stamp_ns + 500_000_000
    });
    times.push(estop_and_clear(&p, &probe, "Walking"));
    // An e-stop mid-trot leaves two feet in the air with the joints held and no thrust: the
    // robot may tip over its diagonal, and the controller rightly refuses to stand a robot
    // tilted past `max_tilt_rad`. As an operator rights the robot, the plant starts again (a
    // new epoch: the controller holds, passive, until the Stand).
    let old_epoch = probe
        .telemetry_until("a plant", |t| t.plant_epoch != 0)
        .plant_epoch;
    assert!(plant.terminate().success());
    plant = start(&p, &["plant-sim"]);
    probe.telemetry_until("Hold on the new plant", |t| {
        t.plant_epoch != 0 && t.plant_epoch != old_epoch && t.mode() == Some(ControllerMode::Hold)
    });
    // Hold: the controller's loop stalls (SIGSTOP 300 ms, its own missed deadlines beyond
    // the 100 ms staleness limit of these tests).
    stand(&p, &probe);
    ctrl.signal(libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(300));
    ctrl.signal(libc::SIGCONT);
    probe.telemetry_until("Hold after the stall", |t| {
        t.mode() == Some(ControllerMode::Hold)
    });
    times.push(estop_and_clear(&p, &probe, "Hold"));
    // After the last clear and a Stand it stands again.
    stand(&p, &probe);
    eprintln!(
        "husky estop to the controller's first EStop tick, ms (Idle, Standing, Walking, Hold): {times:?}"
    );
    drop(probe);
    assert!(plant.terminate().success());
    assert!(ctrl.terminate().success());
    assert_released(&p);
}

#[test]
fn operator_commands_with_nobody_listening_exit_1_and_bad_values_exit_2() {
    let p = prefix();
    for args in [
        &["estop"][..],
        &["estop", "--clear"],
        &["cmd", "--mode", "stand"],
        &["cmd", "--vx", "0.1"],
        &["cmd", "--reset-faults"],
    ] {
        let o = run(&p, args);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {}", text(&o));
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("nobody is subscribed"), "{args:?}: {err}");
        assert!(o.stdout.is_empty(), "{args:?}: {}", text(&o));
    }
    // Non-finite values are read as values (not as flags) and refused; so are speeds beyond
    // the channel's range.
    for v in ["-inf", "inf", "nan", "NaN", "1e9"] {
        let o = run(&p, &["cmd", "--vx", v]);
        assert_eq!(o.status.code(), Some(2), "--vx {v}: {}", text(&o));
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("--vx") || err.contains("velocity"), "{err}");
    }
    let o = run(&p, &["cmd", "--vy", "-inf"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    // A negative number is a value too (exit 1 here only because nobody listens).
    let o = run(&p, &["cmd", "--vx", "-0.1"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert_released(&p);
}

#[test]
fn two_cmds_20_ms_apart_both_work_and_a_mode_only_command_keeps_the_velocity() {
    let p = prefix();
    let probe = Probe::new(&p);
    let mut ctrl = start(&p, &["controller"]);
    let mut plant = start(&p, &["plant-sim"]);
    probe.telemetry_until("a plant", |t| t.plant_epoch != 0);
    stand(&p, &probe);
    let a = husky(&p, &["cmd", "--vx", "0.25"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cmd a");
    std::thread::sleep(Duration::from_millis(20));
    let b = husky(&p, &["cmd", "--mode", "walk"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cmd b");
    let (a, b) = (
        a.wait_with_output().expect("a"),
        b.wait_with_output().expect("b"),
    );
    assert!(a.status.success(), "{}", text(&a));
    assert!(b.status.success(), "{}", text(&b));
    assert!(
        String::from_utf8_lossy(&b.stdout).contains("velocity kept"),
        "{}",
        text(&b)
    );
    let w = probe.telemetry_until("Walking", |t| t.mode() == Some(ControllerMode::Walking));
    let t = probe.telemetry_until("a second of walking", |t| {
        t.header.stamp_ns > w.header.stamp_ns + 1_500_000_000
    });
    assert_eq!(t.mode(), Some(ControllerMode::Walking));
    assert_eq!(
        t.r,
        [0.25, 0.0],
        "the mode-only command zeroed the velocity"
    );
    assert!(t.v_w[0] > 0.1, "walks in place: {:?}", t.v_w);
    drop(probe);
    assert!(plant.terminate().success());
    assert!(ctrl.terminate().success());
    assert_released(&p);
}
