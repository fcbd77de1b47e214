//! The I/O edge: a non-blocking MAVLink link over UDP or a serial port, from the configured url.
//!
//! Urls have mavlink's syntax (`mavlink::connect`): `udpin:HOST:PORT` (listen; reply to the
//! address the last valid frame came from), `udpout:HOST:PORT` (send to it; the socket is
//! connected, so only that address is heard) and `serial:DEVICE:BAUD` (8N1, no flow control).
//! Bytes go through our [`Decoder`] and [`Encoder`] (see the crate docs for why not mavlink's
//! connection), so every drop is counted. `udpin` cannot send before the autopilot has spoken:
//! such sends are counted (`tx_no_peer`), not silently lost. A UDP datagram is a unit: a frame
//! cut at its end is dropped (`truncated`), never glued to the next datagram.

use std::io::{self, Read, Write};
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::os::fd::{AsRawFd, RawFd};
use std::path::Path;
use std::time::Duration;

use husky_config::Mavlink;
use mavlink::MavHeader;
use mavlink::dialects::common::MavMessage;
use thiserror::Error;

use crate::codec::{DecodeCounters, Decoder, DecoderConfig, Encoder, MAX_PUSH};
use crate::signing::{SigningError, SigningKey, signing_timestamp_now};

/// Why a link could not be opened or used.
#[derive(Debug, Error)]
pub enum LinkError {
    /// The url is not `udpin:HOST:PORT`, `udpout:HOST:PORT` or `serial:DEVICE:BAUD`.
    #[error("mavlink.url = {url:?}: {reason}")]
    Url {
        /// The url.
        url: String,
        /// What is wrong.
        reason: String,
    },
    /// The signing key file.
    #[error(transparent)]
    Signing(#[from] SigningError),
    /// Opening the socket or port failed.
    #[error("mavlink link {url}: cannot open: {source}")]
    Open {
        /// The url.
        url: String,
        /// The OS error.
        source: io::Error,
    },
    /// The serial port failed while running (unplugged, ...).
    #[error("mavlink link {url}: {source}")]
    Io {
        /// The url.
        url: String,
        /// The OS error.
        source: io::Error,
    },
}

/// A parsed link url.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkAddress {
    /// Listen on this address; reply to the autopilot's address.
    UdpIn(SocketAddr),
    /// Send to this address.
    UdpOut(SocketAddr),
    /// A serial device and baud rate.
    Serial {
        /// Device path, e.g. `/dev/ttyTHS1`.
        path: String,
        /// Baud rate.
        baud: u32,
    },
}

impl LinkAddress {
    /// Parses `udpin:HOST:PORT`, `udpout:HOST:PORT` or `serial:DEVICE:BAUD`.
    ///
    /// ```
    /// use husky_mavlink_bridge::LinkAddress;
    /// let a = LinkAddress::parse("serial:/dev/ttyTHS1:921600").unwrap();
    /// assert_eq!(a, LinkAddress::Serial { path: "/dev/ttyTHS1".into(), baud: 921600 });
    /// assert!(LinkAddress::parse("tcpout:127.0.0.1:5760").is_err());
    /// ```
    pub fn parse(url: &str) -> Result<Self, LinkError> {
        let err = |reason: &str| LinkError::Url {
            url: url.to_string(),
            reason: reason.to_string(),
        };
        let (scheme, rest) = url.split_once(':').ok_or_else(|| err("no scheme"))?;
        let socket = |rest: &str| -> Result<SocketAddr, LinkError> {
            rest.to_socket_addrs()
                .map_err(|e| err(&format!("not HOST:PORT ({e})")))?
                .next()
                .ok_or_else(|| err("HOST:PORT resolves to no address"))
        };
        match scheme {
            "udpin" => Ok(Self::UdpIn(socket(rest)?)),
            "udpout" => Ok(Self::UdpOut(socket(rest)?)),
            "serial" => {
                let (path, baud) = rest
                    .rsplit_once(':')
                    .ok_or_else(|| err("expected serial:DEVICE:BAUD"))?;
                let baud: u32 = baud.parse().map_err(|_| err("baud rate is not a number"))?;
                if path.is_empty() || baud == 0 {
                    return Err(err("expected serial:DEVICE:BAUD"));
                }
                Ok(Self::Serial {
                    path: path.to_string(),
                    baud,
                })
            }
            _ => Err(err(
                "supported: udpin:HOST:PORT, udpout:HOST:PORT, serial:DEVICE:BAUD",
            )),
        }
    }
}

/// Identity and security of a link.
#[derive(Debug, Clone)]
pub struct LinkSettings {
    /// Our system id.
    pub system_id: u8,
    /// Our component id.
    pub component_id: u8,
    /// The autopilot's system id: frames from others are dropped.
    pub target_system: u8,
    /// Signing key and our link id; `None` = signing off.
    pub signing: Option<(SigningKey, u8)>,
}

impl LinkSettings {
    /// From the config section; reads the key file (refused if group/others can read it).
    pub fn from_config(m: &Mavlink) -> Result<Self, LinkError> {
        let signing = if m.signing_key_file.is_empty() {
            None
        } else {
            Some((
                SigningKey::from_file(Path::new(&m.signing_key_file))?,
                m.signing_link_id,
            ))
        };
        Ok(Self {
            system_id: m.system_id,
            component_id: m.component_id,
            target_system: m.target_system,
            signing,
        })
    }
}

enum Transport {
    Udp {
        socket: UdpSocket,
        /// udpin: where replies go (set by the last datagram that held a valid frame).
        peer: Option<SocketAddr>,
        /// udpin: sender of the datagram being decoded.
        from: Option<SocketAddr>,
        listen: bool,
    },
    Serial(serialport::TTYPort),
}

/// A non-blocking MAVLink 2 link. Not thread-safe by design: one loop owns it.
pub struct Link {
    url: String,
    transport: Transport,
    decoder: Decoder,
    encoder: Encoder,
    rx: Box<[u8; MAX_PUSH]>,
    tx_frames: u64,
    tx_errors: u64,
    tx_no_peer: u64,
}

impl core::fmt::Debug for Link {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Link")
            .field("url", &self.url)
            .field("decoder", &self.decoder)
            .field("encoder", &self.encoder)
            .field("tx_frames", &self.tx_frames)
            .field("tx_errors", &self.tx_errors)
            .field("tx_no_peer", &self.tx_no_peer)
            .finish()
    }
}

fn would_block(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut | io::ErrorKind::Interrupted
    )
}

impl Link {
    /// Opens the link of the config section (url, ids, signing key file).
    pub fn open(m: &Mavlink) -> Result<Self, LinkError> {
        let address = LinkAddress::parse(&m.url)?;
        Self::open_with(&address, LinkSettings::from_config(m)?)
    }

    /// Opens `address` with explicit settings.
    pub fn open_with(address: &LinkAddress, settings: LinkSettings) -> Result<Self, LinkError> {
        let url = match address {
            LinkAddress::UdpIn(a) => format!("udpin:{a}"),
            LinkAddress::UdpOut(a) => format!("udpout:{a}"),
            LinkAddress::Serial { path, baud } => format!("serial:{path}:{baud}"),
        };
        let open = |source| LinkError::Open {
            url: url.clone(),
            source,
        };
        let transport = match address {
            LinkAddress::UdpIn(a) => {
                let socket = UdpSocket::bind(a).map_err(open)?;
                socket.set_nonblocking(true).map_err(open)?;
                Transport::Udp {
                    socket,
                    peer: None,
                    from: None,
                    listen: true,
                }
            }
            LinkAddress::UdpOut(a) => {
                let any: SocketAddr = if a.is_ipv4() { "0.0.0.0:0" } else { "[::]:0" }
                    .parse()
                    .map_err(|_| open(io::Error::other("bad wildcard address")))?;
                let socket = UdpSocket::bind(any).map_err(open)?;
                socket.connect(a).map_err(open)?;
                socket.set_nonblocking(true).map_err(open)?;
                Transport::Udp {
                    socket,
                    peer: Some(*a),
                    from: None,
                    listen: false,
                }
            }
            LinkAddress::Serial { path, baud } => {
                let port = serialport::new(path, *baud)
                    .data_bits(serialport::DataBits::Eight)
                    .parity(serialport::Parity::None)
                    .stop_bits(serialport::StopBits::One)
                    .flow_control(serialport::FlowControl::None)
                    .timeout(Duration::ZERO)
                    .open_native()
                    .map_err(|e| open(io::Error::other(e.to_string())))?;
                Transport::Serial(port)
            }
        };
        let key = settings.signing.as_ref().map(|(k, _)| k.clone());
        Ok(Self {
            url,
            transport,
            decoder: Decoder::new(DecoderConfig {
                expected_system: settings.target_system,
                signing: key,
            }),
            encoder: Encoder::new(settings.system_id, settings.component_id, settings.signing),
            rx: Box::new([0u8; MAX_PUSH]),
            tx_frames: 0,
            tx_errors: 0,
            tx_no_peer: 0,
        })
    }

    /// The url it was opened with.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// The local UDP address (tests bind port 0 and ask), `None` for serial.
    pub fn local_addr(&self) -> Option<SocketAddr> {
        match &self.transport {
            Transport::Udp { socket, .. } => socket.local_addr().ok(),
            Transport::Serial(_) => None,
        }
    }

    /// What the decoder dropped and passed on.
    pub fn decode_counters(&self) -> &DecodeCounters {
        self.decoder.counters()
    }

    /// Frames sent.
    pub fn tx_frames(&self) -> u64 {
        self.tx_frames
    }

    /// Send failures, including sends before a `udpin` link knows the autopilot's address.
    pub fn tx_errors(&self) -> u64 {
        self.tx_errors + self.tx_no_peer
    }

    /// Sends before a `udpin` link knew where to (counted in [`Link::tx_errors`] too).
    pub fn tx_no_peer(&self) -> u64 {
        self.tx_no_peer
    }

    /// The next valid message, without blocking; `Ok(None)` when nothing (more) is there.
    /// Only a failing serial port is an error; UDP errors (ICMP unreachable) are counted.
    pub fn recv(&mut self) -> Result<Option<(MavHeader, MavMessage)>, LinkError> {
        loop {
            if let Some(m) = self.decoder.next_message(signing_timestamp_now()) {
                if let Transport::Udp {
                    peer,
                    from,
                    listen: true,
                    ..
                } = &mut self.transport
                {
                    // Reply where the autopilot speaks from, never where noise came from.
                    *peer = from.or(*peer);
                }
                return Ok(Some(m));
            }
            let n = match &mut self.transport {
                Transport::Udp { socket, from, .. } => match socket.recv_from(&mut self.rx[..]) {
                    Ok((n, addr)) => {
                        *from = Some(addr);
                        self.decoder.push_datagram(&self.rx[..n]);
                        continue;
                    }
                    Err(e) if would_block(&e) => return Ok(None),
                    // ECONNREFUSED from an earlier send to a closed port: nothing to read, go on.
                    Err(_) => {
                        self.tx_errors += 1;
                        return Ok(None);
                    }
                },
                Transport::Serial(port) => match port.read(&mut self.rx[..]) {
                    Ok(0) => return Ok(None),
                    Ok(n) => n,
                    Err(e) if would_block(&e) => return Ok(None),
                    Err(source) => {
                        return Err(LinkError::Io {
                            url: self.url.clone(),
                            source,
                        });
                    }
                },
            };
            self.decoder.push(&self.rx[..n]);
        }
    }

    /// Encodes and sends `msg`. UDP failures are counted, a failing serial port is an error.
    pub fn send(&mut self, msg: &MavMessage) -> Result<(), LinkError> {
        let frame = self.encoder.encode(msg, signing_timestamp_now());
        let result = match &mut self.transport {
            Transport::Udp {
                socket,
                peer,
                listen,
                ..
            } => match (*listen, *peer) {
                (true, None) => {
                    self.tx_no_peer += 1;
                    return Ok(());
                }
                (true, Some(p)) => socket.send_to(frame, p).map(|_| ()),
                (false, _) => socket.send(frame).map(|_| ()),
            },
            Transport::Serial(port) => match port.write_all(frame) {
                Err(e) if !would_block(&e) => {
                    return Err(LinkError::Io {
                        url: self.url.clone(),
                        source: e,
                    });
                }
                r => r,
            },
        };
        match result {
            Ok(()) => self.tx_frames += 1,
            Err(_) => self.tx_errors += 1,
        }
        Ok(())
    }

    /// Blocks until bytes can be read or `timeout` passes. Returns whether bytes are ready.
    pub fn wait_readable(&self, timeout: Duration) -> bool {
        let fd: RawFd = match &self.transport {
            Transport::Udp { socket, .. } => socket.as_raw_fd(),
            Transport::Serial(port) => port.as_raw_fd(),
        };
        matches!(
            husky_os::poll::wait_readable(fd, timeout),
            Ok(husky_os::poll::Wake::Readable)
        )
    }
}

/// CLOCK_MONOTONIC now, ns: the clock of every message header in the stack.
pub use husky_os::time::monotonic_ns;

#[cfg(test)]
mod tests {
    use super::*;

    fn plain() -> LinkSettings {
        LinkSettings {
            system_id: 1,
            component_id: 191,
            target_system: 1,
            signing: None,
        }
    }

    #[test]
    fn urls_parse_like_mavlink_connect() {
        assert_eq!(
            LinkAddress::parse("udpin:127.0.0.1:14540").unwrap(),
            LinkAddress::UdpIn("127.0.0.1:14540".parse().unwrap())
        );
        assert_eq!(
            LinkAddress::parse("udpout:127.0.0.1:14550").unwrap(),
            LinkAddress::UdpOut("127.0.0.1:14550".parse().unwrap())
        );
        for bad in [
            "",
            "udpin",
            "udpin:nohost",
            "serial:/dev/ttyS0",
            "serial:/dev/ttyS0:fast",
            "file:/x",
        ] {
            assert!(LinkAddress::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn missing_serial_device_is_an_open_error_naming_the_url() {
        let a = LinkAddress::parse("serial:/dev/husky-no-such-tty:921600").unwrap();
        let e = Link::open_with(&a, plain()).unwrap_err().to_string();
        assert!(e.contains("/dev/husky-no-such-tty"), "{e}");
    }

    #[test]
    fn udpin_counts_sends_before_the_autopilot_spoke() {
        let a = LinkAddress::parse("udpin:127.0.0.1:0").unwrap();
        let mut link = Link::open_with(&a, plain()).unwrap();
        let hb = MavMessage::HEARTBEAT(mavlink::dialects::common::HEARTBEAT_DATA::default());
        link.send(&hb).unwrap();
        assert_eq!(link.tx_no_peer(), 1);
        assert_eq!(link.tx_frames(), 0);
        assert!(link.recv().unwrap().is_none());
    }

    #[test]
    fn monotonic_clock_moves_forward() {
        let a = monotonic_ns();
        std::thread::sleep(Duration::from_millis(2));
        assert!(monotonic_ns() >= a + 1_000_000);
    }
}
