//! `husky can-driver` and `husky can-sim` as processes (STYLE.md, "processes as processes"):
//! the real binary, twice, on four python-can `udp_multicast` buses on loopback, with the test
//! on the other side of iceoryx2 playing the controller (JointCommand out, JointState in).
//!
//! Each test has its own iceoryx2 prefix (`husky_cd<pid>_<n>_`) and its own four UDP ports.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use husky_config::Config;
use ipc_types::{Health, JOINTS, JointMode, JointState, Source, drive_status};

use common::commander::{COMMAND_PERIOD, Commander, WAIT};
use common::counter;

const BIN: &str = env!("CARGO_BIN_EXE_husky");
/// The test config's `can.quick_stop_ms` (the shipped value).
const QUICK_STOP_MS: u64 = 200;

static N: AtomicU32 = AtomicU32::new(0);

/// A test's own prefix, temp dir and UDP ports.
struct Setup {
    prefix: String,
    dir: PathBuf,
    config_path: PathBuf,
}

impl Setup {
    /// `buses`: the `[[can.bus]]` tables; `None` gives four `udp_multicast` buses on ports of
    /// this test alone.
    fn new(buses: Option<&str>) -> Self {
        let n = N.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        let prefix = format!("husky_cd{pid}_{n}_");
        let dir = std::env::temp_dir().join(format!("husky_cd{pid}_{n}"));
        std::fs::create_dir_all(&dir).expect("temp dir");
        // 24 ports per test binary (4 per test, at most 6 tests), 500 binaries side by side:
        // 20000..32000, clear of python-can's 43113 and of the ephemeral range (32768..).
        assert!(n < 6, "more tests than ports per binary");
        let base = 20000 + (pid % 500) * 24 + n * 4;
        let udp = common::udp_can_buses(base);
        let toml = format!(
            "[ipc]\nprefix = \"{prefix}\"\n\
             [realtime]\nlock_memory = false\ncan = {{ priority = 0, cpus = [] }}\n\
             [can]\nquick_stop_ms = {QUICK_STOP_MS}.0\n{}",
            buses.unwrap_or(&udp)
        );
        let config_path = dir.join("husky.toml");
        std::fs::write(&config_path, toml).expect("write config");
        Self {
            prefix,
            dir,
            config_path,
        }
    }

    fn config(&self) -> Config {
        Config::load(&[&self.config_path]).expect("test config is valid")
    }

    fn spawn(&self, name: &str, args: &[&str]) -> Proc {
        Proc::spawn(args, self.dir.join(format!("{name}.log")), WAIT)
    }

    fn sim(&self) -> Proc {
        let p = self.spawn(
            "can-sim",
            &[
                "can-sim",
                "--config",
                self.config_path.to_str().expect("utf-8"),
            ],
        );
        // The driver boots the drives at once; let the simulated ones listen first.
        p.wait_for_log("can-sim running");
        p
    }

    fn driver(&self) -> Proc {
        self.spawn(
            "can-driver",
            &[
                "can-driver",
                "--config",
                self.config_path.to_str().expect("utf-8"),
                "--prefix",
                &self.prefix,
            ],
        )
    }
}

impl Setup {
    /// Runs `husky can-driver` (with this test's config file, or with the compiled-in
    /// defaults) to completion; checks that it refused to start without a panic; its stderr.
    fn driver_refused(&self, with_config: bool) -> String {
        let mut cmd = Command::new(BIN);
        cmd.arg("can-driver").args(["--prefix", &self.prefix]);
        if with_config {
            cmd.arg("--config").arg(&self.config_path);
        }
        let out = cmd
            .env_remove("NOTIFY_SOCKET")
            .env_remove("JOURNAL_STREAM")
            .env_remove("INVOCATION_ID")
            .output()
            .expect("run husky");
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(!out.status.success(), "{err}");
        assert!(!err.contains("panicked"), "{err}");
        err
    }
}

impl Drop for Setup {
    fn drop(&mut self) {
        if let Ok(c) = Config::load(&[&self.config_path]) {
            let _ = husky_runtime::release_prefix(&c);
        }
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// A child that is killed if the test ends without stopping it.
/// A child with its log (the shared harness's).
type Proc = common::LoggedProc;

/// Distinct targets per joint, inside every joint's range.
fn targets() -> [f64; JOINTS] {
    core::array::from_fn(|j| 0.02 * (j as f64 + 1.0) * if j % 2 == 0 { 1.0 } else { -1.0 })
}

fn all(s: &JointState, flag: u32) -> bool {
    s.status.iter().all(|st| st & flag != 0)
}

fn none(s: &JointState, flag: u32) -> bool {
    s.status.iter().all(|st| st & flag == 0)
}

fn follows(s: &JointState, target: &[f64; JOINTS]) -> bool {
    s.position
        .iter()
        .zip(target)
        .all(|(p, t)| (p - t).abs() < 1e-3)
}

/// SIGTERM to the driver, then to the simulated drives: both exit 0.
fn stop_both(driver: &mut Proc, sim: &mut Proc) {
    let d = driver.terminate();
    assert!(d.success(), "can-driver: {d}\n{}", driver.log());
    let s = sim.terminate();
    assert!(s.success(), "can-sim: {s}\n{}", sim.log());
}

#[test]
fn sim_and_driver_processes_enable_twelve_drives_and_follow_joint_commands() {
    let setup = Setup::new(None);
    let mut ctl = Commander::new(&setup.config());
    let mut sim = setup.sim();
    let mut driver = setup.driver();

    let zero = [0.0; JOINTS];
    let first = ctl.command_until(
        JointMode::Track,
        &zero,
        "all 12 joints are ENABLED",
        &driver,
        |s| all(s, drive_status::ENABLED),
    );
    assert!(first.header.epoch != 0);
    assert!(none(&first, drive_status::FAULT), "{first:?}");

    let target = targets();
    let followed = ctl.command_until(
        JointMode::Track,
        &target,
        "positions follow the command",
        &driver,
        |s| follows(s, &target),
    );
    assert!(all(&followed, drive_status::ENABLED), "{followed:?}");
    assert_eq!(
        followed.header.epoch, first.header.epoch,
        "one epoch per start"
    );

    // NodeStatus at 10 Hz: healthy, counting cycles, with the bus-load line.
    let t0 = Instant::now();
    let status = loop {
        ctl.send(JointMode::Track, &target);
        let _ = ctl.states();
        if let Some(s) = ctl
            .statuses()
            .into_iter()
            .rev()
            .find(|s| s.health() == Some(Health::Ok))
        {
            break s;
        }
        assert!(
            t0.elapsed() < WAIT,
            "no healthy NodeStatus:\n{}",
            driver.log()
        );
        std::thread::sleep(COMMAND_PERIOD);
    };
    assert_eq!(status.node(), "can-driver");
    assert_eq!(status.header.source(), Some(Source::Hardware));
    assert!(
        counter(&status, "cycles").is_some_and(|c| c > 0),
        "{status:?}"
    );
    assert_eq!(counter(&status, "faults"), Some(0), "{status:?}");
    assert!(
        status.detail().contains("worst-case load"),
        "{}",
        status.detail()
    );
    assert!(status.ticks > 0);

    stop_both(&mut driver, &mut sim);
    assert!(!driver.log().contains("panicked"), "{}", driver.log());
}

#[test]
fn driver_process_holds_then_quick_stops_when_joint_commands_stop() {
    let setup = Setup::new(None);
    let mut ctl = Commander::new(&setup.config());
    let mut sim = setup.sim();
    let mut driver = setup.driver();

    let target = targets();
    ctl.command_until(
        JointMode::Track,
        &target,
        "all ENABLED and following",
        &driver,
        |s| all(s, drive_status::ENABLED) && follows(s, &target),
    );
    // Commands flowing: no quick stop anywhere.
    let flowing = ctl.command_until(JointMode::Track, &target, "a fresh sample", &driver, |_| {
        true
    });
    assert!(none(&flowing, drive_status::QUICK_STOP), "{flowing:?}");

    // The last command; then silence.
    let last_ns = husky_runtime::monotonic_ns();
    ctl.send(JointMode::Track, &target);
    let t0 = Instant::now();
    let mut held = 0;
    let quick_stopped = loop {
        let states = ctl.states();
        let mut found = None;
        for s in states {
            if !none(&s, drive_status::QUICK_STOP) {
                // Never before quick_stop_ms of silence (the bus took the command after last_ns).
                assert!(
                    s.header.stamp_ns >= last_ns + QUICK_STOP_MS * 1_000_000,
                    "quick stop {} ms after the last command",
                    (s.header.stamp_ns.saturating_sub(last_ns)) / 1_000_000
                );
            } else if s.header.stamp_ns > last_ns + 40_000_000 {
                // Past the 20 ms hold time: the drives hold the last target, still enabled.
                assert!(follows(&s, &target), "not held: {s:?}");
                if !all(&s, drive_status::ENABLED) {
                    // The NodeStatus detail names the drive problem; give it time to arrive.
                    std::thread::sleep(Duration::from_millis(300));
                    let details: Vec<String> = ctl
                        .statuses()
                        .iter()
                        .map(|x| x.detail().to_string())
                        .collect();
                    panic!("not enabled while held: {s:?}\nNodeStatus: {details:#?}");
                }
                held += 1;
            }
            if all(&s, drive_status::QUICK_STOP) {
                found = Some(s);
                break;
            }
        }
        if let Some(s) = found {
            break s;
        }
        assert!(
            t0.elapsed() < WAIT,
            "no QUICK_STOP on all 12 joints:\n{}",
            driver.log()
        );
        std::thread::sleep(Duration::from_millis(2));
    };
    assert!(held > 0, "no sample seen in the hold window");
    assert!(
        none(&quick_stopped, drive_status::ENABLED),
        "{quick_stopped:?}"
    );

    // NodeStatus says so.
    let t0 = Instant::now();
    loop {
        if ctl.statuses().iter().any(|s| {
            counter(s, "watchdog_quick_stops").is_some_and(|c| c > 0)
                && s.detail().contains("quick-stopped")
        }) {
            break;
        }
        assert!(
            t0.elapsed() < WAIT,
            "no NodeStatus with the quick stop:\n{}",
            driver.log()
        );
        std::thread::sleep(Duration::from_millis(20));
    }

    stop_both(&mut driver, &mut sim);
}

#[test]
fn driver_refuses_a_configuration_over_the_bus_load_limit_naming_the_numbers() {
    let buses: String = (0..4)
        .map(|i| {
            format!("[[can.bus]]\ninterface = \"can{i}\"\nbitrate = 1000000\ncycle_hz = 2000.0\n")
        })
        .collect();
    let setup = Setup::new(Some(&buses));
    let err = setup.driver_refused(true);
    // 3 drives: SYNC + 3 x (RPDO1 + TPDO1) = 55 + 6 * 115 = 745 worst-case bits per cycle,
    // x 2000 Hz, + 3 heartbeats of 65 bits every 100 ms = 1,491,950 bit/s on 1 Mbit/s.
    for needle in [
        "can.bus[0]",
        "2000 Hz",
        "1000000 bit/s",
        "149.2 %",
        "limit of 70 %",
    ] {
        assert!(err.contains(needle), "{needle:?} not in: {err}");
    }
}

#[test]
fn driver_with_the_default_config_and_no_kernel_can_names_can0_and_exits_non_zero() {
    if Path::new("/sys/class/net/can0").exists() {
        eprintln!("skipped: this machine has can0; the test is for a machine without CAN");
        return;
    }
    let setup = Setup::new(Some(""));
    let err = setup.driver_refused(false);
    let line = err
        .lines()
        .find(|l| l.starts_with("husky can-driver:"))
        .unwrap_or_else(|| panic!("no error line in: {err}"));
    assert!(line.contains("can0"), "{line}");
    assert!(line.contains("SocketCAN"), "{line}");
}

#[test]
fn driver_refuses_to_start_while_another_process_publishes_joint_state() {
    let setup = Setup::new(None);
    let config = setup.config();
    let node = husky_runtime::create_node(&config, "test-plant").expect("node");
    let _plant =
        ipc_types::publisher(&ipc_types::joint_state(&node).expect("channel")).expect("publisher");
    let err = setup.driver_refused(true);
    assert!(err.contains("husky/plant/joint_state"), "{err}");
    assert!(err.contains("already has a publisher"), "{err}");
}
