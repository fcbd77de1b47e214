//! [`SimPixhawkLink`]: a [`SimPixhawk`] on a non-blocking UDP socket.

use std::io;
use std::net::{SocketAddr, UdpSocket};

use husky_config::Config;
use ipc_types::THRUSTERS;

use super::{PlantImu, SimPixhawk, SimPixhawkConfig, SimPixhawkError};
use crate::codec::MAX_PUSH;
use crate::link::{LinkAddress, LinkError};
use crate::signing::signing_timestamp_now;

/// Datagrams taken from the socket per [`SimPixhawkLink::poll`] at most (a flood cannot stall the
/// robot's tick).
pub const MAX_DATAGRAMS_PER_POLL: usize = 64;

/// A [`SimPixhawk`] on a non-blocking UDP socket: the counterpart of the bridge's `mavlink.url`.
///
/// - bridge `udpout:HOST:PORT`: the simulated Pixhawk binds `HOST:PORT` and answers whoever sent
///   the last datagram holding a valid frame (nothing is sent before the bridge spoke);
/// - bridge `udpin:HOST:PORT`: it binds an ephemeral port and sends to `HOST:PORT` (to
///   127.0.0.1 for a wildcard host), so the bridge learns its address from the heartbeat.
///
/// Buffers are allocated once in [`SimPixhawkLink::open`]; [`SimPixhawkLink::poll`] never
/// allocates, blocks or logs: call it every tick of the robot's loop.
pub struct SimPixhawkLink {
    sim: SimPixhawk,
    socket: UdpSocket,
    /// Where frames go: fixed (bridge udpin) or learned (bridge udpout).
    peer: Option<SocketAddr>,
    learn_peer: bool,
    rx: Box<[u8; MAX_PUSH]>,
    rx_datagrams: u64,
    tx_errors: u64,
    tx_no_peer: u64,
    silent: bool,
}

impl core::fmt::Debug for SimPixhawkLink {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("SimPixhawkLink")
            .field("sim", &self.sim)
            .field("local", &self.socket.local_addr().ok())
            .field("peer", &self.peer)
            .field("rx_datagrams", &self.rx_datagrams)
            .field("tx_errors", &self.tx_errors)
            .field("tx_no_peer", &self.tx_no_peer)
            .finish()
    }
}

impl SimPixhawkLink {
    /// Builds the simulated Pixhawk of `config` and opens the counterpart of `mavlink.url`.
    pub fn open(config: &Config, now_ns: u64) -> Result<Self, SimPixhawkError> {
        let cfg = SimPixhawkConfig::from_config(config)?;
        let address = LinkAddress::parse(&config.mavlink.url)?;
        Self::open_with(cfg, &address, now_ns)
    }

    /// As [`SimPixhawkLink::open`], with an explicit configuration and the bridge's address.
    pub fn open_with(
        cfg: SimPixhawkConfig,
        bridge_address: &LinkAddress,
        now_ns: u64,
    ) -> Result<Self, SimPixhawkError> {
        let (bind, peer, learn_peer, url): (SocketAddr, Option<SocketAddr>, bool, String) =
            match bridge_address {
                LinkAddress::UdpOut(a) => (*a, None, true, format!("udpout:{a}")),
                LinkAddress::UdpIn(a) => {
                    let mut to = *a;
                    if to.ip().is_unspecified() {
                        to.set_ip(if a.is_ipv4() {
                            std::net::Ipv4Addr::LOCALHOST.into()
                        } else {
                            std::net::Ipv6Addr::LOCALHOST.into()
                        });
                    }
                    let any: SocketAddr = if a.is_ipv4() {
                        (std::net::Ipv4Addr::UNSPECIFIED, 0).into()
                    } else {
                        (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
                    };
                    (any, Some(to), false, format!("udpin:{a}"))
                }
                LinkAddress::Serial { path, baud } => {
                    return Err(SimPixhawkError::NotUdp(format!("serial:{path}:{baud}")));
                }
            };
        let open = |source: io::Error| {
            SimPixhawkError::Link(LinkError::Open {
                url: url.clone(),
                source,
            })
        };
        let socket = UdpSocket::bind(bind).map_err(open)?;
        socket.set_nonblocking(true).map_err(open)?;
        let clock = if cfg.signing.is_some() {
            signing_timestamp_now()
        } else {
            0
        };
        Ok(Self {
            sim: SimPixhawk::new(cfg, now_ns, clock),
            socket,
            peer,
            learn_peer,
            rx: Box::new([0u8; MAX_PUSH]),
            rx_datagrams: 0,
            tx_errors: 0,
            tx_no_peer: 0,
            silent: false,
        })
    }

    /// The local address (tests bind port 0 and ask).
    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.socket.local_addr().ok()
    }

    /// The simulated Pixhawk.
    pub fn sim(&self) -> &SimPixhawk {
        &self.sim
    }

    /// The simulated Pixhawk, mutable (tests: parameters).
    pub fn sim_mut(&mut self) -> &mut SimPixhawk {
        &mut self.sim
    }

    /// A Pixhawk that stops talking (a cut TX line, a hung firmware): while `silent` nothing is
    /// sent (what would go out is dropped); it still receives and its fans still run.
    pub fn set_silent(&mut self, silent: bool) {
        self.silent = silent;
    }

    /// Frames dropped because nobody had spoken to us yet (bridge `udpout`: nothing is sent
    /// before the bridge's first frame), beside [`SimPixhawkLink::tx_errors`].
    pub fn tx_before_peer(&self) -> u64 {
        self.tx_no_peer
    }

    /// Send failures of the socket alone.
    pub fn tx_socket_errors(&self) -> u64 {
        self.tx_errors
    }

    /// Datagrams received.
    pub fn rx_datagrams(&self) -> u64 {
        self.rx_datagrams
    }

    /// Send failures, including frames dropped before the bridge's address was known.
    pub fn tx_errors(&self) -> u64 {
        self.tx_errors + self.tx_no_peer
    }

    /// One tick: takes what arrived (at most [`MAX_DATAGRAMS_PER_POLL`] datagrams), runs
    /// [`SimPixhawk::tick`] with `plant`, sends what is due, and returns the fans' thrust, N.
    pub fn poll(&mut self, now_ns: u64, plant: &PlantImu) -> [f64; THRUSTERS] {
        for _ in 0..MAX_DATAGRAMS_PER_POLL {
            match self.socket.recv_from(&mut self.rx[..]) {
                Ok((n, from)) => {
                    self.rx_datagrams += 1;
                    let before = self.sim.decode_counters().frames;
                    self.sim.receive(&self.rx[..n], now_ns);
                    if self.learn_peer && self.sim.decode_counters().frames > before {
                        self.peer = Some(from);
                    }
                }
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                // ECONNREFUSED from an earlier send to a closed port, and the like: counted.
                Err(_) => {
                    self.tx_errors += 1;
                    break;
                }
            }
        }
        let fans = self.sim.tick(now_ns, plant);
        let (socket, peer) = (&self.socket, if self.silent { None } else { self.peer });
        let (mut errors, mut no_peer) = (0u64, 0u64);
        self.sim.drain(|frame| match peer {
            Some(p) => {
                if socket.send_to(frame, p).is_err() {
                    errors += 1;
                }
            }
            None => no_peer += 1,
        });
        self.tx_errors += errors;
        if !self.silent {
            self.tx_no_peer += no_peer;
        }
        fans
    }
}
