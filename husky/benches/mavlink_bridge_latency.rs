//! Latency from a ThrustCommand publish on iceoryx2 to its UDP datagram on the wire, through the
//! real `husky mavlink-bridge` process.
//!
//! Per sample: the bench publishes a ThrustCommand (armed, a thrust that differs from the previous
//! one) on `husky/cmd/thrust`, then reads datagrams on the loopback socket the bridge's udpout
//! link sends to, decodes them (the bridge's own decoder), and stops at the first
//! DO_SET_ACTUATOR that carries the new thrust; latency = its reception time - the publish time,
//! both CLOCK_MONOTONIC. Samples are spread over the bridge's thrust schedule by a pseudo-random
//! pause, so the numbers include the wait for the next thrust slot (0 .. 1/thrust_rate_hz, by
//! design: docs/architecture.md "Time"); a second run at the highest rate the config allows (1 kHz)
//! shows how much of it is that wait. The path after the bridge takes the command is measured in
//! isolation by `cargo bench -p husky-mavlink-bridge --bench thrust_latency`.
//!
//! `cargo bench -p husky --bench mavlink_bridge_latency` (prints p50/p99/max per rate).

use std::net::UdpSocket;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use husky_mavlink_bridge::codec::DecoderConfig;
use husky_mavlink_bridge::{Decoder, MavMessage, monotonic_ns};
use ipc_types::{Header, Message, Source, ThrustCommand};

const SAMPLES: usize = 2000;
const DO_SET_ACTUATOR: u32 = 187;

fn percentile(sorted: &[u64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize] as f64 / 1e3
}

/// The normalised command PX4 gets for `thrust_n` with the shipped calibration, as sent (2 c - 1).
fn wire_value(cfg: &husky_config::Mavlink, thrust_n: f64) -> f32 {
    let cal = husky_mavlink_bridge::calibration::Calibration::new(
        &cfg.calibration_thrust_n,
        &cfg.calibration_command,
    )
    .expect("shipped calibration");
    (2.0 * cal.command(thrust_n).clamp(0.0, 1.0) - 1.0) as f32
}

fn run(rate_hz: f64) {
    let prefix = format!("husky_mbbench{}_{}_", std::process::id(), rate_hz as u64);
    let mut config = husky_config::Config::defaults();
    config.ipc.prefix = prefix.clone();
    config.mavlink.thrust_rate_hz = rate_hz;
    let dir = std::env::temp_dir().join(&prefix);
    std::fs::create_dir_all(&dir).expect("temp dir");
    let cfg_path = dir.join("husky.toml");
    std::fs::write(
        &cfg_path,
        format!("[mavlink]\nthrust_rate_hz = {rate_hz:.1}\n"),
    )
    .expect("write the config");

    let wire = UdpSocket::bind("127.0.0.1:0").expect("bind the autopilot's socket");
    wire.set_read_timeout(Some(Duration::from_secs(5)))
        .expect("timeout");
    let url = format!("udpout:{}", wire.local_addr().expect("address"));
    let node = husky_runtime::create_node(&config, "bench").expect("node");
    let thrust = ipc_types::publisher(&ipc_types::thrust_command(&node).expect("channel"))
        .expect("publisher");
    let mut child: Child = Command::new(env!("CARGO_BIN_EXE_husky"))
        .args(["mavlink-bridge", "--config"])
        .arg(&cfg_path)
        .args(["--prefix", &prefix, "--url", &url])
        .env_remove("NOTIFY_SOCKET")
        .env_remove("WATCHDOG_USEC")
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .expect("start husky mavlink-bridge");

    let mut decoder = Decoder::new(DecoderConfig {
        expected_system: config.mavlink.system_id,
        signing: None,
    });
    let mut buf = [0u8; 2048];
    let mut next_setpoint = |want: Option<f32>| -> Option<u64> {
        loop {
            let n = wire.recv(&mut buf).ok()?;
            let t = monotonic_ns();
            decoder.push_datagram(&buf[..n]);
            while let Some((_, m)) = decoder.next_message(0) {
                if let MavMessage::COMMAND_LONG(c) = m
                    && c.command as u32 == DO_SET_ACTUATOR
                    && want.is_none_or(|w| c.param1 == w)
                {
                    return Some(t);
                }
            }
        }
    };
    // The bridge is up once its setpoints arrive.
    next_setpoint(None).expect("no setpoint from the bridge within 5 s");

    let values = [2.0, 7.5];
    let mut lat = Vec::with_capacity(SAMPLES);
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    for i in 0..SAMPLES + 50 {
        let t_n = values[i % 2];
        let mut c = ThrustCommand::zeroed();
        let t0 = monotonic_ns();
        c.header = Header::new(Source::Software, 1, i as u64, t0);
        c.thrust_n = [t_n; 4];
        c.armed = 1;
        ipc_types::send(&thrust, &c).expect("publish");
        let t1 = next_setpoint(Some(wire_value(&config.mavlink, t_n)))
            .expect("the new thrust never reached the wire");
        if i >= 50 {
            lat.push(t1 - t0);
        }
        // xorshift: a pause of 0..2 thrust periods, so publishes land at every phase of a slot.
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        let period_us = (1e6 / rate_hz) as u64;
        std::thread::sleep(Duration::from_micros(rng % (2 * period_us)));
    }
    // SAFETY: a plain system call on our own child's pid.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
    let status = child.wait().expect("wait");
    lat.sort_unstable();
    println!(
        "mavlink-bridge process, thrust_rate_hz {rate_hz}: {} samples, ThrustCommand publish -> \
         DO_SET_ACTUATOR datagram: p50 {:.1} us, p99 {:.1} us, max {:.1} us (bridge exit {status})",
        lat.len(),
        percentile(&lat, 0.50),
        percentile(&lat, 0.99),
        percentile(&lat, 1.0),
    );
    drop(thrust);
    drop(node);
    let _ = husky_runtime::release_prefix(&config);
    let _ = std::fs::remove_dir_all(&dir);
}

fn main() {
    // `cargo test --benches` runs bench binaries with `--bench` absent: keep that quick.
    if !std::env::args().any(|a| a == "--bench") {
        println!("mavlink_bridge_latency: run with `cargo bench` to measure");
        return;
    }
    for rate in [100.0, 1000.0] {
        run(rate);
    }
}
