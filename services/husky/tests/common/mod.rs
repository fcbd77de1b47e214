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
