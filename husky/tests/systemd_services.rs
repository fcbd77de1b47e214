//! The services as systemd runs them (issue 8), without systemd: every unit's process started
//! the way its unit starts it (`husky <subcommand> --config FILE`), with `NOTIFY_SOCKET` on a
//! datagram socket of the test's own and `WATCHDOG_USEC` set as `WatchdogSec=` sets it; and the
//! hot swap as `systemctl start husky-hw.target` performs it (the Conflicts= stop the simulated
//! plant, the target starts the drivers), against simulated ELMO drives (`husky can-sim`, python-can
//! `udp_multicast` on loopback) and a fake Pixhawk (pymavlink).
//!
//! The recorder runs through the swap (it is part of neither target) and its one recording holds
//! the simulated plant's epoch, then the hardware's.
//!
//! Each test has its own iceoryx2 prefix (`husky_sd<pid>_<n>_`), temp dir and UDP ports, and
//! releases the prefix at the end. Timing checks are on the ping *spacing* (the median, which
//! load cannot move much), never on how long a test takes.

mod common;
#[path = "../../drivers/mavlink-bridge/tests/peer/mod.rs"]
mod peer;

use std::os::unix::net::UnixDatagram;
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

use ipc_types::{ControllerMode, ControllerTelemetry, Source, Sub, hold_reason};

const BIN: &str = env!("CARGO_BIN_EXE_husky");
/// A bound on a hang only (two shared cores, other builds running), never a speed bound.
const PATIENCE: Duration = Duration::from_secs(60);
/// `WATCHDOG_USEC` the tests give: `WatchdogSec=1s`, as in every unit.
const WATCHDOG_USEC: u64 = 1_000_000;

static N: AtomicU32 = AtomicU32::new(0);

/// A test's own temp dir, config file (with its iceoryx2 prefix) and UDP ports.
struct Setup {
    dir: PathBuf,
    config_path: PathBuf,
}

impl Setup {
    /// `extra`: TOML appended to the test config (after the `[ipc]`, `[realtime]` and CAN buses).
    fn new(extra: &str) -> Self {
        let n = N.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        let prefix = format!("husky_sd{pid}_{n}_");
        let dir = std::env::temp_dir().join(format!("husky_sd{pid}_{n}"));
        std::fs::create_dir_all(&dir).expect("temp dir");
        // 8 tests x 4 ports per binary, 300 binaries side by side: 10000..19600, clear of the
        // CAN process tests' 20000.., python-can's 43113 and the ephemeral range (32768..).
        assert!(n < 8, "more tests than ports per binary");
        let base = 10000 + (pid % 300) * 32 + n * 4;
        let buses = common::udp_can_buses(base);
        // Real-time scheduling off: the test runs beside other tests on two cores. The units'
        // real-time settings are checked by systemd-analyze in systemd_units.rs.
        let toml = format!(
            "[ipc]\nprefix = \"{prefix}\"\n\
             [realtime]\nlock_memory = false\n\
             controller = {{ priority = 0, cpus = [] }}\nplant = {{ priority = 0, cpus = [] }}\n\
             can = {{ priority = 0, cpus = [] }}\nmavlink = {{ priority = 0, cpus = [] }}\n\
             {extra}\n{buses}"
        );
        let config_path = dir.join("husky.toml");
        std::fs::write(&config_path, toml).expect("write config");
        Self { dir, config_path }
    }

    fn config(&self) -> husky_config::Config {
        husky_config::Config::load(&[&self.config_path]).expect("test config is valid")
    }

    /// Starts `husky <args> --config FILE` as its unit does, with a notify socket of its own.
    fn service(&self, name: &str, args: &[&str]) -> Service {
        let notify_path = self.dir.join(format!("{name}.notify"));
        let _ = std::fs::remove_file(&notify_path);
        let socket = UnixDatagram::bind(&notify_path).expect("bind the notify socket");
        let (tx, notify) = channel();
        // Read as it arrives: the socket's queue is short, unread pings would crowd out
        // STOPPING=1.
        std::thread::spawn(move || {
            let mut buf = [0u8; 512];
            while let Ok(n) = socket.recv(&mut buf) {
                let msg = String::from_utf8_lossy(&buf[..n]).into_owned();
                for line in msg.lines() {
                    if tx.send((Instant::now(), line.to_string())).is_err() {
                        return;
                    }
                }
            }
        });
        let log = self.dir.join(format!("{name}.log"));
        let child = Command::new(BIN)
            .args(args)
            .arg("--config")
            .arg(&self.config_path)
            .env("NOTIFY_SOCKET", &notify_path)
            .env("WATCHDOG_USEC", WATCHDOG_USEC.to_string())
            .env_remove("WATCHDOG_PID")
            .env_remove("JOURNAL_STREAM")
            .env_remove("INVOCATION_ID")
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).expect("log file"))
            .spawn()
            .unwrap_or_else(|e| panic!("start husky {args:?}: {e}"));
        Service {
            name: name.to_string(),
            child,
            notify,
            log,
        }
    }

    /// `husky can-sim`: simulated ELMO drives on the test's buses, once they listen (the CAN
    /// driver boots the drives at once).
    fn drives(&self) -> Service {
        let drives = self.plain("can-sim", &["can-sim"]);
        let t0 = Instant::now();
        while !drives.log().contains("can-sim running") {
            assert!(
                t0.elapsed() < PATIENCE,
                "can-sim did not start\n{}",
                drives.log()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        drives
    }

    /// `husky cmd --mode stand --config FILE`: the operator's Stand (the controller is passive
    /// after a start, a Hold or a new epoch until one).
    fn stand(&self) {
        let o = Command::new(BIN)
            .args(["cmd", "--mode", "stand", "--config"])
            .arg(&self.config_path)
            .env_remove("NOTIFY_SOCKET")
            .stdin(Stdio::null())
            .output()
            .expect("husky cmd");
        assert!(
            o.status.success(),
            "husky cmd --mode stand: {:?}\n{}",
            o.status,
            String::from_utf8_lossy(&o.stderr)
        );
    }

    /// A process that is not a unit here (the simulated drives stand in for the hardware).
    fn plain(&self, name: &str, args: &[&str]) -> Service {
        let mut s = self.service(name, args);
        s.name = format!("{name} (no unit)");
        s
    }
}

impl Drop for Setup {
    fn drop(&mut self) {
        let _ = husky_runtime::release_prefix(&self.config());
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// A service process; SIGKILLed if the test ends without stopping it.
struct Service {
    name: String,
    child: Child,
    notify: Receiver<(Instant, String)>,
    log: PathBuf,
}

impl Service {
    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Collects notify messages until one equals `want`; returns all of them, `want` last.
    fn until(&mut self, want: &str) -> Vec<(Instant, String)> {
        let mut seen = vec![];
        let end = Instant::now() + PATIENCE;
        loop {
            if let Ok(Some(s)) = self.child.try_wait() {
                // What it sent before exiting may still be queued.
                while let Ok(m) = self.notify.try_recv() {
                    let done = m.1 == want;
                    seen.push(m);
                    if done {
                        return seen;
                    }
                }
                panic!(
                    "{} exited ({s}) before {want}: {seen:?}\n{}",
                    self.name,
                    self.log()
                );
            }
            match self.notify.recv_timeout(Duration::from_millis(50)) {
                Ok(m) => {
                    let done = m.1 == want;
                    seen.push(m);
                    if done {
                        return seen;
                    }
                }
                Err(_) if Instant::now() > end => {
                    panic!("no {want} from {}: {seen:?}\n{}", self.name, self.log())
                }
                Err(_) => {}
            }
        }
    }

    /// Collects notify messages for `d`.
    fn collect(&mut self, d: Duration) -> Vec<(Instant, String)> {
        let end = Instant::now() + d;
        let mut seen = vec![];
        while let Some(left) = end.checked_duration_since(Instant::now()) {
            if let Ok(m) = self.notify.recv_timeout(left) {
                seen.push(m);
            }
        }
        seen
    }

    fn running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    fn signal(&self, sig: i32) {
        // SAFETY: a plain system call on our own, unreaped child.
        let r = unsafe { libc::kill(self.child.id() as libc::pid_t, sig) };
        assert_eq!(r, 0, "kill({sig}) {}", self.name);
    }

    /// SIGTERM as `systemctl stop` sends it: STOPPING=1 on the socket, then exit 0.
    fn stop(&mut self) -> Vec<(Instant, String)> {
        self.signal(libc::SIGTERM);
        let seen = self.until("STOPPING=1");
        let status = self.wait();
        assert_eq!(
            status.code(),
            Some(0),
            "{} after SIGTERM: {status:?}\n{}",
            self.name,
            self.log()
        );
        seen
    }

    fn wait(&mut self) -> ExitStatus {
        let end = Instant::now() + PATIENCE;
        loop {
            if let Some(s) = self.child.try_wait().expect("wait") {
                return s;
            }
            if Instant::now() > end {
                let _ = self.child.kill();
                panic!(
                    "{} still running 60 s after SIGTERM\n{}",
                    self.name,
                    self.log()
                );
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// The systemd contract of one service: READY=1 once, after which WATCHDOG=1 comes every
/// WATCHDOG_USEC / 2 (median spacing within 25 %, and never a gap as long as the whole
/// interval, which is when systemd would kill it), and STOPPING=1 on SIGTERM with exit 0.
fn check_notify_contract(svc: &mut Service) {
    let before = svc.until("READY=1");
    let ready_at = before.last().expect("READY=1").0;
    assert!(
        !before.iter().any(|(_, m)| m == "WATCHDOG=1"),
        "{}: a watchdog ping before READY=1: {before:?}",
        svc.name
    );
    let running = svc.collect(Duration::from_millis(3300));
    let mut pings: Vec<Instant> = vec![ready_at];
    pings.extend(
        running
            .iter()
            .filter(|(_, m)| m == "WATCHDOG=1")
            .map(|(t, _)| *t),
    );
    assert!(
        !running.iter().any(|(_, m)| m == "READY=1"),
        "{}: READY=1 twice: {running:?}",
        svc.name
    );
    let mut gaps: Vec<f64> = pings
        .windows(2)
        .map(|w| (w[1] - w[0]).as_secs_f64() * 1e3)
        .collect();
    assert!(
        gaps.len() >= 5,
        "{}: {} watchdog pings in 3.3 s at a 500 ms period: {running:?}",
        svc.name,
        gaps.len()
    );
    gaps.sort_by(f64::total_cmp);
    let half_ms = WATCHDOG_USEC as f64 / 2e3;
    let median = gaps[gaps.len() / 2];
    assert!(
        (median - half_ms).abs() <= 0.25 * half_ms,
        "{}: median ping spacing {median:.1} ms, want {half_ms} ms; gaps {gaps:?}",
        svc.name
    );
    let max = *gaps.last().expect("gaps");
    assert!(
        max < 2.0 * half_ms,
        "{}: a {max:.1} ms gap, systemd kills at {} ms; gaps {gaps:?}",
        svc.name,
        2.0 * half_ms
    );
    let stopping = svc.stop();
    assert!(
        !stopping.iter().any(|(_, m)| m == "READY=1"),
        "{}: {stopping:?}",
        svc.name
    );
}

#[test]
fn controller_service_sends_ready_watchdog_at_half_the_interval_and_stopping() {
    let s = Setup::new("");
    let mut svc = s.service("controller", &["controller"]);
    check_notify_contract(&mut svc);
}

#[test]
fn plant_sim_service_sends_ready_watchdog_at_half_the_interval_and_stopping() {
    let s = Setup::new("");
    let mut svc = s.service("plant-sim", &["plant-sim"]);
    check_notify_contract(&mut svc);
}

#[test]
fn can_driver_service_sends_ready_watchdog_at_half_the_interval_and_stopping() {
    let s = Setup::new("");
    let mut drives = s.drives();
    let mut svc = s.service("can-driver", &["can-driver"]);
    check_notify_contract(&mut svc);
    drives.signal(libc::SIGTERM);
    drives.wait();
}

#[test]
fn mavlink_bridge_service_sends_ready_watchdog_at_half_the_interval_and_stopping() {
    let mut pixhawk = peer::Peer::start(&[]);
    let s = Setup::new(&format!(
        "[mavlink]\nurl = \"udpout:127.0.0.1:{}\"\n",
        pixhawk.port
    ));
    let mut svc = s.service("mavlink-bridge", &["mavlink-bridge"]);
    check_notify_contract(&mut svc);
    pixhawk.pump(Duration::from_millis(10));
    let _ = pixhawk.finish();
}

#[test]
fn recorder_service_sends_ready_watchdog_at_half_the_interval_and_stopping() {
    let s = Setup::new("");
    let out = s.dir.join("run");
    let mut svc = s.service(
        "recorder",
        &["record", "--out", out.to_str().expect("utf-8")],
    );
    check_notify_contract(&mut svc);
    assert!(out.join("recording.mcap").is_file(), "{}", svc.log());
}

/// (source, epoch) of every BodyState in a recording, in order.
fn body_sources(mcap_path: &std::path::Path) -> Vec<(u32, u64)> {
    let bytes = std::fs::read(mcap_path).expect("recording.mcap");
    let mut v = vec![];
    for m in mcap::MessageStream::new(&bytes).expect("an MCAP file") {
        let m = m.expect("a readable message");
        if m.channel.topic == <ipc_types::BodyState as ipc_types::Message>::SERVICE {
            // The recorder's default encoding is protobuf (docs/recording.md).
            let shape = husky::record::Kind::BodyState.proto_shape();
            let b: ipc_types::BodyState =
                husky::record::proto::decode(&shape, &m.data).expect("BodyState protobuf");
            v.push((b.header.source, b.header.epoch));
        }
    }
    v
}

/// Newest controller telemetry, read the way `husky top` reads it.
struct Telemetry {
    sub: Sub<ControllerTelemetry>,
    newest: Option<ControllerTelemetry>,
    // Dropped last: the port above belongs to it.
    _node: iceoryx2::prelude::Node<ipc_types::Ipc>,
}

impl Telemetry {
    fn open(config: &husky_config::Config) -> Self {
        let node = husky_runtime::create_node(config, "test").expect("node");
        let sub = ipc_types::subscriber(
            &ipc_types::controller_telemetry(&node).expect("telemetry service"),
            ipc_types::SUBSCRIBER_MAX_BUFFER,
        )
        .expect("subscriber");
        Self {
            sub,
            newest: None,
            _node: node,
        }
    }

    /// Reads until `ok` holds for a sample; that sample (panics after [`PATIENCE`]).
    fn until(
        &mut self,
        what: &str,
        controller: &mut Service,
        mut ok: impl FnMut(&ControllerTelemetry) -> bool,
    ) -> ControllerTelemetry {
        let end = Instant::now() + PATIENCE;
        loop {
            while let Ok(Some(s)) = self.sub.receive() {
                let t = *s.payload();
                self.newest = Some(t);
                if ok(&t) {
                    return t;
                }
            }
            assert!(
                controller.running(),
                "the controller exited waiting for {what}\n{}",
                controller.log()
            );
            assert!(
                Instant::now() < end,
                "no {what}; newest telemetry {:?}\n{}",
                self.newest,
                controller.log()
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

fn standing_on(t: &ControllerTelemetry, source: Source) -> bool {
    t.mode() == Some(ControllerMode::Standing) && t.plant_source == source as u32
}

/// `systemctl start husky-sim.target`, then `systemctl start husky-hw.target`: the hw target's
/// Conflicts= stops the simulated plant (SIGTERM), then its units start the CAN driver and the
/// MAVLink bridge. The controller (PartOf neither target) keeps running: same process, never
/// restarted. On the new (hardware) epoch it is passive, whatever the fresh data, until the
/// operator's Stand after the swap; then it stands on the hardware source.
#[test]
fn swap_as_the_targets_perform_it_keeps_the_controller_and_ends_standing_on_hardware() {
    let mut pixhawk = peer::Peer::start(&[]);
    // A Pixhawk at rest, level: attitude and IMU at the rates the bridge asks for (250 Hz).
    pixhawk.say("stream 250");
    // The shipped state_source ("auto"): the truth on the simulated plant, the estimate on
    // hardware, with no change of configuration at the swap.
    let s = Setup::new(&format!(
        "[mavlink]\nurl = \"udpout:127.0.0.1:{}\"\n",
        pixhawk.port
    ));

    // husky-sim.target: controller + simulated plant + recorder.
    let run = s.dir.join("run");
    let mut recorder = s.service(
        "recorder",
        &["record", "--out", run.to_str().expect("utf-8")],
    );
    recorder.until("READY=1");
    let mut controller = s.service("controller", &["controller"]);
    let mut plant = s.service("plant-sim", &["plant-sim"]);
    controller.until("READY=1");
    plant.until("READY=1");
    let controller_pid = controller.child.id();
    let mut telemetry = Telemetry::open(&s.config());
    telemetry.until("the simulated plant", &mut controller, |t| {
        t.plant_source == Source::Sim as u32
    });
    s.stand();
    let sim = telemetry.until("Standing on Sim", &mut controller, |t| {
        standing_on(t, Source::Sim)
    });
    let sim_epoch = sim.plant_epoch;

    // systemctl start husky-hw.target: the conflicting plant-sim is stopped first ...
    plant.stop();
    // ... the controller sees the plant go and holds (it keeps running) ...
    telemetry.until("Hold after the plant stopped", &mut controller, |t| {
        t.mode() == Some(ControllerMode::Hold)
    });
    // ... then the target's units start: the drives (hardware, here simulated) are on the bus,
    // the CAN driver and the MAVLink bridge come up.
    let mut drives = s.drives();
    let mut can = s.service("can-driver", &["can-driver"]);
    let mut bridge = s.service("mavlink-bridge", &["mavlink-bridge"]);
    can.until("READY=1");
    bridge.until("READY=1");

    // The safety test of issue 14: on the new epoch the controller stays passive (Hold, joints
    // held, thrust zero) with fresh hardware data, until the operator's Stand.
    let fresh = telemetry.until(
        "fresh hardware data, waiting for a Stand",
        &mut controller,
        |t| {
            assert!(
                !standing_on(t, Source::Hardware),
                "stood up on the hardware without a Stand"
            );
            t.plant_source == Source::Hardware as u32
                && t.hold_reason == hold_reason::AWAITING_STAND
        },
    );
    telemetry.until("a second of passive ticks", &mut controller, |t| {
        assert_ne!(
            t.mode(),
            Some(ControllerMode::Standing),
            "stood up on the hardware without a Stand: {t:?}"
        );
        assert_ne!(t.mode(), Some(ControllerMode::Walking));
        t.tick >= fresh.tick + 2000
    });
    // The operator's Stand. A BodyState that goes stale on this loaded machine (the fake
    // Pixhawk is Python at 250 Hz) holds the controller again, and after a Hold it waits for a
    // Stand, as designed: so the operator asks again, every half second, as a person would.
    let mut asked = Instant::now() - Duration::from_secs(1);
    let hw = telemetry.until("Standing on Hardware", &mut controller, |t| {
        if asked.elapsed() > Duration::from_millis(500)
            && t.mode() != Some(ControllerMode::Standing)
        {
            s.stand();
            asked = Instant::now();
        }
        standing_on(t, Source::Hardware)
    });
    assert_ne!(hw.plant_epoch, 0);
    assert_ne!(hw.plant_epoch, sim_epoch, "the swap is a new epoch");
    // A second of ticks later it is still on the hardware: the same process, its tick count
    // running on (Standing, or in Hold if a late Pixhawk frame under load held it: then it
    // waits for a Stand; never walking).
    let later = telemetry.until("a second later on Hardware", &mut controller, |t| {
        assert_ne!(t.mode(), Some(ControllerMode::Walking));
        t.tick >= hw.tick + 2000 && t.plant_source == Source::Hardware as u32
    });
    assert_eq!(later.plant_epoch, hw.plant_epoch, "no further swap");
    assert!(controller.running(), "{}", controller.log());
    let log = controller.log();
    let sim_at = log.find("new plant: body position and velocity from the plant's truth");
    let hw_at = log.find("new plant: body position and velocity from the estimator");
    assert!(
        matches!((sim_at, hw_at), (Some(a), Some(b)) if a < b),
        "the controller says where the body state comes from at each plant:\n{log}"
    );
    assert_eq!(controller.child.id(), controller_pid);
    assert!(
        later.tick > sim.tick,
        "the controller's tick count went on across the swap (no restart)"
    );

    bridge.stop();
    can.stop();
    controller.stop();
    // The recorder, part of neither target, ran through the swap: one recording, the simulated
    // plant's epoch first, then the hardware's.
    assert!(recorder.running(), "{}", recorder.log());
    recorder.stop();
    let mut runs = body_sources(&run.join("recording.mcap"));
    runs.dedup();
    let sources: Vec<u32> = runs.iter().map(|r| r.0).collect();
    assert_eq!(
        sources,
        [Source::Sim as u32, Source::Hardware as u32],
        "BodyState (source, epoch) runs in the recording, in order: {runs:?}"
    );
    // The bridge's epoch is its own (the controller's plant epoch is the joint side's).
    assert_ne!(runs[0].1, runs[1].1, "{runs:?}");
    drives.signal(libc::SIGTERM);
    drives.wait();
    drop(telemetry);
    pixhawk.pump(Duration::from_millis(10));
    let _ = pixhawk.finish();
}
