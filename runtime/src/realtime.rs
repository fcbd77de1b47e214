//! Real-time set-up from `[realtime]`: memory locking, SCHED_FIFO, CPU affinity.
//!
//! Each step is tried on its own; one that is not permitted (a laptop, a container, a missing
//! `LimitRTPRIO=`/`LimitMEMLOCK=` in the unit) logs one warning naming the step, the errno and
//! the fix, and the process carries on without it. The report says what was applied.
//!
//! Scheduling and affinity apply to the calling thread (the tick thread) and are inherited by
//! threads it creates afterwards: helper threads of this crate drop back to normal scheduling
//! themselves ([`use_normal_scheduling`]).
//!
//! Memory: `mlockall(MCL_CURRENT | MCL_FUTURE)`. With `MCL_FUTURE` every later mapping (iceoryx2
//! segments, thread stacks, heap growth) counts against `RLIMIT_MEMLOCK`, and fails once over
//! it. Without `CAP_IPC_LOCK` and with a finite limit, locking is therefore not attempted: a
//! process that locks its memory and then cannot open a channel is worse than one that pages.

use std::fmt;

use husky_config::RtProcess;
use husky_os::sched as os;

/// What happened to one real-time setting.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RtOutcome {
    /// Not asked for in the configuration.
    NotRequested,
    /// Applied.
    Applied,
    /// Asked for and not applied.
    Failed {
        /// What failed and why, with the errno name where there is one.
        reason: String,
    },
}

impl RtOutcome {
    /// True when applied.
    pub fn is_applied(&self) -> bool {
        matches!(self, Self::Applied)
    }
}

impl fmt::Display for RtOutcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NotRequested => f.write_str("off"),
            Self::Applied => f.write_str("applied"),
            Self::Failed { reason } => write!(f, "FAILED ({reason})"),
        }
    }
}

/// What [`apply_realtime`] applied.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RtReport {
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`.
    pub memory_lock: RtOutcome,
    /// SCHED_FIFO at the configured priority.
    pub scheduling: RtOutcome,
    /// CPU affinity.
    pub affinity: RtOutcome,
}

impl RtReport {
    /// Nothing asked for: normal scheduling (lockstep, the recorder).
    pub fn normal() -> Self {
        Self {
            memory_lock: RtOutcome::NotRequested,
            scheduling: RtOutcome::NotRequested,
            affinity: RtOutcome::NotRequested,
        }
    }
}

impl fmt::Display for RtReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "real-time: memory lock {}, SCHED_FIFO {}, CPU affinity {}",
            self.memory_lock, self.scheduling, self.affinity
        )
    }
}

/// Applies `lock_memory` and one process's `[realtime.<process>]` settings to the calling
/// thread. Never fails: what cannot be applied is warned about and reported.
pub fn apply_realtime(lock_memory: bool, settings: &RtProcess) -> RtReport {
    let memory_lock = if lock_memory {
        lock_all_memory()
    } else {
        RtOutcome::NotRequested
    };
    let scheduling = if settings.priority == 0 {
        RtOutcome::NotRequested
    } else {
        set_fifo(settings.priority)
    };
    let affinity = if settings.cpus.is_empty() {
        RtOutcome::NotRequested
    } else {
        set_affinity(&settings.cpus)
    };
    RtReport {
        memory_lock,
        scheduling,
        affinity,
    }
}

/// For `realtime.required`: checks, before a process starts, that [`apply_realtime`] would get
/// what `[realtime]` asks for this process: the memory lock's precondition (RLIMIT_MEMLOCK
/// unlimited or CAP_IPC_LOCK, the check `apply_realtime` makes before `mlockall`) and SCHED_FIFO
/// at the configured priority, tried on a scratch thread (the same limits, capabilities and
/// cgroup as the tick thread; the process's own scheduling is not changed). `Err` is one line
/// naming what was refused and how to grant it.
pub fn check_realtime_permitted(lock_memory: bool, settings: &RtProcess) -> Result<(), String> {
    let mut refused = Vec::new();
    if lock_memory && let Some(why) = memory_lock_refusal() {
        refused.push(format!(
            "locked memory ({why}; grant LimitMEMLOCK=infinity in the unit, or CAP_IPC_LOCK)"
        ));
    }
    if settings.priority > 0 {
        let prio = settings.priority;
        let tried = std::thread::Builder::new()
            .name("rt-check".into())
            .spawn(move || {
                let r = set_fifo_quiet(prio);
                use_normal_scheduling();
                r
            })
            .map_err(|e| format!("cannot start a thread to try SCHED_FIFO: {e}"))?
            .join()
            .map_err(|_| "the SCHED_FIFO trial thread panicked".to_string())?;
        if let Err(why) = tried {
            refused.push(format!(
                "SCHED_FIFO priority {prio} ({why}; grant LimitRTPRIO=99 in the unit or                  CAP_SYS_NICE, and with CONFIG_RT_GROUP_SCHED a real-time budget for the                  service's cgroup, cpu.rt_runtime_us)"
            ));
        }
    }
    if refused.is_empty() {
        Ok(())
    } else {
        Err(format!(
            "real time is required (realtime.required) but refused: {}",
            refused.join("; ")
        ))
    }
}

/// Why `mlockall` would not be attempted or would fail, if it would.
fn memory_lock_refusal() -> Option<String> {
    match os::memlock_limit() {
        Some(limit) if !has_cap_ipc_lock() => Some(format!(
            "RLIMIT_MEMLOCK is {} KiB and the process lacks CAP_IPC_LOCK",
            limit / 1024
        )),
        _ => None,
    }
}

/// SCHED_FIFO at `priority` on the calling thread, without logging.
fn set_fifo_quiet(priority: u32) -> Result<(), String> {
    let prio = i32::try_from(priority).map_err(|_| format!("priority {priority} out of range"))?;
    os::set_fifo(prio)
}

/// Puts the calling thread back on normal (SCHED_OTHER) scheduling. Lowering is always permitted.
pub fn use_normal_scheduling() {
    os::use_normal_scheduling();
}

fn failed(what: &str, reason: String, fix: &str) -> RtOutcome {
    tracing::warn!("real-time: {what} not applied: {reason}; {fix}; carrying on without it");
    RtOutcome::Failed { reason }
}

/// CAP_IPC_LOCK (capability number 14) in the effective set, from /proc/self/status.
fn has_cap_ipc_lock() -> bool {
    const CAP_IPC_LOCK: u32 = 14;
    let Ok(status) = std::fs::read_to_string("/proc/self/status") else {
        return false;
    };
    status
        .lines()
        .find_map(|l| l.strip_prefix("CapEff:"))
        .and_then(|hex| u64::from_str_radix(hex.trim(), 16).ok())
        .is_some_and(|caps| caps & (1 << CAP_IPC_LOCK) != 0)
}

fn lock_all_memory() -> RtOutcome {
    let fix = "run with LimitMEMLOCK=infinity (systemd) or CAP_IPC_LOCK";
    if let Some(limit) = os::memlock_limit()
        && !has_cap_ipc_lock()
    {
        return failed(
            "mlockall(MCL_CURRENT|MCL_FUTURE)",
            format!(
                "RLIMIT_MEMLOCK is {} KiB and the process lacks CAP_IPC_LOCK, so every later \
                 mapping (iceoryx2 segments, thread stacks) would fail once over it",
                limit / 1024
            ),
            fix,
        );
    }
    if let Err(reason) = os::lock_all_memory() {
        return failed("mlockall(MCL_CURRENT|MCL_FUTURE)", reason, fix);
    }
    prefault_stack();
    RtOutcome::Applied
}

/// Touches the next 256 KiB of this thread's stack so that its pages are resident (and, with
/// MCL_FUTURE, locked) before the first tick instead of faulting in during one.
#[inline(never)]
fn prefault_stack() {
    const BYTES: usize = 256 * 1024;
    let mut buf = [0u8; BYTES];
    for i in (0..BYTES).step_by(4096) {
        // SAFETY: in-bounds write to a local array; volatile so it is not optimised away.
        unsafe { core::ptr::write_volatile(buf.as_mut_ptr().add(i), 1) };
    }
    std::hint::black_box(&buf);
}

fn set_fifo(priority: u32) -> RtOutcome {
    let fix = "run with LimitRTPRIO=99 (systemd), CAP_SYS_NICE, or an rtprio limit in limits.conf";
    let (min, max) = os::fifo_priority_range();
    let Ok(prio) = i32::try_from(priority) else {
        return failed(
            "SCHED_FIFO",
            format!("priority {priority} out of range"),
            "use 1..99",
        );
    };
    if prio < min || prio > max {
        return failed(
            &format!("SCHED_FIFO priority {priority}"),
            format!("outside {min}..{max}"),
            "use a priority in that range",
        );
    }
    if let Err(reason) = os::set_fifo(prio) {
        return failed(&format!("SCHED_FIFO priority {priority}"), reason, fix);
    }
    RtOutcome::Applied
}

fn set_affinity(cpus: &[usize]) -> RtOutcome {
    if let Some(bad) = cpus.iter().find(|&&c| c >= os::CPU_SETSIZE) {
        return failed(
            &format!("CPU affinity {cpus:?}"),
            format!("CPU {bad} is beyond CPU_SETSIZE {}", os::CPU_SETSIZE),
            "list CPUs of this machine",
        );
    }
    if let Err(reason) = os::set_affinity(cpus) {
        let online = std::thread::available_parallelism().map_or(0, |n| n.get());
        return failed(
            &format!("CPU affinity {cpus:?}"),
            format!("{reason} ({online} CPUs available to this process)"),
            "list CPUs that exist and are allowed (cgroup cpuset, taskset)",
        );
    }
    RtOutcome::Applied
}

#[cfg(test)]
mod tests {
    use super::*;

    fn current_policy() -> (os::Policy, i32) {
        os::current_policy()
    }

    fn current_cpus() -> Vec<usize> {
        os::current_affinity()
    }

    #[test]
    fn nothing_requested_changes_nothing() {
        let before = (current_policy(), current_cpus());
        let r = std::thread::spawn(|| {
            apply_realtime(
                false,
                &RtProcess {
                    priority: 0,
                    cpus: vec![],
                },
            )
        })
        .join()
        .expect("thread");
        assert_eq!(r.memory_lock, RtOutcome::NotRequested);
        assert_eq!(r.scheduling, RtOutcome::NotRequested);
        assert_eq!(r.affinity, RtOutcome::NotRequested);
        assert_eq!((current_policy(), current_cpus()), before);
    }

    #[test]
    fn fifo_report_matches_the_threads_actual_policy() {
        // On a thread of its own: the test harness's threads keep normal scheduling.
        let (report, policy) = std::thread::spawn(|| {
            let r = apply_realtime(
                false,
                &RtProcess {
                    priority: 10,
                    cpus: vec![],
                },
            );
            let p = current_policy();
            use_normal_scheduling();
            (r, (p, current_policy()))
        })
        .join()
        .expect("thread");
        let ((applied_policy, applied_prio), after_reset) = policy;
        match report.scheduling {
            RtOutcome::Applied => {
                assert_eq!(applied_policy, os::Policy::Fifo);
                assert_eq!(applied_prio, 10);
            }
            RtOutcome::Failed { ref reason } => {
                assert_ne!(applied_policy, os::Policy::Fifo);
                assert!(reason.contains("EPERM"), "{reason}");
            }
            RtOutcome::NotRequested => panic!("priority 10 was requested"),
        }
        assert_eq!(after_reset.0, os::Policy::Other);
    }

    #[test]
    fn the_start_check_agrees_with_apply_realtime_and_names_the_grant() {
        let settings = RtProcess {
            priority: 10,
            cpus: vec![],
        };
        let check = check_realtime_permitted(false, &settings);
        let applied = {
            let s = settings.clone();
            std::thread::spawn(move || {
                let r = apply_realtime(false, &s);
                use_normal_scheduling();
                r
            })
            .join()
            .expect("thread")
        };
        match (&check, &applied.scheduling) {
            (Ok(()), RtOutcome::Applied) => {}
            (Err(e), RtOutcome::Failed { .. }) => {
                assert!(e.contains("SCHED_FIFO priority 10"), "{e}");
                assert!(
                    e.contains("LimitRTPRIO") && e.contains("CAP_SYS_NICE"),
                    "{e}"
                );
                assert!(e.contains("rt_runtime_us"), "{e}");
            }
            other => panic!("the check and the real thing disagree: {other:?}"),
        }
        assert_eq!(
            current_policy().0,
            os::Policy::Other,
            "the check changed this thread"
        );
        assert_eq!(
            check_realtime_permitted(
                false,
                &RtProcess {
                    priority: 0,
                    cpus: vec![]
                }
            ),
            Ok(())
        );
    }

    #[test]
    fn out_of_range_priority_fails_with_the_range() {
        let r = std::thread::spawn(|| {
            apply_realtime(
                false,
                &RtProcess {
                    priority: 150,
                    cpus: vec![],
                },
            )
        })
        .join()
        .expect("thread");
        match r.scheduling {
            RtOutcome::Failed { reason } => assert!(reason.contains("outside 1..99"), "{reason}"),
            other => panic!("priority 150 accepted: {other:?}"),
        }
    }

    #[test]
    fn affinity_pins_the_calling_thread_only() {
        let allowed = current_cpus();
        let cpu = *allowed.last().expect("at least one CPU");
        let (report, pinned) = std::thread::spawn(move || {
            let r = apply_realtime(
                false,
                &RtProcess {
                    priority: 0,
                    cpus: vec![cpu],
                },
            );
            (r, current_cpus())
        })
        .join()
        .expect("thread");
        assert_eq!(report.affinity, RtOutcome::Applied);
        assert_eq!(pinned, vec![cpu]);
        assert_eq!(current_cpus(), allowed, "the test thread was pinned too");
    }

    #[test]
    fn affinity_to_a_missing_cpu_fails_with_einval() {
        let r = std::thread::spawn(|| {
            apply_realtime(
                false,
                &RtProcess {
                    priority: 0,
                    cpus: vec![1000],
                },
            )
        })
        .join()
        .expect("thread");
        match r.affinity {
            RtOutcome::Failed { reason } => assert!(reason.contains("EINVAL"), "{reason}"),
            other => panic!("CPU 1000 accepted: {other:?}"),
        }
    }
}
