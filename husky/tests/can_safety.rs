//! `husky can-driver` against `husky can-sim` as processes, for the driver's safety behaviour
//! (docs/can-driver.md): SIGTERM runs the exit sequence, SIGKILL leaves the drives to their
//! heartbeat consumers, faults are reset on request only, the hold target is latched after
//! enable on drives resting away from zero, and the e-stop (and anything malformed on the safety
//! channel) latches quick stop then disable. A listener on each `udp_multicast` bus stamps every
//! frame with CLOCK_MONOTONIC; after the driver has gone the test reads the simulated drives'
//! statuswords by SDO itself.
//!
//! Each test has its own iceoryx2 prefix (`husky_cs<pid>_<n>_`) and its own four UDP ports.

mod common;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use husky_can_driver::transport::CanTransport;
use husky_can_driver::transport::udp_multicast::{UdpMulticastConfig, UdpMulticastTransport};
use husky_can_driver::{CanFrame, CobId};
use husky_config::Config;
use ipc_types::{
    Header, JOINTS, JointMode, JointState, SafetyAction, SafetyCommand, Source, drive_status,
};

use common::commander::{COMMAND_PERIOD, Commander, WAIT};
use common::counter;

/// The shipped `can.heartbeat_consumer_ms` and `can.master_node_id`.
const CONSUMER_MS: f64 = 150.0;
const MASTER: u16 = 127;
const GROUP: std::net::Ipv4Addr = std::net::Ipv4Addr::new(239, 74, 163, 2);

static N: AtomicU32 = AtomicU32::new(0);

struct Setup {
    prefix: String,
    dir: PathBuf,
    config_path: PathBuf,
    ports: [u16; 4],
}

impl Setup {
    fn new() -> Self {
        let n = N.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        let prefix = format!("husky_cs{pid}_{n}_");
        let dir = std::env::temp_dir().join(format!("husky_cs{pid}_{n}"));
        std::fs::create_dir_all(&dir).expect("temp dir");
        // 24 ports per binary (4 per test, at most 6 tests): 10000..19600, clear of the CAN
        // process tests' 20000.. and of the ephemeral range.
        assert!(n < 6, "more tests than ports per binary");
        let base = 10000 + (pid % 400) * 24 + n * 4;
        // The drives' own heartbeat (0x1017, guarded by the master for two periods) at 500 ms:
        // this shared machine stalls processes for 200 ms at times, and this file tests the
        // master's heartbeat and the drives' consumer (shipped values), not the drives' heartbeat.
        let toml = format!(
            "[ipc]\nprefix = \"{prefix}\"\n\
             [realtime]\nlock_memory = false\ncan = {{ priority = 0, cpus = [] }}\n\
             [can]\nheartbeat_period_ms = 500\n{}",
            common::udp_can_buses(base)
        );
        let config_path = dir.join("husky.toml");
        std::fs::write(&config_path, toml).expect("write config");
        let ports = core::array::from_fn(|i| (base + i as u32) as u16);
        Self {
            prefix,
            dir,
            config_path,
            ports,
        }
    }

    fn config(&self) -> Config {
        Config::load(&[&self.config_path]).expect("test config is valid")
    }

    fn spawn(&self, name: &str, args: &[&str]) -> Proc {
        Proc::spawn(args, self.dir.join(format!("{name}.log")), WAIT)
    }

    fn sim(&self, extra: &[&str]) -> Proc {
        let mut args = vec![
            "can-sim",
            "--config",
            self.config_path.to_str().expect("utf-8"),
        ];
        args.extend_from_slice(extra);
        let p = self.spawn("can-sim", &args);
        p.wait_for_log("can-sim running");
        p
    }

    fn driver(&self, name: &str) -> Proc {
        self.spawn(
            name,
            &[
                "can-driver",
                "--config",
                self.config_path.to_str().expect("utf-8"),
                "--prefix",
                &self.prefix,
            ],
        )
    }

    fn transport(&self, bus: usize) -> UdpMulticastTransport {
        UdpMulticastTransport::open(
            &format!("test{bus}"),
            UdpMulticastConfig::loopback(GROUP, self.ports[bus]),
        )
        .expect("udp transport")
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

/// A child with its log (the shared harness's).
type Proc = common::LoggedProc;

/// Every frame on the four buses, stamped with CLOCK_MONOTONIC at reception.
struct Listener {
    frames: Arc<Mutex<Vec<(u64, usize, CanFrame)>>>,
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl Listener {
    fn start(setup: &Setup) -> Self {
        let frames = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let threads = (0..4)
            .map(|b| {
                let mut t = setup.transport(b);
                let (frames, stop) = (Arc::clone(&frames), Arc::clone(&stop));
                std::thread::spawn(move || {
                    while !stop.load(Ordering::Relaxed) {
                        if let Ok(Some(f)) = t.recv_timeout(Duration::from_millis(20)) {
                            let now = husky_runtime::monotonic_ns();
                            frames.lock().expect("lock").push((now, b, f));
                        }
                    }
                })
            })
            .collect();
        Self {
            frames,
            stop,
            threads,
        }
    }
    fn frames(&self) -> Vec<(u64, usize, CanFrame)> {
        self.frames.lock().expect("lock").clone()
    }
}

impl Drop for Listener {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// The test's own SDO client (the driver has gone): expedited upload of `index:sub`.
fn sdo_upload(t: &mut UdpMulticastTransport, node: u16, index: u16, sub: u8) -> u32 {
    let i = index.to_le_bytes();
    let req = CanFrame::new(
        CobId::new(0x600 + node).expect("cob"),
        &[0x40, i[0], i[1], sub, 0, 0, 0, 0],
    )
    .expect("frame");
    for _ in 0..20 {
        t.send(&req).expect("send SDO");
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_millis(500) {
            if let Ok(Some(f)) = t.recv_timeout(Duration::from_millis(50))
                && f.id().raw() == 0x580 + node
                && f.data()[0] & 0xE0 == 0x40
                && f.data()[1..3] == i
            {
                let d = f.data();
                return u32::from_le_bytes([d[4], d[5], d[6], d[7]]);
            }
        }
    }
    panic!("node {node}: no SDO answer for 0x{index:04X}:{sub}");
}

/// (bus, node) of each joint in the shipped drive map: bus = joint / 3, node = joint + 1.
fn nodes() -> impl Iterator<Item = (usize, u16)> {
    (0..JOINTS).map(|j| (j / 3, j as u16 + 1))
}

fn all(s: &JointState, flag: u32) -> bool {
    s.status.iter().all(|st| st & flag != 0)
}

fn none(s: &JointState, flag: u32) -> bool {
    s.status.iter().all(|st| st & flag == 0)
}

fn cw(f: &CanFrame) -> u16 {
    u16::from_le_bytes([f.data()[0], f.data()[1]])
}

fn counts(f: &CanFrame) -> i32 {
    let d = f.data();
    i32::from_le_bytes([d[2], d[3], d[4], d[5]])
}

fn targets() -> [f64; JOINTS] {
    core::array::from_fn(|j| 0.02 * (j as f64 + 1.0) * if j % 2 == 0 { 1.0 } else { -1.0 })
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// CiA 402 state of a statusword: Switch On Disabled, Fault.
const SOD: (u16, u16) = (0x4F, 0x40);
const FAULT: (u16, u16) = (0x4F, 0x08);

#[test]
fn sigterm_quick_stops_disables_and_sets_every_drive_pre_operational_in_order() {
    let setup = Setup::new();
    let mut ctl = Commander::new(&setup.config());
    let _sim = setup.sim(&[]);
    let mut driver = setup.driver("can-driver");
    let target = targets();
    ctl.command_until(JointMode::Track, &target, "all ENABLED", &driver, |s| {
        all(s, drive_status::ENABLED)
    });
    let listen = Listener::start(&setup);
    ctl.command_for(JointMode::Track, &target, Duration::from_millis(300));
    let t_term = driver.signal(libc::SIGTERM);
    let st = driver.wait();
    assert!(st.success(), "{st}\n{}", driver.log());
    std::thread::sleep(Duration::from_millis(50));
    let frames = listen.frames();
    let mut last_nmt = 0u64;
    for (bus, n) in nodes() {
        let of = |id: u16| -> Vec<(u64, CanFrame)> {
            frames
                .iter()
                .filter(|(t, b, f)| *b == bus && *t >= t_term && f.id().raw() == id)
                .map(|(t, _, f)| (*t, *f))
                .collect()
        };
        let rpdo = of(0x200 + n);
        let mut seq: Vec<u16> = rpdo.iter().map(|(_, f)| cw(f)).collect();
        seq.dedup();
        // Possibly a last enable-operation frame before the signal was taken, then the two.
        let tail: Vec<u16> = seq.iter().copied().skip_while(|c| *c == 0x000F).collect();
        assert_eq!(tail, [0x0002, 0x0000], "node {n}: {seq:04X?}");
        let sdo = of(0x600 + n);
        assert_eq!(sdo.len(), 1, "node {n}: {sdo:?}");
        assert_eq!(
            sdo[0].1.data(),
            &[0x23, 0x16, 0x10, 0x01, 0, 0, 0, 0],
            "node {n}"
        );
        let nmt: Vec<_> = of(0x000)
            .into_iter()
            .filter(|(_, f)| f.data() == [0x80, n as u8])
            .collect();
        assert_eq!(nmt.len(), 1, "node {n}: one NMT enter pre-operational");
        let first_qs = rpdo.iter().find(|(_, f)| cw(f) == 2).expect("quick stop").0;
        let first_dis = rpdo.iter().find(|(_, f)| cw(f) == 0).expect("disable").0;
        let last_rpdo = rpdo.last().expect("rpdo").0;
        assert!(first_qs < first_dis && first_dis < sdo[0].0, "node {n}");
        assert!(last_rpdo <= nmt[0].0 && sdo[0].0 <= nmt[0].0, "node {n}");
        last_nmt = last_nmt.max(nmt[0].0);
        if n == 1 {
            let ms = |t: u64| (t - t_term) as f64 / 1e6;
            println!(
                "node 1 after SIGTERM: quick stop {:.1} ms, disable {:.1} ms, 0x1016 off {:.1} ms, \
                 NMT {:.1} ms",
                ms(first_qs),
                ms(first_dis),
                ms(sdo[0].0),
                ms(nmt[0].0)
            );
        }
    }
    println!(
        "SIGTERM -> last NMT enter pre-operational on the bus: {:.1} ms (12 drives, 4 buses)",
        (last_nmt - t_term) as f64 / 1e6
    );
    let line = driver
        .log()
        .lines()
        .find(|l| l.contains("exit sequence"))
        .map(str::to_string);
    println!("driver: {line:?}");
    assert!(line.is_some(), "{}", driver.log());
    drop(listen);
    // The simulated drives: Switch On Disabled, NMT pre-operational, and no fault after the
    // consumer time (the consumer was switched off).
    std::thread::sleep(Duration::from_millis(3 * CONSUMER_MS as u64));
    for b in 0..4 {
        let mut t = setup.transport(b);
        for (_, n) in nodes().filter(|(bus, _)| *bus == b) {
            let sw = sdo_upload(&mut t, n, 0x6041, 0) as u16;
            assert_eq!(sw & SOD.0, SOD.1, "node {n}: statusword 0x{sw:04X}");
            let t0 = Instant::now();
            let hb = loop {
                if let Ok(Some(f)) = t.recv_timeout(Duration::from_millis(50))
                    && f.id().raw() == 0x700 + n
                {
                    break f.data()[0];
                }
                assert!(t0.elapsed() < WAIT, "node {n}: no heartbeat");
            };
            assert_eq!(hb, 0x7F, "node {n}: NMT pre-operational");
        }
    }
}

#[test]
fn sigkill_faults_every_drive_by_its_heartbeat_consumer_and_only_a_reset_request_clears_it() {
    let setup = Setup::new();
    let mut ctl = Commander::new(&setup.config());
    let _sim = setup.sim(&[]);
    let mut driver = setup.driver("can-driver");
    let target = targets();
    ctl.command_until(JointMode::Track, &target, "all ENABLED", &driver, |s| {
        all(s, drive_status::ENABLED)
    });
    let listen = Listener::start(&setup);
    ctl.command_for(JointMode::Track, &target, Duration::from_millis(300));
    let t_kill = driver.signal(libc::SIGKILL);
    let _ = driver.wait();
    std::thread::sleep(Duration::from_millis(4 * CONSUMER_MS as u64));
    let frames = listen.frames();
    let mut after = Vec::new();
    for (bus, n) in nodes() {
        let last_hb = frames
            .iter()
            .filter(|(t, b, f)| {
                *b == bus && *t < t_kill + 5_000_000 && f.id().raw() == 0x700 + MASTER
            })
            .map(|(t, _, _)| *t)
            .max()
            .expect("master heartbeats");
        let emcy: Vec<_> = frames
            .iter()
            .filter(|(t, b, f)| *b == bus && *t > t_kill && f.id().raw() == 0x080 + n)
            .collect();
        assert_eq!(emcy.len(), 1, "node {n}: one EMCY");
        assert_eq!(
            &emcy[0].2.data()[..2],
            &[0x30, 0x81],
            "node {n}: EMCY 0x8130"
        );
        after.push((emcy[0].0 - last_hb) as f64 / 1e6);
    }
    let worst = after.iter().copied().fold(0.0, f64::max);
    println!(
        "SIGKILL: EMCY 0x8130 after the master's last heartbeat: p50 {:.1} ms, max {worst:.1} ms \
         (consumer {CONSUMER_MS} ms)",
        percentile(&mut after.clone(), 0.5)
    );
    // Not before the consumer time (less the listener's own stamping jitter, a few ms).
    assert!(after.iter().all(|a| *a > CONSUMER_MS - 10.0), "{after:?}");
    // The stated bound: the consumer time plus the simulation's 1 ms tick and loopback; the
    // margin is for this shared machine's scheduling.
    assert!(worst < CONSUMER_MS + 100.0, "{after:?}");
    drop(listen);
    for b in 0..4 {
        let mut t = setup.transport(b);
        for (_, n) in nodes().filter(|(bus, _)| *bus == b) {
            let sw = sdo_upload(&mut t, n, 0x6041, 0) as u16;
            assert_eq!(sw & FAULT.0, FAULT.1, "node {n}: statusword 0x{sw:04X}");
        }
    }
    // A new driver boots them but leaves them in Fault (no reset at boot) ...
    let mut driver = setup.driver("can-driver-2");
    let hold = [0.0; JOINTS];
    ctl.command_until(
        JointMode::Hold,
        &hold,
        "all FAULT, none STALE",
        &driver,
        |s| all(s, drive_status::FAULT) && none(s, drive_status::STALE),
    );
    ctl.command_for(JointMode::Hold, &hold, Duration::from_millis(1000));
    let s = ctl.command_until(JointMode::Hold, &hold, "a sample", &driver, |_| true);
    assert!(all(&s, drive_status::FAULT), "{s:?}");
    // ... until the operator's reset.
    ctl.safety(&SafetyCommand::new(SafetyAction::ResetFaults, "test"));
    let s = ctl.command_until(JointMode::Hold, &hold, "all ENABLED again", &driver, |s| {
        all(s, drive_status::ENABLED)
    });
    assert!(none(&s, drive_status::FAULT), "{s:?}");
    for (j, p) in s.position.iter().enumerate() {
        assert!(
            (p - target[j]).abs() < 1e-3,
            "joint {j} held where it stopped: {p}"
        );
    }
    let st = driver.signal(libc::SIGTERM);
    let _ = st;
    assert!(driver.wait().success(), "{}", driver.log());
}

#[test]
fn hold_on_drives_resting_away_from_zero_never_sends_a_target_away_from_the_actual() {
    // A standing leg: hip frontal 0.05, hip sagittal -0.4, knee 0.63 rad (mirrored per side).
    let rest: [f64; JOINTS] = core::array::from_fn(|j| {
        [0.05, -0.4, 0.63][j % 3] * if j / 3 % 2 == 0 { 1.0 } else { -1.0 }
    });
    let arg: Vec<String> = rest
        .iter()
        .enumerate()
        .map(|(j, r)| format!("{j}={r}"))
        .collect();
    let setup = Setup::new();
    let mut ctl = Commander::new(&setup.config());
    let listen = Listener::start(&setup);
    let _sim = setup.sim(&["--initial-position", &arg.join(",")]);
    // The controller runs and holds before the driver starts (the hot swap).
    ctl.command_for(JointMode::Hold, &[0.0; JOINTS], Duration::from_millis(100));
    let mut driver = setup.driver("can-driver");
    let s = ctl.command_until(
        JointMode::Hold,
        &[0.0; JOINTS],
        "all ENABLED",
        &driver,
        |s| all(s, drive_status::ENABLED),
    );
    for j in 0..JOINTS {
        assert!(
            (s.position[j] - rest[j]).abs() < 1e-4,
            "joint {j}: {}",
            s.position[j]
        );
    }
    ctl.command_for(JointMode::Hold, &[0.0; JOINTS], Duration::from_millis(500));
    let frames = listen.frames();
    let mut worst = 0i32;
    for (bus, n) in nodes() {
        let mut actual: Option<i32> = None;
        let mut rpdos = 0;
        for (_, b, f) in &frames {
            if *b != bus {
                continue;
            }
            if f.id().raw() == 0x180 + n {
                actual = Some(counts(f));
            } else if f.id().raw() == 0x200 + n {
                let a = actual.expect("an RPDO1 before the drive's first TPDO1");
                worst = worst.max((counts(f) - a).abs());
                rpdos += 1;
            }
        }
        assert!(rpdos > 100, "node {n}: {rpdos} RPDO1");
    }
    // 187,745 counts per rad (17-bit encoder, gear 9): the stated step is 0 counts, the drive
    // rests and every target is the actual position it last reported.
    println!("hold at rest, through the processes: largest |target - actual| = {worst} counts");
    assert_eq!(worst, 0);
    driver.signal(libc::SIGTERM);
    assert!(driver.wait().success(), "{}", driver.log());
}

#[test]
fn estop_and_malformed_safety_messages_quick_stop_then_disable_until_clear() {
    let setup = Setup::new();
    let mut ctl = Commander::new(&setup.config());
    let _sim = setup.sim(&[]);
    let mut driver = setup.driver("can-driver");
    let target = targets();
    ctl.command_until(JointMode::Track, &target, "all ENABLED", &driver, |s| {
        all(s, drive_status::ENABLED)
    });
    let listen = Listener::start(&setup);
    let mut unknown = SafetyCommand::new(SafetyAction::Clear, "fuzz");
    unknown.action = 77;
    let mut bad_header = SafetyCommand::new(SafetyAction::Clear, "fuzz");
    bad_header.header = Header::new(Source::Software, 7, 1, 1);
    bad_header.header.source = 99;
    let tries = [
        ("estop", SafetyCommand::new(SafetyAction::EStop, "test")),
        ("unknown action 77", unknown),
        ("estop", SafetyCommand::new(SafetyAction::EStop, "test")),
        ("bad header", bad_header),
        ("estop", SafetyCommand::new(SafetyAction::EStop, "test")),
    ];
    let mut first_ms = Vec::new();
    let mut all_ms = Vec::new();
    for (k, (what, msg)) in tries.iter().enumerate() {
        ctl.command_until(JointMode::Track, &target, "all ENABLED", &driver, |s| {
            all(s, drive_status::ENABLED)
        });
        ctl.command_for(JointMode::Track, &target, Duration::from_millis(100));
        let t_pub = ctl.safety(msg);
        // Commands keep coming: ignored while latched.
        let s = ctl.command_until(
            JointMode::Track,
            &[0.0; JOINTS],
            "none ENABLED",
            &driver,
            |s| none(s, drive_status::ENABLED) && none(s, drive_status::QUICK_STOP),
        );
        for (j, p) in s.position.iter().enumerate() {
            assert!(
                (p - target[j]).abs() < 1e-3,
                "{what}: joint {j} moved to {p}"
            );
        }
        ctl.command_for(JointMode::Track, &[0.0; JOINTS], Duration::from_millis(300));
        if k == 0 {
            // A fault reset while latched is refused, and counted.
            ctl.safety(&SafetyCommand::new(SafetyAction::ResetFaults, "test"));
            let t0 = Instant::now();
            loop {
                ctl.send(JointMode::Hold, &target);
                if ctl.statuses().iter().any(|s| {
                    counter(s, "resets_refused") == Some(1)
                        && counter(s, "estop") == Some(1)
                        && s.detail().contains("e-stop latched")
                }) {
                    break;
                }
                assert!(t0.elapsed() < WAIT, "no NodeStatus with the refused reset");
                std::thread::sleep(COMMAND_PERIOD);
            }
        }
        let frames = listen.frames();
        let mut per_bus = Vec::new();
        for (bus, n) in nodes() {
            let rpdo: Vec<_> = frames
                .iter()
                .filter(|(t, b, f)| *b == bus && *t >= t_pub && f.id().raw() == 0x200 + n)
                .collect();
            let mut seq: Vec<u16> = rpdo.iter().map(|(_, _, f)| cw(f)).collect();
            seq.dedup();
            let tail: Vec<u16> = seq.iter().copied().skip_while(|c| *c == 0x000F).collect();
            assert_eq!(tail, [0x0002, 0x0000], "{what}: node {n}: {seq:04X?}");
            let qs = rpdo
                .iter()
                .find(|(_, _, f)| cw(f) == 2)
                .expect("quick stop")
                .0;
            per_bus.push((qs - t_pub) as f64 / 1e6);
        }
        first_ms.push(per_bus.iter().copied().fold(f64::INFINITY, f64::min));
        all_ms.push(per_bus.iter().copied().fold(0.0, f64::max));
        // Clear: re-enabled, holding where the joints are (the controller is passive: Hold).
        let t_clear = ctl.safety(&SafetyCommand::new(SafetyAction::Clear, "test"));
        let s = ctl.command_until(
            JointMode::Hold,
            &[0.0; JOINTS],
            "ENABLED again",
            &driver,
            |s| all(s, drive_status::ENABLED),
        );
        for (j, p) in s.position.iter().enumerate() {
            assert!(
                (p - target[j]).abs() < 1e-3,
                "after clear: joint {j} at {p}"
            );
        }
        ctl.command_for(JointMode::Hold, &[0.0; JOINTS], Duration::from_millis(100));
        let frames = listen.frames();
        for (bus, n) in nodes() {
            let mut actual = None;
            for (t, _, f) in frames.iter().filter(|(_, b, _)| *b == bus) {
                if f.id().raw() == 0x180 + n {
                    actual = Some(counts(f));
                } else if f.id().raw() == 0x200 + n && *t > t_clear {
                    let a = actual.expect("tpdo");
                    assert!(
                        (counts(f) - a).abs() <= 2,
                        "node {n}: target {} actual {a}",
                        counts(f)
                    );
                }
            }
        }
    }
    println!(
        "SafetyCommand published -> first quick-stop RPDO1 on the bus ({} tries): p50 {:.2} ms, \
         max {:.2} ms; on every drive: p50 {:.2} ms, max {:.2} ms",
        tries.len(),
        percentile(&mut first_ms.clone(), 0.5),
        first_ms.iter().copied().fold(0.0, f64::max),
        percentile(&mut all_ms.clone(), 0.5),
        all_ms.iter().copied().fold(0.0, f64::max),
    );
    driver.signal(libc::SIGTERM);
    assert!(driver.wait().success(), "{}", driver.log());
}
