//! Bytes <-> MAVLink 2 frames, sans-I/O: bytes and clocks in, messages and counters out.
//!
//! Frame layout (MAVLink 2, <https://mavlink.io/en/guide/serialization.html>):
//! `0xFD len incompat compat seq sys comp msgid[3] payload[len] crc[2] (signature[13])`, the CRC
//! (X.25 over everything after the marker, plus the message's CRC_EXTRA byte) is mavlink's
//! `calculate_crc`. The [`Decoder`] keeps a fixed buffer, finds frames in any byte stream (UDP
//! datagrams or a serial port) and drops, counting each:
//! - bytes that do not start a frame (`garbage_bytes`) and candidates whose CRC fails (`bad_crc`);
//! - frames cut short at the end of a datagram (`truncated`, see [`Decoder::push_datagram`]);
//! - MAVLink 1 frames with a valid CRC (`mavlink1`): we speak MAVLink 2 only (signing needs it);
//! - frames with incompatibility flags other than "signed" (`garbage_bytes`: the spec says a
//!   receiver must drop what it does not understand; mavlink 0.21 also accepts a non-standard
//!   32-bit system id flag, which we do not);
//! - with signing on: unsigned frames (`unsigned`) and wrong signatures or replays (`bad_signature`);
//! - frames from a system other than the autopilot's (`wrong_system`);
//! - message ids outside the common dialect (`unknown_message`: ArduPilot streams its own) and
//!   payloads that do not parse, e.g. an enum value this dialect does not know (`bad_payload`).
//!
//! The [`Encoder`] writes MAVLink 2 frames with our system/component ids and its own sequence
//! numbers, signed when a key is configured. Neither allocates.

use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message, calculate_crc};

use crate::signing::{Rejection, SIGNATURE_LEN, Signer, SigningKey, Verifier};

/// MAVLink 2 start marker.
pub const STX_V2: u8 = 0xFD;
/// MAVLink 1 start marker.
pub const STX_V1: u8 = 0xFE;
/// The "frame is signed" incompatibility flag, the only one MAVLink 2 defines.
pub const IFLAG_SIGNED: u8 = 0x01;
/// MAVLink 2 header length including the marker.
const V2_HEADER: usize = 10;
/// MAVLink 1 header length including the marker.
const V1_HEADER: usize = 6;
/// Longest MAVLink 2 frame: header, 255 payload bytes, CRC, signature.
pub const MAX_FRAME: usize = V2_HEADER + 255 + 2 + SIGNATURE_LEN;
/// Bytes the link may push at once: one receive buffer.
pub const MAX_PUSH: usize = 4096;
/// Decoder buffer: one push plus a pending partial frame.
const BUF_LEN: usize = MAX_PUSH + 2 * MAX_FRAME;

/// What the decoder dropped, and what it passed on, since start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecodeCounters {
    /// Frames passed on (valid, right system, signature ok when signing is on).
    pub frames: u64,
    /// Bytes skipped while looking for a frame start.
    pub garbage_bytes: u64,
    /// Frame candidates whose CRC did not match.
    pub bad_crc: u64,
    /// Frames cut short at the end of a datagram.
    pub truncated: u64,
    /// MAVLink 1 frames (valid CRC), dropped.
    pub mavlink1: u64,
    /// Frames from a system id other than the autopilot's.
    pub wrong_system: u64,
    /// Unsigned frames while signing is on.
    pub unsigned: u64,
    /// Signed frames with a wrong signature or a replayed/stale timestamp.
    pub bad_signature: u64,
    /// Frames with a message id outside the dialect.
    pub unknown_message: u64,
    /// Frames whose payload did not parse (e.g. an unknown enum value).
    pub bad_payload: u64,
    /// Bytes refused because the buffer was full (the link pushed too much at once).
    pub overflow_bytes: u64,
}

/// Decoder settings.
#[derive(Debug, Clone)]
pub struct DecoderConfig {
    /// Only frames from this system id are passed on (the autopilot's, `mavlink.target_system`).
    pub expected_system: u8,
    /// With a key, only frames signed with it are passed on.
    pub signing: Option<SigningKey>,
}

/// Finds, checks and parses MAVLink 2 frames in a byte stream.
pub struct Decoder {
    buf: Box<[u8; BUF_LEN]>,
    start: usize,
    end: usize,
    expected_system: u8,
    verifier: Option<Verifier>,
    counters: DecodeCounters,
    /// The buffer ends where a datagram ended: nothing incomplete in it will be completed.
    datagram_end: bool,
}

impl core::fmt::Debug for Decoder {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Decoder")
            .field("buffered", &(self.end - self.start))
            .field("expected_system", &self.expected_system)
            .field("signing", &self.verifier.is_some())
            .field("counters", &self.counters)
            .finish()
    }
}

enum Step {
    NeedMore,
    Skip(usize),
    Frame(usize),
}

impl Decoder {
    /// An empty decoder (allocates its buffer once, here).
    pub fn new(config: DecoderConfig) -> Self {
        Self {
            buf: Box::new([0u8; BUF_LEN]),
            start: 0,
            end: 0,
            expected_system: config.expected_system,
            verifier: config.signing.map(Verifier::new),
            counters: DecodeCounters::default(),
            datagram_end: false,
        }
    }

    /// The counters.
    pub fn counters(&self) -> &DecodeCounters {
        &self.counters
    }

    /// Whether frames must be signed.
    pub fn signing(&self) -> bool {
        self.verifier.is_some()
    }

    /// Appends received bytes; returns how many were taken. Up to [`MAX_PUSH`] bytes always fit
    /// once [`Decoder::next_message`] has returned `None`; bytes that do not fit are counted.
    pub fn push(&mut self, bytes: &[u8]) -> usize {
        if self.start > 0 {
            self.buf.copy_within(self.start..self.end, 0);
            self.end -= self.start;
            self.start = 0;
        }
        let n = bytes.len().min(BUF_LEN - self.end);
        self.buf[self.end..self.end + n].copy_from_slice(&bytes[..n]);
        self.end += n;
        self.counters.overflow_bytes += (bytes.len() - n) as u64;
        n
    }

    /// Appends one UDP datagram. Over UDP a frame never spans two datagrams, so whatever is left
    /// incomplete at its end is not a frame: it is counted (`truncated`) and scanned past, and any
    /// frame behind it is still found.
    pub fn push_datagram(&mut self, bytes: &[u8]) -> usize {
        let n = self.push(bytes);
        self.datagram_end = true;
        n
    }

    /// The next valid message in the buffer, or `None` when more bytes are needed.
    /// `signing_clock` is the signing timestamp now ([`crate::signing::signing_timestamp_now`]).
    pub fn next_message(&mut self, signing_clock: u64) -> Option<(MavHeader, MavMessage)> {
        loop {
            match self.step() {
                Step::NeedMore if self.datagram_end && self.start < self.end => {
                    // Incomplete at the end of a datagram: the rest will never come.
                    self.counters.truncated += 1;
                    self.start += 1;
                }
                Step::NeedMore => {
                    self.datagram_end = false;
                    return None;
                }
                Step::Skip(n) => self.start += n,
                Step::Frame(len) => {
                    let at = self.start;
                    self.start += len;
                    if let Some(m) = self.accept(at, len, signing_clock) {
                        return Some(m);
                    }
                }
            }
        }
    }

    /// Looks at the bytes at `start`: a complete frame with a valid CRC, bytes to skip, or too few.
    fn step(&mut self) -> Step {
        let c = &self.buf[self.start..self.end];
        let Some(i) = c.iter().position(|&b| b == STX_V2 || b == STX_V1) else {
            self.counters.garbage_bytes += c.len() as u64;
            self.start = 0;
            self.end = 0;
            return Step::NeedMore;
        };
        if i > 0 {
            self.counters.garbage_bytes += i as u64;
            return Step::Skip(i);
        }
        if c[0] == STX_V1 {
            if c.len() < V1_HEADER {
                return Step::NeedMore;
            }
            let len = V1_HEADER + usize::from(c[1]) + 2;
            if c.len() < len {
                return Step::NeedMore;
            }
            if crc_ok(&c[..len], V1_HEADER, u32::from(c[5])) {
                self.counters.mavlink1 += 1;
                return Step::Skip(len);
            }
            self.counters.garbage_bytes += 1;
            return Step::Skip(1);
        }
        if c.len() < V2_HEADER {
            return Step::NeedMore;
        }
        let flags = c[2];
        if flags & !IFLAG_SIGNED != 0 {
            self.counters.garbage_bytes += 1;
            return Step::Skip(1);
        }
        let signed = flags & IFLAG_SIGNED != 0;
        let len = V2_HEADER + usize::from(c[1]) + 2 + if signed { SIGNATURE_LEN } else { 0 };
        if c.len() < len {
            return Step::NeedMore;
        }
        let id = u32::from_le_bytes([c[7], c[8], c[9], 0]);
        if !known_message(id) {
            // No CRC_EXTRA, so the CRC cannot be checked. A frame of another dialect is followed by
            // the next frame or the end of the data; a stray marker in noise almost never is.
            let next = c.get(len);
            if next.is_none() || next == Some(&STX_V2) || next == Some(&STX_V1) {
                self.counters.unknown_message += 1;
                return Step::Skip(len);
            }
            self.counters.garbage_bytes += 1;
            return Step::Skip(1);
        }
        let unsigned_len = len - if signed { SIGNATURE_LEN } else { 0 };
        if !crc_ok(&c[..unsigned_len], V2_HEADER, id) {
            self.counters.bad_crc += 1;
            return Step::Skip(1);
        }
        Step::Frame(len)
    }

    /// Signature, system id and payload checks of a frame with a valid CRC at `buf[at..at + len]`.
    fn accept(
        &mut self,
        at: usize,
        len: usize,
        signing_clock: u64,
    ) -> Option<(MavHeader, MavMessage)> {
        let frame = &self.buf[at..at + len];
        let (signed, system, component) = (frame[2] & IFLAG_SIGNED != 0, frame[5], frame[6]);
        if let Some(v) = self.verifier.as_mut() {
            if !signed {
                self.counters.unsigned += 1;
                return None;
            }
            match v.verify(frame, system, component, signing_clock) {
                Ok(()) => {}
                Err(Rejection::BadSignature | Rejection::StaleTimestamp) => {
                    self.counters.bad_signature += 1;
                    // The CRC does not cover the signature: in a stream with lost bytes the 13
                    // "signature" bytes may be the start of the next frame. If they hold a marker,
                    // scan them again instead of swallowing that frame (found by the fuzz test).
                    let tail = &frame[len - SIGNATURE_LEN..];
                    if tail.iter().any(|&b| b == STX_V2 || b == STX_V1) {
                        self.start = at + len - SIGNATURE_LEN;
                    }
                    return None;
                }
            }
        }
        if system != self.expected_system {
            self.counters.wrong_system += 1;
            return None;
        }
        let id = u32::from_le_bytes([frame[7], frame[8], frame[9], 0]);
        let payload = &frame[V2_HEADER..V2_HEADER + usize::from(frame[1])];
        match MavMessage::parse(MavlinkVersion::V2, id, payload) {
            Ok(msg) => {
                self.counters.frames += 1;
                let header = MavHeader {
                    system_id: u32::from(system),
                    component_id: component,
                    sequence: frame[4],
                };
                Some((header, msg))
            }
            Err(_) => {
                self.counters.bad_payload += 1;
                None
            }
        }
    }
}

/// Whether `id` is a message of the common dialect. `extra_crc` answers 0 for unknown ids, and one
/// known message (COMPONENT_INFORMATION, 395) really has CRC_EXTRA 0.
fn known_message(id: u32) -> bool {
    const COMPONENT_INFORMATION: u32 = 395;
    id <= 0xFF_FFFF && (MavMessage::extra_crc(id) != 0 || id == COMPONENT_INFORMATION)
}

/// CRC of a frame without signature: X.25 over bytes 1..len-2 plus CRC_EXTRA, stored little endian.
fn crc_ok(frame: &[u8], header: usize, id: u32) -> bool {
    let n = frame.len();
    if n < header + 2 {
        return false;
    }
    let stored = u16::from_le_bytes([frame[n - 2], frame[n - 1]]);
    calculate_crc(&frame[1..n - 2], MavMessage::extra_crc(id)) == stored
}

/// Writes MAVLink 2 frames from our system and component.
pub struct Encoder {
    system: u8,
    component: u8,
    sequence: u8,
    signer: Option<Signer>,
    raw: MAVLinkV2MessageRaw,
    len: usize,
}

impl core::fmt::Debug for Encoder {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Encoder")
            .field("system", &self.system)
            .field("component", &self.component)
            .field("sequence", &self.sequence)
            .field("signing", &self.signer.is_some())
            .finish()
    }
}

impl Encoder {
    /// An encoder for `system`/`component`, signing with `signing` = (key, link id) when given.
    pub fn new(system: u8, component: u8, signing: Option<(SigningKey, u8)>) -> Self {
        Self {
            system,
            component,
            sequence: 0,
            signer: signing.map(|(k, link)| Signer::new(k, link)),
            raw: MAVLinkV2MessageRaw::new(),
            len: 0,
        }
    }

    /// Serialises `msg` into the encoder's buffer and returns the frame bytes.
    /// `signing_clock` as for [`Decoder::next_message`].
    pub fn encode(&mut self, msg: &MavMessage, signing_clock: u64) -> &[u8] {
        let header = MavHeader {
            system_id: u32::from(self.system),
            component_id: self.component,
            sequence: self.sequence,
        };
        self.sequence = self.sequence.wrapping_add(1);
        // A fresh buffer: mavlink's serialize_message keeps whatever incompatibility flags a
        // reused buffer had (a stale "signed" flag would corrupt every later frame).
        self.raw = MAVLinkV2MessageRaw::new();
        match self.signer.as_mut() {
            Some(signer) => {
                self.raw.serialize_message_for_signing(header, msg);
                let n = self.raw.raw_bytes().len();
                signer.sign(&mut self.raw.as_mut_slice()[..n], signing_clock);
            }
            None => self.raw.serialize_message(header, msg),
        }
        self.len = self.raw.raw_bytes().len();
        &self.raw.as_slice()[..self.len]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::*;

    const CLOCK: u64 = 300_000_000_000;

    fn attitude(q1: f32) -> MavMessage {
        MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            time_boot_ms: 1234,
            q1,
            q2: 0.0,
            q3: 0.0,
            q4: 0.0,
            rollspeed: 0.1,
            pitchspeed: -0.2,
            yawspeed: 0.3,
            repr_offset_q: [0.0; 4],
        })
    }

    fn decoder(signing: Option<SigningKey>) -> Decoder {
        Decoder::new(DecoderConfig {
            expected_system: 1,
            signing,
        })
    }

    fn drain(d: &mut Decoder) -> Vec<(MavHeader, MavMessage)> {
        let mut v = Vec::new();
        while let Some(m) = d.next_message(CLOCK) {
            v.push(m);
        }
        v
    }

    #[test]
    fn encoded_frames_decode_back() {
        let mut e = Encoder::new(1, 1, None);
        let mut d = decoder(None);
        let f1 = e.encode(&attitude(1.0), CLOCK).to_vec();
        let f2 = e.encode(&attitude(0.5), CLOCK).to_vec();
        d.push(&f1);
        d.push(&f2);
        let got = drain(&mut d);
        assert_eq!(got.len(), 2);
        assert_eq!(
            got[0].0,
            MavHeader {
                system_id: 1,
                component_id: 1,
                sequence: 0
            }
        );
        assert_eq!(got[1].0.sequence, 1);
        assert_eq!(got[1].1, attitude(0.5));
        assert_eq!(d.counters().frames, 2);
    }

    #[test]
    fn frames_split_anywhere_in_a_stream_decode() {
        let mut e = Encoder::new(1, 1, None);
        let bytes: Vec<u8> = (0..5)
            .flat_map(|i| e.encode(&attitude(i as f32), CLOCK).to_vec())
            .collect();
        for cut in 1..bytes.len() {
            let mut d = decoder(None);
            d.push(&bytes[..cut]);
            let mut n = drain(&mut d).len();
            d.push(&bytes[cut..]);
            n += drain(&mut d).len();
            assert_eq!(n, 5, "cut at {cut}");
        }
    }

    #[test]
    fn garbage_and_bad_crc_are_counted_and_skipped() {
        let mut e = Encoder::new(1, 1, None);
        let good = e.encode(&attitude(1.0), CLOCK).to_vec();
        let mut bad = good.clone();
        bad[15] ^= 0x40;
        let mut d = decoder(None);
        d.push(&[0x00, 0x11, 0x22]);
        d.push(&bad);
        d.push(&good);
        let got = drain(&mut d);
        assert_eq!(got.len(), 1);
        assert_eq!(d.counters().bad_crc, 1);
        assert!(d.counters().garbage_bytes >= 3);
    }

    #[test]
    fn truncated_frame_at_datagram_end_is_counted() {
        let mut e = Encoder::new(1, 1, None);
        let good = e.encode(&attitude(1.0), CLOCK).to_vec();
        let mut d = decoder(None);
        d.push_datagram(&good[..good.len() - 3]);
        assert!(drain(&mut d).is_empty());
        assert_eq!(d.counters().truncated, 1);
        d.push_datagram(&good);
        assert_eq!(drain(&mut d).len(), 1);
        // A stray marker whose length runs past the datagram does not hide the frame behind it.
        let mut dgram = vec![STX_V2, 200, 0];
        dgram.extend_from_slice(&good);
        d.push_datagram(&dgram);
        assert_eq!(drain(&mut d).len(), 1);
    }

    #[test]
    fn wrong_system_is_dropped_and_counted() {
        let mut e = Encoder::new(42, 1, None);
        let mut d = decoder(None);
        d.push(e.encode(&attitude(1.0), CLOCK));
        assert!(drain(&mut d).is_empty());
        assert_eq!(d.counters().wrong_system, 1);
    }

    #[test]
    fn mavlink1_frame_is_dropped_and_counted() {
        // HEARTBEAT as MAVLink 1, serialised by mavlink's own v1 writer.
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        });
        let mut v1 = Vec::new();
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 0,
        };
        mavlink::write_v1_msg(&mut v1, h, &hb).unwrap();
        let mut d = decoder(None);
        d.push(&v1);
        assert!(drain(&mut d).is_empty());
        assert_eq!(d.counters().mavlink1, 1);
        assert_eq!(d.counters().garbage_bytes, 0);
    }

    #[test]
    fn signed_frames_pass_and_unsigned_or_forged_ones_do_not() {
        let key = SigningKey::from_bytes([9; 32]);
        let mut signed = Encoder::new(1, 1, Some((key.clone(), 0)));
        let mut forged = Encoder::new(1, 1, Some((SigningKey::from_bytes([8; 32]), 0)));
        let mut plain = Encoder::new(1, 1, None);
        let mut d = decoder(Some(key));
        d.push(signed.encode(&attitude(1.0), CLOCK));
        assert_eq!(drain(&mut d).len(), 1);
        d.push(plain.encode(&attitude(1.0), CLOCK));
        d.push(forged.encode(&attitude(1.0), CLOCK + 10));
        assert!(drain(&mut d).is_empty());
        assert_eq!(d.counters().unsigned, 1);
        assert_eq!(d.counters().bad_signature, 1);
    }

    #[test]
    fn replayed_signed_frame_is_refused() {
        let key = SigningKey::from_bytes([9; 32]);
        let mut e = Encoder::new(1, 1, Some((key.clone(), 0)));
        let frame = e.encode(&attitude(1.0), CLOCK).to_vec();
        let mut d = decoder(Some(key));
        d.push(&frame);
        d.push(&frame);
        assert_eq!(drain(&mut d).len(), 1);
        assert_eq!(d.counters().bad_signature, 1);
    }

    #[test]
    fn signed_frame_cut_in_its_signature_does_not_swallow_the_next_frame() {
        let key = SigningKey::from_bytes([9; 32]);
        let mut e = Encoder::new(1, 1, Some((key.clone(), 0)));
        let first = e.encode(&attitude(0.5), CLOCK).to_vec();
        let second = e.encode(&attitude(1.0), CLOCK).to_vec();
        let mut d = decoder(Some(key));
        // A serial stream that lost the last 6 bytes of the first frame's signature.
        d.push(&first[..first.len() - 6]);
        d.push(&second);
        let got = drain(&mut d);
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].1, attitude(1.0));
        assert_eq!(d.counters().bad_signature, 1);
    }

    #[test]
    fn new_stream_older_than_a_minute_is_refused() {
        let key = SigningKey::from_bytes([9; 32]);
        let mut e = Encoder::new(1, 1, Some((key.clone(), 0)));
        let frame = e
            .encode(
                &attitude(1.0),
                CLOCK - crate::signing::NEW_STREAM_MAX_AGE - 1,
            )
            .to_vec();
        let mut d = decoder(Some(key));
        d.push(&frame);
        assert!(d.next_message(CLOCK).is_none());
        assert_eq!(d.counters().bad_signature, 1);
    }

    #[test]
    fn unknown_dialect_message_is_skipped_whole() {
        // A frame with message id 150 (ardupilotmega SENSOR_OFFSETS, not in common) then a good one.
        let mut e = Encoder::new(1, 1, None);
        let good = e.encode(&attitude(1.0), CLOCK).to_vec();
        let mut other = good.clone();
        other[7] = 150;
        let mut d = decoder(None);
        d.push(&other);
        d.push(&good);
        assert_eq!(drain(&mut d).len(), 1);
        assert_eq!(d.counters().unknown_message, 1);
        assert_eq!(d.counters().bad_crc, 0);
    }

    #[test]
    fn unsupported_incompatibility_flag_is_dropped() {
        let mut e = Encoder::new(1, 1, None);
        let mut f = e.encode(&attitude(1.0), CLOCK).to_vec();
        f[2] = 0x02; // mavlink 0.21's non-standard 32-bit system id flag
        let mut d = decoder(None);
        d.push(&f);
        assert!(drain(&mut d).is_empty());
        assert_eq!(d.counters().frames, 0);
    }
}
