//! Opening the files a process reads (configuration, keys, pid files) so that no path can hang
//! or exhaust it: a FIFO, a device, a socket or a directory where a file is expected is refused
//! at once, and a file longer than its bound is refused without reading it all.
//!
//! - `open(2)` with `O_NONBLOCK | O_NOCTTY | O_CLOEXEC`: opening a FIFO with no writer, or a
//!   terminal, returns at once instead of blocking (a blocked `open(2)` is not interruptible by
//!   the process's SIGTERM flag).
//! - `fstat(2)` on the open descriptor (no race with a rename between check and use): only a
//!   regular file passes.
//! - The read stops one byte after the bound: `/dev/zero` behind a symlink, or a file that grows
//!   while it is read, costs at most `max + 1` bytes.
//! - With `follow_symlinks = false`, `O_NOFOLLOW` refuses a symlink in the last path component
//!   (pid files in a shared directory such as /tmp).

use std::fmt;
use std::fs::{File, Metadata};
use std::io::Read;
use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
use std::path::Path;

/// Why a file was refused.
#[derive(Debug)]
pub enum FileError {
    /// The OS refused to open or read it.
    Io(std::io::Error),
    /// Not a regular file: what it is instead ("a FIFO", "a character device", ...).
    NotRegular(&'static str),
    /// A symlink where none is allowed.
    Symlink,
    /// Longer than the bound.
    TooLarge {
        /// Its length (at least), bytes.
        len: u64,
        /// The bound, bytes.
        max: u64,
    },
}

impl fmt::Display for FileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io(e) => write!(f, "{e}"),
            Self::NotRegular(what) => write!(f, "{what}, not a regular file"),
            Self::Symlink => f.write_str("a symbolic link (refused: it could point anywhere)"),
            Self::TooLarge { len, max } => {
                write!(f, "{len} bytes or more, over the limit of {max} bytes")
            }
        }
    }
}

impl std::error::Error for FileError {}

impl From<std::io::Error> for FileError {
    fn from(e: std::io::Error) -> Self {
        if e.raw_os_error() == Some(husky_os::ELOOP) {
            Self::Symlink
        } else {
            Self::Io(e)
        }
    }
}

/// What `meta` is, in words, when it is not a regular file.
pub fn kind_of(meta: &Metadata) -> Option<&'static str> {
    let t = meta.file_type();
    if t.is_file() {
        None
    } else if t.is_fifo() {
        Some("a FIFO")
    } else if t.is_char_device() {
        Some("a character device")
    } else if t.is_block_device() {
        Some("a block device")
    } else if t.is_socket() {
        Some("a socket")
    } else if t.is_dir() {
        Some("a directory")
    } else if t.is_symlink() {
        Some("a symbolic link")
    } else {
        Some("not a file")
    }
}

/// Opens `path` for reading without blocking and checks on the descriptor that it is a regular
/// file. Returns the file and its metadata.
pub fn open_regular(path: &Path, follow_symlinks: bool) -> Result<(File, Metadata), FileError> {
    use husky_os::fs::{CLOEXEC, NOCTTY, NOFOLLOW, NONBLOCK};
    let mut flags = NONBLOCK | NOCTTY | CLOEXEC;
    if !follow_symlinks {
        flags |= NOFOLLOW;
    }
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(flags)
        .open(path)?;
    let meta = file.metadata()?;
    if let Some(what) = kind_of(&meta) {
        return Err(FileError::NotRegular(what));
    }
    Ok((file, meta))
}

/// Reads the regular file `path`, at most `max` bytes (more is an error).
pub fn read_regular(path: &Path, max: u64, follow_symlinks: bool) -> Result<Vec<u8>, FileError> {
    let (file, meta) = open_regular(path, follow_symlinks)?;
    if meta.len() > max {
        return Err(FileError::TooLarge {
            len: meta.len(),
            max,
        });
    }
    read_bounded(file, max)
}

/// Reads at most `max` bytes of `file` (more is an error).
pub fn read_bounded(file: File, max: u64) -> Result<Vec<u8>, FileError> {
    let mut buf = Vec::new();
    file.take(max.saturating_add(1)).read_to_end(&mut buf)?;
    if buf.len() as u64 > max {
        return Err(FileError::TooLarge {
            len: buf.len() as u64,
            max,
        });
    }
    Ok(buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("husky_fsio_{}_{name}", std::process::id()));
        let _ = std::fs::remove_file(&d);
        d
    }

    #[test]
    fn a_fifo_is_refused_without_blocking() {
        let p = tmp("fifo");
        husky_os::fs::make_fifo(&p, 0o600).unwrap();
        let e = read_regular(&p, 1024, true).unwrap_err();
        assert!(matches!(e, FileError::NotRegular("a FIFO")), "{e}");
        std::fs::remove_file(&p).unwrap();
    }

    #[test]
    fn a_device_is_refused_and_a_long_file_is_not_read_past_the_bound() {
        let e = read_regular(Path::new("/dev/zero"), 1024, true).unwrap_err();
        assert!(
            matches!(e, FileError::NotRegular("a character device")),
            "{e}"
        );
        let p = tmp("long");
        std::fs::write(&p, vec![b'x'; 2000]).unwrap();
        let e = read_regular(&p, 1000, true).unwrap_err();
        assert!(
            matches!(
                e,
                FileError::TooLarge {
                    len: 2000,
                    max: 1000
                }
            ),
            "{e}"
        );
        assert_eq!(read_regular(&p, 2000, true).unwrap().len(), 2000);
        std::fs::remove_file(&p).unwrap();
    }

    #[test]
    fn a_symlink_is_refused_only_when_asked() {
        let target = tmp("target");
        let link = tmp("link");
        std::fs::write(&target, b"42\n").unwrap();
        std::os::unix::fs::symlink(&target, &link).unwrap();
        assert!(matches!(
            read_regular(&link, 10, false).unwrap_err(),
            FileError::Symlink
        ));
        assert_eq!(read_regular(&link, 10, true).unwrap(), b"42\n");
        std::fs::remove_file(&link).unwrap();
        std::fs::remove_file(&target).unwrap();
    }
}
