//! Waiting for a descriptor to become readable, with ns resolution (`ppoll`, not `poll`).

use std::os::fd::RawFd;
use std::time::Duration;

/// What ended a [`wait_readable`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// The timeout passed.
    TimedOut,
    /// Data to read (`POLLIN`).
    Readable,
    /// Something else to learn from a read: an error or a hang-up (`POLLERR`, `POLLHUP`).
    Other,
}

/// Waits until `fd` is readable or `timeout` has passed. `Err` when the call failed, `EINTR`
/// included: the caller decides whether to wait again.
pub fn wait_readable(fd: RawFd, timeout: Duration) -> std::io::Result<Wake> {
    let ts = libc::timespec {
        tv_sec: timeout.as_secs().min(i32::MAX as u64) as libc::time_t,
        tv_nsec: libc::c_long::from(timeout.subsec_nanos() as i32),
    };
    let mut pfd = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    // SAFETY: `pfd` and `ts` are valid for the duration of the call, nfds = 1 matches `pfd`,
    // and a null signal mask leaves the mask unchanged.
    let r = unsafe { libc::ppoll(&mut pfd, 1, &ts, core::ptr::null()) };
    match r {
        0 => Ok(Wake::TimedOut),
        n if n > 0 && pfd.revents & libc::POLLIN != 0 => Ok(Wake::Readable),
        n if n > 0 => Ok(Wake::Other),
        _ => Err(std::io::Error::last_os_error()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;
    use std::os::fd::AsRawFd;
    use std::os::unix::net::UnixStream;

    #[test]
    fn readable_after_a_write_and_a_timeout_before() {
        let (mut a, b) = UnixStream::pair().unwrap();
        let t0 = std::time::Instant::now();
        let wait = |t| wait_readable(b.as_raw_fd(), t).unwrap();
        assert_eq!(wait(Duration::from_millis(30)), Wake::TimedOut);
        assert!(t0.elapsed() >= Duration::from_millis(25));
        a.write_all(b"x").unwrap();
        assert_eq!(wait(Duration::from_secs(1)), Wake::Readable);
    }
}
