//! `[can]`: the bus timings and node ids, the buses, the drives and their defaults.

use std::collections::HashSet;
use std::net::Ipv4Addr;

use super::V;
use crate::{CanTransportKind, Config};

/// Every check of `[can]`.
pub(super) fn can(c: &Config, v: &mut V) {
    timing(c, v);
    buses(c, v);
    drives(c, v);
    drive_defaults(c, v);
}

/// The heartbeats, the timeouts and the master's node id.
fn timing(c: &Config, v: &mut V) {
    let k = &c.can;
    v.within("can.load_limit_pct", k.load_limit_pct, 1.0, 100.0);
    if k.heartbeat_period_ms == 0 || k.heartbeat_period_ms > 65_535 {
        v.add(
            "can.heartbeat_period_ms",
            format!(
                "= {}: must be within [1, 65535] (0x1017 is a u16)",
                k.heartbeat_period_ms
            ),
        );
    }
    if k.sdo_timeout_ms == 0 {
        v.add("can.sdo_timeout_ms", "= 0: must be positive");
    }
    if k.master_node_id == 0 || k.master_node_id > 127 {
        let m = k.master_node_id;
        v.add(
            "can.master_node_id",
            format!("= {m}: must be within [1, 127]"),
        );
    } else if let Some(i) = k.drive.iter().position(|d| d.node_id == k.master_node_id) {
        let m = k.master_node_id;
        v.add(
            "can.master_node_id",
            format!("= {m}: can.drive[{i}] uses it"),
        );
    }
    if k.master_heartbeat_ms == 0 || k.master_heartbeat_ms > 65_535 {
        let m = k.master_heartbeat_ms;
        v.add(
            "can.master_heartbeat_ms",
            format!("= {m}: must be within [1, 65535]"),
        );
    }
    if k.heartbeat_consumer_ms <= k.master_heartbeat_ms || k.heartbeat_consumer_ms > 65_535 {
        v.add(
            "can.heartbeat_consumer_ms",
            format!(
                "= {}: must exceed master_heartbeat_ms = {} (CiA 301) and fit 0x1016 (65535)",
                k.heartbeat_consumer_ms, k.master_heartbeat_ms
            ),
        );
    }
    if k.exit_timeout_ms == 0 {
        v.add("can.exit_timeout_ms", "= 0: must be positive");
    }
    if k.boot_timeout_ms == 0 {
        v.add("can.boot_timeout_ms", "= 0: must be positive");
    }
    v.positive("can.command_hold_ms", k.command_hold_ms);
    if !(k.quick_stop_ms.is_finite() && k.quick_stop_ms > k.command_hold_ms) {
        v.add(
            "can.quick_stop_ms",
            format!(
                "= {}: must exceed command_hold_ms = {}",
                k.quick_stop_ms, k.command_hold_ms
            ),
        );
    }
}

/// `[[can.bus]]`: interfaces, bit rates, cycle rates and the UDP transport.
fn buses(c: &Config, v: &mut V) {
    let k = &c.can;
    const BITRATES: [u32; 4] = [125_000, 250_000, 500_000, 1_000_000];
    let mut ifaces = HashSet::new();
    let mut udp = HashSet::new();
    for (i, b) in k.bus.iter().enumerate() {
        if b.interface.is_empty() || b.interface.len() > 15 {
            v.add(
                format!("can.bus[{i}].interface"),
                format!("= {:?}: 1..15 characters (IFNAMSIZ)", b.interface),
            );
        }
        if !ifaces.insert(b.interface.clone()) {
            v.add(
                format!("can.bus[{i}].interface"),
                format!("= {:?}: used twice", b.interface),
            );
        }
        if !BITRATES.contains(&b.bitrate) {
            v.add(
                format!("can.bus[{i}].bitrate"),
                format!("= {}: must be one of {BITRATES:?}", b.bitrate),
            );
        }
        v.within(&format!("can.bus[{i}].cycle_hz"), b.cycle_hz, 1.0, 4000.0);
        if b.transport == CanTransportKind::UdpMulticast {
            match b.udp_group.parse::<Ipv4Addr>() {
                Ok(g) if g.is_multicast() => {}
                _ => v.add(
                    format!("can.bus[{i}].udp_group"),
                    format!(
                        "= {:?}: must be an IPv4 multicast address (224.0.0.0/4)",
                        b.udp_group
                    ),
                ),
            }
            if b.udp_port == 0 {
                v.add(
                    format!("can.bus[{i}].udp_port"),
                    "= 0: must be within [1, 65535]",
                );
            }
            if !udp.insert((b.udp_group.clone(), b.udp_port)) {
                v.add(
                    format!("can.bus[{i}].udp_port"),
                    format!(
                        "= {}: group {} and port used twice (the two buses would be one)",
                        b.udp_port, b.udp_group
                    ),
                );
            }
        }
    }
}

/// `[[can.drive]]`: node ids, buses, joints and the per-drive overrides.
fn drives(c: &Config, v: &mut V) {
    let k = &c.can;
    let mut joints = [false; 12];
    let mut nodes = HashSet::new();
    for (i, d) in k.drive.iter().enumerate() {
        if d.node_id == 0 || d.node_id > 127 {
            v.add(
                format!("can.drive[{i}].node_id"),
                format!("= {}: must be within [1, 127]", d.node_id),
            );
        }
        if d.bus >= k.bus.len() {
            v.add(
                format!("can.drive[{i}].bus"),
                format!(
                    "= {}: there are only {} buses (can.bus)",
                    d.bus,
                    k.bus.len()
                ),
            );
        }
        if !nodes.insert((d.bus, d.node_id)) {
            v.add(
                format!("can.drive[{i}].node_id"),
                format!("= {}: used twice on bus {}", d.node_id, d.bus),
            );
        }
        if d.joint >= 12 {
            v.add(
                format!("can.drive[{i}].joint"),
                format!("= {}: must be within [0, 11]", d.joint),
            );
        } else if joints[d.joint] {
            v.add(
                format!("can.drive[{i}].joint"),
                format!("= {}: driven twice", d.joint),
            );
        } else {
            joints[d.joint] = true;
        }
        if let Some(g) = d.gear_ratio {
            v.positive(&format!("can.drive[{i}].gear_ratio"), g);
        }
        if d.counts_per_rev == Some(0) {
            v.add(
                format!("can.drive[{i}].counts_per_rev"),
                "= 0: must be positive",
            );
        }
        if let Some(dir) = d.direction
            && dir != 1
            && dir != -1
        {
            v.add(
                format!("can.drive[{i}].direction"),
                format!("= {dir}: must be 1 or -1"),
            );
        }
    }
}

/// `[can.drive_defaults]`.
fn drive_defaults(c: &Config, v: &mut V) {
    let k = &c.can;
    let dd = &k.drive_defaults;
    if dd.counts_per_rev == 0 {
        v.add("can.drive_defaults.counts_per_rev", "= 0: must be positive");
    }
    v.positive("can.drive_defaults.gear_ratio", dd.gear_ratio);
    if dd.direction != 1 && dd.direction != -1 {
        v.add(
            "can.drive_defaults.direction",
            format!("= {}: must be 1 or -1", dd.direction),
        );
    }
    if dd.rated_torque_mnm == 0 {
        v.add(
            "can.drive_defaults.rated_torque_mnm",
            "= 0: must be positive",
        );
    }
}
