//! Fuzz-style robustness: random and mutated frames into the decoder and the bridge.
//!
//! A fixed number of cases from a fixed seed (reproducible; a failing case prints its number).
//! Nothing may panic, and after every case the decoder must still decode a good frame: bad input
//! is counted and forgotten, it never poisons the state.

use husky_config::Config;
use husky_mavlink_bridge::codec::{DecoderConfig, MAX_FRAME};
use husky_mavlink_bridge::{Bridge, BridgeConfig, Decoder, Encoder, MavMessage, SigningKey};
use ipc_types::{Header, Message, ThrustCommand};
use mavlink::Message as _;
use mavlink::dialects::common::*;

const CASES: u64 = 20_000;
const SEED: u64 = 0x5EED_4D41_564C_494E;
const CLOCK: u64 = 400_000_000_000;

/// xorshift64*: small, deterministic, good enough to pick mutations.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }
    fn byte(&mut self) -> u8 {
        self.next() as u8
    }
}

fn sample_messages() -> Vec<MavMessage> {
    let mut v = vec![
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            base_mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
            ..Default::default()
        }),
        MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            q1: 1.0,
            rollspeed: 0.2,
            ..Default::default()
        }),
        MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
            zacc: -9.81,
            fields_updated: HighresImuUpdatedFlags::all(),
            ..Default::default()
        }),
        MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            result: MavResult::MAV_RESULT_DENIED,
            ..Default::default()
        }),
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command: MavCmd::MAV_CMD_DO_SET_ACTUATOR,
            param1: f32::NAN,
            ..Default::default()
        }),
    ];
    // Plus the default of every message id the dialect knows in a few ranges.
    for id in (0..400).chain(12_900..12_930) {
        if let Some(m) = MavMessage::default_message_from_id(id) {
            v.push(m);
        }
    }
    v
}

fn mutate(rng: &mut Rng, frame: &mut Vec<u8>) {
    for _ in 0..=rng.below(4) {
        if frame.len() < 3 {
            return;
        }
        let i = rng.below(frame.len() as u64) as usize;
        match rng.below(7) {
            0 => frame[i] ^= 1 << rng.below(8),
            1 => frame[i] = rng.byte(),
            2 => frame.truncate(i),
            3 => frame.insert(i, rng.byte()),
            4 => frame[1] = rng.byte(), // length field
            5 => frame[2] = if rng.below(2) == 0 { 1 } else { rng.byte() }, // incompat flags
            _ => {
                frame.remove(i);
            }
        }
    }
}

/// Random payload bytes under a *valid* CRC (unsigned frames): the parser itself gets fuzzed.
fn reseal(rng: &mut Rng, frame: &mut [u8]) {
    let len = usize::from(frame[1]);
    if frame[2] != 0 || len == 0 {
        return;
    }
    for _ in 0..=rng.below(4) {
        let i = 10 + rng.below(len as u64) as usize;
        frame[i] = rng.byte();
    }
    let id = u32::from_le_bytes([frame[7], frame[8], frame[9], 0]);
    let crc = mavlink::calculate_crc(&frame[1..10 + len], MavMessage::extra_crc(id));
    frame[10 + len..12 + len].copy_from_slice(&crc.to_le_bytes());
}

fn mavlink1(msg: &MavMessage) -> Vec<u8> {
    let mut v = Vec::new();
    let h = mavlink::MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };
    // Messages with ids above 255 cannot be MAVLink 1: mavlink returns an error, we send nothing.
    let _ = mavlink::write_v1_msg(&mut v, h, msg);
    v
}

fn random_thrust(rng: &mut Rng) -> ThrustCommand {
    let mut c = ThrustCommand::zeroed();
    c.header = Header::new(
        ipc_types::Source::Software,
        rng.next(),
        rng.next(),
        rng.next(),
    );
    c.header.source = rng.below(5) as u32;
    for t in &mut c.thrust_n {
        *t = match rng.below(4) {
            0 => f64::from_bits(rng.next()),
            1 => -(rng.below(100) as f64),
            _ => rng.below(3000) as f64 / 100.0,
        };
    }
    c.armed = rng.below(3) as u32;
    c
}

#[test]
fn random_and_mutated_frames_never_panic_nor_poison_the_decoder() {
    let key = SigningKey::from_bytes([0xA5; 32]);
    let messages = sample_messages();
    let mut rng = Rng(SEED);
    let mut signed_enc = Encoder::new(1, 1, Some((key.clone(), 3)));
    let mut plain_enc = Encoder::new(1, 1, None);
    let mut stranger = Encoder::new(9, 1, None);
    let mut decoders = [
        Decoder::new(DecoderConfig {
            expected_system: 1,
            signing: None,
        }),
        Decoder::new(DecoderConfig {
            expected_system: 1,
            signing: Some(key),
        }),
    ];
    let m = Config::defaults().mavlink;
    let mut bridge = Bridge::new(BridgeConfig::from_config(&m).unwrap(), 1, 0);
    let good = MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
        q1: 1.0,
        ..Default::default()
    });
    let mut accepted = 0u64;
    for case in 0..CASES {
        let which = rng.below(2) as usize;
        let mut bytes = Vec::new();
        for _ in 0..=rng.below(3) {
            match rng.below(5) {
                0 => bytes.extend((0..rng.below(600)).map(|_| rng.byte())),
                k => {
                    let msg = &messages[rng.below(messages.len() as u64) as usize];
                    let enc = match k {
                        1 => &mut signed_enc,
                        2 => &mut plain_enc,
                        3 => &mut stranger,
                        _ if which == 1 => &mut signed_enc,
                        _ => &mut plain_enc,
                    };
                    let mut frame = enc.encode(msg, CLOCK + case).to_vec();
                    match rng.below(6) {
                        0 => {}
                        1 => reseal(&mut rng, &mut frame),
                        2 => frame = mavlink1(msg),
                        _ => mutate(&mut rng, &mut frame),
                    }
                    bytes.extend(frame);
                }
            }
        }
        let now = case * 1_000_000;
        let d = &mut decoders[which];
        let datagram = rng.below(2) == 0;
        let mut rest = &bytes[..];
        while !rest.is_empty() {
            let n = if datagram {
                rest.len()
            } else {
                (1 + rng.below(64) as usize).min(rest.len())
            };
            if datagram {
                d.push_datagram(&rest[..n]);
            } else {
                d.push(&rest[..n]);
            }
            rest = &rest[n..];
            while let Some((h, msg)) = d.next_message(CLOCK + case) {
                accepted += 1;
                bridge.on_mavlink(&h, &msg, now);
            }
        }
        let _ = bridge.on_thrust_command(&random_thrust(&mut rng), now);
        let _ = bridge.poll(now);
        let _ = bridge.body_state(now);
        // Whatever came before, a good frame decodes. In a byte stream (serial) a damaged frame
        // left pending may swallow what follows, as in any MAVLink parser, but at most one
        // frame's length (MAX_FRAME bytes): good frames after that must decode. A datagram
        // ends such damage at once.
        let enc = if which == 1 {
            &mut signed_enc
        } else {
            &mut plain_enc
        };
        let mut found = false;
        let mut pushed = 0;
        while !found && (pushed == 0 || (!datagram && pushed <= 2 * MAX_FRAME)) {
            let frame = enc.encode(&good, CLOCK + case).to_vec();
            pushed += frame.len();
            if datagram {
                d.push_datagram(&frame);
            } else {
                d.push(&frame);
            }
            while let Some((_, msg)) = d.next_message(CLOCK + case) {
                found |= msg == good;
            }
        }
        d.push_datagram(&[]);
        while d.next_message(CLOCK + case).is_some() {}
        assert!(found, "case {case}: the decoder did not recover");
    }
    let c = [*decoders[0].counters(), *decoders[1].counters()];
    eprintln!(
        "{CASES} cases, {accepted} frames accepted besides the probes; plain {:?}; signed {:?}",
        c[0], c[1]
    );
    // The mutations really exercised the drop paths.
    assert!(
        c[0].bad_crc > 0 && c[0].garbage_bytes > 0 && c[0].truncated > 0 && c[0].wrong_system > 0
    );
    assert!(c[0].mavlink1 > 0 && c[0].bad_payload > 0);
    assert!(c[1].unsigned > 0 && c[1].bad_signature > 0);
    assert!(bridge.counters().thrust_invalid > 0);
}
