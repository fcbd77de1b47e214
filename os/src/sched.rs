//! The calling thread's scheduling (SCHED_FIFO, SCHED_OTHER, CPU affinity) and the process's
//! memory lock.

use crate::{errno_text, last_errno};

/// A scheduling policy of a thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Policy {
    /// SCHED_OTHER: normal time sharing.
    Other,
    /// SCHED_FIFO: real time, at a priority.
    Fifo,
    /// Anything else (SCHED_RR, SCHED_BATCH, ...), by number.
    Unknown(i32),
}

/// The priority range of SCHED_FIFO on this system (1..99 on Linux).
pub fn fifo_priority_range() -> (i32, i32) {
    // SAFETY: plain queries without arguments in memory.
    unsafe {
        (
            libc::sched_get_priority_min(libc::SCHED_FIFO),
            libc::sched_get_priority_max(libc::SCHED_FIFO),
        )
    }
}

/// SCHED_FIFO at `priority` for the calling thread; `Err` names the error number.
pub fn set_fifo(priority: i32) -> Result<(), String> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: valid thread handle and parameter. Returns an error number.
    let r = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
    if r == 0 { Ok(()) } else { Err(errno_text(r)) }
}

/// Puts the calling thread back on normal (SCHED_OTHER) scheduling. Lowering is always permitted.
pub fn use_normal_scheduling() {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: valid thread handle and parameter; the result only says whether it changed.
    unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_OTHER, &param) };
}

/// The calling thread's policy and priority.
pub fn current_policy() -> (Policy, i32) {
    let mut policy = 0;
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: valid handle and out-pointers.
    unsafe { libc::pthread_getschedparam(libc::pthread_self(), &mut policy, &mut param) };
    let p = match policy {
        libc::SCHED_OTHER => Policy::Other,
        libc::SCHED_FIFO => Policy::Fifo,
        n => Policy::Unknown(n),
    };
    (p, param.sched_priority)
}

/// The most CPUs an affinity mask can name.
pub const CPU_SETSIZE: usize = libc::CPU_SETSIZE as usize;

/// Pins the calling thread to `cpus` (each below [`CPU_SETSIZE`]); `Err` names the error number.
pub fn set_affinity(cpus: &[usize]) -> Result<(), String> {
    if let Some(bad) = cpus.iter().find(|&&c| c >= CPU_SETSIZE) {
        return Err(format!("CPU {bad} is beyond CPU_SETSIZE {CPU_SETSIZE}"));
    }
    // SAFETY: cpu_set_t is plain data; zeroed is the empty set.
    let mut set: libc::cpu_set_t = unsafe { core::mem::zeroed() };
    for &c in cpus {
        // SAFETY: c < CPU_SETSIZE, checked above.
        unsafe { libc::CPU_SET(c, &mut set) };
    }
    // SAFETY: pid 0 = the calling thread; `set` is a valid cpu_set_t of the given size.
    let r = unsafe { libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set) };
    if r == 0 {
        Ok(())
    } else {
        Err(errno_text(last_errno()))
    }
}

/// The CPUs the calling thread may run on.
pub fn current_affinity() -> Vec<usize> {
    // SAFETY: zeroed cpu_set_t is valid; pid 0 = the calling thread.
    let mut set: libc::cpu_set_t = unsafe { core::mem::zeroed() };
    // SAFETY: as above, with the set's own size.
    unsafe { libc::sched_getaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &mut set) };
    (0..CPU_SETSIZE)
        // SAFETY: c < CPU_SETSIZE.
        .filter(|&c| unsafe { libc::CPU_ISSET(c, &set) })
        .collect()
}

/// RLIMIT_MEMLOCK's soft limit, bytes; `None` when unlimited (or unreadable).
pub fn memlock_limit() -> Option<u64> {
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: `lim` is a valid, writable rlimit.
    let have_limit = unsafe { libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut lim) } == 0;
    (have_limit && lim.rlim_cur != libc::RLIM_INFINITY).then_some(lim.rlim_cur)
}

/// `mlockall(MCL_CURRENT | MCL_FUTURE)`; `Err` names the error number.
pub fn lock_all_memory() -> Result<(), String> {
    // SAFETY: plain system call with constant flags.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
        Ok(())
    } else {
        Err(errno_text(last_errno()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_thread_pinned_to_its_first_cpu_runs_there_and_normal_scheduling_is_always_permitted() {
        std::thread::spawn(|| {
            let cpus = current_affinity();
            assert!(!cpus.is_empty());
            set_affinity(&cpus[..1]).unwrap();
            assert_eq!(current_affinity(), cpus[..1].to_vec());
            use_normal_scheduling();
            assert_eq!(current_policy(), (Policy::Other, 0));
            let e = set_affinity(&[CPU_SETSIZE]).unwrap_err();
            assert!(e.contains("beyond CPU_SETSIZE"), "{e}");
        })
        .join()
        .unwrap();
        let (min, max) = fifo_priority_range();
        assert!(min >= 1 && max >= min, "{min}..{max}");
    }
}
