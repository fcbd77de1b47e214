//! User ids, signals to processes and their handlers, and what a child does between `fork` and
//! `exec`.

/// A process id.
pub type Pid = i32;

/// The effective user id of this process.
pub fn euid() -> u32 {
    // SAFETY: geteuid(2) cannot fail.
    unsafe { libc::geteuid() }
}

/// The signals the stack sends or handles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Signal {
    /// SIGTERM: stop cleanly.
    Term,
    /// SIGUSR1 (robot-sim: inject a drive fault).
    Usr1,
    /// SIGUSR2 (robot-sim: silence the simulated autopilot).
    Usr2,
}

impl Signal {
    fn raw(self) -> libc::c_int {
        match self {
            Self::Term => libc::SIGTERM,
            Self::Usr1 => libc::SIGUSR1,
            Self::Usr2 => libc::SIGUSR2,
        }
    }
}

/// Sends `signal` to `pid`; `Err` when there is no such process or it is not ours to signal.
pub fn send_signal(pid: Pid, signal: Signal) -> std::io::Result<()> {
    // SAFETY: kill(2) takes plain integers.
    if unsafe { libc::kill(pid, signal.raw()) } == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// Whether `pid` exists (signal 0: nothing is sent). A zombie exists.
pub fn exists(pid: Pid) -> bool {
    // SAFETY: signal 0 only checks that the process exists.
    unsafe { libc::kill(pid, 0) == 0 }
}

/// A signal handler: a plain function that may only do async-signal-safe things (store to an
/// atomic).
pub type Handler = extern "C" fn(i32);

/// Installs `handler` for `signal` (`signal(2)`).
pub fn on_signal(signal: Signal, handler: Handler) -> std::io::Result<()> {
    // SAFETY: the handler is a plain extern "C" function; the caller's contract (module docs)
    // is that it only does async-signal-safe work.
    let r = unsafe { libc::signal(signal.raw(), handler as *const () as libc::sighandler_t) };
    if r == libc::SIG_ERR {
        Err(std::io::Error::last_os_error())
    } else {
        Ok(())
    }
}

/// Makes `cmd`'s child the leader of a new session (`setsid` before `exec`): a signal to the
/// parent's process group or terminal does not reach it.
pub fn new_session_before_exec(cmd: &mut std::process::Command) {
    use std::os::unix::process::CommandExt;
    // SAFETY: setsid(2) is async-signal-safe and touches no memory of the parent's.
    unsafe {
        cmd.pre_exec(|| {
            if libc::setsid() < 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
}

/// Makes `cmd`'s child receive SIGTERM when the thread that spawns it dies
/// (`PR_SET_PDEATHSIG`), and refuse to start when that parent is already gone.
pub fn terminate_with_parent(cmd: &mut std::process::Command) {
    use std::os::unix::process::CommandExt;
    let parent = std::process::id() as libc::pid_t;
    // SAFETY: prctl(2) and getppid(2) are async-signal-safe; nothing else runs between fork
    // and exec, and the closure touches no memory of the parent's but the copied pid.
    unsafe {
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The parent died before the prctl: nobody would send the signal.
            if libc::getppid() != parent {
                return Err(std::io::Error::other("the parent exited while starting it"));
            }
            Ok(())
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicBool, Ordering};

    static GOT: AtomicBool = AtomicBool::new(false);
    extern "C" fn on_usr1(_: i32) {
        GOT.store(true, Ordering::Release);
    }

    #[test]
    fn a_child_in_its_own_session_is_terminated_and_a_handled_signal_arrives() {
        let mut cmd = std::process::Command::new("sleep");
        cmd.arg("30");
        new_session_before_exec(&mut cmd);
        terminate_with_parent(&mut cmd);
        let mut child = cmd.spawn().unwrap();
        let pid = child.id() as Pid;
        assert!(exists(pid));
        // Its own session: its session id is its pid (field 6 of /proc/<pid>/stat).
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
        let after = stat.rsplit_once(") ").unwrap().1;
        let sid: Pid = after.split(' ').nth(3).unwrap().parse().unwrap();
        assert_eq!(sid, pid);
        send_signal(pid, Signal::Term).unwrap();
        let status = child.wait().unwrap();
        use std::os::unix::process::ExitStatusExt;
        assert_eq!(status.signal(), Some(libc::SIGTERM));
        assert!(!exists(pid));
        assert!(send_signal(pid, Signal::Term).is_err());

        on_signal(Signal::Usr1, on_usr1).unwrap();
        send_signal(std::process::id() as Pid, Signal::Usr1).unwrap();
        let until = std::time::Instant::now() + std::time::Duration::from_secs(5);
        while !GOT.load(Ordering::Acquire) && std::time::Instant::now() < until {
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        assert!(GOT.load(Ordering::Acquire));
        assert_eq!(
            euid(),
            std::fs::metadata("/proc/self")
                .map(|m| {
                    use std::os::unix::fs::MetadataExt;
                    m.uid()
                })
                .unwrap()
        );
    }
}
