//! python-can's `udp_multicast` interface (python-can 4.x, `can/interfaces/udp_multicast`):
//! one UDP datagram per CAN frame, the frame a msgpack map (`utils.pack_message`) with the keys,
//! in this order, `timestamp` (float 64), `arbitration_id`, `is_extended_id`, `is_remote_frame`,
//! `is_error_frame`, `channel` (nil), `dlc`, `data` (bin), `is_fd`, `bitrate_switch`,
//! `error_state_indicator`. Group 239.74.163.2, port 43113, TTL 1, SO_REUSEADDR (docs/drivers.md).
//!
//! The encoding is byte-for-byte what msgpack-python's `packb(..., use_bin_type=True)` writes:
//! a fixmap, fixstr keys, integers in their shortest form, `True`/`False`/`None` as 0xC3/0xC2/0xC0,
//! the data as bin 8. Decoding and encoding work on stack buffers: no allocation per frame.
//!
//! Loopback only by default: datagrams leave through, and the group is joined on, the interface
//! with address [`UdpMulticastConfig::interface`] (127.0.0.1). python-can's own socket joins on
//! INADDR_ANY and so uses the default route's interface: a peer on this machine sets
//! IP_MULTICAST_IF and adds a membership on 127.0.0.1 (see the interoperability tests).
//!
//! Own datagrams come back through multicast loopback (which must stay on for peers on the same
//! host to hear us). They are dropped by source address: this transport sends from its own socket
//! bound to an ephemeral port, so every datagram from that address is our own.

use std::io;
use std::net::{Ipv4Addr, SocketAddr, SocketAddrV4, UdpSocket};
use std::os::fd::AsRawFd;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use rmp::Marker;
use socket2::{Domain, Protocol, Socket, Type};

use husky_os::net::{
    RecvBatch, drop_datagrams_from, enable_receive_timestamps, recv_batch, send_batch,
};

use super::{CanTransport, TransportError, wait_readable};
use crate::frame::{CanFrame, CobId};

/// python-can's default IPv4 group (`UdpMulticastBus.DEFAULT_GROUP_IPv4`).
pub const DEFAULT_GROUP: Ipv4Addr = Ipv4Addr::new(239, 74, 163, 2);
/// python-can's default port.
pub const DEFAULT_PORT: u16 = 43113;
/// Largest datagram read; a packed CAN 2.0 frame is under 200 bytes, python-can reads 4096.
const MAX_DATAGRAM: usize = 4096;
/// Largest datagram written (11 keys, 8 data bytes: 198 bytes).
const MAX_PACKED: usize = 256;

/// Where the multicast bus is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UdpMulticastConfig {
    /// IPv4 multicast group.
    pub group: Ipv4Addr,
    /// UDP port.
    pub port: u16,
    /// Address of the local interface to send from and join on.
    pub interface: Ipv4Addr,
    /// IP_MULTICAST_TTL (python-can's hop_limit, 1).
    pub ttl: u32,
}

impl UdpMulticastConfig {
    /// python-can's group on `port`, loopback interface, TTL 1.
    pub fn loopback(group: Ipv4Addr, port: u16) -> Self {
        Self {
            group,
            port,
            interface: Ipv4Addr::LOCALHOST,
            ttl: 1,
        }
    }
}

impl Default for UdpMulticastConfig {
    fn default() -> Self {
        Self::loopback(DEFAULT_GROUP, DEFAULT_PORT)
    }
}

/// Why a datagram is not a frame this transport delivers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum UnpackError {
    /// Not a msgpack map of the expected shape.
    #[error("not a python-can msgpack frame")]
    Malformed,
    /// An extended, remote, error or CAN FD frame, or more than 8 bytes.
    #[error("not a CAN 2.0A data frame")]
    NotClassicData,
}

/// Packs `frame` as python-can's `pack_message` does, with `timestamp` in seconds. Returns the
/// number of bytes written to `buf`.
pub fn pack(frame: &CanFrame, timestamp: f64, buf: &mut [u8; MAX_PACKED]) -> usize {
    let mut w: &mut [u8] = &mut buf[..];
    let total = w.len();
    // Writing at most 198 bytes into 256 cannot fail.
    let _ = write_all(&mut w, frame, timestamp);
    total - w.len()
}

fn write_all(w: &mut &mut [u8], frame: &CanFrame, timestamp: f64) -> Result<(), ()> {
    use rmp::encode::*;
    fn key(w: &mut &mut [u8], k: &str) -> Result<(), ()> {
        write_str(w, k).map_err(|_| ())
    }
    write_map_len(w, 11).map_err(|_| ())?;
    key(w, "timestamp")?;
    write_f64(w, timestamp).map_err(|_| ())?;
    key(w, "arbitration_id")?;
    write_uint(w, u64::from(frame.id().raw())).map_err(|_| ())?;
    for k in ["is_extended_id", "is_remote_frame", "is_error_frame"] {
        key(w, k)?;
        write_bool(w, false).map_err(|_| ())?;
    }
    key(w, "channel")?;
    write_nil(w).map_err(|_| ())?;
    key(w, "dlc")?;
    write_uint(w, frame.dlc() as u64).map_err(|_| ())?;
    key(w, "data")?;
    write_bin(w, frame.data()).map_err(|_| ())?;
    for k in ["is_fd", "bitrate_switch", "error_state_indicator"] {
        key(w, k)?;
        write_bool(w, false).map_err(|_| ())?;
    }
    Ok(())
}

/// A msgpack value of the kinds python-can writes.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Value<'a> {
    Nil,
    Bool(bool),
    Int(i128),
    Float(f64),
    Str(&'a [u8]),
    Bin(&'a [u8]),
}

struct Reader<'a>(&'a [u8]);

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], UnpackError> {
        if self.0.len() < n {
            return Err(UnpackError::Malformed);
        }
        let (a, b) = self.0.split_at(n);
        self.0 = b;
        Ok(a)
    }
    fn be<const N: usize>(&mut self) -> Result<[u8; N], UnpackError> {
        let s = self.take(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }
    fn len_of(&mut self, width: usize) -> Result<usize, UnpackError> {
        Ok(match width {
            1 => usize::from(self.be::<1>()?[0]),
            2 => usize::from(u16::from_be_bytes(self.be()?)),
            _ => u32::from_be_bytes(self.be()?) as usize,
        })
    }
    fn marker(&mut self) -> Result<Marker, UnpackError> {
        Ok(Marker::from_u8(self.be::<1>()?[0]))
    }
    fn value(&mut self) -> Result<Value<'a>, UnpackError> {
        Ok(match self.marker()? {
            Marker::Null => Value::Nil,
            Marker::True => Value::Bool(true),
            Marker::False => Value::Bool(false),
            Marker::FixPos(v) => Value::Int(i128::from(v)),
            Marker::FixNeg(v) => Value::Int(i128::from(v)),
            Marker::U8 => Value::Int(i128::from(self.be::<1>()?[0])),
            Marker::U16 => Value::Int(i128::from(u16::from_be_bytes(self.be()?))),
            Marker::U32 => Value::Int(i128::from(u32::from_be_bytes(self.be()?))),
            Marker::U64 => Value::Int(i128::from(u64::from_be_bytes(self.be()?))),
            Marker::I8 => Value::Int(i128::from(i8::from_be_bytes(self.be()?))),
            Marker::I16 => Value::Int(i128::from(i16::from_be_bytes(self.be()?))),
            Marker::I32 => Value::Int(i128::from(i32::from_be_bytes(self.be()?))),
            Marker::I64 => Value::Int(i128::from(i64::from_be_bytes(self.be()?))),
            Marker::F32 => Value::Float(f64::from(f32::from_be_bytes(self.be()?))),
            Marker::F64 => Value::Float(f64::from_be_bytes(self.be()?)),
            Marker::FixStr(n) => Value::Str(self.take(usize::from(n))?),
            Marker::Str8 => {
                let n = self.len_of(1)?;
                Value::Str(self.take(n)?)
            }
            Marker::Str16 => {
                let n = self.len_of(2)?;
                Value::Str(self.take(n)?)
            }
            Marker::Str32 => {
                let n = self.len_of(4)?;
                Value::Str(self.take(n)?)
            }
            Marker::Bin8 => {
                let n = self.len_of(1)?;
                Value::Bin(self.take(n)?)
            }
            Marker::Bin16 => {
                let n = self.len_of(2)?;
                Value::Bin(self.take(n)?)
            }
            Marker::Bin32 => {
                let n = self.len_of(4)?;
                Value::Bin(self.take(n)?)
            }
            _ => return Err(UnpackError::Malformed),
        })
    }
}

/// Unpacks a python-can datagram into a CAN 2.0A data frame.
pub fn unpack(datagram: &[u8]) -> Result<CanFrame, UnpackError> {
    let mut r = Reader(datagram);
    let n = match r.marker()? {
        Marker::FixMap(n) => usize::from(n),
        Marker::Map16 => r.len_of(2)?,
        Marker::Map32 => r.len_of(4)?,
        _ => return Err(UnpackError::Malformed),
    };
    let mut id: Option<i128> = None;
    let mut data: Option<&[u8]> = None;
    // python-can's Message defaults: is_extended_id True, everything else False.
    let mut extended = true;
    let mut other = false;
    for _ in 0..n {
        let Value::Str(k) = r.value()? else {
            return Err(UnpackError::Malformed);
        };
        let v = r.value()?;
        match (k, v) {
            (b"arbitration_id", Value::Int(i)) => id = Some(i),
            (b"data", Value::Bin(d)) => data = Some(d),
            (b"is_extended_id", Value::Bool(b)) => extended = b,
            (b"is_remote_frame" | b"is_error_frame" | b"is_fd", Value::Bool(b)) => other |= b,
            (
                b"arbitration_id" | b"data" | b"is_extended_id" | b"is_remote_frame"
                | b"is_error_frame" | b"is_fd",
                _,
            ) => {
                return Err(UnpackError::Malformed);
            }
            _ => {}
        }
    }
    let (Some(id), Some(data)) = (id, data) else {
        return Err(UnpackError::Malformed);
    };
    if extended || other {
        return Err(UnpackError::NotClassicData);
    }
    let id = u16::try_from(id)
        .ok()
        .and_then(CobId::new)
        .ok_or(UnpackError::NotClassicData)?;
    CanFrame::new(id, data).ok_or(UnpackError::NotClassicData)
}

/// A CAN bus carried by UDP multicast in python-can's format.
#[derive(Debug)]
pub struct UdpMulticastTransport {
    rx: UdpSocket,
    tx: UdpSocket,
    own: SocketAddr,
    dest: SocketAddrV4,
    name: Arc<str>,
    dropped: u64,
    own_dropped: u64,
    own_filtered: bool,
    /// The kernel stamps each datagram's arrival (`SO_TIMESTAMPNS`): asked for at the first
    /// [`CanTransport::recv_waiting_stamped`] (None before), false when refused.
    stamped: Option<bool>,
    buf: Box<[u8; MAX_DATAGRAM]>,
    /// [`CanTransport::recv_waiting`]'s datagrams (one `recvmmsg` takes up to 16).
    batch: RecvBatch<BATCH, MAX_PACKED>,
    /// [`CanTransport::send_all`]'s packed frames (one `sendmmsg` sends up to 16).
    packed: Box<[[u8; MAX_PACKED]; BATCH]>,
}

/// Datagrams in one `recvmmsg` / `sendmmsg` call.
const BATCH: usize = 16;

impl UdpMulticastTransport {
    /// Joins `cfg.group` on `cfg.port`; `name` labels errors (the bus's interface name).
    pub fn open(name: &str, cfg: UdpMulticastConfig) -> Result<Self, TransportError> {
        let name: Arc<str> = Arc::from(name);
        let io = |op: &'static str| {
            let name = Arc::clone(&name);
            move |source: io::Error| TransportError::Io {
                interface: name,
                op,
                source,
            }
        };
        let rx = Socket::new(Domain::IPV4, Type::DGRAM, Some(Protocol::UDP))
            .map_err(io("open UDP socket"))?;
        rx.set_reuse_address(true).map_err(io("set SO_REUSEADDR"))?;
        rx.set_reuse_port(true).map_err(io("set SO_REUSEPORT"))?;
        rx.bind(&SocketAddrV4::new(cfg.group, cfg.port).into())
            .map_err(io("bind the multicast port"))?;
        rx.join_multicast_v4(&cfg.group, &cfg.interface)
            .map_err(io("join the multicast group"))?;
        rx.set_multicast_loop_v4(true)
            .map_err(io("set IP_MULTICAST_LOOP"))?;
        rx.set_nonblocking(true).map_err(io("set O_NONBLOCK"))?;
        let rx: UdpSocket = rx.into();

        let tx = Socket::new(Domain::IPV4, Type::DGRAM, Some(Protocol::UDP))
            .map_err(io("open UDP socket"))?;
        tx.set_multicast_if_v4(&cfg.interface)
            .map_err(io("set IP_MULTICAST_IF"))?;
        tx.set_multicast_ttl_v4(cfg.ttl)
            .map_err(io("set IP_MULTICAST_TTL"))?;
        tx.set_multicast_loop_v4(true)
            .map_err(io("set IP_MULTICAST_LOOP"))?;
        tx.bind(&SocketAddrV4::new(cfg.interface, 0).into())
            .map_err(io("bind the sending socket"))?;
        let tx: UdpSocket = tx.into();
        let own = tx.local_addr().map_err(io("read the sending address"))?;
        // Our own datagrams looped back are dropped by the kernel; should the filter not
        // attach, the check on every datagram below still drops them (counted).
        let own_filtered = match own {
            SocketAddr::V4(a) => drop_datagrams_from(rx.as_raw_fd(), &a).is_ok(),
            SocketAddr::V6(_) => false,
        };
        Ok(Self {
            rx,
            tx,
            own,
            own_filtered,
            stamped: None,
            dest: SocketAddrV4::new(cfg.group, cfg.port),
            name,
            dropped: 0,
            own_dropped: 0,
            buf: Box::new([0u8; MAX_DATAGRAM]),
            batch: RecvBatch::new(),
            packed: Box::new([[0u8; MAX_PACKED]; BATCH]),
        })
    }

    /// Our own datagrams seen and dropped here (multicast loopback) because the kernel's
    /// filter did not drop them: 0 while [`Self::own_filtered`].
    pub fn own_dropped(&self) -> u64 {
        self.own_dropped
    }

    /// The kernel drops our own looped-back datagrams before they are queued (a socket filter,
    /// `husky_os::net::drop_datagrams_from`).
    pub fn own_filtered(&self) -> bool {
        self.own_filtered
    }

    fn io(&self, op: &'static str, source: io::Error) -> TransportError {
        TransportError::Io {
            interface: Arc::clone(&self.name),
            op,
            source,
        }
    }

    /// Every datagram waiting into `inbox` (module docs; [`CanTransport::recv_waiting`]), and
    /// with `stamps` each frame's arrival: the kernel's stamp by the clocks' offset when there
    /// is one, else the caller's `now`, never later than `now` (a stamp is not in the future).
    fn receive(
        &mut self,
        inbox: &mut crate::frame::Outbox,
        mut stamps: Option<(&mut [u64; crate::frame::OUTBOX_CAPACITY], u64, Option<i64>)>,
    ) -> Result<usize, TransportError> {
        let fd = self.rx.as_raw_fd();
        let mut n = 0;
        loop {
            let room = crate::frame::OUTBOX_CAPACITY - inbox.frames().len();
            let got = recv_batch(fd, &mut self.batch, room).map_err(|e| self.io("receive", e))?;
            for i in 0..got {
                let (data, from) = self.batch.get(i);
                if from.map(SocketAddr::V4) == Some(self.own) {
                    self.own_dropped += 1;
                    continue;
                }
                match data.map(unpack) {
                    Some(Ok(f)) => {
                        if let Some((arrivals, now, offset)) = stamps.as_mut() {
                            let at = match (self.batch.stamp(i), *offset) {
                                (Some(rt), Some(off)) => {
                                    husky_os::time::realtime_to_monotonic(rt, off).min(*now)
                                }
                                _ => *now,
                            };
                            arrivals[inbox.frames().len()] = at;
                        }
                        inbox.push(f);
                        n += 1;
                    }
                    _ => self.dropped += 1,
                }
            }
            // Fewer than asked: the socket is empty; a full inbox leaves the rest queued.
            if got < room.min(BATCH) || inbox.frames().len() >= crate::frame::OUTBOX_CAPACITY {
                return Ok(n);
            }
        }
    }

    fn read(&mut self, timeout: Duration) -> Result<Option<CanFrame>, TransportError> {
        let deadline = Instant::now() + timeout;
        loop {
            match self.rx.recv_from(&mut self.buf[..]) {
                Ok((n, from)) => {
                    if from == self.own {
                        self.own_dropped += 1;
                        continue;
                    }
                    match unpack(&self.buf[..n]) {
                        Ok(f) => return Ok(Some(f)),
                        Err(_) => self.dropped += 1,
                    }
                }
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                    // The socket is non-blocking; wait on a high-resolution timer.
                    match wait_readable(self.rx.as_raw_fd(), deadline) {
                        Ok(true) => {}
                        Ok(false) => return Ok(None),
                        Err(e) => return Err(self.io("wait for a datagram", e)),
                    }
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(self.io("receive", e)),
            }
        }
    }
}

impl CanTransport for UdpMulticastTransport {
    fn send(&mut self, frame: &CanFrame) -> Result<(), TransportError> {
        let ts = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        let mut buf = [0u8; MAX_PACKED];
        let n = pack(frame, ts, &mut buf);
        self.tx
            .send_to(&buf[..n], self.dest)
            .map_err(|e| self.io("send", e))?;
        Ok(())
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, TransportError> {
        self.read(timeout)
    }

    /// `recvmmsg`: up to 16 datagrams a call, our own looped-back ones dropped; a datagram over
    /// the packed size of a classic frame is not one of ours and is dropped (counted).
    fn recv_waiting(&mut self, inbox: &mut crate::frame::Outbox) -> Result<usize, TransportError> {
        self.receive(inbox, None)
    }

    /// The kernel's receive stamps (`SO_TIMESTAMPNS`, asked for at the first call), brought to
    /// `CLOCK_MONOTONIC` by the clocks' offset read once a call; `now_ns` for a datagram
    /// without one (a socket that refused them: the reader's instant, as on a transport without
    /// stamps).
    fn recv_waiting_stamped(
        &mut self,
        inbox: &mut crate::frame::Outbox,
        arrivals: &mut [u64; crate::frame::OUTBOX_CAPACITY],
        now_ns: u64,
    ) -> Result<usize, TransportError> {
        let fd = self.rx.as_raw_fd();
        let stamped = *self
            .stamped
            .get_or_insert_with(|| enable_receive_timestamps(fd).is_ok());
        let offset = stamped.then(husky_os::time::realtime_offset_ns);
        self.receive(inbox, Some((arrivals, now_ns, offset)))
    }

    /// `sendmmsg`: up to 16 frames a call, each its own datagram, in order.
    fn send_all(&mut self, frames: &[CanFrame]) -> Result<(), TransportError> {
        let ts = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        let fd = self.tx.as_raw_fd();
        for chunk in frames.chunks(BATCH) {
            let mut lens = [0usize; BATCH];
            for (i, f) in chunk.iter().enumerate() {
                lens[i] = pack(f, ts, &mut self.packed[i]);
            }
            let datagrams: [&[u8]; BATCH] = core::array::from_fn(|i| &self.packed[i][..lens[i]]);
            let sent = send_batch(fd, &self.dest, &datagrams[..chunk.len()])
                .map_err(|e| self.io("send", e))?;
            if sent < chunk.len() {
                return Err(self.io("send", io::Error::from(io::ErrorKind::WriteZero)));
            }
        }
        Ok(())
    }

    fn name(&self) -> &str {
        &self.name
    }

    fn dropped(&self) -> u64 {
        self.dropped
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pack_then_unpack_is_identity() {
        let f = CanFrame::new(
            CobId::new(0x601).unwrap(),
            &[0x40, 0x00, 0x10, 0, 0, 0, 0, 0],
        )
        .unwrap();
        let mut b = [0u8; MAX_PACKED];
        let n = pack(&f, 1.5, &mut b);
        assert_eq!(unpack(&b[..n]), Ok(f));
    }

    #[test]
    fn extended_and_fd_frames_are_refused() {
        let f = CanFrame::new(CobId::new(0x80).unwrap(), &[]).unwrap();
        let mut b = [0u8; MAX_PACKED];
        let n = pack(&f, 0.0, &mut b);
        // Flip is_extended_id (the key follows arbitration_id) from False (0xC2) to True.
        let pos = b[..n]
            .windows(14)
            .position(|w| w == b"is_extended_id")
            .unwrap()
            + 14;
        b[pos] = 0xC3;
        assert_eq!(unpack(&b[..n]), Err(UnpackError::NotClassicData));
        assert_eq!(unpack(&[0x91, 0x00]), Err(UnpackError::Malformed));
        assert_eq!(unpack(&b[..n - 3]), Err(UnpackError::Malformed));
    }
}
