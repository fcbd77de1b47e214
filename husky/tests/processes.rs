//! The processes as processes (issue 4): the built `husky` binary in child processes, one
//! iceoryx2 prefix per test (`husky_t<pid>_<n>_`), killed and restarted; every test checks at
//! the end that nothing of its prefix is left in /dev/shm but the segment iceoryx2 keeps.
//!
//! Lockstep where the check allows it (deterministic under load); the hot-swap and watchdog
//! checks need the real-time loops and judge by the processes' own stamps, never by wall time.

mod common;

use std::process::Stdio;
use std::time::{Duration, Instant};

use common::{
    Proc, assert_released, expect_counter, husky, prefix_config, receive_until, start,
    unique_prefix,
};

use husky::scenario::{self, Scenario};
use ipc_types::{
    ControllerMode, ControllerTelemetry, Header, JointCommand, JointMode, JointState, Message,
    NodeStatus, OperatorCommand, OperatorMode, Pub, Source, Sub, ThrustCommand, hold_reason,
};

/// Generous: only to stop a hung test, never a performance bound.
const PATIENCE: Duration = Duration::from_secs(60);

fn prefix() -> String {
    unique_prefix("husky_t")
}

/// The test's own view of the channels.
struct Probe {
    node: iceoryx2::node::Node<ipc_types::Ipc>,
    op: Pub<OperatorCommand>,
    tel: Sub<ControllerTelemetry>,
    jc: Sub<JointCommand>,
    thrust: Sub<ThrustCommand>,
    js: Sub<JointState>,
    ctrl_status: Sub<NodeStatus>,
    plant_status: Sub<NodeStatus>,
}

impl Probe {
    fn new(prefix: &str) -> Self {
        let c = prefix_config(prefix);
        let node = husky_runtime::create_node(&c, "probe").expect("node");
        let big = ipc_types::SUBSCRIBER_MAX_BUFFER;
        Self {
            op: ipc_types::publisher(&ipc_types::operator_command(&node).unwrap()).unwrap(),
            tel: ipc_types::subscriber(&ipc_types::controller_telemetry(&node).unwrap(), big)
                .unwrap(),
            jc: ipc_types::subscriber(&ipc_types::joint_command(&node).unwrap(), big).unwrap(),
            thrust: ipc_types::subscriber(&ipc_types::thrust_command(&node).unwrap(), big).unwrap(),
            js: ipc_types::subscriber(&ipc_types::joint_state(&node).unwrap(), big).unwrap(),
            ctrl_status: ipc_types::subscriber(
                &ipc_types::node_status(&node, "controller").unwrap(),
                4,
            )
            .unwrap(),
            plant_status: ipc_types::subscriber(
                &ipc_types::node_status(&node, "plant-sim").unwrap(),
                4,
            )
            .unwrap(),
            node,
        }
    }

    /// Sends an operator command (seq: the send time, so every one is a new event).
    fn send(&self, mode: OperatorMode, vx: f64) {
        let seq = husky_runtime::monotonic_ns();
        ipc_types::send(&self.op, &operator(mode, vx, seq)).unwrap();
    }

    /// The operator's Stand, once the controller is up (it ignores commands stamped before its
    /// start) and has a plant, then telemetry until the controller is Standing.
    fn stand(&self) -> ControllerTelemetry {
        self.telemetry_until(|t| t.plant_epoch != 0 && t.mode().is_some_and(|m| m.is_passive()));
        self.send(OperatorMode::Stand, 0.0);
        self.telemetry_until(|t| t.mode() == Some(ControllerMode::Standing))
    }

    /// Telemetry until `pred` holds; returns that sample.
    fn telemetry_until(
        &self,
        pred: impl FnMut(&ControllerTelemetry) -> bool,
    ) -> ControllerTelemetry {
        receive_until(&self.tel, PATIENCE, Duration::from_millis(1), pred)
            .unwrap_or_else(|_| panic!("telemetry never satisfied the condition"))
    }

    /// A counter of the controller's first status published after this call.
    fn ctrl_counter(&self, name: &str) -> u64 {
        let now = husky_runtime::monotonic_ns();
        let next = Self::status_until(&self.ctrl_status, |s| s.header.stamp_ns > now);
        expect_counter(&next, name)
    }

    fn status_until(sub: &Sub<NodeStatus>, pred: impl FnMut(&NodeStatus) -> bool) -> NodeStatus {
        receive_until(sub, PATIENCE, Duration::from_millis(5), pred)
            .unwrap_or_else(|_| panic!("status never satisfied the condition"))
    }
}

fn operator(mode: OperatorMode, vx: f64, seq: u64) -> OperatorCommand {
    let mut op = OperatorCommand::zeroed();
    op.header = Header::new(Source::Software, 7, seq, husky_runtime::monotonic_ns());
    op.velocity = [vx, 0.0];
    op.mode = mode as u32;
    op
}

fn run_lockstep_json(prefix: &str, duration: &str) -> serde_json::Value {
    let out = husky(
        prefix,
        &[
            "run",
            "--lockstep",
            "--duration",
            duration,
            "--json",
            "--no-record",
        ],
    )
    .stderr(Stdio::inherit())
    .output()
    .expect("husky run");
    assert!(out.status.success(), "husky run failed: {:?}", out.status);
    serde_json::from_slice(&out.stdout).expect("JSON summary")
}

#[test]
fn lockstep_walk_over_ipc_matches_in_process_sim_and_repeats_bit_for_bit() {
    let p = prefix();
    let a = run_lockstep_json(&p, "2");
    let b = run_lockstep_json(&p, "2");
    assert_released(&p);
    assert_eq!(a["missed"], 0, "telemetry samples lost");
    assert_eq!(
        a["telemetry_hash"], b["telemetry_hash"],
        "two lockstep runs differ"
    );
    let sc = Scenario {
        stand_s: 1.5,
        walk_s: 2.0,
        ..Scenario::default()
    };
    let local = scenario::run(&husky_config::Config::defaults(), &sc, |_| {}).expect("sim");
    let local = serde_json::to_value(local).expect("json");
    // Tolerance: 1e-9 relative (the same inputs in the same order give the same floats; the
    // margin only covers JSON's decimal round trip).
    for (k, v) in local.as_object().expect("object") {
        let ipc = &a["summary"][k];
        let flat = |x: &serde_json::Value| -> Vec<f64> {
            match x {
                serde_json::Value::Array(v) => v.iter().filter_map(|e| e.as_f64()).collect(),
                other => other.as_f64().into_iter().collect(),
            }
        };
        let (l, r) = (flat(v), flat(ipc));
        assert_eq!(l.len(), r.len(), "{k}: {v} vs {ipc}");
        for (x, y) in l.iter().zip(&r) {
            assert!(
                (x - y).abs() <= 1e-9 * x.abs().max(1.0) || (x.is_infinite() && x == y),
                "{k}: in-process {x} vs over IPC {y}"
            );
        }
    }
    assert!(
        a["summary"]["distance_m"].as_f64().unwrap() > 0.1,
        "did not walk"
    );
}

#[test]
fn run_lockstep_for_5_s_exits_0_and_prints_the_summary() {
    let p = prefix();
    let out = husky(&p, &["run", "--lockstep", "--duration", "5", "--no-record"])
        .stderr(Stdio::inherit())
        .output()
        .expect("husky run");
    assert!(out.status.success(), "{:?}", out.status);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("distance walked (x)"), "{text}");
    assert!(text.contains("observer RMSE"), "{text}");
    assert_released(&p);
}

#[test]
fn a_second_plant_is_refused_and_the_first_runs_on_and_sigterm_leaves_nothing() {
    let p = prefix();
    let probe = Probe::new(&p);
    let mut ctrl = start(&p, &["controller"]);
    let mut plant = start(&p, &["plant-sim"]);
    let first = Probe::status_until(&probe.plant_status, |s| s.ticks > 0);
    let out = husky(&p, &["plant-sim"]).output().expect("second plant");
    assert!(!out.status.success(), "a second plant started");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("another plant is running"), "{err}");
    assert!(plant.running(), "the first plant stopped");
    let later = Probe::status_until(&probe.plant_status, |s| s.ticks > first.ticks + 100);
    assert_eq!(
        expect_counter(&later, "epoch"),
        expect_counter(&first, "epoch")
    );
    drop(probe);
    assert!(
        plant.terminate().success(),
        "plant did not exit 0 on SIGTERM"
    );
    assert!(
        ctrl.terminate().success(),
        "controller did not exit 0 on SIGTERM"
    );
    assert_released(&p);
}

#[test]
fn pulled_plant_holds_within_10_ms_and_a_new_plant_stands_without_walking() {
    let p = prefix();
    let probe = Probe::new(&p);
    let mut ctrl = start(&p, &["controller"]);
    let mut plant = start(&p, &["plant-sim"]);
    let walking = walk(&probe);
    let old_epoch = walking.plant_epoch;
    // Every output is stamped with its tick's deadline (a grid of the 0.5 ms period), not with
    // the wake-up after it: the CAN driver brings each command from its stamp to its cycle.
    let mut on_grid = 0;
    probe.telemetry_until(|t| {
        let d = t.header.stamp_ns.abs_diff(walking.header.stamp_ns);
        assert_eq!(
            d % 500_000,
            0,
            "a stamp {d} ns from another, off the tick grid"
        );
        on_grid += 1;
        t.header.stamp_ns > walking.header.stamp_ns + 200_000_000
    });
    assert!(on_grid >= 100, "{on_grid} telemetry samples");
    let mut commands = 0;
    while let Ok(Some(s)) = probe.jc.receive() {
        let d = s
            .payload()
            .header
            .stamp_ns
            .abs_diff(walking.header.stamp_ns);
        assert_eq!(
            d % 500_000,
            0,
            "a JointCommand {d} ns from the telemetry, off the grid"
        );
        commands += 1;
    }
    assert!(commands >= 100, "{commands} JointCommands");
    plant.signal(libc::SIGKILL);
    plant.wait();
    let mut last_js = 0u64;
    let hold = {
        let until = Instant::now() + PATIENCE;
        loop {
            assert!(Instant::now() < until, "never held");
            while let Ok(Some(s)) = probe.js.receive() {
                last_js = last_js.max(s.payload().header.stamp_ns);
            }
            let mut found = None;
            while let Ok(Some(s)) = probe.tel.receive() {
                if s.payload().mode() == Some(ControllerMode::Hold) && found.is_none() {
                    found = Some(*s.payload());
                }
            }
            if let Some(h) = found {
                while let Ok(Some(s)) = probe.js.receive() {
                    last_js = last_js.max(s.payload().header.stamp_ns);
                }
                break h;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    };
    let lag_ns = hold.header.stamp_ns.saturating_sub(last_js);
    assert!(
        lag_ns <= 10_000_000,
        "Hold {lag_ns} ns after the last plant sample"
    );
    // Every thrust command from the Hold tick on is zero and disarmed.
    let mut checked = 0;
    let until = Instant::now() + PATIENCE;
    while checked < 20 && Instant::now() < until {
        while let Ok(Some(s)) = probe.thrust.receive() {
            let t = s.payload();
            if t.header.stamp_ns >= hold.header.stamp_ns {
                assert!(t.thrust_n.iter().all(|f| *f == 0.0), "{:?}", t.thrust_n);
                assert_eq!(t.armed, 0);
                checked += 1;
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    assert!(checked >= 20);

    let mut plant2 = start(&p, &["plant-sim"]);
    // The new plant: passive (Hold) until an operator's Stand, however long it waits.
    let fresh = probe.telemetry_until(|t| {
        t.plant_epoch != old_epoch && t.hold_reason == hold_reason::AWAITING_STAND
    });
    probe.telemetry_until(|t| {
        assert_eq!(t.mode(), Some(ControllerMode::Hold), "stood up on its own");
        t.header.stamp_ns > fresh.header.stamp_ns + 1_000_000_000
    });
    let back = probe.stand();
    assert_ne!(back.plant_epoch, 0);
    assert_ne!(back.plant_epoch, old_epoch);
    // It stays standing: no Walk without a new command (2 s of its own telemetry).
    probe.telemetry_until(|t| {
        assert_ne!(t.mode(), Some(ControllerMode::Walking), "walked on its own");
        t.header.stamp_ns > back.header.stamp_ns + 2_000_000_000
    });
    assert!(ctrl.running(), "the controller restarted or died");
    drop(probe);
    assert!(plant2.terminate().success());
    assert!(ctrl.terminate().success());
    assert_released(&p);
}

#[test]
fn a_joint_state_with_nan_is_rejected_counted_and_the_controller_holds() {
    let p = prefix();
    let probe = Probe::new(&p);
    let mut ctrl = start(&p, &["controller"]);
    let mut plant = start(&p, &["plant-sim"]);
    probe.stand();
    let mut good = None;
    while good.is_none() {
        ipc_types::drain_newest(&probe.js, &mut good);
    }
    assert!(plant.terminate().success());
    let before = probe.telemetry_until(|t| t.mode() == Some(ControllerMode::Hold));
    let js_pub = ipc_types::publisher(&ipc_types::joint_state(&probe.node).unwrap()).unwrap();
    let mut bad: JointState = good.expect("a joint state");
    bad.position[4] = f64::NAN;
    bad.header.stamp_ns = husky_runtime::monotonic_ns();
    ipc_types::send(&js_pub, &bad).unwrap();
    let after = probe.telemetry_until(|t| t.rejected_inputs > before.rejected_inputs);
    assert_eq!(after.rejected_inputs, before.rejected_inputs + 1);
    assert_eq!(after.mode(), Some(ControllerMode::Hold));
    assert_ne!(after.hold_reason & ipc_types::hold_reason::INVALID_INPUT, 0);
    let st = Probe::status_until(&probe.ctrl_status, |s| expect_counter(s, "rejected") >= 1);
    assert_eq!(st.mode, ControllerMode::Hold as u32);
    drop((js_pub, probe));
    assert!(ctrl.terminate().success());
    assert_released(&p);
}

#[test]
fn killed_controller_the_plant_holds_and_a_new_controller_takes_over() {
    let p = prefix();
    let probe = Probe::new(&p);
    let mut ctrl = start(&p, &["controller"]);
    let mut plant = start(&p, &["plant-sim"]);
    probe.stand();
    Probe::status_until(&probe.plant_status, |s| expect_counter(s, "holding") == 0);
    ctrl.signal(libc::SIGKILL);
    ctrl.wait();
    let held = Probe::status_until(&probe.plant_status, |s| expect_counter(s, "holding") == 1);
    assert!(expect_counter(&held, "watchdog_trips") >= 1);
    assert!(held.detail().contains("thrust zero"), "{}", held.detail());
    // No clean-up by hand: the new controller removes the dead one's resources and publishes.
    let mut ctrl2 = start(&p, &["controller"]);
    Probe::status_until(&probe.plant_status, |s| expect_counter(s, "holding") == 0);
    // A new controller starts passive: it stands only when told.
    probe.telemetry_until(|t| t.mode() == Some(ControllerMode::Idle) && t.plant_epoch != 0);
    probe.stand();
    drop(probe);
    assert!(ctrl2.terminate().success());
    assert!(plant.terminate().success());
    assert_released(&p);
}

/// The processes whose command line names `prefix`, with the subcommand, from /proc; zombies
/// (exited, not yet reaped by whoever adopted them) do not count.
fn processes_of(prefix: &str) -> Vec<(i32, String)> {
    let mut found = vec![];
    for e in std::fs::read_dir("/proc").expect("/proc").flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmdline) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmdline
            .split(|b| *b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        if !args.iter().any(|a| a == prefix) {
            continue;
        }
        let stat = std::fs::read_to_string(e.path().join("stat")).unwrap_or_default();
        let state = stat.rsplit(") ").next().and_then(|s| s.chars().next());
        if matches!(state, Some('Z') | None) {
            continue;
        }
        found.push((pid, args.get(1).cloned().unwrap_or_default()));
    }
    found
}

/// `husky run` SIGKILLed (it has no chance to stop its children; the same as a panic or
/// `husky run | head` dying of the broken pipe): the kernel sends its controller, plant and
/// recorder SIGTERM, they stop as on Ctrl-C, the recording is a finished MCAP, and nothing of
/// the prefix is left.
#[test]
fn a_killed_run_takes_its_children_with_it() {
    let p = prefix();
    let out = std::env::temp_dir().join(format!("husky-killed-run-{p}"));
    let _ = std::fs::remove_dir_all(&out);
    let out_s = out.to_str().expect("utf-8").to_owned();
    let mut run = start(&p, &["run", "--duration", "60", "--out", &out_s]);
    let until = Instant::now() + PATIENCE;
    let mut children = processes_of(&p);
    // `husky run` itself, its recorder, controller and plant.
    while children.len() < 4 {
        assert!(
            Instant::now() < until,
            "children did not start: {children:?}"
        );
        assert!(run.running(), "husky run exited early");
        std::thread::sleep(Duration::from_millis(20));
        children = processes_of(&p);
    }
    let mut kinds: Vec<&str> = children.iter().map(|(_, k)| k.as_str()).collect();
    kinds.sort();
    assert_eq!(
        kinds,
        ["controller", "plant-sim", "record", "run"],
        "{children:?}"
    );
    // Let the stack come up (the recorder has its subscribers) before the kill.
    std::thread::sleep(Duration::from_millis(500));
    run.signal(libc::SIGKILL);
    run.wait();
    let until = Instant::now() + PATIENCE;
    loop {
        let left = processes_of(&p);
        if left.is_empty() {
            break;
        }
        assert!(
            Instant::now() < until,
            "left running after the run died: {left:?}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // The recorder stopped as on SIGTERM: its MCAP ends with the footer's magic.
    let mcap = std::fs::read(out.join("recording.mcap")).expect("recording.mcap");
    assert!(
        mcap.ends_with(b"\x89MCAP0\r\n"),
        "recording.mcap is not finished ({} bytes)",
        mcap.len()
    );
    let _ = std::fs::remove_dir_all(&out);
    assert_released(&p);
}

/// A stall of the plant while `husky run` runs in real time (SIGSTOP for 100 ms, the way a
/// loaded machine stalls it): the run says when the controller held and why, warns at the end
/// that its summary is not the whole scenario, and lists the hold in summary.json.
#[test]
fn a_hold_during_husky_run_is_reported_with_its_reason() {
    let p = prefix();
    let out = std::env::temp_dir().join(format!("husky-held-run-{p}"));
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).expect("out dir");
    let log_path = out.join("stderr.txt");
    let log = std::fs::File::create(&log_path).expect("log file");
    let run_dir = out.join("run");
    let mut run = Proc(
        husky(
            &p,
            &[
                "run",
                "--duration",
                "2",
                "--out",
                run_dir.to_str().expect("utf-8"),
            ],
        )
        .stdout(Stdio::null())
        .stderr(Stdio::from(log))
        .spawn()
        .expect("spawn husky run"),
    );
    let until = Instant::now() + PATIENCE;
    let plant = loop {
        if let Some((pid, _)) = processes_of(&p).into_iter().find(|(_, k)| k == "plant-sim") {
            break pid;
        }
        assert!(Instant::now() < until, "no plant-sim");
        assert!(run.running(), "husky run exited early");
        std::thread::sleep(Duration::from_millis(20));
    };
    // Standing by now (the scenario stands 1.5 s), so the hold falls inside the scenario.
    std::thread::sleep(Duration::from_millis(1000));
    // SAFETY: kill(2) on a process of this test's own prefix.
    unsafe {
        assert_eq!(libc::kill(plant, libc::SIGSTOP), 0);
        std::thread::sleep(Duration::from_millis(100));
        assert_eq!(libc::kill(plant, libc::SIGCONT), 0);
    }
    let status = run.wait();
    let text = std::fs::read_to_string(&log_path).expect("stderr");
    assert!(status.success(), "{status:?}\n{text}");
    assert!(
        // The SIGSTOP holds it with JOINT_STATE_STALE; on a loaded machine the controller may
        // have held before that for a stall of its own (STALLED, BODY_STATE_STALE): either way
        // the hold is reported with its reason's name, which is what this test is about.
        ipc_types::hold_reason::NAMES
            .iter()
            .any(|(_, n)| text.contains(&format!("the controller holds ({n}"))),
        "no hold line:\n{text}"
    );
    assert!(
        text.contains("warning: the controller held"),
        "no warning:\n{text}"
    );
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("summary.json")).expect("summary.json"),
    )
    .expect("summary.json parses");
    let holds = summary["holds"].as_array().expect("holds");
    assert!(!holds.is_empty(), "{summary}");
    let names = holds[0]["names"].as_str().expect("names");
    assert!(names.contains("JOINT_STATE_STALE"), "{names}");
    assert!(holds[0]["t_s"].as_f64().expect("t_s") > 0.0);
    let _ = std::fs::remove_dir_all(&out);
    assert_released(&p);
}

/// Stands before a walk when the machine stalls the controller into Hold first.
const WALK_ATTEMPTS: u32 = 5;

/// Standing past the ramp, then walking (real time); the first Walking telemetry.
///
/// The two 2 kHz loops share 2 cores with the other tests, and a stall of more than the
/// staleness limit (5 ms) puts the controller in Hold, as it must (JOINT_STATE_STALE, STALLED);
/// it then waits for a Stand. When that happens before the walk has started, this stands again
/// (and says so on stderr), up to [`WALK_ATTEMPTS`] times: the tests that walk are about what
/// follows the walk, and before this a stall there failed them after a minute's wait for a
/// Walking that could not come.
fn walk(probe: &Probe) -> ControllerTelemetry {
    let held = |t: &ControllerTelemetry| t.mode() == Some(ControllerMode::Hold);
    for attempt in 1..=WALK_ATTEMPTS {
        let standing = probe.stand();
        let ramp_end = standing.header.stamp_ns + 1_200_000_000;
        let mut t = probe.telemetry_until(|t| held(t) || t.header.stamp_ns > ramp_end);
        if !held(&t) {
            probe.send(OperatorMode::Walk, 0.2);
            t = probe.telemetry_until(|t| held(t) || t.mode() == Some(ControllerMode::Walking));
            if !held(&t) {
                return t;
            }
        }
        eprintln!(
            "walk attempt {attempt}: Hold before the walk began (hold_reason {:#x}): the \
             machine stalled the loops; standing again",
            t.hold_reason
        );
    }
    panic!("no walk in {WALK_ATTEMPTS} attempts: the controller held before each")
}

/// Issue 15 item 8: the controller stopped for 200 ms (SIGSTOP, as a stalled core would) while
/// walking. The plant runs on, so its samples are fresh when the controller wakes; the
/// controller sees its own clock jump, holds at its first tick, and then waits for a Stand.
#[test]
fn a_stalled_controller_sees_its_missed_deadlines_and_holds_until_a_stand() {
    let p = prefix();
    let probe = Probe::new(&p);
    let mut ctrl = start(&p, &["controller"]);
    let mut plant = start(&p, &["plant-sim"]);
    let walking = walk(&probe);
    let before =
        probe.telemetry_until(|t| t.header.stamp_ns > walking.header.stamp_ns + 300_000_000);
    ctrl.signal(libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(200));
    ctrl.signal(libc::SIGCONT);
    // The first tick after the gap (in the controller's own stamps), counted from the last tick
    // taken before the stop: when the stop lands right after that tick, the next sample is
    // already the one after the gap (starting from `None` missed it, ~1 run in 5).
    let mut prev: Option<u64> = Some(before.header.stamp_ns);
    let first = probe.telemetry_until(|t| {
        let gap = prev.is_some_and(|p| t.header.stamp_ns > p + 100_000_000);
        prev = Some(t.header.stamp_ns);
        gap
    });
    assert_eq!(first.mode(), Some(ControllerMode::Hold), "{first:?}");
    assert_ne!(first.hold_reason & hold_reason::STALLED, 0, "{first:?}");
    // Its joint command of that tick holds (no command from before the stall is replayed).
    let until = Instant::now() + PATIENCE;
    'find: loop {
        assert!(Instant::now() < until, "no joint command of the first tick");
        while let Ok(Some(s)) = probe.jc.receive() {
            if s.payload().header.seq == first.header.seq {
                assert_eq!(s.payload().mode, JointMode::Hold as u32);
                break 'find;
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    // Then the usual recovery, which is passive.
    let fresh = probe.telemetry_until(|t| t.hold_reason == hold_reason::AWAITING_STAND);
    probe.telemetry_until(|t| {
        assert_eq!(t.mode(), Some(ControllerMode::Hold), "left Hold on its own");
        t.header.stamp_ns > fresh.header.stamp_ns + 500_000_000
    });
    // Telemetry's reason reads AWAITING_STAND now; the status keeps the cause, and the count.
    let cause = probe.ctrl_counter("last_hold_reason") as u32;
    assert_eq!(cause, first.hold_reason, "{}", hold_reason::describe(cause));
    assert!(probe.ctrl_counter("holds") >= 1);
    probe.stand();
    drop(probe);
    assert!(plant.terminate().success());
    assert!(ctrl.terminate().success());
    assert_released(&p);
}

/// Issue 15 item 9: malformed operator commands (mode 99, a NaN velocity) from a same-user
/// process are dropped and counted; the walk goes on with the last valid command.
#[test]
fn malformed_operator_commands_are_counted_and_the_walk_goes_on() {
    let p = prefix();
    let probe = Probe::new(&p);
    let mut ctrl = start(&p, &["controller"]);
    let mut plant = start(&p, &["plant-sim"]);
    let mut attempt = 1;
    loop {
        let walking = walk(&probe);
        let rejected_before = probe.ctrl_counter("operator_rejected");
        let mut bad = operator(OperatorMode::Walk, 0.2, husky_runtime::monotonic_ns());
        bad.mode = 99;
        ipc_types::send(&probe.op, &bad).unwrap();
        let mut bad = operator(OperatorMode::Stop, f64::NAN, husky_runtime::monotonic_ns());
        bad.velocity[1] = 0.1;
        ipc_types::send(&probe.op, &bad).unwrap();
        let st = Probe::status_until(&probe.ctrl_status, |s| {
            expect_counter(s, "operator_rejected") >= rejected_before + 2
        });
        assert_eq!(
            expect_counter(&st, "operator_rejected"),
            rejected_before + 2
        );
        assert_eq!(
            expect_counter(&st, "rejected"),
            0,
            "counted as a plant input"
        );
        // Still walking, at the last valid command's velocity, every tick of the next half
        // second.
        let end = st.header.stamp_ns + 500_000_000;
        let later = probe.telemetry_until(|t| {
            t.mode() != Some(ControllerMode::Walking) || t.header.stamp_ns > end
        });
        if later.mode() == Some(ControllerMode::Walking) {
            assert_eq!(later.r, [0.2, 0.0]);
            assert!(later.tick > walking.tick);
            break;
        }
        // A hold: its cause at the tick it was entered, from the controller's status.
        let reason = probe.ctrl_counter("last_hold_reason") as u32;
        let machine =
            hold_reason::STALLED | hold_reason::JOINT_STATE_STALE | hold_reason::BODY_STATE_STALE;
        assert!(
            later.mode() == Some(ControllerMode::Hold) && reason != 0 && reason & !machine == 0,
            "the walk did not go on: {later:?}, last hold {}",
            hold_reason::describe(reason)
        );
        // The machine stalled a loop (see `walk`): nothing to do with the commands.
        eprintln!(
            "attempt {attempt}: Hold ({}) during the check: the machine stalled the loops; again",
            hold_reason::describe(reason)
        );
        attempt += 1;
        assert!(attempt <= WALK_ATTEMPTS, "held in {WALK_ATTEMPTS} attempts");
    }
    drop(probe);
    assert!(plant.terminate().success());
    assert!(ctrl.terminate().success());
    assert_released(&p);
}
