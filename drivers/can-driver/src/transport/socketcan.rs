//! Linux SocketCAN (`can0`...) through the `socketcan` crate (docs/drivers.md: open fails with ENODEV
//! (19) when the interface does not exist and EAFNOSUPPORT (97) when the kernel has no CAN; the
//! errno is tested, not the `io::ErrorKind`).
//!
//! The socket's own frames are not looped back to it (CAN_RAW_RECV_OWN_MSGS is off by default),
//! which matches a real bus where a node does not receive what it sends.

use std::io;
use std::os::fd::AsRawFd;
use std::sync::Arc;
use std::time::{Duration, Instant};

use socketcan::{EmbeddedFrame, Id, Socket, StandardId};

use super::{CanTransport, TransportError, wait_readable};
use crate::frame::{CanFrame, CobId};

/// errno ENODEV: no such device.
const ENODEV: i32 = 19;
/// errno EAFNOSUPPORT: address family (AF_CAN) not supported by the kernel.
const EAFNOSUPPORT: i32 = 97;
/// errno EPROTONOSUPPORT: CAN_RAW not available.
const EPROTONOSUPPORT: i32 = 93;

/// A SocketCAN raw socket bound to one interface.
#[derive(Debug)]
pub struct SocketCanTransport {
    socket: socketcan::CanSocket,
    interface: Arc<str>,
    dropped: u64,
}

impl SocketCanTransport {
    /// Opens `interface`. Without CAN support or without the interface this is a
    /// [`TransportError::NoCan`] naming it; never a panic.
    pub fn open(interface: &str) -> Result<Self, TransportError> {
        let name: Arc<str> = Arc::from(interface);
        let socket = socketcan::CanSocket::open(interface).map_err(|e| open_error(&name, e))?;
        socket
            .set_nonblocking(true)
            .map_err(|e| open_error(&name, e))?;
        Ok(Self {
            socket,
            interface: name,
            dropped: 0,
        })
    }

    fn io(&self, op: &'static str, source: io::Error) -> TransportError {
        TransportError::Io {
            interface: Arc::clone(&self.interface),
            op,
            source,
        }
    }

    fn read(&mut self, timeout: Duration) -> Result<Option<CanFrame>, TransportError> {
        let deadline = Instant::now() + timeout;
        loop {
            match self.socket.read_frame() {
                Ok(socketcan::CanFrame::Data(f)) => {
                    match (f.id(), CanFrame::new_from(f.id(), f.data())) {
                        (Id::Standard(_), Some(frame)) => return Ok(Some(frame)),
                        _ => self.dropped += 1,
                    }
                }
                Ok(_) => self.dropped += 1,
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                    // Non-blocking socket, high-resolution wait (see `wait_readable`).
                    match wait_readable(self.socket.as_raw_fd(), deadline) {
                        Ok(true) => {}
                        Ok(false) => return Ok(None),
                        Err(e) => return Err(self.io("wait for a frame", e)),
                    }
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(self.io("receive", e)),
            }
        }
    }
}

impl CanFrame {
    fn new_from(id: Id, data: &[u8]) -> Option<Self> {
        match id {
            Id::Standard(s) => CanFrame::new(CobId::new(s.as_raw())?, data),
            Id::Extended(_) => None,
        }
    }
}

fn open_error(interface: &Arc<str>, e: io::Error) -> TransportError {
    let reason = match e.raw_os_error() {
        Some(ENODEV) => Some("no such CAN interface"),
        Some(EAFNOSUPPORT) => Some("this kernel has no CAN support (AF_CAN)"),
        Some(EPROTONOSUPPORT) => Some("this kernel has no CAN_RAW protocol"),
        _ => None,
    };
    match (reason, e.raw_os_error()) {
        (Some(reason), Some(code)) => TransportError::NoCan {
            interface: Arc::clone(interface),
            code,
            reason,
        },
        _ => TransportError::Io {
            interface: Arc::clone(interface),
            op: "open SocketCAN",
            source: e,
        },
    }
}

impl CanTransport for SocketCanTransport {
    fn send(&mut self, frame: &CanFrame) -> Result<(), TransportError> {
        let id = StandardId::new(frame.id().raw()).ok_or_else(|| {
            self.io(
                "send",
                io::Error::new(io::ErrorKind::InvalidInput, "identifier over 11 bits"),
            )
        })?;
        let f = socketcan::CanFrame::new(id, frame.data()).ok_or_else(|| {
            self.io(
                "send",
                io::Error::new(io::ErrorKind::InvalidInput, "more than 8 bytes"),
            )
        })?;
        self.socket.write_frame(&f).map_err(|e| self.io("send", e))
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, TransportError> {
        self.read(timeout)
    }

    fn name(&self) -> &str {
        &self.interface
    }

    fn dropped(&self) -> u64 {
        self.dropped
    }
}
