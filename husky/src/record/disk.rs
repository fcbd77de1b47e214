//! The recorder's disk guard (`[record]` of the config): a recording never fills the disk.
//!
//! - **Free space**: every [`FREE_CHECK`] the free space of the recording's file system
//!   (`statvfs`, the blocks available to an unprivileged user) is compared with
//!   `record.min_free_mb`. Below it the recording stops: the writer finishes the MCAP file (its
//!   summary and index), so the file stays readable, and the recorder says why in its
//!   NodeStatus (health Fault, the detail) and the journal.
//! - **Quota**: every [`QUOTA_CHECK`] the runs in `record.runs_dir` are measured. While they
//!   total more than `record.quota_gb`, the oldest run goes (by the modification time of its
//!   `recording.mcap`), never the current one. A run is a directory of the runs folder that
//!   holds a `recording.mcap`: nothing else in the folder is touched. When the current run alone
//!   is over the quota, the recording stops as for free space. A recording outside the runs
//!   folder (`--out` elsewhere) has no quota, only the free-space limit.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

/// How often the free space is read.
pub const FREE_CHECK: Duration = Duration::from_secs(1);
/// How often the runs folder is measured (a walk of every run's files).
pub const QUOTA_CHECK: Duration = Duration::from_secs(5);

/// Bytes available to an unprivileged user on the file system of `path`.
pub fn free_bytes(path: &Path) -> std::io::Result<u64> {
    husky_os::fs::available_bytes(path)
}

/// [`free_bytes`] of `path`, or of its nearest ancestor that exists (a run folder not made
/// yet).
pub fn free_bytes_near(path: &Path) -> std::io::Result<u64> {
    let mut err = None;
    for p in path.ancestors().filter(|p| !p.as_os_str().is_empty()) {
        match free_bytes(p) {
            Ok(b) => return Ok(b),
            Err(e) => err = err.or(Some(e)),
        }
    }
    // A relative path's last ancestor is the working directory.
    free_bytes(Path::new(".")).map_err(|e| err.unwrap_or(e))
}

/// Why a recording into `out` must not start: free space below `record.min_free_mb` (checked
/// before anything is made there).
pub fn refuse_start(out: &Path, r: &husky_config::Record) -> Option<String> {
    let min = (r.min_free_mb > 0.0).then_some((r.min_free_mb * 1e6) as u64)?;
    match free_bytes_near(out) {
        Ok(free) if free < min => Some(format!(
            "{:.0} MB free < record.min_free_mb = {:.0} MB",
            free as f64 / 1e6,
            min as f64 / 1e6
        )),
        _ => None,
    }
}

/// Size of the files under `dir`, bytes (symbolic links are not followed; what cannot be read
/// counts 0).
pub fn dir_size(dir: &Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .flatten()
        .map(|e| match e.file_type() {
            Ok(t) if t.is_dir() => dir_size(&e.path()),
            Ok(t) if t.is_file() => e.metadata().map_or(0, |m| m.len()),
            _ => 0,
        })
        .sum()
}

/// One run of the runs folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Run {
    /// Its directory.
    pub dir: PathBuf,
    /// Its size, bytes.
    pub bytes: u64,
    /// The modification time of its `recording.mcap`.
    pub modified: SystemTime,
}

/// The runs of `runs_dir` (directories holding a `recording.mcap`), oldest first.
pub fn runs(runs_dir: &Path) -> Vec<Run> {
    let Ok(entries) = std::fs::read_dir(runs_dir) else {
        return Vec::new();
    };
    let mut v: Vec<Run> = entries
        .flatten()
        .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
        .filter_map(|e| {
            let dir = e.path();
            let modified = std::fs::metadata(dir.join(super::MCAP_FILE))
                .and_then(|m| m.modified())
                .ok()?;
            Some(Run {
                bytes: dir_size(&dir),
                dir,
                modified,
            })
        })
        .collect();
    v.sort_by(|a, b| a.modified.cmp(&b.modified).then_with(|| a.dir.cmp(&b.dir)));
    v
}

/// Which runs must go for the runs to total at most `quota` bytes, oldest first, never
/// `current`; and whether `current` alone is still over it.
pub fn over_quota(runs: &[Run], current: &Path, quota: u64) -> (Vec<PathBuf>, bool) {
    let mut total: u64 = runs.iter().map(|r| r.bytes).sum();
    let mut remove = Vec::new();
    for r in runs {
        if total <= quota {
            break;
        }
        if r.dir == current {
            continue;
        }
        total -= r.bytes;
        remove.push(r.dir.clone());
    }
    (remove, total > quota)
}

/// The guard of one recording.
#[derive(Debug)]
pub struct DiskGuard {
    out: PathBuf,
    /// The runs folder, when the recording is one of its runs.
    runs_dir: Option<PathBuf>,
    quota: Option<u64>,
    min_free: Option<u64>,
    next_free: Instant,
    next_quota: Instant,
    /// Runs removed for the quota.
    pub removed: u64,
}

/// What a check found.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Go on.
    Ok,
    /// Stop the recording: why.
    Stop(String),
}

impl DiskGuard {
    /// The guard of the recording in `out` with the `[record]` limits.
    pub fn new(out: &Path, r: &husky_config::Record, now: Instant) -> Self {
        let canon = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
        let out = canon(out);
        let runs = canon(Path::new(&r.runs_dir));
        let runs_dir = out.parent().filter(|p| *p == runs).map(Path::to_path_buf);
        Self {
            out,
            runs_dir,
            quota: (r.quota_gb > 0.0).then_some((r.quota_gb * 1e9) as u64),
            min_free: (r.min_free_mb > 0.0).then_some((r.min_free_mb * 1e6) as u64),
            next_free: now,
            next_quota: now,
            removed: 0,
        }
    }

    /// Whether a quota covers this recording (it is in the runs folder and a quota is set).
    pub fn has_quota(&self) -> bool {
        self.runs_dir.is_some() && self.quota.is_some()
    }

    /// The checks that are due at `now`: removes runs over the quota (logged), and says
    /// whether the recording must stop.
    pub fn check(&mut self, now: Instant) -> Verdict {
        if let (Some(runs_dir), Some(quota)) = (&self.runs_dir, self.quota)
            && now >= self.next_quota
        {
            self.next_quota = now + QUOTA_CHECK;
            let (remove, still_over) = over_quota(&runs(runs_dir), &self.out, quota);
            for dir in remove {
                match std::fs::remove_dir_all(&dir) {
                    Ok(()) => {
                        self.removed += 1;
                        tracing::warn!(
                            "record.quota_gb: removed the oldest run {} (the runs in {} are over {:.3} GB)",
                            dir.display(),
                            runs_dir.display(),
                            quota as f64 / 1e9
                        );
                    }
                    Err(e) => {
                        tracing::error!("record.quota_gb: cannot remove {}: {e}", dir.display())
                    }
                }
            }
            if still_over {
                return Verdict::Stop(format!(
                    "stopped: this run alone is over record.quota_gb = {:.3} GB",
                    quota as f64 / 1e9
                ));
            }
        }
        if let Some(min) = self.min_free
            && now >= self.next_free
        {
            self.next_free = now + FREE_CHECK;
            match free_bytes(&self.out) {
                Ok(free) if free < min => {
                    return Verdict::Stop(format!(
                        "stopped: {:.0} MB free < record.min_free_mb = {:.0} MB",
                        free as f64 / 1e6,
                        min as f64 / 1e6
                    ));
                }
                Ok(_) => {}
                Err(e) => {
                    tracing::warn!("cannot read the free space of {}: {e}", self.out.display())
                }
            }
        }
        Verdict::Ok
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(name: &str, bytes: u64, age_s: u64) -> Run {
        Run {
            dir: PathBuf::from(name),
            bytes,
            modified: SystemTime::UNIX_EPOCH + Duration::from_secs(1_000_000 - age_s),
        }
    }

    #[test]
    fn the_oldest_runs_go_first_and_never_the_current() {
        let runs = [run("a", 40, 30), run("b", 40, 20), run("c", 40, 10)];
        // 120 over 100: the oldest alone is enough.
        assert_eq!(
            over_quota(&runs, Path::new("c"), 100),
            (vec![PathBuf::from("a")], false)
        );
        // Over 50: a and b go, c (current) stays and fits.
        assert_eq!(
            over_quota(&runs, Path::new("c"), 50),
            (vec![PathBuf::from("a"), PathBuf::from("b")], false)
        );
        // The current is the oldest: it is skipped, the next ones go.
        assert_eq!(
            over_quota(&runs, Path::new("a"), 50),
            (vec![PathBuf::from("b"), PathBuf::from("c")], false)
        );
        // The current alone is over: everything else goes, and it says so.
        assert_eq!(
            over_quota(&runs, Path::new("b"), 30),
            (vec![PathBuf::from("a"), PathBuf::from("c")], true)
        );
        assert_eq!(over_quota(&runs, Path::new("c"), 1000), (vec![], false));
    }

    /// Against df(1) (coreutils' own statvfs reading, in 1-byte blocks): the same to 1 % (the
    /// disk may change between the two readings).
    #[test]
    fn free_space_agrees_with_df() {
        let dir = std::env::temp_dir();
        let ours = free_bytes(&dir).unwrap() as f64;
        let o = std::process::Command::new("df")
            .args(["--output=avail", "-B1"])
            .arg(&dir)
            .output()
            .expect("df");
        let text = String::from_utf8_lossy(&o.stdout);
        let df: f64 = text
            .lines()
            .nth(1)
            .and_then(|l| l.trim().parse().ok())
            .unwrap_or_else(|| panic!("df said {text:?}"));
        assert!(
            (ours - df).abs() <= 0.01 * df.max(1e6),
            "ours {ours}, df {df}"
        );
        assert!(free_bytes(Path::new("/no/such/dir")).is_err());
    }
}
