//! What several process tests of the `husky` binary share.
// Each test binary uses a subset of these.
#![allow(dead_code, unused_imports)]

pub mod commander;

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

/// The config of a hardware-path test (tests/hil.rs, tests/hil_swap.rs) under `prefix`: the four
/// CAN buses on udp_multicast at `base..base + 4`, the MAVLink link on `base + 4`, memory not
/// locked, and hil.toml's staleness limits (a loaded 2-core machine stalls the loops), written
/// into `dir/husky.toml`. Its path.
pub fn write_hil_config(dir: &std::path::Path, prefix: &str, base: u32) -> std::path::PathBuf {
    let toml = format!(
        "[ipc]\nprefix = \"{prefix}\"\n\
         [realtime]\nlock_memory = false\n\
         [controller.safety]\nstale_after_ms = 100.0\nbody_stale_after_ms = 200.0\n\
         [mavlink]\nurl = \"udpout:127.0.0.1:{}\"\n\
         {}",
        base + 4,
        udp_can_buses(base)
    );
    let path = dir.join("husky.toml");
    std::fs::write(&path, toml).expect("write config");
    path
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

/// The controller's telemetry as a test reads it: (mode, plant source, plant epoch) of the
/// newest tick, and every mode seen since the last look.
pub struct Telemetry {
    sub: ipc_types::Sub<ipc_types::ControllerTelemetry>,
    _node: iceoryx2::node::Node<ipc_types::Ipc>,
    /// The newest tick's (mode, plant source, plant epoch).
    pub newest: Option<(Option<ipc_types::ControllerMode>, u32, u64)>,
    patience: std::time::Duration,
}

impl Telemetry {
    /// Subscribes under `config`'s prefix; [`Telemetry::wait`] gives up after `patience`.
    pub fn open(config: &husky_config::Config, patience: std::time::Duration) -> Self {
        let node = husky_runtime::create_node(config, "test-telemetry").expect("node");
        let sub = ipc_types::subscriber(&ipc_types::controller_telemetry(&node).expect("ch"), 1024)
            .expect("sub");
        Self {
            sub,
            _node: node,
            newest: None,
            patience,
        }
    }

    /// Takes what arrived; returns the modes seen.
    pub fn poll(&mut self) -> Vec<Option<ipc_types::ControllerMode>> {
        let mut modes = Vec::new();
        while let Ok(Some(t)) = self.sub.receive() {
            let t = t.payload();
            if modes.last() != Some(&t.mode()) {
                modes.push(t.mode());
            }
            self.newest = Some((t.mode(), t.plant_source, t.plant_epoch));
        }
        modes
    }

    /// The modes seen over the next `d`.
    pub fn modes_for(&mut self, d: std::time::Duration) -> Vec<Option<ipc_types::ControllerMode>> {
        let until = std::time::Instant::now() + d;
        let mut seen = Vec::new();
        while std::time::Instant::now() < until {
            seen.extend(self.poll());
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        seen
    }

    /// Waits until `ok` holds for the newest tick; panics with `logs` after the patience.
    pub fn wait(
        &mut self,
        what: &str,
        logs: impl Fn() -> String,
        ok: impl Fn((Option<ipc_types::ControllerMode>, u32, u64)) -> bool,
    ) {
        let until = std::time::Instant::now() + self.patience;
        loop {
            self.poll();
            if self.newest.is_some_and(&ok) {
                return;
            }
            assert!(
                std::time::Instant::now() < until,
                "never {what} (newest {:?}):\n{}",
                self.newest,
                logs()
            );
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
    }
}
