//! What an iceoryx2 prefix has left on the machine: files in /dev/shm (POSIX shared memory on
//! Linux) and under iceoryx2's root directory (`/tmp/iceoryx2`, node and service records).
//!
//! iceoryx2 0.10 removes everything of a node when it is dropped (or when a later process cleans
//! up after a dead one) except one thing it keeps by design: a 16-byte "global management segment"
//! per prefix, `/dev/shm/<prefix><hash>_node.<major>_<minor>_<patch>.global_mgmt`, a persistent
//! node counter from which unique node ids are drawn. It is created by the first node of a prefix
//! and never removed; it is harmless to keep and safe to remove only when no process uses the
//! prefix (tests with a prefix of their own, `husky run` with a private prefix after its children
//! have stopped).
//!
//! iceoryx2 0.10 creates that segment with `enable_global_access(true)` hard-wired
//! (`GlobalManagementSegment::open_or_create`): mode 0666, whatever the umask, with no setting
//! to change it. Every other file of a prefix is owner-only. So each process makes it owner-only
//! itself right after creating its node ([`restrict_management_segment`], called by
//! [`crate::create_node`]): `fchmod(0600)` on a descriptor opened with `O_NOFOLLOW`, only for a
//! segment this user owns. iceoryx2 reopens it read-write as its owner, so 0600 is all it needs.
//! The window between iceoryx2's creation and our chmod (microseconds, once per prefix) remains;
//! `docs/robustness.md` says what another user could do in it (count node ids) and what not.

use std::path::{Path, PathBuf};

/// Files of one prefix.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Leftovers {
    /// The global management segment(s) iceoryx2 keeps by design.
    pub management_segment: Vec<PathBuf>,
    /// Everything else: nodes or services that are still open, or were not cleaned up.
    pub other: Vec<PathBuf>,
}

impl Leftovers {
    /// Nothing at all.
    pub fn is_empty(&self) -> bool {
        self.management_segment.is_empty() && self.other.is_empty()
    }
}

fn is_management_segment(dir: &Path, name: &str) -> bool {
    dir == Path::new(SHM_DIR) && name.ends_with(".global_mgmt")
}

const SHM_DIR: &str = "/dev/shm";

/// The files whose names start with `prefix` in /dev/shm and, recursively, under `iceoryx2_root`
/// (the `root_path` of the iceoryx2 configuration, `/tmp/iceoryx2` by default).
pub fn leftovers(prefix: &str, iceoryx2_root: &Path) -> Leftovers {
    fn walk(dir: &Path, prefix: &str, out: &mut Leftovers) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let path = e.path();
            let name = e.file_name().to_string_lossy().into_owned();
            if e.file_type().is_ok_and(|t| t.is_dir()) {
                walk(&path, prefix, out);
            } else if name.starts_with(prefix) {
                if is_management_segment(dir, &name) {
                    out.management_segment.push(path);
                } else {
                    out.other.push(path);
                }
            }
        }
    }
    let mut out = Leftovers::default();
    walk(Path::new(SHM_DIR), prefix, &mut out);
    if iceoryx2_root != Path::new(SHM_DIR) {
        walk(iceoryx2_root, prefix, &mut out);
    }
    out.management_segment.sort();
    out.other.sort();
    out
}

/// [`leftovers`] of `config.ipc.prefix` under the iceoryx2 root this crate configures.
pub fn prefix_leftovers(config: &husky_config::Config) -> Leftovers {
    let root = match crate::iceoryx_config(config) {
        Ok(iox) => PathBuf::from(iox.global.root_path().as_str()),
        Err(_) => PathBuf::from("/tmp/iceoryx2"),
    };
    leftovers(&config.ipc.prefix, &root)
}

/// Removes the management segment of `prefix`; returns how many files it removed.
/// Only when no process uses the prefix any more: a running node's next sibling would reuse ids.
pub fn remove_management_segment(prefix: &str) -> std::io::Result<usize> {
    let found = leftovers(prefix, Path::new(SHM_DIR)).management_segment;
    for p in &found {
        std::fs::remove_file(p)?;
    }
    Ok(found.len())
}

/// Makes the management segment(s) of `prefix` owner-only (0600) where this user owns them and
/// they are not already; returns how many it changed. See the module docs.
pub fn restrict_management_segment(prefix: &str) -> std::io::Result<usize> {
    use std::os::unix::fs::{MetadataExt, OpenOptionsExt, PermissionsExt};
    let me = husky_os::proc::euid();
    let mut changed = 0;
    for p in leftovers(prefix, Path::new(SHM_DIR)).management_segment {
        let file = std::fs::OpenOptions::new()
            .read(true)
            .custom_flags(husky_os::fs::NOFOLLOW | husky_os::fs::NONBLOCK | husky_os::fs::CLOEXEC)
            .open(&p)?;
        let meta = file.metadata()?;
        if !meta.is_file() || meta.uid() != me || meta.mode() & 0o077 == 0 {
            continue;
        }
        file.set_permissions(std::fs::Permissions::from_mode(0o600))?;
        changed += 1;
    }
    Ok(changed)
}

/// For the end of a prefix's life (the last process of a test or of `husky run` has stopped):
/// checks that nothing of `config.ipc.prefix` is left but the management segment, and removes
/// that. When anything else is left, nothing is removed and the error lists what is there.
pub fn release_prefix(config: &husky_config::Config) -> Result<(), Leftovers> {
    let left = prefix_leftovers(config);
    if !left.other.is_empty() {
        return Err(left);
    }
    if remove_management_segment(&config.ipc.prefix).is_err() {
        return Err(prefix_leftovers(config));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_are_found_by_prefix_and_only_the_management_segment_is_removed() {
        let prefix = format!("husky_unit_shm_{}_", std::process::id());
        let root = std::env::temp_dir().join(format!("{prefix}root"));
        let nested = root.join("services");
        std::fs::create_dir_all(&nested).expect("temp root");
        let mgmt = Path::new(SHM_DIR).join(format!("{prefix}abc_node.0_10_0.global_mgmt"));
        let data = Path::new(SHM_DIR).join(format!("{prefix}123.data"));
        let record = nested.join(format!("{prefix}456.service"));
        let unrelated = nested.join("other_prefix_456.service");
        for f in [&mgmt, &data, &record, &unrelated] {
            std::fs::write(f, b"x").expect("write");
        }

        let l = leftovers(&prefix, &root);
        assert_eq!(l.management_segment, vec![mgmt.clone()]);
        assert_eq!(l.other, vec![data.clone(), record.clone()]);
        assert_eq!(remove_management_segment(&prefix).expect("remove"), 1);
        assert!(!mgmt.exists());
        assert!(data.exists(), "removed more than the management segment");

        std::fs::remove_file(&data).expect("clean up");
        assert_eq!(leftovers(&prefix, &root).other, vec![record]);
        std::fs::remove_dir_all(&root).expect("clean up");
        assert!(leftovers(&prefix, &root).is_empty());
    }
}
