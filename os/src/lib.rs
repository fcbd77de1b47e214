//! Every call into the C library of the Husky Carbon stack, each behind a safe function with
//! its `SAFETY` argument written once (docs/architecture.md, "Layers"). Nothing above this crate
//! writes `unsafe` for a system call or depends on `libc`.
//!
//! - [`time`]: `CLOCK_MONOTONIC` and the absolute sleep on it.
//! - [`poll`]: waiting for a descriptor to become readable.
//! - [`sched`]: SCHED_FIFO, CPU affinity, the memory lock and its limit.
//! - [`proc`]: user ids, signals to processes, signal handlers, what a forked child does before
//!   `exec`.
//! - [`fs`]: open flags, the free space of a file system, the identity of stderr, FIFOs.
//! - [`net`]: batches of UDP datagrams in one system call (`recvmmsg`, `sendmmsg`).

#![warn(missing_docs)]

pub mod fs;
pub mod net;
pub mod poll;
pub mod proc;
pub mod sched;
pub mod time;

/// The name of an error number (`EPERM`, ...) and its text: `"EPERM: Operation not permitted
/// (os error 1)"`.
pub fn errno_text(code: i32) -> String {
    let name = match code {
        libc::EPERM => "EPERM",
        libc::EINVAL => "EINVAL",
        libc::ENOMEM => "ENOMEM",
        libc::EAGAIN => "EAGAIN",
        libc::ESRCH => "ESRCH",
        libc::EFAULT => "EFAULT",
        _ => "errno",
    };
    format!("{name}: {}", std::io::Error::from_raw_os_error(code))
}

/// The calling thread's `errno` of the last failed call.
pub fn last_errno() -> i32 {
    std::io::Error::last_os_error().raw_os_error().unwrap_or(0)
}

/// `ELOOP`: what opening a symbolic link with [`fs::NOFOLLOW`] fails with.
pub const ELOOP: i32 = libc::ELOOP;
