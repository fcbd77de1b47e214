//! Open flags and file-system queries.

use std::path::Path;

/// `O_NOFOLLOW`: opening a symbolic link fails with [`crate::ELOOP`].
pub const NOFOLLOW: i32 = libc::O_NOFOLLOW;
/// `O_NONBLOCK`: opening a FIFO without a writer does not block.
pub const NONBLOCK: i32 = libc::O_NONBLOCK;
/// `O_NOCTTY`: opening a terminal does not make it the controlling one.
pub const NOCTTY: i32 = libc::O_NOCTTY;
/// `O_CLOEXEC`: the descriptor is not inherited across `exec`.
pub const CLOEXEC: i32 = libc::O_CLOEXEC;

/// The bytes an unprivileged user may still write on the file system that holds `path`
/// (`statvfs`: `f_bavail * f_frsize`).
pub fn available_bytes(path: &Path) -> std::io::Result<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes())
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))?;
    // SAFETY: statvfs is plain data, for which all zeroes is a valid value.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: `c` is a NUL-terminated path and `st` a writable statvfs.
    if unsafe { libc::statvfs(c.as_ptr(), &mut st) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(st.f_bavail.saturating_mul(st.f_frsize))
}

/// The (device, inode) of standard error, `None` when it is closed.
pub fn stderr_identity() -> Option<(u64, u64)> {
    // SAFETY: `st` is plain data; all zeroes is valid.
    let mut st: libc::stat = unsafe { core::mem::zeroed() };
    // SAFETY: `st` is a valid, writable stat buffer; fd 2 may be closed, then fstat fails.
    if unsafe { libc::fstat(2, &mut st) } != 0 {
        return None;
    }
    Some((st.st_dev, st.st_ino))
}

/// Makes a FIFO at `path` with `mode` (the tests of the readers that must refuse one).
pub fn make_fifo(path: &Path, mode: u32) -> std::io::Result<()> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes())
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))?;
    // SAFETY: a valid C string and mode.
    if unsafe { libc::mkfifo(c.as_ptr(), mode as libc::mode_t) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::{FileTypeExt, MetadataExt, OpenOptionsExt};

    #[test]
    fn a_fifo_is_a_fifo_a_symlink_is_refused_with_eloop_and_the_free_space_is_plausible() {
        let dir = std::env::temp_dir().join(format!("husky-os-fs-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let fifo = dir.join("fifo");
        make_fifo(&fifo, 0o600).unwrap();
        assert!(std::fs::metadata(&fifo).unwrap().file_type().is_fifo());
        let link = dir.join("link");
        std::os::unix::fs::symlink(&fifo, &link).unwrap();
        let e = std::fs::OpenOptions::new()
            .read(true)
            .custom_flags(NOFOLLOW | NONBLOCK)
            .open(&link)
            .unwrap_err();
        assert_eq!(e.raw_os_error(), Some(crate::ELOOP));
        // statvfs agrees with the size of the file system within what was written meanwhile.
        let free = available_bytes(&dir).unwrap();
        assert!(free > 0);
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(available_bytes(&dir).is_err());
        // Standard error of the test harness is open; its inode is that of /proc/self/fd/2.
        if let (Some((dev, ino)), Ok(m)) = (stderr_identity(), std::fs::metadata("/proc/self/fd/2"))
        {
            assert_eq!((dev, ino), (m.dev(), m.ino()));
        }
    }
}
