//! The systemd units and the install script (issue "On the robot").

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .unwrap()
}

fn unit_files() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(repo().join("systemd"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            matches!(
                p.extension().and_then(|e| e.to_str()),
                Some("service" | "target")
            )
        })
        .collect();
    v.sort();
    v
}

#[test]
fn systemd_analyze_verify_accepts_every_unit_and_target() {
    if Command::new("systemd-analyze")
        .arg("--version")
        .output()
        .is_err()
    {
        eprintln!("SKIP: systemd-analyze is not installed on this machine");
        return;
    }
    let bin = Path::new(env!("CARGO_BIN_EXE_husky"));
    let bindir = bin.parent().unwrap().to_str().unwrap().to_string();
    let dir = tempfile_dir("units");
    let mut paths = Vec::new();
    for f in unit_files() {
        let text = std::fs::read_to_string(&f).unwrap();
        assert!(
            text.contains("@BINDIR@") || f.extension().unwrap() == "target",
            "{f:?}"
        );
        let out = dir.join(f.file_name().unwrap());
        std::fs::write(&out, text.replace("@BINDIR@", &bindir)).unwrap();
        paths.push(out);
    }
    assert_eq!(paths.len(), 7, "5 services and 2 targets: {paths:?}");
    let o = Command::new("systemd-analyze")
        .arg("verify")
        .args(&paths)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success() && stderr.trim().is_empty(),
        "systemd-analyze verify: {stderr}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn targets_conflict_and_the_controller_survives_a_swap() {
    let read = |n: &str| std::fs::read_to_string(repo().join("systemd").join(n)).unwrap();
    assert!(read("husky-sim.target").contains("Conflicts=husky-hw.target"));
    assert!(read("husky-hw.target").contains("Conflicts=husky-sim.target"));
    // Stopping a target stops what is PartOf it: the plant side, never the controller.
    assert!(read("husky-plant-sim.service").contains("PartOf=husky-sim.target"));
    assert!(read("husky-can-driver.service").contains("PartOf=husky-hw.target"));
    assert!(read("husky-mavlink-bridge.service").contains("PartOf=husky-hw.target"));
    assert!(!read("husky-controller.service").contains("PartOf="));
    // The recorder, like the controller, is in both targets and part of neither: a swap goes
    // into the same recording.
    assert!(!read("husky-record.service").contains("PartOf="));
    for target in ["husky-sim.target", "husky-hw.target"] {
        for unit in ["husky-controller.service", "husky-record.service"] {
            assert!(
                read(target)
                    .lines()
                    .any(|l| l.starts_with("Wants=") && l.contains(unit)),
                "{target} does not want {unit}"
            );
        }
    }
    for f in unit_files()
        .iter()
        .filter(|f| f.extension().unwrap() == "service")
    {
        let t = std::fs::read_to_string(f).unwrap();
        for key in [
            "Type=notify",
            "WatchdogSec=",
            "Restart=on-failure",
            "User=husky",
            "RemoveIPC=no",
            "PrivateTmp=no",
            "NoNewPrivileges=yes",
            "ProtectSystem=strict",
            "LimitMEMLOCK=infinity",
            "LimitRTPRIO=",
        ] {
            assert!(t.contains(key), "{f:?} lacks {key}");
        }
        // Real-time priorities for the 2 kHz loops and the drivers only.
        let rt = !f.ends_with("husky-record.service");
        assert_eq!(t.contains("LimitRTPRIO=99"), rt, "{f:?}");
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

fn files_under(root: &Path) -> BTreeSet<String> {
    fn walk(root: &Path, d: &Path, out: &mut BTreeSet<String>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                out.insert(format!("/{}", p.strip_prefix(root).unwrap().display()));
            }
        }
    }
    let mut out = BTreeSet::new();
    walk(root, root, &mut out);
    out
}

fn install(prefix: &Path, extra: &[&str]) -> String {
    let o = Command::new(repo().join("systemd/install.sh"))
        .arg("--prefix")
        .arg(prefix)
        .arg("--binary")
        .arg(env!("CARGO_BIN_EXE_husky"))
        .args(extra)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "install.sh: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

#[test]
fn install_dry_run_lists_and_install_writes_exactly_the_expected_files() {
    let prefix = tempfile_dir("install");
    let mut expected: BTreeSet<String> = [
        "/usr/local/bin/husky",
        "/etc/husky/husky.toml",
        "/etc/systemd/system/husky-controller.service.d/cpu-affinity.conf",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    for f in unit_files() {
        expected.insert(format!(
            "/etc/systemd/system/{}",
            f.file_name().unwrap().to_str().unwrap()
        ));
    }
    for i in 0..4 {
        expected.insert(format!("/etc/systemd/network/80-husky-can{i}.network"));
    }
    let listed: BTreeSet<String> = install(&prefix, &["--dry-run"])
        .lines()
        .filter_map(|l| l.strip_prefix("install ").map(str::to_string))
        .collect();
    assert_eq!(listed, expected);
    assert!(files_under(&prefix).is_empty(), "--dry-run wrote files");
    let out = install(&prefix, &[]);
    assert_eq!(files_under(&prefix), expected, "{out}");
    // The installed units run the installed binary, not the build tree.
    let unit = std::fs::read_to_string(prefix.join("etc/systemd/system/husky-controller.service"))
        .unwrap();
    assert!(
        unit.contains("ExecStart=/usr/local/bin/husky controller --config /etc/husky/husky.toml")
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
    std::fs::remove_dir_all(&prefix).ok();
}
