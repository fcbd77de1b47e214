//! What several process tests of the `husky` binary share.
// Each test binary uses a subset of these.
#![allow(dead_code)]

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

/// Generous: only to stop a hung child, never a performance bound.
pub const CHILD_PATIENCE: std::time::Duration = std::time::Duration::from_secs(60);

/// A `husky` child process that is SIGKILLed (and reaped) if the test panics.
#[derive(Debug)]
pub struct Proc(pub std::process::Child);

impl Proc {
    /// Sends `sig` to the child.
    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own, unreaped child.
        assert_eq!(unsafe { libc::kill(self.0.id() as i32, sig) }, 0);
    }

    /// SIGTERM, then the exit status (waits at most [`CHILD_PATIENCE`]).
    pub fn terminate(&mut self) -> std::process::ExitStatus {
        self.signal(libc::SIGTERM);
        let until = std::time::Instant::now() + CHILD_PATIENCE;
        while std::time::Instant::now() < until {
            if let Some(s) = self.0.try_wait().expect("try_wait") {
                return s;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        panic!("child {} did not exit", self.0.id());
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
pub fn text(o: &std::process::Output) -> String {
    format!(
        "status {:?}\nstdout: {}\nstderr: {}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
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
