//! Latency from a ThrustCommand handed to the bridge to its UDP datagram on the wire.
//!
//! Measured path, per sample: `Bridge::on_thrust_command`, `Bridge::poll` at a due thrust slot
//! (DO_SET_ACTUATOR through the calibration), `Link::send` (encode + sendto on a real udpout
//! socket), and the kernel handing the datagram to a loopback socket that receives it. The
//! schedule's own wait for the next thrust slot (0 .. 1/thrust_rate_hz, 10 ms at 100 Hz) comes on
//! top and is by design. Criterion reports the mean; the p50/p99 of the individual samples are
//! printed too (`cargo bench -p husky-mavlink-bridge --bench thrust_latency`).

use std::net::UdpSocket;
use std::time::{Duration, Instant};

use criterion::{Criterion, criterion_group, criterion_main};
use husky_config::Config;
use husky_mavlink_bridge::link::LinkSettings;
use husky_mavlink_bridge::{Bridge, BridgeConfig, Link, LinkAddress, SigningKey, monotonic_ns};
use ipc_types::{Header, Message, Source, ThrustCommand};

fn rig(signed: bool) -> (Link, Bridge, UdpSocket, u64) {
    let peer = UdpSocket::bind("127.0.0.1:0").expect("bind the receiving socket");
    peer.set_read_timeout(Some(Duration::from_secs(1)))
        .expect("timeout");
    let m = Config::defaults().mavlink;
    let addr = LinkAddress::UdpOut(peer.local_addr().expect("local address"));
    let settings = LinkSettings {
        system_id: m.system_id,
        component_id: m.component_id,
        target_system: m.target_system,
        signing: signed.then(|| (SigningKey::from_bytes([0x42; 32]), 0)),
    };
    let link = Link::open_with(&addr, settings).expect("open the link");
    let cfg = BridgeConfig::from_config(&m).expect("bridge config");
    let period = cfg.thrust_period_ns;
    let bridge = Bridge::new(cfg, 1, monotonic_ns());
    (link, bridge, peer, period)
}

fn command(i: u64) -> ThrustCommand {
    let mut c = ThrustCommand::zeroed();
    c.header = Header::new(Source::Software, 1, i, monotonic_ns());
    c.thrust_n = [(i % 20) as f64, 5.0, 7.5, 12.0];
    c.armed = 1;
    c
}

/// One sample: command in, datagram out and received. Returns the elapsed time.
fn once(
    link: &mut Link,
    bridge: &mut Bridge,
    peer: &UdpSocket,
    now: &mut u64,
    period: u64,
    i: u64,
    buf: &mut [u8],
) -> Duration {
    // Virtual time one thrust period on per sample: every poll has a due thrust slot.
    *now += period;
    let start = Instant::now();
    let _ = bridge.on_thrust_command(&command(i), *now);
    let out = bridge.poll(*now);
    let mut sent = 0;
    for m in out.iter() {
        let _ = link.send(m);
        sent += 1;
    }
    for _ in 0..sent {
        let _ = peer.recv(buf);
    }
    start.elapsed()
}

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn bench(c: &mut Criterion) {
    for signed in [false, true] {
        let name = if signed {
            "thrust_command_to_datagram_signed"
        } else {
            "thrust_command_to_datagram"
        };
        let (mut link, mut bridge, peer, period) = rig(signed);
        let mut now = monotonic_ns();
        let mut buf = [0u8; 2048];
        let mut samples = Vec::new();
        let mut i = 0u64;
        c.bench_function(name, |b| {
            b.iter_custom(|iters| {
                let mut total = Duration::ZERO;
                for _ in 0..iters {
                    i += 1;
                    let d = once(&mut link, &mut bridge, &peer, &mut now, period, i, &mut buf);
                    samples.push(d);
                    total += d;
                }
                total
            })
        });
        samples.sort();
        if !samples.is_empty() {
            println!(
                "{name}: {} samples, p50 {:.1} us, p99 {:.1} us, max {:.1} us",
                samples.len(),
                percentile(&samples, 0.50).as_secs_f64() * 1e6,
                percentile(&samples, 0.99).as_secs_f64() * 1e6,
                samples[samples.len() - 1].as_secs_f64() * 1e6,
            );
        }
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
