//! The configuration of one bus, taken from `husky_config` (`can` section): the drives on it,
//! their unit conversion (defaults filled in), the protocol timeouts and the watchdog.

use std::net::Ipv4Addr;

use husky_config::{CanTransportKind, Config};
use ipc_types::JOINTS;

use crate::frame::NodeId;
use crate::units::JointScaling;

/// A joint index, 0..12 (3 * leg + {hip frontal, hip sagittal, knee}).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct JointIndex(u8);

impl JointIndex {
    /// `Some` for 0..JOINTS.
    pub const fn new(i: usize) -> Option<Self> {
        if i < JOINTS {
            Some(Self(i as u8))
        } else {
            None
        }
    }
    /// The index into the 12-joint arrays of JointCommand / JointState.
    pub const fn get(self) -> usize {
        self.0 as usize
    }
}

/// How the bus is reached.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TransportSpec {
    /// SocketCAN on the bus's interface.
    SocketCan,
    /// python-can `udp_multicast` on group:port.
    UdpMulticast {
        /// IPv4 multicast group.
        group: Ipv4Addr,
        /// UDP port.
        port: u16,
    },
}

/// One drive on a bus.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveConfig {
    /// CANopen node id.
    pub node: NodeId,
    /// The joint it moves.
    pub joint: JointIndex,
    /// Unit conversion.
    pub scaling: JointScaling,
    /// Motor rated torque 0x6076, mN m (the simulated drive reports it).
    pub rated_torque_mnm: u32,
}

/// Everything the master of one bus needs.
#[derive(Debug, Clone, PartialEq)]
pub struct BusConfig {
    /// Index into `can.bus`.
    pub bus: usize,
    /// Interface name (`can0`), a label for `udp_multicast`.
    pub interface: String,
    /// Transport.
    pub transport: TransportSpec,
    /// Bit rate, bit/s.
    pub bitrate: u32,
    /// SYNC rate, Hz.
    pub cycle_hz: f64,
    /// Drives on this bus.
    pub drives: Vec<DriveConfig>,
    /// Heartbeat producer time written to 0x1017, ms.
    pub heartbeat_period_ms: u16,
    /// SDO timeout, ms.
    pub sdo_timeout_ms: u32,
    /// Boot attempts per drive.
    pub boot_retries: u32,
    /// Longest wait for boot-up, first TPDO and Operation Enabled, ms.
    pub boot_timeout_ms: u32,
    /// No command for this long: hold the last target, ms.
    pub command_hold_ms: f64,
    /// No command for this long: quick stop, ms.
    pub quick_stop_ms: f64,
    /// The master's node id (its heartbeat is 0x700 + this id).
    pub master_node: NodeId,
    /// The master's heartbeat producer period, ms.
    pub master_heartbeat_ms: u16,
    /// The drives' heartbeat consumer time on the master (0x1016:01), ms.
    pub heartbeat_consumer_ms: u16,
    /// The exit sequence's longest run, ms.
    pub exit_timeout_ms: u32,
    /// Worst-case bus-load limit, percent.
    pub load_limit_pct: f64,
    /// Map the velocity offset 0x60B1 in RPDO2 when the load allows (`can.velocity_offset`).
    pub velocity_offset: bool,
}

impl BusConfig {
    /// SYNC period, us (rounded).
    pub fn period_us(&self) -> u32 {
        (1e6 / self.cycle_hz).round() as u32
    }
}

/// A value the CAN driver cannot use (the config validation should have refused it).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{key} = {value}: {why}")]
pub struct BusConfigError {
    /// Key path.
    pub key: String,
    /// The value.
    pub value: String,
    /// What is wrong.
    pub why: &'static str,
}

/// One [`BusConfig`] per `can.bus`, with the drives that name it.
pub fn bus_configs(c: &Config) -> Result<Vec<BusConfig>, BusConfigError> {
    let k = &c.can;
    let dd = &k.drive_defaults;
    let heartbeat_period_ms = u16::try_from(k.heartbeat_period_ms).map_err(|_| BusConfigError {
        key: "can.heartbeat_period_ms".into(),
        value: k.heartbeat_period_ms.to_string(),
        why: "0x1017 is a u16",
    })?;
    let ms16 = |key: &str, v: u32| {
        u16::try_from(v).map_err(|_| BusConfigError {
            key: format!("can.{key}"),
            value: v.to_string(),
            why: "must fit a u16 (CiA 301 heartbeat times)",
        })
    };
    let master_heartbeat_ms = ms16("master_heartbeat_ms", k.master_heartbeat_ms)?;
    let heartbeat_consumer_ms = ms16("heartbeat_consumer_ms", k.heartbeat_consumer_ms)?;
    let master_node = NodeId::new(k.master_node_id).ok_or_else(|| BusConfigError {
        key: "can.master_node_id".into(),
        value: k.master_node_id.to_string(),
        why: "must be within [1, 127]",
    })?;
    let mut buses = Vec::with_capacity(k.bus.len());
    for (i, b) in k.bus.iter().enumerate() {
        let transport = match b.transport {
            CanTransportKind::Socketcan => TransportSpec::SocketCan,
            CanTransportKind::UdpMulticast => TransportSpec::UdpMulticast {
                group: b.udp_group.parse().map_err(|_| BusConfigError {
                    key: format!("can.bus[{i}].udp_group"),
                    value: b.udp_group.clone(),
                    why: "not an IPv4 address",
                })?,
                port: b.udp_port,
            },
        };
        buses.push(BusConfig {
            bus: i,
            interface: b.interface.clone(),
            transport,
            bitrate: b.bitrate,
            cycle_hz: b.cycle_hz,
            drives: Vec::new(),
            heartbeat_period_ms,
            sdo_timeout_ms: k.sdo_timeout_ms,
            boot_retries: k.boot_retries.max(1),
            boot_timeout_ms: k.boot_timeout_ms,
            command_hold_ms: k.command_hold_ms,
            quick_stop_ms: k.quick_stop_ms,
            master_node,
            master_heartbeat_ms,
            heartbeat_consumer_ms,
            exit_timeout_ms: k.exit_timeout_ms,
            load_limit_pct: k.load_limit_pct,
            velocity_offset: k.velocity_offset,
        });
    }
    for (i, d) in k.drive.iter().enumerate() {
        let err = |key: &str, value: String, why| BusConfigError {
            key: format!("can.drive[{i}].{key}"),
            value,
            why,
        };
        let node = NodeId::new(d.node_id)
            .ok_or_else(|| err("node_id", d.node_id.to_string(), "must be within [1, 127]"))?;
        let joint = JointIndex::new(d.joint)
            .ok_or_else(|| err("joint", d.joint.to_string(), "must be within [0, 11]"))?;
        let rated = d.rated_torque_mnm.unwrap_or(dd.rated_torque_mnm);
        let scaling = JointScaling::new(
            d.counts_per_rev.unwrap_or(dd.counts_per_rev),
            d.gear_ratio.unwrap_or(dd.gear_ratio),
            d.direction.unwrap_or(dd.direction),
            d.zero_offset_counts.unwrap_or(dd.zero_offset_counts),
            rated,
        );
        let bus = buses
            .get_mut(d.bus)
            .ok_or_else(|| err("bus", d.bus.to_string(), "no such can.bus"))?;
        bus.drives.push(DriveConfig {
            node,
            joint,
            scaling,
            rated_torque_mnm: rated,
        });
    }
    Ok(buses)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_config_gives_four_buses_of_three_drives() {
        let b = bus_configs(&Config::defaults()).unwrap();
        assert_eq!(b.len(), 4);
        assert!(b.iter().all(|b| b.drives.len() == 3));
        assert_eq!(b[1].drives[0].node.get(), 4);
        assert_eq!(b[3].drives[2].joint.get(), 11);
        assert_eq!(b[0].period_us(), 2000);
        assert_eq!(b[0].transport, TransportSpec::SocketCan);
    }

    #[test]
    fn udp_multicast_bus_carries_group_and_port() {
        let c = Config::from_toml_str(
            "[[can.bus]]\ninterface = \"sim0\"\nbitrate = 1000000\ncycle_hz = 500.0\n\
             transport = \"udp_multicast\"\nudp_port = 50000\n\
             [[can.drive]]\nnode_id = 1\nbus = 0\njoint = 0\n",
            "t",
        )
        .unwrap();
        let b = bus_configs(&c).unwrap();
        assert_eq!(
            b[0].transport,
            TransportSpec::UdpMulticast {
                group: Ipv4Addr::new(239, 74, 163, 2),
                port: 50000
            }
        );
    }
}
