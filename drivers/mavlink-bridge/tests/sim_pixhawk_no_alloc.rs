//! The simulated Pixhawk's tick allocates nothing (docs/architecture.md, "no heap allocation
//! inside a tick"): a counting global allocator watches the bridge's frames in (signed), the
//! tick with its heartbeat, streams and fan lag, the frames out, and the UDP link's poll, after a
//! warm-up. Its own test binary, so the allocator sees only it.

use husky_config::{Config, MavBackend};
use husky_mavlink_bridge::codec::DecoderConfig;
use husky_mavlink_bridge::sim_pixhawk::{PlantImu, SimPixhawk, SimPixhawkConfig, SimPixhawkLink};
use husky_mavlink_bridge::{Bridge, BridgeConfig, Decoder, Encoder, SigningKey};
use husky_test_support::{CountingAlloc, allocations_in};
use ipc_types::{Header, Message, Source, ThrustCommand};

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

/// The bridge's side of the wire: the real bridge core and the codec (both allocation-free).
struct BridgeSide {
    bridge: Bridge,
    enc: Encoder,
    dec: Decoder,
    cmd: ThrustCommand,
}

impl BridgeSide {
    fn new(c: &Config, key: Option<SigningKey>) -> Self {
        let mut cmd = ThrustCommand::zeroed();
        cmd.header = Header::new(Source::Software, 1, 0, 0);
        Self {
            bridge: Bridge::new(BridgeConfig::from_config(&c.mavlink).unwrap(), 1, 0),
            enc: Encoder::new(1, 191, key.clone().map(|k| (k, 0))),
            dec: Decoder::new(DecoderConfig {
                expected_system: 1,
                signing: key,
            }),
            cmd,
        }
    }

    fn take(&mut self, frame: &[u8], now: u64, clock: u64) {
        self.dec.push_datagram(frame);
        while let Some((h, m)) = self.dec.next_message(clock) {
            self.bridge.on_mavlink(&h, &m, now);
        }
    }

    /// The controller's command (armed after 1 s) and what the bridge sends now.
    fn send(&mut self, i: u64, now: u64, clock: u64, mut out: impl FnMut(&[u8])) {
        self.cmd.armed = u32::from(i > 2000);
        self.cmd.thrust_n = [(i % 20) as f64, 1.0, 2.0, 3.0];
        let _ = self.bridge.on_thrust_command(&self.cmd, now);
        for m in self.bridge.poll(now).iter() {
            out(self.enc.encode(m, clock));
        }
    }
}

fn config(backend: MavBackend) -> Config {
    let mut c = Config::defaults();
    c.mavlink.backend = backend;
    c
}

#[test]
fn sim_pixhawk_does_not_allocate_per_tick() {
    let key = SigningKey::from_bytes([7; 32]);
    for backend in [MavBackend::Px4, MavBackend::Ardupilot] {
        let c = config(backend);
        let mut side = BridgeSide::new(&c, Some(key.clone()));
        let mut cfg = SimPixhawkConfig::from_config(&c).unwrap();
        cfg.signing = Some((key.clone(), 1));
        let clock0 = 1_000_000_000u64;
        let mut sim = SimPixhawk::new(cfg, 0, clock0);
        let mut plant = PlantImu::LEVEL_AT_REST;
        let mut sink = 0usize;
        let mut tick = |i: u64, sim: &mut SimPixhawk, side: &mut BridgeSide| {
            let now = i * 500_000;
            let clock = clock0 + now / 10_000;
            plant.angular_velocity[0] = (i % 7) as f64 * 0.01;
            let fans = sim.tick(now, &plant);
            sink += fans.len();
            sim.drain(|f| side.take(f, now, clock));
            side.send(i, now, clock, |f| sim.receive(f, now));
        };
        for i in 0..200 {
            tick(i, &mut sim, &mut side);
        }
        let (_, during) = allocations_in(|| {
            for i in 200..3000 {
                tick(i, &mut sim, &mut side);
            }
        });
        assert!(sim.armed(), "{sim:?}");
        assert!(sim.counters().frames_out > 500 && sink > 0, "{sim:?}");
        assert_eq!(during, 0, "{backend:?}: {during} allocations in 2800 ticks");
    }
}

#[test]
fn sim_pixhawk_link_poll_does_not_allocate() {
    let mut c = config(MavBackend::Px4);
    c.mavlink.url = "udpout:127.0.0.1:0".into();
    let mut link = SimPixhawkLink::open(&c, 0).unwrap();
    let to = link.local_addr().unwrap();
    let socket = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    socket.set_nonblocking(true).unwrap();
    let mut side = BridgeSide::new(&c, None);
    let mut buf = [0u8; 2048];
    let plant = PlantImu::LEVEL_AT_REST;
    let mut got = 0u64;
    let mut tick = |i: u64, link: &mut SimPixhawkLink, side: &mut BridgeSide| {
        let now = i * 500_000;
        side.send(i, now, 0, |f| {
            socket.send_to(f, to).unwrap();
        });
        link.poll(now, &plant);
        while let Ok(n) = socket.recv(&mut buf) {
            got += n as u64;
            side.take(&buf[..n], now, 0);
        }
    };
    for i in 0..200 {
        tick(i, &mut link, &mut side);
    }
    let (_, during) = allocations_in(|| {
        for i in 200..3000 {
            tick(i, &mut link, &mut side);
        }
    });
    assert!(
        link.sim().armed() && got > 0 && link.tx_errors() == 0,
        "{link:?}"
    );
    assert_eq!(during, 0, "{during} allocations in 2800 polls");
}
