//! The hot path allocates nothing (docs/architecture.md, "no heap allocation inside a tick"): a
//! counting global allocator watches thrust in, poll, encode, decode, telemetry in and BodyState
//! out, signed, after a warm-up. This file is its own test binary, so the allocator sees only it.

use husky_config::Config;
use husky_mavlink_bridge::codec::DecoderConfig;
use husky_mavlink_bridge::{Bridge, BridgeConfig, Decoder, Encoder, MavMessage, SigningKey};
use husky_test_support::{CountingAlloc, allocations_in};
use ipc_types::{Header, Message, Source, ThrustCommand};
use mavlink::dialects::common::*;

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

#[test]
fn bridge_and_codec_do_not_allocate_per_tick() {
    let key = SigningKey::from_bytes([7; 32]);
    let m = Config::defaults().mavlink;
    let cfg = BridgeConfig::from_config(&m).unwrap();
    let period = cfg.thrust_period_ns;
    let mut bridge = Bridge::new(cfg, 1, 0);
    let mut ours = Encoder::new(1, 191, Some((key.clone(), 0)));
    let mut autopilot = Encoder::new(1, 1, Some((key.clone(), 1)));
    let mut decoder = Decoder::new(DecoderConfig {
        expected_system: 1,
        signing: Some(key),
    });
    let mut cmd = ThrustCommand::zeroed();
    cmd.header = Header::new(Source::Software, 1, 0, 0);
    cmd.armed = 1;
    let telemetry = [
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            base_mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
            ..Default::default()
        }),
        MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            q1: 1.0,
            ..Default::default()
        }),
        MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
            zacc: -9.81,
            fields_updated: HighresImuUpdatedFlags::all(),
            ..Default::default()
        }),
        MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: MavCmd::MAV_CMD_DO_SET_ACTUATOR,
            result: MavResult::MAV_RESULT_ACCEPTED,
            ..Default::default()
        }),
    ];
    let clock = 500_000_000_000u64;
    let mut sink = 0usize;
    let mut tick = |i: u64| {
        let now = i * period;
        cmd.thrust_n = [(i % 20) as f64, 1.0, 2.0, 3.0];
        let _ = bridge.on_thrust_command(&cmd, now);
        for m in bridge.poll(now).iter() {
            sink += ours.encode(m, clock + i).len();
        }
        for m in &telemetry {
            let frame = autopilot.encode(m, clock + i);
            decoder.push_datagram(frame);
            while let Some((h, msg)) = decoder.next_message(clock + i) {
                bridge.on_mavlink(&h, &msg, now);
            }
        }
        if let Some(b) = bridge.body_state(now) {
            sink += b.header.seq as usize;
        }
    };
    for i in 0..100 {
        tick(i);
    }
    let (_, during) = allocations_in(|| {
        for i in 100..2100 {
            tick(i);
        }
    });
    assert!(sink > 0);
    assert_eq!(during, 0, "{during} allocations in 2000 ticks");
}
