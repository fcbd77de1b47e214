//! Bus load from the configuration: physics, not taste (`docs/drivers.md`, CAN section).
//!
//! A CAN 2.0A data frame with `n` data bytes has 47 + 8 n bits without stuffing (start of frame,
//! 11-bit identifier, RTR, IDE, r0, DLC, data, CRC 15 + delimiter, ACK slot + delimiter, end of
//! frame 7, intermission 3: ISO 11898-1). Stuffing inserts one bit after five equal bits in the
//! 34 + 8 n bits from start of frame to the end of the CRC, at worst one every four bits after the
//! first: worst case 47 + 8 n + floor((34 + 8 n - 1) / 4) bits (Davis, Burns, Bril, Lukkien,
//! "Controller Area Network (CAN) schedulability analysis", Real-Time Systems 35, 2007, eq. 1).
//! An 8-byte frame: 111 bits unstuffed, 135 worst case.
//!
//! Per cycle this master sends SYNC (0 bytes), one RPDO1 per drive (controlword + target
//! position, 6 bytes) and, where the budget allows, one RPDO2 per drive (the velocity offset
//! 0x60B1, the CSP velocity feed-forward, 4 bytes); each drive answers TPDO1 (statusword + actual
//! position, 6 bytes) and, where the budget allows, TPDO2 (actual velocity + actual torque, 6
//! bytes). Heartbeats (1 byte per drive per heartbeat period) are added. Load = worst-case bits
//! per second / bit rate.
//!
//! What goes first when the budget is short ([`plan_bus_load`]): TPDO2, then the velocity offset.
//! The velocity offset is what the controller commands (without it a CSP drive lags a moving
//! target by its position loop's following error); TPDO2's velocity can be differentiated from
//! TPDO1's position, and its torque is telemetry. At the shipped layout (3 drives, 500 Hz,
//! 1 Mbit/s, 100 ms heartbeats) everything fits: (55 + 3 (115 + 95 + 115 + 115)) 500 + 1950 =
//! 689,450 bit/s, 68.9 % of the 70 % limit (54.7 % without the velocity offset, 51.7 % without
//! TPDO2, 37.4 % with neither).

/// Data bytes of RPDO1 (controlword u16 + target position i32).
pub const RPDO1_BYTES: usize = 6;
/// Data bytes of RPDO2 (velocity offset i32).
pub const RPDO2_BYTES: usize = 4;
/// Data bytes of TPDO1 (statusword u16 + position actual i32).
pub const TPDO1_BYTES: usize = 6;
/// Data bytes of TPDO2 (velocity actual i32 + torque actual i16).
pub const TPDO2_BYTES: usize = 6;
/// Data bytes of SYNC (no counter).
pub const SYNC_BYTES: usize = 0;
/// Data bytes of a heartbeat.
pub const HEARTBEAT_BYTES: usize = 1;

/// Bits of a base-format data frame with `dlc` bytes, without stuffing.
pub const fn frame_bits_unstuffed(dlc: usize) -> u32 {
    47 + 8 * dlc as u32
}

/// Bits of a base-format data frame with `dlc` bytes, worst-case stuffing.
pub const fn frame_bits_worst(dlc: usize) -> u32 {
    let n = 8 * dlc as u32;
    47 + n + (34 + n - 1) / 4
}

/// The load one bus would carry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BusLoad {
    /// Frames per SYNC cycle (SYNC + RPDOs + TPDOs).
    pub frames_per_cycle: u32,
    /// Worst-case bits per cycle.
    pub bits_per_cycle: u32,
    /// Cycle rate, Hz.
    pub cycle_hz: f64,
    /// Worst-case heartbeat bits per second.
    pub heartbeat_bits_per_s: f64,
    /// Bit rate, bit/s.
    pub bitrate: u32,
    /// Worst-case load, percent.
    pub load_pct: f64,
    /// Whether TPDO2 is counted.
    pub tpdo2: bool,
    /// Whether RPDO2 (the velocity offset) is counted.
    pub velocity_offset: bool,
}

/// Worst-case load of `drives` drives at `cycle_hz` on a `bitrate` bus with heartbeats every
/// `heartbeat_ms`, with or without TPDO2 and RPDO2 (the velocity offset).
pub fn bus_load(
    drives: usize,
    cycle_hz: f64,
    bitrate: u32,
    heartbeat_ms: u32,
    tpdo2: bool,
    velocity_offset: bool,
) -> BusLoad {
    let per_drive = frame_bits_worst(RPDO1_BYTES)
        + frame_bits_worst(TPDO1_BYTES)
        + if tpdo2 {
            frame_bits_worst(TPDO2_BYTES)
        } else {
            0
        }
        + if velocity_offset {
            frame_bits_worst(RPDO2_BYTES)
        } else {
            0
        };
    let bits_per_cycle = frame_bits_worst(SYNC_BYTES) + drives as u32 * per_drive;
    let frames_per_cycle = 1 + drives as u32 * (2 + u32::from(tpdo2) + u32::from(velocity_offset));
    let heartbeat_bits_per_s = if heartbeat_ms == 0 {
        0.0
    } else {
        drives as f64 * f64::from(frame_bits_worst(HEARTBEAT_BYTES)) * 1000.0
            / f64::from(heartbeat_ms)
    };
    let bits_per_s = f64::from(bits_per_cycle) * cycle_hz + heartbeat_bits_per_s;
    BusLoad {
        frames_per_cycle,
        bits_per_cycle,
        cycle_hz,
        heartbeat_bits_per_s,
        bitrate,
        load_pct: 100.0 * bits_per_s / f64::from(bitrate.max(1)),
        tpdo2,
        velocity_offset,
    }
}

/// A bus whose configuration the physics refuses.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "can.bus[{bus}] ({interface}): {frames_per_cycle} frames per cycle ({drives} drives: SYNC + RPDO1 + TPDO1 each) \
     at {cycle_hz} Hz on {bitrate} bit/s is {load_pct:.1} % worst-case bus load, over the limit of {limit_pct} % \
     (can.load_limit_pct); lower can.bus[{bus}].cycle_hz or spread the drives over more buses"
)]
pub struct BusLoadError {
    /// Index into `can.bus`.
    pub bus: usize,
    /// Interface name.
    pub interface: String,
    /// Drives on the bus.
    pub drives: usize,
    /// Frames per cycle (without TPDO2).
    pub frames_per_cycle: u32,
    /// Cycle rate, Hz.
    pub cycle_hz: f64,
    /// Bit rate, bit/s.
    pub bitrate: u32,
    /// Worst-case load without TPDO2, percent.
    pub load_pct: f64,
    /// The limit, percent.
    pub limit_pct: f64,
}

/// Plans one bus: the first layout whose load stays within `limit_pct` of, in this order, the
/// velocity offset (when `velocity_offset` asks for it) and TPDO2, the velocity offset without
/// TPDO2, and neither; else the error naming the numbers of the smallest layout.
#[allow(clippy::too_many_arguments)]
pub fn plan_bus_load(
    bus: usize,
    interface: &str,
    drives: usize,
    cycle_hz: f64,
    bitrate: u32,
    heartbeat_ms: u32,
    limit_pct: f64,
    velocity_offset: bool,
) -> Result<BusLoad, BusLoadError> {
    let layouts: &[(bool, bool)] = if velocity_offset {
        &[(true, true), (false, true), (false, false)]
    } else {
        &[(true, false), (false, false)]
    };
    for &(tpdo2, vo) in layouts {
        let l = bus_load(drives, cycle_hz, bitrate, heartbeat_ms, tpdo2, vo);
        if l.load_pct <= limit_pct {
            return Ok(l);
        }
    }
    let without = bus_load(drives, cycle_hz, bitrate, heartbeat_ms, false, false);
    Err(BusLoadError {
        bus,
        interface: interface.to_string(),
        drives,
        frames_per_cycle: without.frames_per_cycle,
        cycle_hz,
        bitrate,
        load_pct: without.load_pct,
        limit_pct,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eight_byte_frame_is_111_bits_unstuffed_and_135_worst_case() {
        assert_eq!(frame_bits_unstuffed(8), 111);
        assert_eq!(frame_bits_worst(8), 135);
        assert_eq!(frame_bits_worst(0), 55);
        assert_eq!(frame_bits_worst(6), 115);
    }

    #[test]
    fn drivers_md_figures_with_8_byte_pdos() {
        // docs/drivers.md counts every PDO as an 8-byte frame: 3 drives per bus, SYNC + 6 PDOs.
        let bits = |hz: f64| (f64::from(frame_bits_worst(0)) + 6.0 * 135.0) * hz / 1e6 * 100.0;
        assert!((bits(1000.0) - 86.5).abs() < 0.05);
        assert!((bits(500.0) - 43.25).abs() < 0.05);
        // 1 Mbit/s carries ~7,400 8-byte frames per second worst case.
        assert_eq!(1_000_000 / frame_bits_worst(8), 7407);
    }

    #[test]
    fn default_layout_fits_with_the_velocity_offset_and_tpdo2() {
        assert_eq!(frame_bits_worst(4), 95);
        let l = plan_bus_load(0, "can0", 3, 500.0, 1_000_000, 100, 70.0, true).unwrap();
        assert!(l.tpdo2 && l.velocity_offset);
        assert_eq!(l.frames_per_cycle, 13);
        // (55 + 3 * (115 + 95 + 115 + 115)) * 500 + 3 * 65 * 10 = 689,450 bit/s.
        assert!((l.load_pct - 68.945).abs() < 1e-9, "{}", l.load_pct);
        // Without the velocity offset: (55 + 9 * 115) * 500 + 1950 = 546,950 bit/s.
        let l = plan_bus_load(0, "can0", 3, 500.0, 1_000_000, 100, 70.0, false).unwrap();
        assert!(l.tpdo2 && !l.velocity_offset);
        assert_eq!(l.frames_per_cycle, 10);
        assert!((l.load_pct - 54.695).abs() < 1e-9, "{}", l.load_pct);
    }

    #[test]
    fn tpdo2_goes_first_then_the_velocity_offset_then_refusal() {
        // 500 Hz, 3 drives, limit 60 %: 68.9 % with both, 51.7 % with the velocity offset only.
        let l = plan_bus_load(0, "can0", 3, 500.0, 1_000_000, 100, 60.0, true).unwrap();
        assert!(!l.tpdo2 && l.velocity_offset);
        assert!((l.load_pct - 51.695).abs() < 1e-9, "{}", l.load_pct);
        // 1 kHz, 3 drives: 138 % with both, 103 % with the offset, 74.7 % with neither.
        let l = plan_bus_load(0, "can0", 3, 1000.0, 1_000_000, 100, 80.0, true).unwrap();
        assert!(!l.tpdo2 && !l.velocity_offset);
        assert!(plan_bus_load(0, "can0", 3, 1000.0, 1_000_000, 100, 70.0, true).is_err());
    }
}
