//! CANopen CiA 402 master for the ELMO joint drives, with simulated drives to test against.
//!
//! Standards: CiA 301 v4.2 (CANopen application layer: NMT, SYNC, EMCY, heartbeat, SDO, PDO)
//! and CiA 402 / IEC 61800-7-201 (drive profile: power state machine, cyclic synchronous
//! position mode). Facts and the bus-load arithmetic: docs/drivers.md, CAN section.
//!
//! Shape (pure core, I/O at the edge; no iceoryx2, tracing or runtime in the dependencies):
//! - [`master::BusMaster`]: the sans-I/O master of one bus (frames and time in, frames out).
//! - [`sim::SimDrive`]: a simulated ELMO drive, sans-I/O too.
//! - [`transport`]: the [`transport::CanTransport`] trait and its three implementations:
//!   an in-process bus, SocketCAN, and python-can's `udp_multicast` wire format.
//! - [`runner`]: the loops a process runs, one thread per bus ([`runner::BusWorker`]) and the
//!   simulated drives ([`runner::run_can_sim`]).
//! - [`exit`]: the panic hook that still stops every bus.
//!
//! The `husky can-driver` and `husky can-sim` processes (iceoryx2, signals, sd_notify,
//! NodeStatus) around the runner are in the `husky` binary (`src/node/can_driver.rs`).

#![warn(missing_docs)]

pub mod boot;
pub mod bus_config;
pub mod busload;
pub mod cia301;
pub mod cia402;
pub mod exit;
pub mod frame;
pub mod master;
pub mod runner;
pub mod sdo;
pub mod sim;
pub mod transport;
pub mod units;

pub use bus_config::{
    BusConfig, BusConfigError, DriveConfig, JointIndex, TransportSpec, bus_configs,
};
pub use frame::{CanFrame, CobId, NodeId, ObjectIndex, Outbox};
pub use master::{BusMaster, DrivePhase, DriveProblem, DriveStatus, MasterError, Watchdog};
pub use transport::{CanTransport, TransportError};
