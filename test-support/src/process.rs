//! The harness of the tests that run the `husky` binary as child processes: one iceoryx2 prefix
//! per test, children that cannot outlive a failed test, and waiting on a channel for a sample.

use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use ipc_types::{Message, NodeStatus, Sub};

/// Generous: only to stop a hung child, never a performance bound.
pub const CHILD_PATIENCE: Duration = Duration::from_secs(60);

/// An iceoryx2 prefix no other test uses, in this process or any other: `<tag><pid>_<n>_`.
pub fn unique_prefix(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "{tag}{}_{}_",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// The default configuration with `ipc.prefix = prefix`.
pub fn prefix_config(prefix: &str) -> husky_config::Config {
    let mut c = husky_config::Config::defaults();
    c.ipc.prefix = prefix.into();
    c
}

/// Releases what iceoryx2 keeps of `prefix` by design and panics if anything else is left (a
/// process of the test that did not clean up).
pub fn assert_released(prefix: &str) {
    if let Err(left) = husky_runtime::release_prefix(&prefix_config(prefix)) {
        panic!("left behind under {prefix}: {left:#?}");
    }
}

/// A child process that is SIGKILLed (and reaped) if the test panics.
#[derive(Debug)]
pub struct Proc(pub Child);

impl Proc {
    /// Spawns `cmd` with stdout to /dev/null and stderr shown with the test's.
    pub fn spawn(mut cmd: Command) -> Self {
        Self(
            cmd.stdout(Stdio::null())
                .stderr(Stdio::inherit())
                .spawn()
                .expect("spawn husky"),
        )
    }

    /// Sends `sig` to the child.
    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own, unreaped child.
        assert_eq!(unsafe { libc::kill(self.0.id() as i32, sig) }, 0);
    }

    /// True while the child has not exited.
    pub fn running(&mut self) -> bool {
        self.0.try_wait().expect("try_wait").is_none()
    }

    /// The exit status (waits at most [`CHILD_PATIENCE`]).
    pub fn wait(&mut self) -> ExitStatus {
        let until = Instant::now() + CHILD_PATIENCE;
        while Instant::now() < until {
            if let Some(s) = self.0.try_wait().expect("try_wait") {
                return s;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        panic!("child {} did not exit", self.0.id());
    }

    /// SIGTERM, then the exit status (waits at most [`CHILD_PATIENCE`]).
    pub fn terminate(&mut self) -> ExitStatus {
        self.signal(libc::SIGTERM);
        self.wait()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if self.0.try_wait().ok().flatten().is_none() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// A finished command's status, stdout and stderr, for assertion messages.
pub fn text(o: &Output) -> String {
    format!(
        "status {:?}\nstdout: {}\nstderr: {}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// The value of the counter `name` of a node's status, `None` when it has none.
pub fn counter(s: &NodeStatus, name: &str) -> Option<u64> {
    s.counter(name)
}

/// Takes the samples of `sub` until one satisfies `pred` and returns it; after `patience`
/// without one, `Err` with the newest sample seen (for the test's message). Sleeps `pause`
/// whenever the subscriber is drained.
pub fn receive_until<T: Message>(
    sub: &Sub<T>,
    patience: Duration,
    pause: Duration,
    mut pred: impl FnMut(&T) -> bool,
) -> Result<T, Option<T>> {
    let until = Instant::now() + patience;
    let mut newest = None;
    while Instant::now() < until {
        while let Ok(Some(s)) = sub.receive() {
            newest = Some(*s.payload());
            if pred(s.payload()) {
                return Ok(*s.payload());
            }
        }
        std::thread::sleep(pause);
    }
    Err(newest)
}

/// The value of the counter `name` of a node's status; panics when it has none.
pub fn expect_counter(s: &NodeStatus, name: &str) -> u64 {
    counter(s, name).unwrap_or_else(|| panic!("no counter {name}"))
}
