//! An in-process CAN bus: every frame one endpoint sends is delivered, in send order, to every
//! other endpoint (a CAN bus does not echo a frame to its sender). Deterministic when driven
//! from one thread with [`CanTransport::try_recv`]; thread-safe for a worker per endpoint.
//!
//! Each endpoint's receive queue is allocated at creation ([`QUEUE_CAPACITY`] frames); a full
//! queue drops the newest frame and counts it, so a stalled endpoint cannot grow memory.

use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use super::{CanTransport, TransportError};
use crate::frame::CanFrame;

/// Frames each endpoint can hold unread.
pub const QUEUE_CAPACITY: usize = 4096;

#[derive(Debug)]
struct State {
    queues: Vec<Option<VecDeque<CanFrame>>>,
    overflow: Vec<u64>,
}

#[derive(Debug)]
struct Shared {
    name: Arc<str>,
    state: Mutex<State>,
    ready: Condvar,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic in another endpoint's thread cannot leave the queues inconsistent (every
        // critical section is a push or a pop), so a poisoned lock is still usable.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// An in-process bus; make endpoints with [`InProcBus::endpoint`].
#[derive(Debug, Clone)]
pub struct InProcBus {
    shared: Arc<Shared>,
}

impl InProcBus {
    /// A bus named `name` (used in errors).
    pub fn new(name: &str) -> Self {
        Self {
            shared: Arc::new(Shared {
                name: Arc::from(name),
                state: Mutex::new(State {
                    queues: Vec::new(),
                    overflow: Vec::new(),
                }),
                ready: Condvar::new(),
            }),
        }
    }
    /// A new endpoint; it receives every frame sent after its creation by any other endpoint.
    pub fn endpoint(&self) -> InProcEndpoint {
        let mut s = self.shared.lock();
        s.queues.push(Some(VecDeque::with_capacity(QUEUE_CAPACITY)));
        s.overflow.push(0);
        InProcEndpoint {
            shared: Arc::clone(&self.shared),
            index: s.queues.len() - 1,
        }
    }
}

/// One node's connection to an [`InProcBus`].
#[derive(Debug)]
pub struct InProcEndpoint {
    shared: Arc<Shared>,
    index: usize,
}

impl InProcEndpoint {
    /// Frames dropped because this endpoint's queue was full.
    pub fn overflowed(&self) -> u64 {
        self.shared.lock().overflow[self.index]
    }
}

impl Drop for InProcEndpoint {
    fn drop(&mut self) {
        self.shared.lock().queues[self.index] = None;
        self.shared.ready.notify_all();
    }
}

impl CanTransport for InProcEndpoint {
    fn send(&mut self, frame: &CanFrame) -> Result<(), TransportError> {
        let mut s = self.shared.lock();
        let State { queues, overflow } = &mut *s;
        let mut others = 0;
        let endpoints = queues.len();
        for (i, q) in queues.iter_mut().enumerate() {
            if i == self.index {
                continue;
            }
            if let Some(q) = q {
                others += 1;
                if q.len() < QUEUE_CAPACITY {
                    q.push_back(*frame);
                } else {
                    overflow[i] += 1;
                }
            }
        }
        drop(s);
        self.shared.ready.notify_all();
        if others == 0 && endpoints > 1 {
            return Err(TransportError::Closed {
                interface: Arc::clone(&self.shared.name),
            });
        }
        Ok(())
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, TransportError> {
        let deadline = Instant::now() + timeout;
        let mut s = self.shared.lock();
        loop {
            if let Some(f) = s.queues[self.index].as_mut().and_then(VecDeque::pop_front) {
                return Ok(Some(f));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            s = match self.shared.ready.wait_timeout(s, deadline - now) {
                Ok((g, _)) => g,
                Err(p) => p.into_inner().0,
            };
        }
    }

    fn try_recv(&mut self) -> Result<Option<CanFrame>, TransportError> {
        Ok(self.shared.lock().queues[self.index]
            .as_mut()
            .and_then(VecDeque::pop_front))
    }

    fn name(&self) -> &str {
        &self.shared.name
    }

    fn dropped(&self) -> u64 {
        0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::CobId;

    fn frame(id: u16, b: u8) -> CanFrame {
        CanFrame::new(CobId::new(id).unwrap(), &[b]).unwrap()
    }

    #[test]
    fn frames_reach_every_other_endpoint_in_order_and_not_the_sender() {
        let bus = InProcBus::new("t");
        let mut a = bus.endpoint();
        let mut b = bus.endpoint();
        let mut c = bus.endpoint();
        a.send(&frame(0x181, 1)).unwrap();
        b.send(&frame(0x182, 2)).unwrap();
        assert_eq!(a.try_recv().unwrap(), Some(frame(0x182, 2)));
        assert_eq!(a.try_recv().unwrap(), None);
        assert_eq!(b.try_recv().unwrap(), Some(frame(0x181, 1)));
        assert_eq!(c.try_recv().unwrap(), Some(frame(0x181, 1)));
        assert_eq!(c.try_recv().unwrap(), Some(frame(0x182, 2)));
        assert_eq!(c.recv_timeout(Duration::from_millis(1)).unwrap(), None);
    }

    #[test]
    fn full_queue_drops_and_counts() {
        let bus = InProcBus::new("t");
        let mut a = bus.endpoint();
        let b = bus.endpoint();
        for _ in 0..QUEUE_CAPACITY + 5 {
            a.send(&frame(0x80, 0)).unwrap();
        }
        assert_eq!(b.overflowed(), 5);
    }

    #[test]
    fn sending_alone_on_a_bus_whose_peers_left_is_an_error() {
        let bus = InProcBus::new("lonely");
        let mut a = bus.endpoint();
        drop(bus.endpoint());
        let e = a.send(&frame(0x80, 0)).unwrap_err();
        assert_eq!(e.to_string(), "lonely: in-process bus closed");
    }

    #[test]
    fn a_receiver_thread_wakes_on_send() {
        let bus = InProcBus::new("t");
        let mut a = bus.endpoint();
        let mut b = bus.endpoint();
        let h = std::thread::spawn(move || b.recv_timeout(Duration::from_secs(30)).unwrap());
        a.send(&frame(0x701, 5)).unwrap();
        assert_eq!(h.join().unwrap(), Some(frame(0x701, 5)));
    }
}
