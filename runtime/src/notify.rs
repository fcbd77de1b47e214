//! sd_notify: telling systemd (a `Type=notify` unit) that the process is ready, alive, stopping.
//!
//! The protocol of `sd_notify(3)`: newline-separated `KEY=VALUE` assignments in one datagram to
//! the `AF_UNIX` socket named by `NOTIFY_SOCKET`; a name starting with `@` is in the abstract
//! namespace. No socket, no messages: every call is a no-op outside systemd.
//!
//! The watchdog (`WatchdogSec=`): systemd sets `WATCHDOG_USEC` (and `WATCHDOG_PID`, the process
//! meant). [`spawn_watchdog`] pings `WATCHDOG=1` at half that interval from a thread of its own,
//! but only while the loop makes progress: a loop that stopped ticking stops the pings, and
//! systemd restarts the service.

use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::sync::Arc;
use std::time::Duration;

use crate::RuntimeError;
use crate::periodic::{HelperThread, spawn_periodic};

#[derive(Debug)]
struct Target {
    socket: UnixDatagram,
    addr: SocketAddr,
    name: String,
}

/// A connection to the service manager's notification socket, or nothing (no-op).
#[derive(Debug, Clone, Default)]
pub struct SdNotify {
    target: Option<Arc<Target>>,
}

impl SdNotify {
    /// From `NOTIFY_SOCKET`; a no-op when it is unset or empty. A socket that cannot be used is
    /// logged and also gives a no-op: a process must not fail to start over its status channel.
    pub fn from_env() -> Self {
        match std::env::var("NOTIFY_SOCKET") {
            Ok(s) if !s.is_empty() => match Self::connect(&s) {
                Ok(n) => n,
                Err(e) => {
                    tracing::warn!("{e}; not notifying systemd");
                    Self::default()
                }
            },
            _ => Self::default(),
        }
    }

    /// To the socket `name` (a path, or `@name` for the abstract namespace).
    pub fn connect(name: &str) -> Result<Self, RuntimeError> {
        let err = |e: std::io::Error| RuntimeError::Notify {
            socket: name.to_string(),
            reason: e.to_string(),
        };
        let addr = if let Some(abstract_name) = name.strip_prefix('@') {
            use std::os::linux::net::SocketAddrExt;
            SocketAddr::from_abstract_name(abstract_name.as_bytes()).map_err(err)?
        } else {
            SocketAddr::from_pathname(name).map_err(err)?
        };
        let socket = UnixDatagram::unbound().map_err(err)?;
        // Never block the caller on a full receive queue: a lost status message is harmless.
        socket.set_nonblocking(true).map_err(err)?;
        Ok(Self {
            target: Some(Arc::new(Target {
                socket,
                addr,
                name: name.to_string(),
            })),
        })
    }

    /// True when there is a socket to notify.
    pub fn is_enabled(&self) -> bool {
        self.target.is_some()
    }

    /// Sends `state` (one or more `KEY=VALUE` lines) as one datagram.
    pub fn notify(&self, state: &str) -> Result<(), RuntimeError> {
        let Some(t) = &self.target else {
            return Ok(());
        };
        t.socket
            .send_to_addr(state.as_bytes(), &t.addr)
            .map(|_| ())
            .map_err(|e| RuntimeError::Notify {
                socket: t.name.clone(),
                reason: e.to_string(),
            })
    }

    /// `READY=1`: start-up is complete (channels open, loop about to start).
    pub fn ready(&self) -> Result<(), RuntimeError> {
        self.notify("READY=1")
    }
    /// `WATCHDOG=1`: the process is alive.
    pub fn watchdog(&self) -> Result<(), RuntimeError> {
        self.notify("WATCHDOG=1")
    }
    /// `STOPPING=1`: a clean stop has begun.
    pub fn stopping(&self) -> Result<(), RuntimeError> {
        self.notify("STOPPING=1")
    }
    /// `STATUS=<text>`: a one-line status shown by `systemctl status` (newlines become spaces).
    pub fn status(&self, text: &str) -> Result<(), RuntimeError> {
        if self.target.is_none() {
            return Ok(());
        }
        let line: String = text
            .chars()
            .map(|c| if c == '\n' { ' ' } else { c })
            .collect();
        self.notify(&format!("STATUS={line}"))
    }
}

/// How often to ping the watchdog (half of `WATCHDOG_USEC`), from the environment; `None` when
/// no watchdog is configured or it is meant for another process (`WATCHDOG_PID`).
pub fn watchdog_interval() -> Option<Duration> {
    watchdog_interval_from(
        std::env::var("WATCHDOG_USEC").ok().as_deref(),
        std::env::var("WATCHDOG_PID").ok().as_deref(),
        std::process::id(),
    )
}

/// [`watchdog_interval`] from explicit values: `usec` of `WATCHDOG_USEC`, `pid` of `WATCHDOG_PID`.
///
/// ```
/// use husky_runtime::watchdog_interval_from;
/// use std::time::Duration;
/// assert_eq!(watchdog_interval_from(Some("2000000"), None, 7), Some(Duration::from_secs(1)));
/// assert_eq!(watchdog_interval_from(Some("2000000"), Some("8"), 7), None);
/// ```
pub fn watchdog_interval_from(
    usec: Option<&str>,
    pid: Option<&str>,
    my_pid: u32,
) -> Option<Duration> {
    let usec: u64 = usec?.trim().parse().ok()?;
    if usec == 0 {
        return None;
    }
    if let Some(pid) = pid {
        // sd_watchdog_enabled(3): a WATCHDOG_PID that does not parse or is not us disables it.
        if pid.trim().parse::<u32>().ok()? != my_pid {
            return None;
        }
    }
    Some(Duration::from_micros(usec) / 2)
}

/// Pings `WATCHDOG=1` every `every` while `progress()` (e.g. the loop's tick count) keeps
/// changing; skips the ping, with a warning, when it has not changed since the last one.
/// The thread stops when the returned handle is dropped.
pub fn spawn_watchdog(
    notify: SdNotify,
    every: Duration,
    progress: impl Fn() -> u64 + Send + 'static,
) -> Result<HelperThread, RuntimeError> {
    let mut last = progress();
    spawn_periodic("husky-watchdog", every, move || {
        let p = progress();
        if p != last {
            if let Err(e) = notify.watchdog() {
                tracing::warn!("{e}");
            }
        } else {
            tracing::warn!("no loop progress in {every:?}: not pinging the systemd watchdog");
        }
        last = p;
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicU64, Ordering};

    fn recv(sock: &UnixDatagram) -> String {
        let mut buf = [0u8; 512];
        let n = sock.recv(&mut buf).expect("datagram");
        String::from_utf8_lossy(&buf[..n]).into_owned()
    }

    fn temp_socket_path(tag: &str) -> std::path::PathBuf {
        std::env::temp_dir().join(format!("husky-notify-{}-{tag}.sock", std::process::id()))
    }

    #[test]
    fn messages_arrive_on_a_path_socket() {
        let path = temp_socket_path("path");
        let _ = std::fs::remove_file(&path);
        let server = UnixDatagram::bind(&path).expect("bind");
        let n = SdNotify::connect(path.to_str().expect("utf-8 path")).expect("connect");
        assert!(n.is_enabled());
        n.ready().expect("send");
        n.watchdog().expect("send");
        n.status("walking\nat 0.2 m/s").expect("send");
        n.stopping().expect("send");
        assert_eq!(recv(&server), "READY=1");
        assert_eq!(recv(&server), "WATCHDOG=1");
        assert_eq!(recv(&server), "STATUS=walking at 0.2 m/s");
        assert_eq!(recv(&server), "STOPPING=1");
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn messages_arrive_on_an_abstract_socket() {
        use std::os::linux::net::SocketAddrExt;
        let name = format!("husky-notify-test-{}", std::process::id());
        let addr = SocketAddr::from_abstract_name(name.as_bytes()).expect("addr");
        let server = UnixDatagram::bind_addr(&addr).expect("bind abstract");
        let n = SdNotify::connect(&format!("@{name}")).expect("connect");
        n.ready().expect("send");
        assert_eq!(recv(&server), "READY=1");
    }

    #[test]
    fn without_a_socket_everything_is_a_no_op() {
        let n = SdNotify::default();
        assert!(!n.is_enabled());
        n.ready().expect("no-op");
        n.status("x").expect("no-op");
    }

    #[test]
    fn a_missing_socket_is_an_error_naming_it() {
        let path = temp_socket_path("missing");
        let _ = std::fs::remove_file(&path);
        let p = path.to_str().expect("utf-8 path");
        let n = SdNotify::connect(p).expect("connect is lazy");
        let e = n.ready().expect_err("nobody listens");
        assert!(e.to_string().contains(p), "{e}");
    }

    #[test]
    fn watchdog_interval_is_half_of_watchdog_usec_for_this_process() {
        let f = watchdog_interval_from;
        assert_eq!(
            f(Some("1000000"), None, 5),
            Some(Duration::from_millis(500))
        );
        assert_eq!(
            f(Some("1000000"), Some("5"), 5),
            Some(Duration::from_millis(500))
        );
        assert_eq!(f(Some("1000000"), Some("6"), 5), None);
        assert_eq!(f(Some("1000000"), Some("x"), 5), None);
        assert_eq!(f(Some("0"), None, 5), None);
        assert_eq!(f(Some("soon"), None, 5), None);
        assert_eq!(f(None, Some("5"), 5), None);
    }

    #[test]
    fn watchdog_pings_only_while_the_loop_progresses() {
        let path = temp_socket_path("watchdog");
        let _ = std::fs::remove_file(&path);
        let server = UnixDatagram::bind(&path).expect("bind");
        let n = SdNotify::connect(path.to_str().expect("utf-8 path")).expect("connect");
        let ticks = Arc::new(AtomicU64::new(0));
        let t = Arc::clone(&ticks);
        let wd = spawn_watchdog(n, Duration::from_millis(20), move || {
            t.load(Ordering::Relaxed)
        })
        .expect("spawn");
        // Progress: each advance is seen by at least one check, so pings arrive.
        for _ in 0..3 {
            ticks.fetch_add(1, Ordering::Relaxed);
            // A bound on a hang, not on speed.
            server
                .set_read_timeout(Some(Duration::from_secs(60)))
                .expect("read timeout");
            assert_eq!(recv(&server), "WATCHDOG=1");
        }
        // No progress: stop the ticks, drain what was in flight, then no more pings arrive
        // over several intervals.
        drop(wd);
        server.set_nonblocking(true).expect("nonblocking");
        let mut buf = [0u8; 64];
        while server.recv(&mut buf).is_ok() {}
        let n2 = SdNotify::connect(path.to_str().expect("utf-8 path")).expect("connect");
        let stalled = Arc::new(AtomicU64::new(7));
        let s = Arc::clone(&stalled);
        let wd2 = spawn_watchdog(n2, Duration::from_millis(10), move || {
            s.load(Ordering::Relaxed)
        })
        .expect("spawn");
        std::thread::sleep(Duration::from_millis(100));
        drop(wd2);
        assert!(server.recv(&mut buf).is_err(), "pinged without progress");
        let _ = std::fs::remove_file(&path);
    }
}
