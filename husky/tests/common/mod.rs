//! What several process tests of the `husky` binary share.
// Each test binary uses a subset of these.
#![allow(dead_code, unused_imports)]

pub use husky_test_support::process::{
    CHILD_PATIENCE, Proc, assert_released, counter, expect_counter, prefix_config, receive_until,
    text, unique_prefix,
};

/// The figures `husky plot` (and so `husky run`) draws into `RUN_DIR/plots`: the paper's Fig. 5-10.
pub const FIGURES: [&str; 6] = [
    "fig5_body.png",
    "fig6_feet.png",
    "fig7_cone.png",
    "fig8_legs.png",
    "fig9_grf.png",
    "fig10_erg.png",
];

/// Four `[[can.bus]]` tables on python-can's `udp_multicast` transport (loopback), on UDP ports
/// `base..base + 4`: one bus per leg at 1 Mbit/s and 500 Hz, like the shipped config's CAN buses.
pub fn udp_can_buses(base: u32) -> String {
    (0..4)
        .map(|i| {
            format!(
                "[[can.bus]]\ninterface = \"sim{i}\"\nbitrate = 1000000\ncycle_hz = 500.0\n\
                 transport = \"udp_multicast\"\nudp_port = {}\n",
                base + i
            )
        })
        .collect()
}

/// The built `husky` binary.
pub const EXE: &str = env!("CARGO_BIN_EXE_husky");

/// `husky <args> --prefix <prefix>`: no systemd notify socket, warnings only, no stdin.
pub fn husky(prefix: &str, args: &[&str]) -> std::process::Command {
    let mut c = std::process::Command::new(EXE);
    c.args(args)
        .args(["--prefix", prefix])
        .env_remove("NOTIFY_SOCKET")
        .env("RUST_LOG", "warn")
        .stdin(std::process::Stdio::null());
    c
}

/// A `husky <args> --prefix <prefix>` process of this test (its stderr shown with the test's).
pub fn start(prefix: &str, args: &[&str]) -> Proc {
    Proc::spawn(husky(prefix, args))
}

/// The files of `dir` with their sizes (for assertion messages).
pub fn dir_listing(dir: &std::path::Path) -> Vec<(String, u64)> {
    std::fs::read_dir(dir)
        .map(|r| {
            r.flatten()
                .map(|e| {
                    let len = e.metadata().map_or(0, |m| m.len());
                    (e.file_name().to_string_lossy().into_owned(), len)
                })
                .collect()
        })
        .unwrap_or_default()
}

/// A `husky` child whose stderr goes to a log file, with `RUST_LOG=info` and none of systemd's
/// variables: the CAN process tests wait on its log lines. Every wait gives up after `patience`,
/// showing the log; dropping it kills a child still running.
pub struct LoggedProc {
    pub child: std::process::Child,
    pub log: std::path::PathBuf,
    patience: std::time::Duration,
}

impl LoggedProc {
    /// `husky ARGS`, its stderr into `log` (created).
    pub fn spawn(args: &[&str], log: std::path::PathBuf, patience: std::time::Duration) -> Self {
        let file = std::fs::File::create(&log).expect("log file");
        let child = std::process::Command::new(env!("CARGO_BIN_EXE_husky"))
            .args(args)
            .env_remove("NOTIFY_SOCKET")
            .env_remove("WATCHDOG_USEC")
            .env_remove("JOURNAL_STREAM")
            .env_remove("INVOCATION_ID")
            .env("RUST_LOG", "info")
            .stdout(std::process::Stdio::null())
            .stderr(file)
            .spawn()
            .expect("spawn husky");
        Self {
            child,
            log,
            patience,
        }
    }

    /// The log so far.
    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Waits until the log contains `text`.
    pub fn wait_for_log(&self, text: &str) {
        let t0 = std::time::Instant::now();
        while !self.log().contains(text) {
            assert!(
                t0.elapsed() < self.patience,
                "no {text:?} in the log:\n{}",
                self.log()
            );
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
    }

    /// Sends `sig`; returns CLOCK_MONOTONIC just before it.
    pub fn signal(&mut self, sig: libc::c_int) -> u64 {
        let t = husky_runtime::monotonic_ns();
        // SAFETY: a plain system call on our own child's pid.
        let r = unsafe { libc::kill(self.child.id() as libc::pid_t, sig) };
        assert_eq!(r, 0, "kill({sig})");
        t
    }

    /// Waits for the child to exit.
    pub fn wait(&mut self) -> std::process::ExitStatus {
        let t0 = std::time::Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().expect("wait") {
                return s;
            }
            assert!(
                t0.elapsed() < self.patience,
                "still running:\n{}",
                self.log()
            );
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
    }

    /// SIGTERM, then waits for the exit.
    pub fn terminate(&mut self) -> std::process::ExitStatus {
        self.signal(libc::SIGTERM);
        self.wait()
    }
}

impl Drop for LoggedProc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
