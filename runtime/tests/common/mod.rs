//! Shared by the integration tests: isolated prefixes, leftovers in shared memory, and child
//! processes (the test binary re-run as a child that plays one role).
// Each test binary uses a subset of these.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};

/// The environment variable that makes the test binary act as a child.
pub const CHILD_ROLE: &str = "HUSKY_TEST_CHILD_ROLE";
/// The environment variable that passes the prefix to a child.
pub const CHILD_PREFIX: &str = "HUSKY_TEST_CHILD_PREFIX";

/// A prefix no other test (in this or any other process) uses: `husky_test_<pid>_<n>_`.
pub fn unique_prefix() -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "husky_test_{}_{}_",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// The default configuration with `ipc.prefix = prefix`.
pub fn config(prefix: &str) -> husky_config::Config {
    let mut c = husky_config::Config::defaults();
    c.ipc.prefix = prefix.to_string();
    c
}

/// Files of `prefix` in /dev/shm and under /tmp/iceoryx2, all of them.
pub fn all_leftovers(prefix: &str) -> Vec<std::path::PathBuf> {
    let l = husky_runtime::prefix_leftovers(&config(prefix));
    l.management_segment.into_iter().chain(l.other).collect()
}

/// Checks that nothing of `prefix` is left but the one segment iceoryx2 0.10 keeps by design,
/// then removes that too (no other process uses a test's prefix).
pub fn assert_only_the_persistent_segment_is_left(prefix: &str) {
    if let Err(left) = husky_runtime::release_prefix(&config(prefix)) {
        panic!("left behind under {prefix}: {left:#?}");
    }
    assert!(husky_runtime::prefix_leftovers(&config(prefix)).is_empty());
}

/// The test binary re-run as a child playing `role`: only the test `entry` runs in it.
pub fn spawn_child(entry: &str, role: &str, prefix: &str, env: &[(&str, &str)]) -> Child {
    let exe = std::env::current_exe().expect("test binary path");
    let mut cmd = Command::new(exe);
    cmd.args([entry, "--exact", "--nocapture", "--test-threads=1"])
        .env(CHILD_ROLE, role)
        .env(CHILD_PREFIX, prefix)
        .env_remove("NOTIFY_SOCKET")
        .env_remove("WATCHDOG_USEC")
        .env_remove("WATCHDOG_PID")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit());
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.spawn().expect("spawn child")
}

/// The test binary re-run as a child playing `role`, to completion, with stdout and stderr.
pub fn run_child(entry: &str, role: &str, env: &[(&str, &str)]) -> std::process::Output {
    let exe = std::env::current_exe().expect("test binary path");
    let mut cmd = Command::new(exe);
    cmd.args([entry, "--exact", "--nocapture", "--test-threads=1"])
        .env(CHILD_ROLE, role)
        .env_remove("RUST_LOG")
        .env_remove("JOURNAL_STREAM")
        .env_remove("INVOCATION_ID");
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.output().expect("run child")
}

/// Reads the child's stdout until a line equal to `line`; false at end of output.
pub fn wait_for_line(out: &mut BufReader<ChildStdout>, line: &str) -> bool {
    let mut buf = String::new();
    loop {
        buf.clear();
        match out.read_line(&mut buf) {
            Ok(0) | Err(_) => return false,
            Ok(_) if buf.trim_end() == line => return true,
            Ok(_) => {}
        }
    }
}

/// Sends `signal` to the child.
pub fn signal(child: &Child, signal: i32) {
    // SAFETY: plain system call on our own child's pid.
    let r = unsafe { libc::kill(child.id() as libc::pid_t, signal) };
    assert_eq!(r, 0, "kill({}, {signal})", child.id());
}
