//! The recorder's disk guard through the process (`[record]`, docs/recording.md "Disk guard"):
//! the quota removes the oldest runs and nothing else, a run alone over the quota stops with its
//! file finished and says so in its NodeStatus, and a disk already below `min_free_mb` records
//! nothing.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant, SystemTime};

use common::{Proc, assert_released, text, unique_prefix};
use ipc_types::{Health, NodeStatus};

const EXE: &str = env!("CARGO_BIN_EXE_husky");

fn prefix() -> String {
    unique_prefix("husky_tq")
}

/// A scratch directory: the runs folder and the config; removed on drop.
struct Dir(PathBuf);

impl Dir {
    fn new(tag: &str) -> Self {
        let d = std::env::temp_dir().join(format!("husky_test_{}_{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(d.join("runs")).expect("scratch");
        Self(d)
    }
    fn config(&self, record: &str) -> PathBuf {
        let p = self.0.join("husky.toml");
        let runs = self.0.join("runs");
        std::fs::write(
            &p,
            format!(
                "[record]\nruns_dir = {:?}\n{record}",
                runs.display().to_string()
            ),
        )
        .expect("config");
        p
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn husky(prefix: &str, config: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(EXE);
    c.args(args)
        .arg("--config")
        .arg(config)
        .args(["--prefix", prefix])
        .env_remove("NOTIFY_SOCKET")
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null());
    c
}

/// A finished run of `bytes` bytes, its recording last modified `age` ago.
fn old_run(dir: &Path, bytes: usize, age: Duration) {
    std::fs::create_dir_all(dir).unwrap();
    let f = std::fs::File::create(dir.join("recording.mcap")).unwrap();
    f.set_len(bytes as u64).unwrap();
    f.set_modified(SystemTime::now() - age).unwrap();
}

fn finished_mcap(path: &Path) -> mcap::Summary {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    mcap::Summary::read(&bytes)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .unwrap_or_else(|| panic!("{}: no summary section (not finished)", path.display()))
}

#[test]
fn the_quota_removes_the_oldest_runs_only_and_a_run_alone_over_it_stops_readable() {
    let d = Dir::new("quota");
    let runs = d.0.join("runs");
    // 0.6 + 0.6 MB of finished runs, and a folder that is not a run (no recording.mcap).
    old_run(
        &runs.join("20200101T000000Z"),
        600_000,
        Duration::from_secs(3600),
    );
    old_run(
        &runs.join("20200102T000000Z"),
        600_000,
        Duration::from_secs(1800),
    );
    std::fs::create_dir_all(runs.join("notes")).unwrap();
    std::fs::write(runs.join("notes/big.bin"), vec![0u8; 3_000_000]).unwrap();
    // 1 MB: at the start the oldest run must go (1.2 MB), the next one fits beside an empty
    // run. Once this run passes 0.4 MB that one goes too; once it alone passes 1 MB it stops.
    let cfg = d.config("quota_gb = 0.001\nmin_free_mb = 0.0\n");
    let p = prefix();
    let mut plant = Proc(
        husky(&p, &cfg, &["plant-sim"])
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("plant-sim"),
    );
    let rec = husky(&p, &cfg, &["record", "--duration", "60"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("record");
    let mut rec = Proc(rec);
    // Its status: Fault, saying why, once this run alone is over the quota (a plant at rest,
    // 2 kHz JointState, BodyState and SimTruth, compresses to about 0.16 MB/s; the quota is
    // checked every 5 s: about 10 s).
    let node = husky_runtime::create_node(
        &{
            let mut c = husky_config::Config::defaults();
            c.ipc.prefix = p.clone();
            c
        },
        "probe",
    )
    .expect("node");
    let st = ipc_types::subscriber(&ipc_types::node_status(&node, "recorder").unwrap(), 4).unwrap();
    // The first check, at the start: the oldest only (the next check is 5 s later).
    let until = Instant::now() + Duration::from_secs(10);
    while runs.join("20200101T000000Z").exists() && Instant::now() < until {
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(
        !runs.join("20200101T000000Z").exists(),
        "the oldest run stays"
    );
    assert!(
        runs.join("20200102T000000Z/recording.mcap").exists(),
        "the second oldest went with the oldest: {:?}",
        std::fs::read_dir(&runs)
            .unwrap()
            .flatten()
            .map(|e| (e.path(), common::dir_listing(&e.path())))
            .collect::<Vec<_>>()
    );
    let until = Instant::now() + Duration::from_secs(40);
    let mut seen: Option<NodeStatus> = None;
    while Instant::now() < until {
        while let Ok(Some(s)) = st.receive() {
            seen = Some(*s.payload());
        }
        if seen.is_some_and(|s| s.health() == Some(Health::Fault)) {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let s = seen.expect("a recorder status");
    assert_eq!(s.health(), Some(Health::Fault), "{:?}", s.detail());
    assert!(
        s.detail().contains("over record.quota_gb"),
        "{:?}",
        s.detail()
    );
    let removed = s.counters.iter().find(|c| c.name() == "runs_removed");
    assert_eq!(removed.map(|c| c.value), Some(2), "{s:?}");
    // Stopped, not gone: it stays until SIGTERM (a restart would start a run on the same disk).
    assert!(rec.0.try_wait().unwrap().is_none(), "the recorder exited");
    let status = rec.terminate();
    let mut err = String::new();
    use std::io::Read as _;
    rec.0
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    assert_eq!(status.code(), Some(1), "{err}");
    assert!(err.contains("over record.quota_gb"), "{err}");
    assert!(plant.terminate().success());

    assert!(!runs.join("20200102T000000Z").exists(), "an old run stays");
    assert!(
        runs.join("notes/big.bin").exists(),
        "not a run, yet removed"
    );
    let current: Vec<PathBuf> = std::fs::read_dir(&runs)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| !p.ends_with("notes"))
        .collect();
    assert_eq!(current.len(), 1, "{current:?}");
    let summary = finished_mcap(&current[0].join("recording.mcap"));
    let js = summary
        .channels
        .values()
        .find(|c| c.topic == "husky/plant/joint_state")
        .expect("joint_state channel");
    let n = summary
        .stats
        .as_ref()
        .and_then(|st| st.channel_message_counts.get(&js.id).copied())
        .unwrap_or(0);
    assert!(n > 1000, "{n} JointStates in the finished file");
    drop(st);
    drop(node);
    assert_released(&p);
}

#[test]
fn a_disk_below_min_free_records_nothing_and_says_why() {
    let d = Dir::new("free");
    // More than any disk has free.
    let cfg = d.config("quota_gb = 0.0\nmin_free_mb = 1e15\n");
    let p = prefix();
    let o = husky(&p, &cfg, &["record", "--duration", "1"])
        .output()
        .expect("record");
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("record.min_free_mb"), "{err}");
    // Nothing made: no run folder (a service restarted on a full disk would leave one a second).
    let made: Vec<_> = std::fs::read_dir(d.0.join("runs"))
        .unwrap()
        .flatten()
        .collect();
    assert!(made.is_empty(), "{made:?}");
    assert_released(&p);
}
