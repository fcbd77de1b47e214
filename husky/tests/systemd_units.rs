//! The systemd units and the install script (issues "On the robot", 14 item 7, 21).
//!
//! - The units as installed (`install.sh --prefix`, rendered from the config in effect) pass
//!   `systemd-analyze verify` on the installed tree, and every service scores at or under 3.0 in
//!   `systemd-analyze security --offline=true`.
//! - The install writes exactly the files the units name, is idempotent, enables what `--boot`
//!   says, takes the serial device and the CAN interfaces from the config, and `--uninstall`
//!   leaves nothing.
//! - The swap's ordering, read from the units and then run by a real systemd (a user manager in a
//!   private mount namespace, root only): the conflicting stop completes before the start, in
//!   both directions; `systemctl stop husky.target` stops everything.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .canonicalize()
        .unwrap()
}

/// The unit and target files of systemd/ (names).
fn unit_names() -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(repo().join("systemd"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.ends_with(".service") || n.ends_with(".target"))
        .collect();
    v.sort();
    v
}

const SERVICES: [&str; 8] = [
    "husky-can-driver.service",
    "husky-controller.service",
    "husky-hil-can-driver.service",
    "husky-hil-mavlink-bridge.service",
    "husky-mavlink-bridge.service",
    "husky-plant-sim.service",
    "husky-record.service",
    "husky-robot-sim.service",
];

/// A unit file as (section, key) -> values, in order; space-separated lists split.
#[derive(Debug)]
struct Unit(BTreeMap<(String, String), Vec<String>>);

impl Unit {
    fn parse(text: &str) -> Self {
        let mut map: BTreeMap<(String, String), Vec<String>> = BTreeMap::new();
        let mut section = String::new();
        for line in text.lines().map(str::trim) {
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            if line.starts_with('[') {
                section = line.trim_matches(['[', ']']).to_string();
                continue;
            }
            // A line without `=` is an install-time placeholder (`@CAN_NETWORK@`).
            let Some((k, v)) = line.split_once('=') else {
                continue;
            };
            map.entry((section.clone(), k.to_string()))
                .or_default()
                .push(v.to_string());
        }
        Self(map)
    }

    fn read(path: &Path) -> Self {
        Self::parse(&std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{path:?}: {e}")))
    }

    /// Every value of `key` in `section`, lists split on whitespace.
    fn list(&self, section: &str, key: &str) -> Vec<String> {
        self.0
            .get(&(section.to_string(), key.to_string()))
            .map(|vs| {
                vs.iter()
                    .flat_map(|v| v.split_whitespace().map(str::to_string))
                    .collect()
            })
            .unwrap_or_default()
    }

    /// The last value of `key` (systemd's rule for single-valued settings).
    fn get(&self, section: &str, key: &str) -> Option<String> {
        self.0
            .get(&(section.to_string(), key.to_string()))
            .and_then(|v| v.last().cloned())
    }

    fn has(&self, section: &str, key: &str, value: &str) -> bool {
        self.list(section, key).iter().any(|v| v == value)
    }
}

fn tempfile_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!(
        "husky-{tag}-{}-{}",
        std::process::id(),
        rand_suffix()
    ));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn rand_suffix() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
}

/// Every file and symlink under `root`, as absolute paths inside it.
fn files_under(root: &Path) -> BTreeSet<String> {
    fn walk(root: &Path, d: &Path, out: &mut BTreeSet<String>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() && !p.is_symlink() {
                walk(root, &p, out);
            } else {
                out.insert(format!("/{}", p.strip_prefix(root).unwrap().display()));
            }
        }
    }
    let mut out = BTreeSet::new();
    if root.exists() {
        walk(root, root, &mut out);
    }
    out
}

fn run_install(prefix: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(repo().join("systemd/install.sh"))
        .arg("--prefix")
        .arg(prefix)
        .arg("--binary")
        .arg(env!("CARGO_BIN_EXE_husky"))
        .args(extra)
        .output()
        .unwrap()
}

fn install(prefix: &Path, extra: &[&str]) -> String {
    let o = run_install(prefix, extra);
    assert!(
        o.status.success(),
        "install.sh {extra:?}: {}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

fn have_systemd_analyze() -> bool {
    Command::new("systemd-analyze")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success())
}

/// systemd's version number (`systemd 252 (...)`).
fn systemd_version() -> Option<u32> {
    let o = Command::new("systemd-analyze")
        .arg("--version")
        .output()
        .ok()?;
    String::from_utf8_lossy(&o.stdout)
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

/// A config that differs from the shipped one in what the units take from it.
/// (An overlay's `[[can.bus]]` replaces the whole array, so every field of every bus.)
const UDP_CONFIG: &str = "[mavlink]\nurl = \"udpout:127.0.0.1:14550\"\n\
    [[can.bus]]\ninterface = \"legs_a\"\nbitrate = 500000\ncycle_hz = 250.0\ntransport = \"socketcan\"\nudp_group = \"239.74.163.2\"\nudp_port = 43113\n\
    [[can.bus]]\ninterface = \"legs_b\"\nbitrate = 500000\ncycle_hz = 250.0\ntransport = \"socketcan\"\nudp_group = \"239.74.163.2\"\nudp_port = 43114\n\
    [[can.bus]]\ninterface = \"legs_c\"\nbitrate = 500000\ncycle_hz = 250.0\ntransport = \"udp_multicast\"\nudp_group = \"239.74.163.2\"\nudp_port = 43115\n\
    [[can.bus]]\ninterface = \"legs_d\"\nbitrate = 500000\ncycle_hz = 250.0\ntransport = \"udp_multicast\"\nudp_group = \"239.74.163.2\"\nudp_port = 43116\n";

/// An install into a fresh prefix, with `config` as /etc/husky/husky.toml if given.
fn installed(tag: &str, config: Option<&str>, extra: &[&str]) -> PathBuf {
    let prefix = tempfile_dir(tag);
    if let Some(c) = config {
        std::fs::create_dir_all(prefix.join("etc/husky")).unwrap();
        std::fs::write(prefix.join("etc/husky/husky.toml"), c).unwrap();
    }
    install(&prefix, extra);
    prefix
}

#[test]
fn systemd_analyze_verify_is_clean_on_the_installed_tree() {
    if !have_systemd_analyze() {
        eprintln!("SKIP: systemd-analyze is not installed on this machine");
        return;
    }
    let dist = ["/usr/lib/systemd/system", "/lib/systemd/system"]
        .into_iter()
        .map(Path::new)
        .find(|p| p.join("sysinit.target").exists());
    let Some(dist) = dist else {
        eprintln!("SKIP: no distribution units (sysinit.target) to verify against");
        return;
    };
    for config in [None, Some(UDP_CONFIG)] {
        let prefix = installed("verify", config, &["--boot", "hw"]);
        // The installed tree, plus the distribution's units it refers to (multi-user.target,
        // sysinit.target), as `--root` needs them; the binary is checked at the installed path.
        let root = tempfile_dir("verify-root");
        let cp = Command::new("cp")
            .arg("-a")
            .arg(format!("{}/.", prefix.display()))
            .arg(&root)
            .status()
            .unwrap();
        assert!(cp.success());
        std::fs::create_dir_all(root.join("usr/lib/systemd")).unwrap();
        let cp = Command::new("cp")
            .arg("-a")
            .arg(dist)
            .arg(root.join("usr/lib/systemd/system"))
            .status()
            .unwrap();
        assert!(cp.success());
        let names = unit_names();
        assert_eq!(names.len(), 12, "8 services and 4 targets: {names:?}");
        let o = Command::new("systemd-analyze")
            .arg("verify")
            .arg(format!("--root={}", root.display()))
            .args(&names)
            .current_dir(&root)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(
            o.status.success() && stderr.trim().is_empty(),
            "systemd-analyze verify ({config:?}): {stderr}"
        );
        // A unit with a mistake in it is not clean: the check can fail.
        let bad = root.join("etc/systemd/system/husky-controller.service");
        let text = std::fs::read_to_string(&bad).unwrap();
        std::fs::write(
            &bad,
            text.replace("[Service]\n", "[Service]\nRestartSecs=1\n"),
        )
        .unwrap();
        let o = Command::new("systemd-analyze")
            .arg("verify")
            .arg(format!("--root={}", root.display()))
            .arg("husky-controller.service")
            .current_dir(&root)
            .output()
            .unwrap();
        assert!(
            String::from_utf8_lossy(&o.stderr).contains("RestartSecs"),
            "verify does not see a bad key"
        );
        std::fs::remove_dir_all(&root).ok();
        std::fs::remove_dir_all(&prefix).ok();
    }
}

#[test]
fn every_service_scores_at_most_3_in_systemd_analyze_security() {
    if !have_systemd_analyze() {
        eprintln!("SKIP: systemd-analyze is not installed on this machine");
        return;
    }
    // --offline= is systemd 250's.
    match systemd_version() {
        Some(v) if v >= 250 => {}
        v => {
            eprintln!("SKIP: systemd {v:?} has no `systemd-analyze security --offline=true`");
            return;
        }
    }
    for config in [None, Some(UDP_CONFIG)] {
        let prefix = installed("security", config, &[]);
        for s in SERVICES {
            let o = Command::new("systemd-analyze")
                .args(["security", "--offline=true", "--no-pager"])
                .arg(format!("--root={}", prefix.display()))
                .arg(s)
                .output()
                .unwrap();
            let out = String::from_utf8_lossy(&o.stdout);
            let line = out
                .lines()
                .find(|l| l.contains("Overall exposure level"))
                .unwrap_or_else(|| panic!("{s}: no score: {out}"));
            let score: f64 = line
                .split(':')
                .nth(1)
                .and_then(|r| r.split_whitespace().next())
                .and_then(|n| n.parse().ok())
                .unwrap_or_else(|| panic!("{s}: cannot read {line:?}"));
            eprintln!("{s} ({}): {score}", config.map_or("shipped", |_| "udp"));
            assert!(
                score <= 3.0,
                "{s}: exposure {score} > 3.0 ({config:?})\n{out}"
            );
        }
        std::fs::remove_dir_all(&prefix).ok();
    }
}

#[test]
fn units_order_the_swap_and_are_part_of_the_umbrella_target() {
    let dir = repo().join("systemd");
    let unit = |n: &str| Unit::read(&dir.join(n));
    let (sim, hw, plant) = (
        unit("husky-sim.target"),
        unit("husky-hw.target"),
        unit("husky-plant-sim.service"),
    );
    assert!(sim.has("Unit", "Conflicts", "husky-hw.target"));
    assert!(hw.has("Unit", "Conflicts", "husky-sim.target"));
    for driver in ["husky-can-driver.service", "husky-mavlink-bridge.service"] {
        let d = unit(driver);
        assert!(d.has("Unit", "Conflicts", "husky-plant-sim.service"));
        assert!(plant.has("Unit", "Conflicts", driver));
        // Conflicts= alone lets systemd run the stop and the start in parallel: the ordering
        // (either direction serves; the stop job goes first) makes it wait. One direction,
        // stated in both files, and never the contrary one (a cycle).
        assert!(
            d.has("Unit", "After", "husky-plant-sim.service"),
            "{driver} is not ordered after the plant"
        );
        assert!(
            plant.has("Unit", "Before", driver),
            "plant not before {driver}"
        );
        assert!(!d.has("Unit", "Before", "husky-plant-sim.service"));
        assert!(!plant.has("Unit", "After", driver));
        assert!(d.has("Unit", "PartOf", "husky-hw.target"));
        assert!(hw.has("Unit", "Wants", driver));
    }
    assert!(plant.has("Unit", "PartOf", "husky-sim.target"));
    for s in SERVICES {
        let u = unit(s);
        // Every unit stops with husky.target, which waits for the stops.
        assert!(u.has("Unit", "PartOf", "husky.target"), "{s}");
        assert!(u.has("Unit", "After", "husky.target"), "{s}");
        for key in [
            ("Service", "Type", "notify"),
            ("Service", "Restart", "on-failure"),
            ("Service", "User", "husky"),
            ("Service", "RemoveIPC", "no"),
            ("Service", "PrivateTmp", "no"),
            ("Service", "NoNewPrivileges", "yes"),
            ("Service", "ProtectSystem", "strict"),
            ("Service", "RuntimeDirectory", "husky"),
            ("Service", "RuntimeDirectoryPreserve", "yes"),
        ] {
            assert!(u.has(key.0, key.1, key.2), "{s} lacks {key:?}");
        }
        assert!(u.get("Service", "WatchdogSec").is_some(), "{s}");
        // No capability: SCHED_FIFO and mlockall come with the limits (RLIMIT_RTPRIO,
        // RLIMIT_MEMLOCK), CAN_RAW needs none.
        assert_eq!(
            u.get("Service", "CapabilityBoundingSet").as_deref(),
            Some(""),
            "{s}"
        );
        assert!(u.get("Service", "AmbientCapabilities").is_none(), "{s}");
        let rt = s != "husky-record.service";
        assert_eq!(
            u.get("Service", "LimitRTPRIO").as_deref() == Some("99"),
            rt,
            "{s}"
        );
        assert_eq!(
            u.get("Service", "LimitMEMLOCK").as_deref() == Some("infinity"),
            rt,
            "{s}"
        );
        assert_eq!(u.get("Service", "RestrictRealtime").is_some(), !rt, "{s}");
    }
    // The controller and the recorder survive a swap: in the three targets, part of none.
    let hil = unit("husky-hil.target");
    for s in ["husky-controller.service", "husky-record.service"] {
        let u = unit(s);
        assert_eq!(u.list("Unit", "PartOf"), ["husky.target"], "{s}");
        assert!(
            sim.has("Unit", "Wants", s)
                && hw.has("Unit", "Wants", s)
                && hil.has("Unit", "Wants", s),
            "{s}"
        );
    }
    // The recorder starts first and stops last.
    let rec = unit("husky-record.service");
    for s in SERVICES.iter().filter(|s| **s != "husky-record.service") {
        assert!(rec.has("Unit", "Before", s), "recorder not before {s}");
    }
    // Only the two targets boot, each into multi-user.target.
    for n in unit_names() {
        let wanted = unit(&n).list("Install", "WantedBy");
        if n == "husky-sim.target" || n == "husky-hw.target" {
            assert_eq!(wanted, ["multi-user.target"], "{n}");
        } else {
            assert!(!wanted.iter().any(|w| w == "multi-user.target"), "{n}");
        }
    }
}

/// `a` and `b` cannot run together and a start of one waits for the stop of the other: a
/// Conflicts= and one ordering (`first` Before= `second`, `second` After= `first`), each stated
/// in both files, never the contrary one (a cycle).
fn exclusive_and_ordered(first: &str, second: &str) {
    let dir = repo().join("systemd");
    let (a, b) = (Unit::read(&dir.join(first)), Unit::read(&dir.join(second)));
    assert!(
        a.has("Unit", "Conflicts", second),
        "{first} !Conflicts {second}"
    );
    assert!(
        b.has("Unit", "Conflicts", first),
        "{second} !Conflicts {first}"
    );
    assert!(a.has("Unit", "Before", second), "{first} !Before {second}");
    assert!(b.has("Unit", "After", first), "{second} !After {first}");
    assert!(!a.has("Unit", "After", second) && !b.has("Unit", "Before", first));
}

#[test]
fn the_simulated_robot_is_a_third_plant_exclusive_of_the_other_two() {
    let dir = repo().join("systemd");
    let unit = |n: &str| Unit::read(&dir.join(n));
    let hil = unit("husky-hil.target");
    for t in ["husky-sim.target", "husky-hw.target"] {
        assert!(hil.has("Unit", "Conflicts", t), "{t}");
        assert!(unit(t).has("Unit", "Conflicts", "husky-hil.target"), "{t}");
    }
    let hil_units = [
        "husky-robot-sim.service",
        "husky-hil-can-driver.service",
        "husky-hil-mavlink-bridge.service",
    ];
    for s in hil_units {
        assert!(hil.has("Unit", "Wants", s), "{s}");
        assert!(unit(s).has("Unit", "PartOf", "husky-hil.target"), "{s}");
        assert_eq!(unit(s).list("Install", "WantedBy"), ["husky-hil.target"]);
        // The simulated plant out before any of them starts, and back only once they are gone.
        exclusive_and_ordered("husky-plant-sim.service", s);
        // The overlay over the robot's config, in that order (the later file wins).
        let exec = unit(s).get("Service", "ExecStart").unwrap();
        assert!(
            exec.contains("--config /etc/husky/husky.toml --config /etc/husky/hil.toml"),
            "{s}: {exec}"
        );
    }
    // The robot's own drivers out before the simulated robot or its drivers start.
    for (real, sim) in [
        ("husky-can-driver.service", "husky-robot-sim.service"),
        ("husky-mavlink-bridge.service", "husky-robot-sim.service"),
        ("husky-can-driver.service", "husky-hil-can-driver.service"),
        (
            "husky-mavlink-bridge.service",
            "husky-hil-mavlink-bridge.service",
        ),
    ] {
        exclusive_and_ordered(real, sim);
    }
    // The drives listen before the driver boots them; the drivers stop before the controller.
    let robot = unit("husky-robot-sim.service");
    for d in [
        "husky-hil-can-driver.service",
        "husky-hil-mavlink-bridge.service",
    ] {
        assert!(robot.has("Unit", "Before", d), "{d}");
        assert!(
            unit(d).has("Unit", "After", "husky-robot-sim.service"),
            "{d}"
        );
        assert!(
            unit(d).has("Unit", "After", "husky-controller.service"),
            "{d}"
        );
    }
    // The recorder starts before all of them.
    let rec = unit("husky-record.service");
    for s in hil_units {
        assert!(rec.has("Unit", "Before", s), "recorder not before {s}");
    }
}

/// The files an install with the shipped config writes.
fn expected_files() -> BTreeSet<String> {
    let mut expected: BTreeSet<String> = [
        "/usr/local/bin/husky",
        "/usr/local/share/doc/husky/README.md",
        "/usr/local/share/doc/husky/bring-up.md",
        "/etc/husky/husky.toml",
        "/etc/husky/hil.toml",
        "/etc/systemd/system/husky-controller.service.d/cpu-affinity.conf",
        "/etc/tmpfiles.d/husky.conf",
        "/etc/modules-load.d/husky-can.conf",
        "/etc/sudoers.d/husky",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    for n in unit_names() {
        expected.insert(format!("/etc/systemd/system/{n}"));
    }
    for i in 0..4 {
        expected.insert(format!("/etc/systemd/network/80-husky-can{i}.network"));
    }
    expected
}

#[test]
fn install_writes_every_file_the_units_name_is_idempotent_and_uninstall_leaves_nothing() {
    let prefix = tempfile_dir("install");
    let expected = expected_files();
    let listed: BTreeSet<String> = install(&prefix, &["--dry-run"])
        .lines()
        .filter_map(|l| l.strip_prefix("install ").map(str::to_string))
        .collect();
    assert_eq!(listed, expected);
    assert!(files_under(&prefix).is_empty(), "--dry-run wrote files");
    let out = install(&prefix, &[]);
    assert_eq!(files_under(&prefix), expected, "{out}");
    assert!(
        out.contains("boot: nothing"),
        "a first install boots nothing: {out}"
    );
    // Every file a unit names is installed: its binary, its config, its documentation.
    for s in SERVICES {
        let u = Unit::read(&prefix.join("etc/systemd/system").join(s));
        let exec = u.get("Service", "ExecStart").unwrap();
        let mut words = exec.split_whitespace();
        let bin = words.next().unwrap();
        assert_eq!(bin, "/usr/local/bin/husky", "{s}: the installed binary");
        let confs: Vec<&str> = exec
            .split("--config ")
            .skip(1)
            .map(|c| c.split(' ').next().unwrap())
            .collect();
        assert!(!confs.is_empty(), "{s}: {exec}");
        for conf in confs {
            assert!(expected.contains(conf), "{s}: {conf}");
        }
        for doc in u.list("Unit", "Documentation") {
            let path = doc.strip_prefix("file://").expect("a file:// URI");
            assert!(
                expected.contains(path),
                "{s}: Documentation={doc} is not installed"
            );
        }
        let text = std::fs::read_to_string(prefix.join("etc/systemd/system").join(s)).unwrap();
        assert!(
            !text.contains("@BINDIR@") && !text.lines().any(|l| l.starts_with('@')),
            "{s}: a placeholder left: {text}"
        );
    }
    let installed_readme =
        std::fs::read_to_string(prefix.join("usr/local/share/doc/husky/README.md")).unwrap();
    assert_eq!(
        installed_readme,
        std::fs::read_to_string(repo().join("README.md")).unwrap()
    );
    // Idempotent: a second run changes nothing.
    let again = install(&prefix, &[]);
    assert!(!again.lines().any(|l| l.starts_with("install ")), "{again}");
    // A configuration the user changed is kept; the new defaults go beside it.
    let conf = prefix.join("etc/husky/husky.toml");
    std::fs::write(&conf, "[robot]\nmass_kg = 8.4\n").unwrap();
    let out = install(&prefix, &[]);
    assert!(out.contains("keep /etc/husky/husky.toml"), "{out}");
    assert_eq!(
        std::fs::read_to_string(&conf).unwrap(),
        "[robot]\nmass_kg = 8.4\n"
    );
    assert!(prefix.join("etc/husky/husky.toml.new").exists());
    // Uninstall keeps the changed config (without --purge), and --purge takes it too.
    let out = install(&prefix, &["--uninstall"]);
    assert!(out.contains("keep /etc/husky/husky.toml"), "{out}");
    assert_eq!(
        files_under(&prefix),
        BTreeSet::from(["/etc/husky/husky.toml".to_string()])
    );
    install(&prefix, &[]);
    install(&prefix, &["--uninstall", "--purge"]);
    assert!(
        files_under(&prefix).is_empty(),
        "{:?}",
        files_under(&prefix)
    );
    std::fs::remove_dir_all(&prefix).ok();
}

#[test]
fn boot_enables_exactly_the_chosen_target_and_a_rerun_keeps_it() {
    if Command::new("systemctl").arg("--version").output().is_err() {
        eprintln!("SKIP: no systemctl on this machine (install.sh --boot uses systemctl --root)");
        return;
    }
    let prefix = tempfile_dir("boot");
    let wants = prefix.join("etc/systemd/system/multi-user.target.wants");
    let enabled = || -> BTreeSet<String> {
        std::fs::read_dir(&wants)
            .map(|d| {
                d.map(|e| e.unwrap().file_name().into_string().unwrap())
                    .collect()
            })
            .unwrap_or_default()
    };
    install(&prefix, &[]);
    assert!(enabled().is_empty(), "default: nothing boots");
    install(&prefix, &["--boot", "hw"]);
    assert_eq!(enabled(), BTreeSet::from(["husky-hw.target".to_string()]));
    let out = install(&prefix, &[]);
    assert!(out.contains("boot: husky-hw.target (unchanged"), "{out}");
    assert_eq!(enabled(), BTreeSet::from(["husky-hw.target".to_string()]));
    install(&prefix, &["--boot", "sim"]);
    assert_eq!(enabled(), BTreeSet::from(["husky-sim.target".to_string()]));
    install(&prefix, &["--boot", "none"]);
    assert!(enabled().is_empty());
    let o = run_install(&prefix, &["--boot", "walk"]);
    assert_eq!(o.status.code(), Some(2), "a bad --boot is a usage error");
    install(&prefix, &["--boot", "hw"]);
    install(&prefix, &["--uninstall"]);
    assert!(
        files_under(&prefix).is_empty(),
        "{:?}",
        files_under(&prefix)
    );
    std::fs::remove_dir_all(&prefix).ok();
}

/// The unit `n` as installed under the prefix `p`.
fn sys(p: &Path, n: &str) -> Unit {
    Unit::read(&p.join("etc/systemd/system").join(n))
}

#[test]
fn serial_device_and_can_interfaces_come_from_the_config() {
    // The shipped config: TELEM2 on ttyTHS1, four SocketCAN buses at 1 Mbit/s.
    let p = installed("link", None, &[]);
    let bridge = sys(&p, "husky-mavlink-bridge.service");
    assert_eq!(
        bridge.list("Service", "DeviceAllow"),
        ["/dev/ttyTHS1", "rw"]
    );
    assert_eq!(
        bridge.get("Service", "PrivateNetwork").as_deref(),
        Some("yes")
    );
    let can = sys(&p, "husky-can-driver.service");
    for i in 0..4 {
        let dev = format!("sys-subsystem-net-devices-can{i}.device");
        assert!(
            can.has("Unit", "After", &dev) && can.has("Unit", "Wants", &dev),
            "{dev}"
        );
        let net = Unit::read(&p.join(format!("etc/systemd/network/80-husky-can{i}.network")));
        assert_eq!(
            net.get("Match", "Name").as_deref(),
            Some(format!("can{i}").as_str())
        );
        assert_eq!(net.get("CAN", "BitRate").as_deref(), Some("1000000"));
    }
    assert_eq!(
        can.list("Service", "RestrictAddressFamilies"),
        ["AF_UNIX", "AF_CAN"]
    );
    assert_eq!(can.get("Service", "IPAddressDeny").as_deref(), Some("any"));
    // A Pixhawk on USB: the unit allows that device, after the config changed and install ran.
    let conf = p.join("etc/husky/husky.toml");
    let shipped = std::fs::read_to_string(&conf).unwrap();
    std::fs::write(
        &conf,
        shipped.replace("serial:/dev/ttyTHS1:921600", "serial:/dev/ttyACM0:115200"),
    )
    .unwrap();
    install(&p, &[]);
    let bridge = sys(&p, "husky-mavlink-bridge.service");
    assert_eq!(
        bridge.list("Service", "DeviceAllow"),
        ["/dev/ttyACM0", "rw"]
    );
    std::fs::remove_dir_all(&p).ok();

    // Renamed interfaces, another bit rate, two simulated buses, MAVLink over UDP.
    let p = installed("link-udp", Some(UDP_CONFIG), &[]);
    let nets: BTreeSet<String> = files_under(&p.join("etc/systemd/network"));
    assert_eq!(
        nets,
        BTreeSet::from([
            "/80-husky-legs_a.network".to_string(),
            "/80-husky-legs_b.network".to_string()
        ])
    );
    let net = Unit::read(&p.join("etc/systemd/network/80-husky-legs_b.network"));
    assert_eq!(net.get("CAN", "BitRate").as_deref(), Some("500000"));
    let can = sys(&p, "husky-can-driver.service");
    assert!(can.has("Unit", "After", "sys-subsystem-net-devices-legs_a.device"));
    assert!(!can.has("Unit", "After", "sys-subsystem-net-devices-legs_c.device"));
    assert!(can.has("Service", "RestrictAddressFamilies", "AF_INET"));
    let bridge = sys(&p, "husky-mavlink-bridge.service");
    assert!(bridge.list("Service", "DeviceAllow").is_empty());
    assert_eq!(
        bridge.get("Service", "PrivateDevices").as_deref(),
        Some("yes")
    );
    assert!(bridge.has("Service", "IPAddressAllow", "localhost"));
    // A config the services would refuse is refused here too, and nothing is rendered from it.
    std::fs::write(p.join("etc/husky/husky.toml"), "[mavlink]\nurl = 3\n").unwrap();
    let o = run_install(&p, &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("does not validate"));
    std::fs::remove_dir_all(&p).ok();
}

#[test]
fn the_simulated_robots_units_take_their_lines_from_hil_toml_over_husky_toml() {
    // The shipped files: the robot on SocketCAN and a serial port, the overlay on loopback.
    let p = installed("hil-lines", None, &[]);
    let can = sys(&p, "husky-hil-can-driver.service");
    assert!(
        !can.list("Unit", "After")
            .iter()
            .any(|u| u.ends_with(".device")),
        "no CAN interface to wait for on udp_multicast"
    );
    assert!(can.has("Service", "RestrictAddressFamilies", "AF_INET"));
    assert_eq!(
        can.list("Service", "IPAddressAllow"),
        ["localhost", "multicast"]
    );
    let bridge = sys(&p, "husky-hil-mavlink-bridge.service");
    assert!(bridge.list("Service", "DeviceAllow").is_empty());
    assert_eq!(
        bridge.get("Service", "PrivateDevices").as_deref(),
        Some("yes")
    );
    assert_eq!(bridge.list("Service", "IPAddressAllow"), ["localhost"]);
    // ... while the robot's own units keep husky.toml's serial port and SocketCAN.
    let real = sys(&p, "husky-mavlink-bridge.service");
    assert_eq!(real.list("Service", "DeviceAllow"), ["/dev/ttyTHS1", "rw"]);
    assert!(!sys(&p, "husky-can-driver.service").has(
        "Service",
        "RestrictAddressFamilies",
        "AF_INET"
    ));
    // An overlay changed locally is kept (the new default beside it); one that puts a bus on
    // SocketCAN is said to keep husky-hil.target from starting, and the robot's units install.
    let hil = p.join("etc/husky/hil.toml");
    let shipped = std::fs::read_to_string(&hil).unwrap();
    let changed = shipped.replacen(
        "transport = \"udp_multicast\"",
        "transport = \"socketcan\"",
        1,
    );
    assert_ne!(changed, shipped);
    std::fs::write(&hil, &changed).unwrap();
    let out = install(&p, &[]);
    assert!(
        out.contains("keep /etc/husky/hil.toml (changed locally)"),
        "{out}"
    );
    assert_eq!(std::fs::read_to_string(&hil).unwrap(), changed);
    assert_eq!(
        std::fs::read_to_string(p.join("etc/husky/hil.toml.new")).unwrap(),
        shipped
    );
    assert!(out.contains("husky-hil.target will not start"), "{out}");
    let can = sys(&p, "husky-hil-can-driver.service");
    assert!(can.has("Unit", "After", "sys-subsystem-net-devices-can0.device"));
    // An overlay that does not parse is refused, named.
    std::fs::write(&hil, "[mavlink\n").unwrap();
    let o = run_install(&p, &[]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("hil.toml") && err.contains("does not validate"),
        "{err}"
    );
    std::fs::remove_dir_all(&p).ok();
}

#[test]
fn can_link_names_an_adapter_by_serial_or_path_and_keeps_it() {
    let p = tempfile_dir("canlink");
    install(
        &p,
        &[
            "--can-link",
            "can2=serial:004A00253133510B",
            "--can-link=can0=path:platform-c310000.mttcan",
        ],
    );
    let l = Unit::read(&p.join("etc/systemd/network/10-husky-can2.link"));
    assert_eq!(
        l.get("Match", "Property").as_deref(),
        Some("ID_SERIAL_SHORT=004A00253133510B")
    );
    assert_eq!(l.get("Link", "Name").as_deref(), Some("can2"));
    let l = Unit::read(&p.join("etc/systemd/network/10-husky-can0.link"));
    assert_eq!(
        l.get("Match", "Path").as_deref(),
        Some("platform-c310000.mttcan")
    );
    let out = install(&p, &[]);
    assert!(
        out.contains("keep /etc/systemd/network/10-husky-can2.link"),
        "{out}"
    );
    let o = run_install(&p, &["--can-link", "can2=serial"]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "a bad --can-link is a usage error"
    );
    install(&p, &["--uninstall"]);
    assert!(files_under(&p).is_empty(), "{:?}", files_under(&p));
    std::fs::remove_dir_all(&p).ok();
}

#[test]
fn tmpfiles_make_the_iceoryx2_folder_for_the_service_user() {
    let p = installed("tmpfiles", None, &[]);
    let t = std::fs::read_to_string(p.join("etc/tmpfiles.d/husky.conf")).unwrap();
    let lines: Vec<Vec<&str>> = t
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| l.split_whitespace().collect())
        .collect();
    for (kind, dir) in [
        ("D", "/tmp/iceoryx2"),
        ("d", "/tmp/iceoryx2/nodes"),
        ("d", "/tmp/iceoryx2/services"),
        ("d", "/run/husky"),
    ] {
        assert!(
            lines
                .iter()
                .any(|l| l.len() >= 5 && l[..5] == [kind, dir, "0750", "husky", "husky"]),
            "{dir}: {t}"
        );
    }
    assert!(
        lines.iter().any(|l| l[..] == ["x", "/tmp/iceoryx2"]),
        "not aged: {t}"
    );
    // The units may write there: /tmp/iceoryx2 and /dev/shm, nothing else of /tmp.
    for s in SERVICES {
        let u = Unit::read(&p.join("etc/systemd/system").join(s));
        let rw = u.list("Service", "ReadWritePaths");
        assert_eq!(rw, ["/dev/shm", "/tmp/iceoryx2"], "{s}");
    }
    // systemd-tmpfiles makes them so, in a root of the test's own with a user husky.
    if Command::new("systemd-tmpfiles")
        .arg("--version")
        .output()
        .is_ok()
    {
        let root = tempfile_dir("tmpfiles-root");
        for d in ["etc/tmpfiles.d", "tmp", "run"] {
            std::fs::create_dir_all(root.join(d)).unwrap();
        }
        std::fs::copy(
            p.join("etc/tmpfiles.d/husky.conf"),
            root.join("etc/tmpfiles.d/husky.conf"),
        )
        .unwrap();
        std::fs::write(
            root.join("etc/passwd"),
            "husky:x:64990:64990::/nonexistent:/usr/sbin/nologin\n",
        )
        .unwrap();
        std::fs::write(root.join("etc/group"), "husky:x:64990:\n").unwrap();
        let o = Command::new("systemd-tmpfiles")
            .arg("--create")
            .arg(format!("--root={}", root.display()))
            .arg("husky.conf")
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        use std::os::unix::fs::MetadataExt;
        for d in [
            "tmp/iceoryx2",
            "tmp/iceoryx2/nodes",
            "tmp/iceoryx2/services",
            "run/husky",
        ] {
            let m = std::fs::metadata(root.join(d)).unwrap();
            assert_eq!(
                (m.uid(), m.gid(), m.mode() & 0o7777),
                (64990, 64990, 0o750),
                "{d}"
            );
        }
        // A running stack's files stay when the file is applied again (install.sh does); a
        // boot empties the folder.
        let stale = root.join("tmp/iceoryx2/nodes/old");
        std::fs::write(&stale, "").unwrap();
        let apply = |args: &[&str]| {
            let o = Command::new("systemd-tmpfiles")
                .args(args)
                .arg(format!("--root={}", root.display()))
                .arg("husky.conf")
                .output()
                .unwrap();
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        };
        apply(&["--create"]);
        assert!(stale.exists());
        apply(&["--create", "--remove", "--boot"]);
        assert!(
            !stale.exists(),
            "a boot leaves the last boot's iceoryx2 files"
        );
        assert!(root.join("tmp/iceoryx2/nodes").is_dir());
        std::fs::remove_dir_all(&root).ok();
    } else {
        eprintln!("SKIP (part): no systemd-tmpfiles to apply the file");
    }
    std::fs::remove_dir_all(&p).ok();
}

/// The swap and the umbrella stop, run by a real systemd: a user manager (PID 1 is not
/// systemd here) in a private mount namespace, with units whose [Unit] dependencies are the
/// installed units' and whose processes log their start and, 300 ms after SIGTERM, their exit.
const HARNESS: &str = r#"
set -u
units=$1; work=$2
mount --make-rprivate /
# The user manager below takes the cgroup it finds for its own: on a cgroup v1 host it moved every
# process of the root cgroup (PID 1 and all) into a new init.scope whose cpu.rt_runtime_us is 0,
# and SCHED_FIFO was refused to every process started afterwards (the process tests then failed).
# In this mount namespace it sees a cgroup2 hierarchy instead (no controllers on such a host).
mount -t cgroup2 none /sys/fs/cgroup || echo "cgroup2 not mounted: the manager sees the host's cgroups" >&2
mkdir -p /run/systemd && mount -t tmpfs tmpfs /run/systemd && mkdir /run/systemd/system
mkdir -p "$work/xdg" "$work/config/systemd/user" && chmod 700 "$work/xdg"
export XDG_RUNTIME_DIR=$work/xdg XDG_CONFIG_HOME=$work/config
log=$work/events.log
: > "$log"
cat > "$work/fake" <<'EOS'
#!/bin/bash
echo "$(date +%s.%N) start $1" >> "$2"
trap 'sleep 0.3; echo "$(date +%s.%N) stopped $1" >> "$2"; exit 0' TERM
while :; do sleep 0.05 & wait $!; done
EOS
chmod +x "$work/fake"
for f in "$units"/*.service "$units"/*.target; do
  n=$(basename "$f")
  {
    echo "[Unit]"
    awk '/^\[/{s=$0; next} s=="[Unit]" && /^(PartOf|Conflicts|After|Before|Wants|Requires|BindsTo)=/' "$f" |
      sed -E 's/ ?(systemd-networkd\.service|network-online\.target|network\.target|sys-subsystem-net-devices-[^ ]*\.device)//g' |
      grep -Ev '^[A-Za-z]+=$'
    case "$n" in
      *.service) printf '[Service]\nType=exec\nExecStart=%s %s %s\nTimeoutStopSec=5s\nKillMode=mixed\n' "$work/fake" "${n%.service}" "$log" ;;
    esac
  } > "$work/config/systemd/user/$n"
done
/lib/systemd/systemd --user --log-target=console --log-level=warning > "$work/manager.log" 2>&1 &
mpid=$!
for i in $(seq 100); do
  systemctl --user is-system-running 2>/dev/null | grep -qE 'running|degraded' && break
  sleep 0.1
done
step() {
  echo "$(date +%s.%N) step $*" >> "$log"
  timeout 30 systemctl --user "$@" || echo "$(date +%s.%N) failed $*" >> "$log"
  # systemctl returns when the target's own job is done; the rest of its transaction (a driver's
  # start, a conflicting unit's stop) may still run. The next step waits for it, as an operator
  # does who sees the swap through; a step into an unfinished swap has left no plant running.
  for i in $(seq 100); do
    [ -z "$(systemctl --user list-jobs --no-legend 2>/dev/null)" ] && break
    sleep 0.1
  done
  sleep 0.2
}
state() { echo "$(date +%s.%N) state $(systemctl --user is-active husky-controller husky-plant-sim husky-can-driver husky-mavlink-bridge husky-record husky-robot-sim husky-hil-can-driver husky-hil-mavlink-bridge | tr '\n' ' ')" >> "$log"; }
step start husky-sim.target
step start husky-hw.target
step start husky-sim.target
step stop husky.target
state
step start husky-controller.service
step stop husky.target
state
step start husky-sim.target
step start husky-hil.target
step start husky-hw.target
step start husky-hil.target
step start husky-sim.target
step stop husky.target
state
kill $mpid; wait $mpid 2>/dev/null
cat "$log"
"#;

/// Runs HARNESS on a folder of units; the event log as (time, what, unit).
fn run_harness(units: &Path) -> Option<Vec<(f64, String, String)>> {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("SKIP: the systemd transaction check needs root (a mount namespace)");
        return None;
    }
    if !Path::new("/lib/systemd/systemd").exists() {
        eprintln!("SKIP: no /lib/systemd/systemd on this machine");
        return None;
    }
    let work = tempfile_dir("harness");
    std::fs::write(work.join("harness.sh"), HARNESS).unwrap();
    let o = Command::new("timeout")
        .args(["120", "unshare", "--mount", "bash"])
        .arg(work.join("harness.sh"))
        .arg(units)
        .arg(&work)
        .output()
        .unwrap();
    if !o.status.success() && String::from_utf8_lossy(&o.stderr).contains("unshare failed") {
        eprintln!(
            "SKIP: no mount namespace here: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        std::fs::remove_dir_all(&work).ok();
        return None;
    }
    let log = String::from_utf8_lossy(&o.stdout).into_owned();
    let manager = std::fs::read_to_string(work.join("manager.log")).unwrap_or_default();
    let events: Vec<(f64, String, String)> = log
        .lines()
        .filter_map(|l| {
            let mut w = l.splitn(3, ' ');
            Some((
                w.next()?.parse().ok()?,
                w.next()?.to_string(),
                w.next().unwrap_or("").to_string(),
            ))
        })
        .collect();
    assert!(
        events.iter().any(|e| e.1 == "start"),
        "the user manager ran nothing: {log}\n{manager}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    std::fs::remove_dir_all(&work).ok();
    Some(events)
}

/// The time of the first `what` of `unit` after `from`.
fn first(events: &[(f64, String, String)], from: f64, what: &str, unit: &str) -> f64 {
    events
        .iter()
        .find(|e| e.0 >= from && e.1 == what && e.2 == unit)
        .unwrap_or_else(|| panic!("no {what} {unit} after {from}: {events:#?}"))
        .0
}

#[test]
fn systemd_runs_the_swap_stop_before_start_in_both_directions() {
    let p = installed("swap", None, &[]);
    let Some(ev) = run_harness(&p.join("etc/systemd/system")) else {
        std::fs::remove_dir_all(&p).ok();
        return;
    };
    let steps: Vec<f64> = ev.iter().filter(|e| e.1 == "step").map(|e| e.0).collect();
    assert_eq!(steps.len(), 12, "{ev:#?}");
    assert!(!ev.iter().any(|e| e.1 == "failed"), "{ev:#?}");
    // Every swap among the three plants (sim -> hw, hw -> sim, then sim -> hil -> hw -> hil ->
    // sim): every unit of the plant going out has exited before any unit of the one coming in
    // starts.
    let sim = ["husky-plant-sim"];
    let hw = ["husky-can-driver", "husky-mavlink-bridge"];
    let hil = [
        "husky-robot-sim",
        "husky-hil-can-driver",
        "husky-hil-mavlink-bridge",
    ];
    let swaps: [(usize, &[&str], &[&str]); 6] = [
        (1, &sim, &hw),
        (2, &hw, &sim),
        (7, &sim, &hil),
        (8, &hil, &hw),
        (9, &hw, &hil),
        (10, &hil, &sim),
    ];
    for (k, out, into) in swaps {
        for o in out {
            let gone = first(&ev, steps[k], "stopped", o);
            for i in into {
                let started = first(&ev, steps[k], "start", i);
                assert!(
                    gone < started,
                    "step {k}: {i} started before {o} exited: {ev:#?}"
                );
            }
        }
    }
    // The controller and the recorder ran through every swap: started once in each sequence.
    for (from, to) in [(0.0, steps[3]), (steps[6], steps[11])] {
        for s in ["husky-controller", "husky-record"] {
            let starts = ev
                .iter()
                .filter(|e| e.0 >= from && e.0 < to && e.1 == "start" && e.2 == s)
                .count();
            assert_eq!(starts, 1, "{s} restarted by a swap: {ev:#?}");
        }
    }
    // systemctl stop husky.target stops everything, and returns when it has; also when
    // husky.target itself was not started (a unit started by hand).
    let states: Vec<&String> = ev.iter().filter(|e| e.1 == "state").map(|e| &e.2).collect();
    assert_eq!(states.len(), 3, "{ev:#?}");
    for s in states {
        assert!(
            s.split_whitespace().all(|w| w == "inactive"),
            "after stop husky.target: {s}"
        );
    }
    let rec = first(&ev, steps[3], "stopped", "husky-record");
    let ctl = first(&ev, steps[3], "stopped", "husky-controller");
    assert!(ctl < rec, "the recorder stops last: {ev:#?}");
    std::fs::remove_dir_all(&p).ok();
}

/// The operators' access, as on the robot, in a private mount namespace (root only; nothing
/// outside it changes): users and groups of the test's own (private copies of /etc/passwd,
/// /etc/group, /etc/shadow), a fresh /tmp, /run and /dev/shm, /tmp/iceoryx2 made by the installed
/// tmpfiles.d file, the installed sudoers rule and binary. The service user `husky` runs the
/// controller and the simulated plant; `huskyop` (in group husky) reads the status through
/// `sudo -u husky`; `huskyout` (not in the group) is refused by sudo; without sudo the operator
/// cannot open iceoryx2's owner-only files, which is why the rule exists.
const PERMISSIONS: &str = r#"
set -u
work=$1; cfg=$work/husky.toml
mount --make-rprivate /
for f in passwd group shadow; do
  cp /etc/$f "$work/$f"
  mount --bind "$work/$f" /etc/$f
done
grep -q '^husky:' /etc/passwd && { echo "SKIP a user husky exists on this machine"; exit 0; }
echo 'husky:x:64991:64991::/nonexistent:/usr/sbin/nologin' >> "$work/passwd"
echo 'huskyop:x:64992:64992::/nonexistent:/bin/sh' >> "$work/passwd"
echo 'huskyout:x:64993:64993::/nonexistent:/bin/sh' >> "$work/passwd"
echo 'husky:x:64991:huskyop' >> "$work/group"
echo 'huskyop:x:64992:' >> "$work/group"
echo 'huskyout:x:64993:' >> "$work/group"
for u in husky huskyop huskyout; do echo "$u:!:19000:0:99999:7:::" >> "$work/shadow"; done
mount -t tmpfs -o mode=1777 tmpfs /tmp
mount -t tmpfs -o mode=1777 tmpfs /dev/shm
mount -t tmpfs -o mode=0755 tmpfs /run
mount -t tmpfs -o mode=0755 tmpfs /usr/local/bin
cp "$work/husky" /usr/local/bin/husky
[ -d /etc/sudoers.d ] || { echo "SKIP no /etc/sudoers.d (sudo's package makes it)"; exit 0; }
mount -t tmpfs -o mode=0755 tmpfs /etc/sudoers.d
cp "$work/sudoers" /etc/sudoers.d/husky
systemd-tmpfiles --create "$work/husky.conf" || echo "RESULT tmpfiles failed"
echo "RESULT tmpdir $(stat -c '%U:%G %a' /tmp/iceoryx2)"
as() { local u=$1; shift; setpriv --reuid "$u" --regid "$(id -g "$u")" --init-groups "$@"; }
# In the background setpriv itself is the job (it execs husky), so $! is husky's pid: a function
# sent to the background would be a subshell, and its TERM would leave husky running.
bg() { local u=$1; shift; setpriv --reuid "$u" --regid "$(id -g "$u")" --init-groups "$@" & }
bg husky /usr/local/bin/husky controller --config "$cfg" > "$work/controller.log" 2>&1
c=$!
bg husky /usr/local/bin/husky plant-sim --config "$cfg" > "$work/plant.log" 2>&1
p=$!
ok=0
for i in $(seq 200); do
  if as husky /usr/local/bin/husky status --config "$cfg" > "$work/status-husky.txt" 2>&1 &&
     grep -q controller "$work/status-husky.txt" && grep -q plant "$work/status-husky.txt"; then ok=1; break; fi
  sleep 0.1
done
echo "RESULT service-user $ok"
as huskyop sudo -n -u husky /usr/local/bin/husky status --config "$cfg" > "$work/status-op.txt" 2>&1
echo "RESULT operator-sudo $? $(grep -c controller "$work/status-op.txt")"
as huskyop /usr/local/bin/husky status --config "$cfg" > "$work/status-op-direct.txt" 2>&1
echo "RESULT operator-direct $? $(grep -c controller "$work/status-op-direct.txt")"
as huskyout sudo -n -u husky /usr/local/bin/husky status --config "$cfg" > "$work/status-out.txt" 2>&1
echo "RESULT outsider-sudo $?"
as huskyop sudo -n -u husky /usr/local/bin/husky plant-sim --config "$cfg" > "$work/op-plant.txt" 2>&1
echo "RESULT operator-other-subcommand $?"
kill -TERM $c $p; wait $c $p
left=$(pgrep -u husky -f 'husky (controller|plant-sim) --config '"$cfg" | wc -l)
echo "RESULT left-running $left"
echo "RESULT owner $(stat -c '%U' /tmp/iceoryx2/nodes)"
"#;

/// These tests mount a fresh tmpfs on /tmp in their namespace: a checkout under /tmp (the
/// binary, CARGO_TARGET_TMPDIR) would vanish inside it and fail them obscurely. Say so instead.
fn require_checkout_outside_tmp() {
    for path in [env!("CARGO_BIN_EXE_husky"), env!("CARGO_TARGET_TMPDIR")] {
        assert!(
            !Path::new(path).starts_with("/tmp"),
            "{path} is under /tmp, which this test's mount namespace replaces with a fresh tmpfs: \
             run the tests from a checkout outside /tmp"
        );
    }
}

#[test]
fn a_member_of_the_husky_group_reads_the_status_through_sudo_and_others_cannot() {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("SKIP: needs root to make users in a private mount namespace");
        return;
    }
    require_checkout_outside_tmp();
    for tool in ["sudo", "setpriv", "unshare", "systemd-tmpfiles"] {
        if Command::new("sh")
            .arg("-c")
            .arg(format!("command -v {tool}"))
            .output()
            .map_or(true, |o| !o.status.success())
        {
            eprintln!("SKIP: {tool} is not installed (apt-get install sudo util-linux systemd)");
            return;
        }
    }
    let p = installed("perm", None, &[]);
    // Outside /tmp (a fresh tmpfs in the namespace), readable by the service user.
    let work = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!(
        "husky-perm-{}-{}",
        std::process::id(),
        rand_suffix()
    ));
    std::fs::create_dir_all(&work).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&work, std::fs::Permissions::from_mode(0o755)).unwrap();
    std::fs::write(
        work.join("husky.toml"),
        format!(
            "[ipc]\nprefix = \"husky_perm{}_\"\n[realtime]\nlock_memory = false\n\
             controller = {{ priority = 0, cpus = [] }}\nplant = {{ priority = 0, cpus = [] }}\n",
            std::process::id()
        ),
    )
    .unwrap();
    // What the script installs in the namespace, from the installed tree (under /tmp, which the
    // namespace replaces).
    std::fs::copy(p.join("usr/local/bin/husky"), work.join("husky")).unwrap();
    std::fs::copy(p.join("etc/sudoers.d/husky"), work.join("sudoers")).unwrap();
    std::fs::copy(p.join("etc/tmpfiles.d/husky.conf"), work.join("husky.conf")).unwrap();
    std::fs::write(work.join("perm.sh"), PERMISSIONS).unwrap();
    let o = Command::new("timeout")
        .args(["120", "unshare", "--mount", "bash"])
        .arg(work.join("perm.sh"))
        .arg(&work)
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    let logs = [
        "controller.log",
        "plant.log",
        "status-op.txt",
        "status-op-direct.txt",
    ]
    .iter()
    .map(|f| {
        format!(
            "--- {f}\n{}",
            std::fs::read_to_string(work.join(f)).unwrap_or_default()
        )
    })
    .collect::<String>();
    if let Some(l) = out.lines().find(|l| l.starts_with("SKIP")) {
        eprintln!("{l}");
        return;
    }
    let result = |k: &str| -> String {
        out.lines()
            .find_map(|l| l.strip_prefix(&format!("RESULT {k} ")))
            .unwrap_or_else(|| panic!("no {k}: {out}\n{err}\n{logs}"))
            .to_string()
    };
    assert_eq!(result("tmpdir"), "husky:husky 750", "{out}");
    assert_eq!(result("service-user"), "1", "{out}\n{err}\n{logs}");
    assert_eq!(
        result("operator-sudo"),
        "0 1",
        "the operator through sudo: {out}\n{logs}"
    );
    assert_ne!(
        result("operator-direct"),
        "0 1",
        "without sudo iceoryx2's owner-only files are closed to the group: {out}\n{logs}"
    );
    assert_ne!(
        result("outsider-sudo"),
        "0",
        "a non-member through sudo: {out}"
    );
    assert_ne!(
        result("operator-other-subcommand"),
        "0",
        "sudo allows only the operator commands"
    );
    assert_eq!(result("owner"), "husky");
    assert_eq!(
        result("left-running"),
        "0",
        "the service user's controller or plant-sim outlived the test"
    );
    std::fs::remove_dir_all(&work).ok();
    std::fs::remove_dir_all(&p).ok();
}

/// The installed controller, plant-sim and recorder units, hardening and all, run by a real
/// systemd (a user manager of root in a private mount namespace, since PID 1 is not systemd
/// here) as the user `husky` of a private /etc/passwd, with /tmp/iceoryx2 from the installed
/// tmpfiles.d file: controller, plant and recorder healthy in `husky status`, the recorder writes a
/// recording only user and group can read, and `systemctl stop husky.target` stops all three.
/// What differs from the system manager, and why: the recorder's WorkingDirectory= becomes
/// `%S/husky` (a user manager's StateDirectory= is not under /var/lib),
/// the manager's notify socket is opened to the service user (the system one is world-writable),
/// and the config is the test's (its own iceoryx2 prefix, under the test's folder).
const REAL: &str = r#"
set -u
units=$1; work=$2; bin=$3
mount --make-rprivate /
# The user manager below takes the cgroup it finds for its own: on a cgroup v1 host it moved every
# process of the root cgroup (PID 1 and all) into a new init.scope whose cpu.rt_runtime_us is 0,
# and SCHED_FIFO was refused to every process started afterwards (the process tests then failed).
# In this mount namespace it sees a cgroup2 hierarchy instead (no controllers on such a host).
mount -t cgroup2 none /sys/fs/cgroup || echo "cgroup2 not mounted: the manager sees the host's cgroups" >&2
for f in passwd group shadow; do cp /etc/$f "$work/$f"; mount --bind "$work/$f" /etc/$f; done
grep -q '^husky:' "$work/passwd" || {
  echo 'husky:x:64991:64991::/nonexistent:/usr/sbin/nologin' >> "$work/passwd"
  echo 'husky:x:64991:' >> "$work/group"
  echo 'husky:!:19000:0:99999:7:::' >> "$work/shadow"
}
mount -t tmpfs -o mode=1777 tmpfs /tmp
mount -t tmpfs -o mode=1777 tmpfs /dev/shm
mount -t tmpfs -o mode=0755 tmpfs /run
mkdir -p /run/systemd/system
# The nodes PID 1 makes at boot, that ProtectHome= and ProtectKernelLogs= mount over what they hide.
i=/run/systemd/inaccessible; mkdir -p $i/dir; touch $i/reg; mknod $i/chr c 0 0; mknod $i/blk b 0 0
mkfifo $i/fifo; python3 -c "import socket; socket.socket(socket.AF_UNIX).bind('$i/sock')"; chmod 000 $i/*
systemd-tmpfiles --create "$work/husky.conf"
mkdir -p "$work/xdg" "$work/config/systemd/user" && chmod 700 "$work/xdg"
export XDG_RUNTIME_DIR=$work/xdg XDG_CONFIG_HOME=$work/config
for n in husky-controller.service husky-plant-sim.service husky-record.service husky.target husky-sim.target \
    husky-hil.target husky-robot-sim.service husky-hil-can-driver.service husky-hil-mavlink-bridge.service; do
  sed -e "s|^WorkingDirectory=/var/lib/husky|WorkingDirectory=%S/husky|" \
      -e "s|/usr/local/bin/husky|$bin|g" -e "s|/etc/husky/husky.toml|$work/husky.toml|g" \
      -e "s|/etc/husky/hil.toml|$work/hil.toml|g" \
      -e "s|^Restart=on-failure|Restart=no|" "$units/$n" > "$work/config/systemd/user/$n"
  case $n in *.service)
    printf '[Service]\nStandardOutput=append:%s/%s.log\nStandardError=append:%s/%s.log\n' "$work" "$n" "$work" "$n" >> "$work/config/systemd/user/$n" ;;
  esac
done
/lib/systemd/systemd --user > "$work/manager.log" 2>&1 &
mpid=$!
for i in $(seq 100); do systemctl --user is-system-running 2>/dev/null | grep -qE 'running|degraded' && break; sleep 0.1; done
chmod 711 "$work/xdg" "$work/xdg/systemd"; chmod 777 "$work/xdg/systemd/notify"
timeout 60 systemctl --user start husky-sim.target; rc=$?; echo "RESULT start $rc"
ok=0
[ $rc -eq 0 ] || { kill $mpid; exit 0; }
for i in $(seq 300); do
  setpriv --reuid husky --regid husky --init-groups "$bin" status --config "$work/husky.toml" > "$work/status.txt" 2>&1
  grep -q '^controller *ok' "$work/status.txt" && grep -q '^plant-sim *ok' "$work/status.txt" &&
    grep -q '^recorder *ok' "$work/status.txt" && { ok=1; break; }
  sleep 0.1
done
echo "RESULT healthy $ok"
echo "RESULT active $(systemctl --user is-active husky-controller husky-plant-sim husky-record | tr '\n' ' ')"
# The swap into the third plant: the simulated robot behind the robot's own drivers.
ctl=$(systemctl --user show -p MainPID --value husky-controller)
timeout 60 systemctl --user start husky-hil.target; echo "RESULT hil-start $?"
ok=0
for i in $(seq 300); do
  setpriv --reuid husky --regid husky --init-groups "$bin" status --config "$work/husky.toml" > "$work/status-hil.txt" 2>&1
  grep -q '^controller *ok' "$work/status-hil.txt" && grep -q '^robot-sim *ok' "$work/status-hil.txt" &&
    grep -q '^can-driver *ok' "$work/status-hil.txt" && grep -q '^mavlink-bridge *ok' "$work/status-hil.txt" &&
    { ok=1; break; }
  sleep 0.1
done
echo "RESULT hil-healthy $ok"
# What the controller now reads: the CAN driver's JointState, from the hardware path.
setpriv --reuid husky --regid husky --init-groups "$bin" echo joint_state --json -n 1 --timeout 5 --config "$work/husky.toml" > "$work/joint_state.json" 2>&1
echo "RESULT hil-source $(grep -o '"source":[0-9]*' "$work/joint_state.json" | head -1)"
echo "RESULT hil-active $(systemctl --user is-active husky-plant-sim husky-robot-sim husky-hil-can-driver husky-hil-mavlink-bridge husky-record | tr '\n' ' ')"
echo "RESULT hil-controller $([ "$(systemctl --user show -p MainPID --value husky-controller)" = "$ctl" ] && echo kept || echo restarted)"
timeout 60 systemctl --user stop husky.target; echo "RESULT stop $?"
echo "RESULT after $(systemctl --user is-active husky-controller husky-plant-sim husky-record husky-robot-sim husky-hil-can-driver husky-hil-mavlink-bridge | tr '\n' ' ')"
f=$(find "$work/config/husky/runs" -name recording.mcap | head -1)
echo "RESULT recording $(stat -c '%U:%G %a %s' "$f")"
kill $mpid; wait $mpid 2>/dev/null
"#;

#[test]
fn the_hardened_units_run_the_stack_under_systemd_as_the_service_user() {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 || !Path::new("/lib/systemd/systemd").exists() {
        eprintln!(
            "SKIP: needs root and /lib/systemd/systemd (a user manager in a mount namespace)"
        );
        return;
    }
    require_checkout_outside_tmp();
    let p = installed("real", None, &[]);
    // Outside /tmp (a fresh tmpfs in the namespace), readable by the service user.
    let work = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!(
        "husky-real-{}-{}",
        std::process::id(),
        rand_suffix()
    ));
    std::fs::create_dir_all(&work).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&work, std::fs::Permissions::from_mode(0o755)).unwrap();
    std::fs::copy(p.join("etc/tmpfiles.d/husky.conf"), work.join("husky.conf")).unwrap();
    // The installed binary, where the service user can reach it.
    std::fs::copy(p.join("usr/local/bin/husky"), work.join("husky")).unwrap();
    let conf = work.join("husky.toml");
    std::fs::write(
        &conf,
        format!("[ipc]\nprefix = \"husky_real{}_\"\n", std::process::id()),
    )
    .unwrap();
    std::fs::set_permissions(&conf, std::fs::Permissions::from_mode(0o644)).unwrap();
    // The installed overlay of the simulated robot, on ports of this test's own.
    let base = 40000 + (std::process::id() % 400) * 5;
    let mut hil = std::fs::read_to_string(p.join("etc/husky/hil.toml")).unwrap();
    for i in 0..4 {
        hil = hil.replace(
            &format!("udp_port = {}", 43113 + i),
            &format!("udp_port = {}", base + i),
        );
    }
    hil = hil.replace("127.0.0.1:14540", &format!("127.0.0.1:{}", base + 4));
    assert!(hil.contains(&format!("udp_port = {}", base + 3)), "{hil}");
    let hil_conf = work.join("hil.toml");
    std::fs::write(&hil_conf, hil).unwrap();
    std::fs::set_permissions(&hil_conf, std::fs::Permissions::from_mode(0o644)).unwrap();
    // The installed units, outside /tmp too.
    let units = work.join("units");
    std::fs::create_dir_all(&units).unwrap();
    for n in unit_names() {
        // The robot's units refuse to start without SCHED_FIFO and locked memory
        // (`--realtime-required`); this VM grants SCHED_FIFO to nobody, not even root, so the
        // copies run without the flag. Everything else of the unit is as installed.
        let text = std::fs::read_to_string(p.join("etc/systemd/system").join(&n)).unwrap();
        std::fs::write(units.join(&n), text.replace(" --realtime-required", "")).unwrap();
    }
    std::fs::write(work.join("real.sh"), REAL).unwrap();
    let o = Command::new("timeout")
        .args(["150", "unshare", "--mount", "bash"])
        .arg(work.join("real.sh"))
        .arg(&units)
        .arg(&work)
        .arg(work.join("husky"))
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    let logs = [
        "husky-controller.service.log",
        "husky-plant-sim.service.log",
        "husky-record.service.log",
        "husky-robot-sim.service.log",
        "husky-hil-can-driver.service.log",
        "husky-hil-mavlink-bridge.service.log",
        "status.txt",
        "status-hil.txt",
        "joint_state.json",
        "manager.log",
    ]
    .iter()
    .map(|f| {
        let t = std::fs::read_to_string(work.join(f)).unwrap_or_default();
        let tail: Vec<&str> = t.lines().rev().take(15).collect();
        format!(
            "--- {f}\n{}\n",
            tail.into_iter().rev().collect::<Vec<_>>().join("\n")
        )
    })
    .collect::<String>();
    let result = |k: &str| -> String {
        out.lines()
            .find_map(|l| l.strip_prefix(&format!("RESULT {k} ")))
            .unwrap_or_else(|| {
                panic!(
                    "no {k}: {out}\n{}\n{logs}",
                    String::from_utf8_lossy(&o.stderr)
                )
            })
            .trim()
            .to_string()
    };
    assert_eq!(result("start"), "0", "{out}\n{logs}");
    assert_eq!(result("healthy"), "1", "{out}\n{logs}");
    assert_eq!(result("active"), "active active active", "{out}\n{logs}");
    assert_eq!(result("hil-start"), "0", "{out}\n{logs}");
    assert_eq!(result("hil-healthy"), "1", "{out}\n{logs}");
    assert_eq!(
        result("hil-active"),
        "inactive active active active active",
        "the plant out, the simulated robot and the drivers in: {out}\n{logs}"
    );
    assert_eq!(result("hil-controller"), "kept", "{out}\n{logs}");
    // Source::Hardware (2, ipc-types): the drivers' JointState, not the simulated plant's.
    assert_eq!(result("hil-source"), "\"source\":2", "{out}\n{logs}");
    assert_eq!(result("stop"), "0");
    assert!(
        result("after").split_whitespace().all(|s| s == "inactive"),
        "{out}\n{logs}"
    );
    let rec = result("recording");
    let mut w = rec.split_whitespace();
    assert_eq!(w.next(), Some("husky:husky"), "{rec}");
    assert_eq!(w.next(), Some("640"), "UMask=0027: {rec}");
    let size: u64 = w.next().unwrap().parse().unwrap();
    assert!(size > 10_000, "{rec}");
    std::fs::remove_dir_all(&work).ok();
    std::fs::remove_dir_all(&p).ok();
}
