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
