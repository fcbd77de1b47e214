//! The robot's own path, closed in simulation (docs/hil.md): `husky run --hil` brings up the
//! controller, `husky robot-sim` (the plant behind simulated ELMO drives on four python-can
//! `udp_multicast` buses and a simulated Pixhawk on MAVLink UDP), and the real `husky
//! can-driver` and `husky mavlink-bridge` against it. The test watches from outside: iceoryx2
//! (JointState, BodyState, NodeStatus) and the CAN buses themselves (a listener on the
//! multicast group, as a CAN analyser on the wire).
//!
//! Each test has its own iceoryx2 prefix (`husky_hil<pid>_<n>_`), its own four CAN UDP ports
//! and MAVLink port.

mod common;

use std::collections::HashMap;
use std::io::Read;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use husky_can_driver::transport::CanTransport;
use husky_can_driver::transport::udp_multicast::{UdpMulticastConfig, UdpMulticastTransport};
use husky_config::Config;
use ipc_types::{BodyState, JointState, NodeStatus, Source};

use common::counter;

const BIN: &str = env!("CARGO_BIN_EXE_husky");
/// Only to stop a hung test, never a performance bound.
const PATIENCE: Duration = Duration::from_secs(120);

static N: AtomicU32 = AtomicU32::new(0);

struct Setup {
    prefix: String,
    dir: PathBuf,
    config_path: PathBuf,
    can_base: u32,
}

impl Setup {
    fn new() -> Self {
        let n = N.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        let prefix = format!("husky_hil{pid}_{n}_");
        let dir = std::env::temp_dir().join(format!("husky_hil{pid}_{n}"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("temp dir");
        // 5 ports per test (4 CAN buses + MAVLink), at most 4 tests per binary, 500 binaries
        // side by side: 10000..20000, clear of the CAN process tests' 20000.. and of the
        // ephemeral range.
        assert!(n < 4, "more tests than ports");
        let base = 10000 + (pid % 500) * 20 + n * 5;
        let config_path = common::write_hil_config(&dir, &prefix, base);
        Self {
            prefix,
            dir,
            config_path,
            can_base: base,
        }
    }

    fn config(&self) -> Config {
        Config::load(&[&self.config_path]).expect("test config is valid")
    }

    /// `husky run --hil` with `args`, stdout piped, stderr into a file.
    fn run(&self, args: &[&str]) -> Run {
        let log = self.dir.join("run.log");
        let child = Command::new(BIN)
            .args(["run", "--hil", "--no-record", "--json"])
            .args(["--config", self.config_path.to_str().expect("utf-8")])
            .args(["--prefix", &self.prefix])
            .args(args)
            .env_remove("NOTIFY_SOCKET")
            .env_remove("WATCHDOG_USEC")
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&log).expect("log"))
            .spawn()
            .expect("spawn husky run --hil");
        Run { child, log }
    }
}

impl Setup {
    /// `husky <args>` with this test's config and prefix, stderr into `<dir>/<args[0]>.log`.
    fn spawn(&self, args: &[&str]) -> common::Proc {
        let log = self.dir.join(format!("{}.log", args[0]));
        let child = Command::new(BIN)
            .args(args)
            .args(["--config", self.config_path.to_str().expect("utf-8")])
            .args(["--prefix", &self.prefix])
            .env_remove("NOTIFY_SOCKET")
            .env_remove("WATCHDOG_USEC")
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).expect("log"))
            .spawn()
            .unwrap_or_else(|e| panic!("spawn husky {args:?}: {e}"));
        common::Proc(child)
    }

    /// Every log of the test's processes, for assertion messages.
    fn logs(&self) -> String {
        let mut out = String::new();
        for n in [
            "controller",
            "plant-sim",
            "robot-sim",
            "can-driver",
            "mavlink-bridge",
        ] {
            if let Ok(t) = std::fs::read_to_string(self.dir.join(format!("{n}.log"))) {
                out.push_str(&format!("--- {n}\n{t}"));
            }
        }
        out
    }

    /// `husky cmd <args>`; panics unless it confirms.
    fn cmd(&self, args: &[&str]) {
        let o = Command::new(BIN)
            .arg("cmd")
            .args(args)
            .args(["--config", self.config_path.to_str().expect("utf-8")])
            .args(["--prefix", &self.prefix])
            .output()
            .expect("husky cmd");
        assert!(
            o.status.success(),
            "husky cmd {args:?}: {}\n{}",
            common::text(&o),
            self.logs()
        );
    }
}

impl Drop for Setup {
    fn drop(&mut self) {
        let _ = husky_runtime::release_prefix(&self.config());
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

struct Run {
    child: Child,
    log: PathBuf,
}

impl Run {
    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Waits for the exit; (success, stdout as JSON).
    fn finish(&mut self) -> (bool, serde_json::Value) {
        let until = Instant::now() + PATIENCE;
        let status = loop {
            if let Some(s) = self.child.try_wait().expect("wait") {
                break s;
            }
            assert!(
                Instant::now() < until,
                "husky run did not end:\n{}",
                self.log()
            );
            std::thread::sleep(Duration::from_millis(20));
        };
        let mut out = String::new();
        let _ = self
            .child
            .stdout
            .take()
            .expect("stdout")
            .read_to_string(&mut out);
        let v = serde_json::from_str(&out)
            .unwrap_or_else(|e| panic!("no JSON ({e}): {out}\n{}", self.log()));
        (status.success(), v)
    }

    /// The pid of the run's child running `husky <name>`.
    fn child_pid(&self, name: &str) -> Option<i32> {
        let me = self.child.id();
        let kids = std::fs::read_to_string(format!("/proc/{me}/task/{me}/children")).ok()?;
        kids.split_whitespace()
            .filter_map(|p| p.parse::<i32>().ok())
            .find(|p| {
                std::fs::read(format!("/proc/{p}/cmdline"))
                    .is_ok_and(|c| c.split(|b| *b == 0).any(|a| a == name.as_bytes()))
            })
    }
}

impl Drop for Run {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            // SIGTERM: the run stops its children.
            // SAFETY: kill(2) on our own, unreaped child.
            unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
            let _ = self.child.wait();
        }
    }
}

/// What the test sees on iceoryx2 while the run goes on.
#[derive(Debug, Default)]
struct Seen {
    joint_states: u64,
    joint_sources: Vec<u32>,
    body_states: u64,
    body_sources: Vec<u32>,
    status: HashMap<&'static str, NodeStatus>,
    /// The most drives robot-sim reported enabled at once (the CAN driver disables them when
    /// it stops, before robot-sim's own last status).
    robot_drives_enabled_max: u64,
    /// robot-sim's first status with its drives enabled (the walk's clock has started).
    robot_first: Option<NodeStatus>,
    /// The stamp (CLOCK_MONOTONIC) of the controller's first Walking tick.
    walk_from_ns: Option<u64>,
}

fn watch(config: &Config, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<Seen> {
    let config = config.clone();
    std::thread::spawn(move || {
        let node = husky_runtime::create_node(&config, "hil-test").expect("node");
        let js =
            ipc_types::subscriber(&ipc_types::joint_state(&node).expect("ch"), 64).expect("sub");
        let bs =
            ipc_types::subscriber(&ipc_types::body_state(&node).expect("ch"), 64).expect("sub");
        let tel = ipc_types::subscriber(&ipc_types::controller_telemetry(&node).expect("ch"), 256)
            .expect("sub");
        let names = ["can-driver", "mavlink-bridge", "robot-sim"];
        let st: Vec<_> = names
            .iter()
            .map(|n| {
                ipc_types::subscriber(&ipc_types::node_status(&node, n).expect("ch"), 4)
                    .expect("sub")
            })
            .collect();
        let mut seen = Seen::default();
        while !stop.load(Ordering::Acquire) {
            while let Ok(Some(s)) = js.receive() {
                let s: JointState = *s.payload();
                seen.joint_states += 1;
                if !seen.joint_sources.contains(&s.header.source) {
                    seen.joint_sources.push(s.header.source);
                }
            }
            while let Ok(Some(t)) = tel.receive() {
                let t = t.payload();
                if seen.walk_from_ns.is_none()
                    && t.mode() == Some(ipc_types::ControllerMode::Walking)
                {
                    seen.walk_from_ns = Some(t.header.stamp_ns);
                }
            }
            while let Ok(Some(s)) = bs.receive() {
                let s: BodyState = *s.payload();
                seen.body_states += 1;
                if !seen.body_sources.contains(&s.header.source) {
                    seen.body_sources.push(s.header.source);
                }
            }
            for (n, sub) in names.iter().zip(&st) {
                let mut newest = None;
                ipc_types::drain_newest(sub, &mut newest);
                // The last status before Stopping (the counters of the run).
                if let Some(s) = newest
                    && s.health() != Some(ipc_types::Health::Stopping)
                {
                    if *n == "robot-sim" {
                        let e = counter(&s, "drives_enabled").unwrap_or(0);
                        seen.robot_drives_enabled_max = seen.robot_drives_enabled_max.max(e);
                        if e == 12 && seen.robot_first.is_none() {
                            seen.robot_first = Some(s);
                        }
                    }
                    seen.status.insert(n, s);
                }
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        seen
    })
}

/// A CAN analyser on every bus: (time, frame) of every frame on the wire.
type Wire = Arc<Mutex<Vec<(usize, u64, husky_can_driver::CanFrame)>>>;

fn listen(config: &Config, stop: Arc<AtomicBool>) -> (Wire, Vec<std::thread::JoinHandle<()>>) {
    let wire: Wire = Arc::new(Mutex::new(Vec::new()));
    let buses = husky_can_driver::bus_configs(config).expect("buses");
    let mut handles = Vec::new();
    for b in buses {
        let husky_can_driver::TransportSpec::UdpMulticast { group, port } = b.transport else {
            panic!("the test buses are udp_multicast");
        };
        let mut t = UdpMulticastTransport::open(
            &format!("spy{}", b.bus),
            UdpMulticastConfig::loopback(group, port),
        )
        .expect("listener");
        let (wire, stop) = (Arc::clone(&wire), Arc::clone(&stop));
        handles.push(std::thread::spawn(move || {
            while !stop.load(Ordering::Acquire) {
                if let Ok(Some(f)) = t.recv_timeout(Duration::from_millis(20)) {
                    let now = husky_runtime::monotonic_ns();
                    wire.lock().expect("wire").push((b.bus, now, f));
                }
            }
        }));
    }
    (wire, handles)
}

/// Walks the paper's scenario through the hardware path for a few seconds: it walks (distance,
/// no hold once the walk started), JointState and BodyState came from the drivers (source
/// Hardware), the drivers' and the robot's counters show no errors. And the drives, which
/// power on at a standing leg's angles (not zero), are never commanded a target far from where
/// they are at any cycle after enable. And the run reports the latency of the three paths
/// ([`check_latency`]).
#[test]
fn the_stack_walks_through_can_and_mavlink_and_no_target_jumps() {
    let s = Setup::new();
    let config = s.config();
    let stop = Arc::new(AtomicBool::new(false));
    let watcher = watch(&config, Arc::clone(&stop));
    let (wire, spies) = listen(&config, Arc::clone(&stop));
    let mut run = s.run(&["--duration", "4"]);
    let (ok, v) = run.finish();
    stop.store(true, Ordering::Release);
    let seen = watcher.join().expect("watcher");
    for h in spies {
        h.join().expect("spy");
    }
    let log = run.log();
    assert!(ok, "husky run --hil failed:\n{log}");
    // Before the walk's checks: the figures do not depend on how well it walked.
    check_latency(&v, &log);

    check_loops(&v, &log);

    // It walked: the whole 4 s after the stand, no hold.
    let sum = &v["summary"];
    let distance = sum["distance_m"].as_f64().expect("distance");
    let holds = v["holds"].as_array().expect("holds");
    assert!(holds.is_empty(), "held: {holds:?}\n{log}");
    assert!(distance > 0.4, "walked {distance} m\n{v}\n{log}");

    // The controller's inputs came from the drivers, never from a simulated plant.
    assert!(seen.joint_states > 1000, "{seen:?}");
    assert!(seen.body_states > 500, "{seen:?}");
    assert_eq!(seen.joint_sources, [Source::Hardware as u32], "{seen:?}");
    assert_eq!(seen.body_sources, [Source::Hardware as u32], "{seen:?}");

    // No errors in the drivers' and the robot's counters.
    let can = seen.status.get("can-driver").expect("can-driver status");
    for c in [
        "boot_failures",
        "heartbeat_losses",
        "emcy",
        "faults",
        "rejected_commands",
        "watchdog_quick_stops",
        "frame_errors",
    ] {
        assert_eq!(counter(can, c), Some(0), "can-driver {c}: {can:?}");
    }
    let robot = seen.status.get("robot-sim").expect("robot-sim status");
    for c in ["drives_faulted", "can_errors", "mavlink_errors"] {
        assert_eq!(counter(robot, c), Some(0), "robot-sim {c}: {robot:?}");
    }
    assert_eq!(seen.robot_drives_enabled_max, 12, "{robot:?}");
    // robot-sim's physics kept the wall clock: between its first status with the drives enabled
    // and its last, the physics ticks stepped plus those it let slip (stalls over 4 ms) make
    // the wall time that passed, whatever its loop's overruns (an overrun that paused the
    // physics ran the world in slow motion: it tipped the robot over).
    let first = seen
        .robot_first
        .as_ref()
        .expect("robot-sim status with drives enabled");
    let ticks = |s: &NodeStatus| {
        counter(s, "sim_ticks").expect("sim_ticks") + counter(s, "ticks_slipped").expect("slipped")
    };
    let period_ns = 1e9 / config.sim.rate_hz;
    let wall = (robot.header.stamp_ns - first.header.stamp_ns) as f64 / period_ns;
    let stepped = (ticks(robot) - ticks(first)) as f64;
    assert!(
        wall > 4000.0 && (stepped - wall).abs() <= 0.01 * wall + 20.0,
        "{stepped} physics ticks (with slips) in {wall:.0} periods of wall time: {robot:?}"
    );
    eprintln!(
        "robot-sim: {stepped} physics ticks in {wall:.0} periods of wall time, {} caught up, {} slipped",
        counter(robot, "ticks_caught_up").unwrap_or(0),
        counter(robot, "ticks_slipped").unwrap_or(0)
    );
    let bridge = seen.status.get("mavlink-bridge").expect("bridge status");
    assert_ne!(
        bridge.health(),
        Some(ipc_types::Health::Fault),
        "{bridge:?}"
    );

    // The targets on the wire: from the first TPDO1 that reports Operation Enabled on, every
    // RPDO1 target is within STEP_RAD of the drive's last reported actual position. The joints
    // start at a standing leg's angles (knee 0.2+ rad): a master that enabled at 0 or at a
    // stale target would show a step of tenths of a radian here.
    let walk_from = seen
        .walk_from_ns
        .expect("the controller's telemetry showed the walk");
    let (checked, worst, walking, knee) = assert_no_target_jumps(&config, &wire, walk_from, 1000);
    eprintln!(
        "hil: walked {distance:.3} m; {checked} targets after enable, the largest {worst:.4} rad \
         from the actual position before the walk (bound {STEP_RAD}), {walking:.4} rad while \
         walking (bound {WALK_STEP_RAD}); FR knee started at {knee:.3} rad"
    );
    let _ = s.can_base;
}

/// No commanded target further than this from the drive's actual position after enable, until
/// the walk starts: where a jump shows (a master that enabled at 0 or at a stale target is
/// tenths of a radian away).
const STEP_RAD: f64 = 0.05;
/// The same while walking: a knee moves at up to 5.5 rad/s, the target reaches the drive 3-4 ms
/// after the command and this 2-core machine stalls the loops for up to ~40 ms now and then
/// (the latency figures' maxima), so the last reported actual position lags a moving target by
/// up to ~0.2 rad; still well below the jump of an enable at the wrong place (0.63 rad for a
/// knee).
const WALK_STEP_RAD: f64 = 0.3;

/// What the wire shows about the targets after enable.
struct Steps {
    /// RPDO1 targets checked.
    checked: u64,
    /// The largest distance of a target from its drive's last reported actual position once the
    /// drive reported Operation Enabled, before `walk_from_ns` and from then on, rad.
    worst: f64,
    worst_walking: f64,
    /// Each node's first reported position, counts.
    first_actual: HashMap<u8, i32>,
    /// Each node's scaling.
    scaling: HashMap<u8, husky_can_driver::units::JointScaling>,
}

/// Over the frames on the wire (frames stamped `walk_from_ns` or later count as walking).
fn target_steps(config: &Config, wire: &Wire, walk_from_ns: u64) -> Steps {
    let buses = husky_can_driver::bus_configs(config).expect("buses");
    let scaling: HashMap<u8, husky_can_driver::units::JointScaling> = buses
        .iter()
        .flat_map(|b| b.drives.iter().map(|d| (d.node.get(), d.scaling)))
        .collect();
    let frames = wire.lock().expect("wire");
    let mut actual: HashMap<u8, (bool, i32)> = HashMap::new();
    let mut checked = 0u64;
    let mut worst = 0.0f64;
    let mut worst_walking = 0.0f64;
    let mut first_actual: HashMap<u8, i32> = HashMap::new();
    for (_, at, f) in frames.iter() {
        let id = f.id().raw();
        let d = f.data();
        match id {
            0x181..=0x18C if d.len() >= 6 => {
                let node = (id - 0x180) as u8;
                let sw = u16::from_le_bytes([d[0], d[1]]);
                let pos = i32::from_le_bytes([d[2], d[3], d[4], d[5]]);
                first_actual.entry(node).or_insert(pos);
                let enabled = sw & 0x6F == 0x27;
                let e = actual.entry(node).or_insert((false, pos));
                *e = (e.0 || enabled, pos);
            }
            0x201..=0x20C if d.len() >= 6 => {
                let node = (id - 0x200) as u8;
                let target = i32::from_le_bytes([d[2], d[3], d[4], d[5]]);
                if let Some((true, pos)) = actual.get(&node) {
                    let s = scaling[&node];
                    let step = (s.counts_to_rad(target) - s.counts_to_rad(*pos)).abs();
                    if *at >= walk_from_ns {
                        worst_walking = worst_walking.max(step);
                    } else {
                        worst = worst.max(step);
                    }
                    checked += 1;
                }
            }
            _ => {}
        }
    }
    Steps {
        checked,
        worst,
        worst_walking,
        first_actual,
        scaling,
    }
}

/// The run's `loops`: the controller's and robot-sim's loops as their statuses gave them, and
/// the warning under the summary exactly when one of them did not keep its rate. Whether one
/// did is the machine's doing; what is checked is that the figures and the warning agree.
fn check_loops(v: &serde_json::Value, log: &str) {
    let loops = v["loops"].as_array().expect("loops");
    let names: Vec<&str> = loops
        .iter()
        .map(|l| l["node"].as_str().expect("node"))
        .collect();
    assert_eq!(names, ["controller", "robot-sim"], "{v}");
    let mut trouble = false;
    for l in loops {
        let ticks = l["ticks"].as_u64().expect("ticks");
        let overruns = l["overruns"].as_u64().expect("overruns");
        assert!(ticks > 4000 && l["windows"].as_u64() > Some(10), "{l}");
        assert!(l["compute_p50_us_median"].as_f64() > Some(0.0), "{l}");
        trouble |= overruns as f64 > 0.001 * ticks as f64;
    }
    let robot = &loops[1];
    let caught_up = robot["ticks_caught_up"].as_u64().expect("ticks_caught_up");
    let sim_ticks = robot["sim_ticks"].as_u64().expect("sim_ticks");
    assert!(sim_ticks > 4000, "{robot}");
    trouble |= caught_up as f64 > 0.01 * sim_ticks as f64;
    assert_eq!(
        log.contains("the machine did not keep the loops' rate"),
        trouble,
        "{loops:?}\n{log}"
    );
}

/// The latency figures of `husky run --hil --json` (docs/hil.md, "Latency"): each of the three
/// paths is there with hundreds of measured arrivals, positive figures and p50 <= p99 <= max.
/// The upper bound is a sanity bound (a latency of seconds is a matching error), not a
/// performance bound: the figures themselves are in docs/hil.md and the notes.
fn check_latency(v: &serde_json::Value, log: &str) {
    const SANITY_US: f64 = 5e6;
    let l = &v["latency"];
    assert_eq!(l["bin_us"].as_f64(), Some(10.0), "{l}\n{log}");
    // Path 1 is measured per bus (4 per command) at 500 Hz, the attitude at 250 Hz, the
    // thrust at the bridge's 100 Hz (the thrust changes with each BodyState, but a value the
    // bridge resends or that two runs of commands share is left out), over the stand and the
    // walk, also when the walk ends early in a hold (the figures do not depend on it).
    for (path, min_count) in [
        ("joint_command_to_drive", 1000),
        ("attitude_to_tick", 300),
        ("thrust_command_to_fan", 100),
    ] {
        let f = &l[path]["latency"];
        let get = |k: &str| {
            f[k].as_f64()
                .unwrap_or_else(|| panic!("{path}.{k} missing: {l}\n{log}"))
        };
        let (count, p50, p99, max) = (get("count"), get("p50_us"), get("p99_us"), get("max_us"));
        assert!(
            count >= f64::from(min_count),
            "{path}: {count} measured: {l}"
        );
        assert!(p50 > 0.0 && p50 <= p99 && p99 <= max, "{path}: {f}");
        assert!(max < SANITY_US, "{path}: max {max} us (sanity bound): {l}");
        eprintln!("hil latency {path}: n {count} p50 {p50} us p99 {p99} us max {max} us");
    }
}

/// The wire's targets within the bounds (STEP_RAD until `walk_from_ns`, WALK_STEP_RAD after),
/// at least `per_drive` checked per drive, and the FR knee powered on away from zero (a standing
/// leg's angle). Returns (targets checked, worst before the walk, worst while walking, the FR
/// knee's first angle).
fn assert_no_target_jumps(
    config: &Config,
    wire: &Wire,
    walk_from_ns: u64,
    per_drive: u64,
) -> (u64, f64, f64, f64) {
    let st = target_steps(config, wire, walk_from_ns);
    let (checked, worst, walking) = (st.checked, st.worst, st.worst_walking);
    assert!(checked > 12 * per_drive, "{checked} targets checked");
    assert!(
        worst <= STEP_RAD,
        "a target {worst} rad from the actual position before the walk"
    );
    assert!(
        walking <= WALK_STEP_RAD,
        "a target {walking} rad from the actual position while walking"
    );
    let knee = st.scaling[&3].counts_to_rad(st.first_actual[&3]);
    assert!(knee.abs() > 0.2, "knee of FR started at {knee} rad");
    (checked, worst, walking, knee)
}

/// Waits until the run's controller walks; returns the pid of its `husky robot-sim`.
fn walking(run: &Run, config: &Config) -> i32 {
    let until = Instant::now() + PATIENCE;
    while run.child_pid("robot-sim").is_none() {
        assert!(Instant::now() < until, "no robot-sim:\n{}", run.log());
        std::thread::sleep(Duration::from_millis(20));
    }
    let robot = run.child_pid("robot-sim").expect("robot-sim");
    let node = husky_runtime::create_node(config, "hil-watch").expect("node");
    let tel = ipc_types::subscriber(&ipc_types::controller_telemetry(&node).expect("ch"), 256)
        .expect("sub");
    let mut walking = false;
    while !walking {
        assert!(Instant::now() < until, "never walked:\n{}", run.log());
        while let Ok(Some(t)) = tel.receive() {
            walking |= t.payload().mode() == Some(ipc_types::ControllerMode::Walking);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    robot
}

/// A Pixhawk that stops talking while the robot walks (SIGUSR2 to `husky robot-sim`: the
/// simulated Pixhawk sends nothing more): the bridge's BodyState stops or goes invalid, and the
/// controller holds.
#[test]
fn a_pixhawk_that_stops_talking_puts_the_controller_in_hold() {
    let s = Setup::new();
    let mut run = s.run(&["--duration", "4"]);
    let robot = walking(&run, &s.config());
    std::thread::sleep(Duration::from_millis(500));
    // SAFETY: kill(2) on a child of our own run.
    assert_eq!(unsafe { libc::kill(robot, libc::SIGUSR2) }, 0);
    let (_, v) = run.finish();
    let holds = v["holds"].as_array().expect("holds");
    assert!(!holds.is_empty(), "no hold:\n{v}\n{}", run.log());
    let names = holds[0]["names"].as_str().expect("names");
    assert!(names.contains("BODY"), "{names}\n{}", run.log());
}

/// A drive that faults while the robot walks (SIGUSR1 to `husky robot-sim`: EMCY and CiA 402
/// Fault, as a real ELMO over-current): the CAN driver reports it in JointState, and the
/// controller holds with DRIVE_FAULT.
#[test]
fn a_faulted_drive_on_the_simulated_robot_puts_the_controller_in_hold() {
    let s = Setup::new();
    let mut run = s.run(&["--duration", "4"]);
    let robot = walking(&run, &s.config());
    std::thread::sleep(Duration::from_millis(500));
    // SAFETY: kill(2) on a child of our own run.
    assert_eq!(unsafe { libc::kill(robot, libc::SIGUSR1) }, 0);
    let (_, v) = run.finish();
    let holds = v["holds"].as_array().expect("holds");
    assert!(!holds.is_empty(), "no hold:\n{v}\n{}", run.log());
    let names = holds[0]["names"].as_str().expect("names");
    assert!(names.contains("DRIVE_FAULT"), "{names}\n{}", run.log());
    assert!(
        run.log().contains("the controller holds (DRIVE_FAULT"),
        "{}",
        run.log()
    );
}

/// The hot swap into the robot's own path while the controller runs: it walks on plant-sim,
/// plant-sim goes, robot-sim and the real drivers come. The controller holds, takes the drivers'
/// new epoch (source Hardware), does not stand before an operator's Stand, and then stands and
/// walks on the hardware path. From the first enable on no target on the wire is more than
/// STEP_RAD from its drive's actual position: the drives power on at a standing leg's angles,
/// not where the controller last held the legs on plant-sim (mid-stride).
#[test]
fn a_hot_swap_from_plant_sim_into_the_drivers_holds_stands_only_when_told_and_never_jumps() {
    use ipc_types::ControllerMode as M;
    let s = Setup::new();
    let config = s.config();
    let stop = Arc::new(AtomicBool::new(false));
    let (wire, spies) = listen(&config, Arc::clone(&stop));
    let mut tel = common::Telemetry::open(&config, PATIENCE);
    let logs = || s.logs();

    let mut controller = s.spawn(&["controller"]);
    let mut plant = s.spawn(&["plant-sim"]);
    tel.wait("fresh inputs from plant-sim", logs, |(_, src, _)| {
        src == Source::Sim as u32
    });
    s.cmd(&["--mode", "stand"]);
    tel.wait("standing on plant-sim", logs, |(m, _, _)| {
        matches!(m, Some(M::Standing | M::Walking))
    });
    s.cmd(&["--mode", "walk", "--vx", "0.2"]);
    tel.wait("walking on plant-sim", logs, |(m, _, _)| {
        m == Some(M::Walking)
    });
    // Mid-stride: the legs are where no drive powers on.
    std::thread::sleep(Duration::from_millis(1300));
    let sim_epoch = tel.newest.expect("telemetry").2;

    // plant-sim out.
    assert!(plant.terminate().success(), "plant-sim:\n{}", logs());
    tel.wait("holding without a plant", logs, |(m, _, _)| {
        m == Some(M::Hold)
    });

    // The simulated robot and the real drivers in (robot-sim first: its drives must listen
    // when the driver boots them).
    let mut robot = s.spawn(&["robot-sim"]);
    std::thread::sleep(Duration::from_millis(500));
    let mut can = s.spawn(&["can-driver"]);
    let mut bridge = s.spawn(&["mavlink-bridge"]);
    tel.wait("on the drivers' epoch", logs, |(_, src, epoch)| {
        src == Source::Hardware as u32 && epoch != sim_epoch
    });
    // Fresh inputs from the hardware path for 2 s, and no operator: it stays in Hold.
    let seen = tel.modes_for(Duration::from_secs(2));
    assert!(
        seen.iter().all(|m| *m == Some(M::Hold)),
        "moved without an operator: {seen:?}\n{}",
        logs()
    );

    // Told: it stands and walks through CAN and MAVLink.
    s.cmd(&["--mode", "stand"]);
    tel.wait("standing on the drivers", logs, |(m, _, _)| {
        matches!(m, Some(M::Standing | M::Walking))
    });
    std::thread::sleep(Duration::from_millis(1500));
    tel.poll();
    let walk_from = husky_runtime::monotonic_ns();
    s.cmd(&["--mode", "walk", "--vx", "0.2"]);
    tel.wait("walking on the drivers", logs, |(m, _, _)| {
        m == Some(M::Walking)
    });
    let walked = tel.modes_for(Duration::from_secs(2));
    assert!(
        walked.iter().all(|m| *m == Some(M::Walking)),
        "the walk on the drivers: {walked:?}\n{}",
        logs()
    );

    for p in [&mut bridge, &mut can, &mut robot, &mut controller] {
        p.terminate();
    }
    stop.store(true, Ordering::Release);
    for h in spies {
        h.join().expect("spy");
    }
    let (checked, worst, walking, _) = assert_no_target_jumps(&config, &wire, walk_from, 500);
    eprintln!(
        "hot swap: {checked} targets after enable, the largest {worst:.4} rad from the actual \
         before the walk, {walking:.4} rad while walking"
    );
}
