//! Transports: how frames reach a bus. One trait, three implementations:
//! - [`inproc`]: an in-process bus (several endpoints, deterministic), for tests and simulation;
//! - [`socketcan`]: Linux SocketCAN (`can0`...), the robot;
//! - [`udp_multicast`]: python-can's `udp_multicast` interface (one msgpack datagram per frame),
//!   which the Python CAN tools and the `canopen` stack speak (docs/drivers.md).
//!
//! A transport carries CAN 2.0A data frames only (the CANopen traffic of this master); remote,
//! error, extended and CAN FD frames are dropped on receive and counted by the transport.

pub mod inproc;
pub mod socketcan;
pub mod udp_multicast;

use std::io;
use std::os::fd::RawFd;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::frame::CanFrame;

/// Send and receive CAN frames.
pub trait CanTransport: Send {
    /// Sends one frame.
    fn send(&mut self, frame: &CanFrame) -> Result<(), TransportError>;
    /// Receives one frame, waiting at most `timeout`; `Ok(None)` when none came.
    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, TransportError>;
    /// Receives one frame if one is waiting, without blocking.
    fn try_recv(&mut self) -> Result<Option<CanFrame>, TransportError> {
        self.recv_timeout(Duration::ZERO)
    }
    /// Every frame waiting, without blocking, into `inbox` until it is full (its capacity,
    /// [`crate::frame::OUTBOX_CAPACITY`]); the number taken. The default takes them one by one;
    /// a transport may take them in one system call.
    fn recv_waiting(&mut self, inbox: &mut crate::frame::Outbox) -> Result<usize, TransportError> {
        let mut n = 0;
        while inbox.frames().len() < crate::frame::OUTBOX_CAPACITY {
            match self.try_recv()? {
                Some(f) => {
                    inbox.push(f);
                    n += 1;
                }
                None => break,
            }
        }
        Ok(n)
    }
    /// [`Self::recv_waiting`], with the instant each frame arrived on `CLOCK_MONOTONIC` (ns) in
    /// `arrivals`, at the frame's index in `inbox`: the kernel's receive stamp where the
    /// transport has one (`udp_multicast`), never later than `now_ns` (the instant of the
    /// call), else `now_ns` (the default).
    /// For a receiver that takes its frames once a tick and must know when each came (the
    /// simulated drives' SYNC: docs/hil.md, "The race with the simulated robot").
    fn recv_waiting_stamped(
        &mut self,
        inbox: &mut crate::frame::Outbox,
        arrivals: &mut [u64; crate::frame::OUTBOX_CAPACITY],
        now_ns: u64,
    ) -> Result<usize, TransportError> {
        let from = inbox.frames().len();
        let n = self.recv_waiting(inbox)?;
        arrivals[from..from + n].fill(now_ns);
        Ok(n)
    }
    /// Sends `frames` in order; stops at the first error. The default sends them one by one; a
    /// transport may send them in one system call.
    fn send_all(&mut self, frames: &[CanFrame]) -> Result<(), TransportError> {
        frames.iter().try_for_each(|f| self.send(f))
    }
    /// The interface name, for errors and logs.
    fn name(&self) -> &str;
    /// Received frames dropped because they are not CAN 2.0A data frames (or not decodable).
    fn dropped(&self) -> u64;
}

/// A transport that failed; every variant names the interface.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// SocketCAN could not be opened: no such interface, or no CAN support in the kernel.
    #[error(
        "{interface}: cannot open SocketCAN: {reason} (os error {code}); \
         check `ip link show {interface}` (on a machine without CAN use transport = \"udp_multicast\")"
    )]
    NoCan {
        /// The interface.
        interface: Arc<str>,
        /// errno.
        code: i32,
        /// What the errno means here.
        reason: &'static str,
    },
    /// A socket operation failed.
    #[error("{interface}: {op} failed: {source}")]
    Io {
        /// The interface.
        interface: Arc<str>,
        /// The operation (open, send, receive, join group...).
        op: &'static str,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Every other endpoint of an in-process bus is gone.
    #[error("{interface}: in-process bus closed")]
    Closed {
        /// The bus name.
        interface: Arc<str>,
    },
}

impl<T: CanTransport + ?Sized> CanTransport for Box<T> {
    fn send(&mut self, frame: &CanFrame) -> Result<(), TransportError> {
        (**self).send(frame)
    }
    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, TransportError> {
        (**self).recv_timeout(timeout)
    }
    fn try_recv(&mut self) -> Result<Option<CanFrame>, TransportError> {
        (**self).try_recv()
    }
    fn recv_waiting(&mut self, inbox: &mut crate::frame::Outbox) -> Result<usize, TransportError> {
        (**self).recv_waiting(inbox)
    }
    fn recv_waiting_stamped(
        &mut self,
        inbox: &mut crate::frame::Outbox,
        arrivals: &mut [u64; crate::frame::OUTBOX_CAPACITY],
        now_ns: u64,
    ) -> Result<usize, TransportError> {
        (**self).recv_waiting_stamped(inbox, arrivals, now_ns)
    }
    fn send_all(&mut self, frames: &[CanFrame]) -> Result<(), TransportError> {
        (**self).send_all(frames)
    }
    fn name(&self) -> &str {
        (**self).name()
    }
    fn dropped(&self) -> u64 {
        (**self).dropped()
    }
}

/// Waits until `fd` is readable or `deadline` passes; true when readable.
///
/// Why not `SO_RCVTIMEO`: the kernel rounds a socket receive timeout up to whole jiffies
/// (measured here: 1 ms asked, 8 ms waited), which stretched a 2 ms SYNC cycle to ~8 ms.
/// `ppoll` sleeps on a high-resolution timer.
pub(crate) fn wait_readable(fd: RawFd, deadline: Instant) -> io::Result<bool> {
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Ok(false);
        }
        match husky_os::poll::wait_readable(fd, left) {
            Ok(husky_os::poll::Wake::TimedOut) => return Ok(false),
            Ok(_) => return Ok(true),
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
}
