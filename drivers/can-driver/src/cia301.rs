//! CiA 301 (CANopen application layer and communication profile, v4.2) frame formats.
//!
//! - NMT node control, section 7.2.8.3.1: COB-ID 0x000, `[command specifier, node id]`.
//! - SYNC, section 7.2.5: COB-ID 0x080, no data (the counter byte is optional and unused here).
//! - EMCY, section 7.2.7: COB-ID 0x080 + node, `[error code u16 LE, error register u8, 5 vendor bytes]`;
//!   error code classes from Table 21.
//! - Heartbeat / boot-up, section 7.2.8.3.2: COB-ID 0x700 + node, one byte NMT state (Table 54).
//! - SDO, section 7.2.4.3: requests on 0x600 + node, responses on 0x580 + node; expedited
//!   initiate download/upload and abort; abort codes from Table 22.
//! - PDO, sections 7.2.2 and 7.4.8: predefined COB-IDs (Table 43), communication parameter
//!   records 0x1400/0x1800 (sub 1 COB-ID with bit 31 "invalid", sub 2 transmission type), mapping
//!   records 0x1600/0x1A00.
//!
//! All multi-byte values on CANopen are little-endian (section 7.1.2).

use core::fmt;

use ipc_types::raw_enum;

use crate::frame::{CanFrame, CobId, NodeId, ObjectIndex, cob};

/// NMT node-control COB-ID.
pub const NMT_COB: CobId = cob(0x000);
/// SYNC COB-ID.
pub const SYNC_COB: CobId = cob(0x080);
/// EMCY function code (+ node id).
pub const EMCY_FUNCTION: u16 = 0x080;
/// TPDO1..4 function codes (+ node id), CiA 301 Table 43.
pub const TPDO_FUNCTION: [u16; 4] = [0x180, 0x280, 0x380, 0x480];
/// RPDO1..4 function codes (+ node id), CiA 301 Table 43.
pub const RPDO_FUNCTION: [u16; 4] = [0x200, 0x300, 0x400, 0x500];
/// SDO server-to-client (response) function code.
pub const SDO_TX_FUNCTION: u16 = 0x580;
/// SDO client-to-server (request) function code.
pub const SDO_RX_FUNCTION: u16 = 0x600;
/// Heartbeat / boot-up function code.
pub const HEARTBEAT_FUNCTION: u16 = 0x700;

/// Producer heartbeat time, u16 ms.
pub const OD_HEARTBEAT_TIME: ObjectIndex = ObjectIndex::new(0x1017, 0);
/// Consumer heartbeat time, first entry (section 7.4.8.10): u32, bits 23..16 the producer's
/// node id, bits 15..0 the consumer time in ms; 0 (or a time of 0) switches it off.
pub const OD_HEARTBEAT_CONSUMER_1: ObjectIndex = ObjectIndex::new(0x1016, 1);
/// Error behaviour, communication error (section 7.4.8.19, 0x1029:01): 0 = to Pre-operational
/// if Operational (the default), 1 = no change, 2 = to Stopped.
pub const OD_ERROR_BEHAVIOUR_COMM: ObjectIndex = ObjectIndex::new(0x1029, 1);
/// EMCY error code of a heartbeat (or life guard) event (Table 21).
pub const EMCY_HEARTBEAT: u16 = 0x8130;

/// The 0x1016 entry value for a consumer of `producer`'s heartbeat with `time_ms`.
pub const fn heartbeat_consumer_entry(producer: NodeId, time_ms: u16) -> u32 {
    ((producer.get() as u32) << 16) | time_ms as u32
}
/// Device type, u32.
pub const OD_DEVICE_TYPE: ObjectIndex = ObjectIndex::new(0x1000, 0);
/// Error register, u8.
pub const OD_ERROR_REGISTER: ObjectIndex = ObjectIndex::new(0x1001, 0);
/// Base index of the RPDO communication parameter records (RPDO n at 0x1400 + n - 1).
pub const RPDO_COMM_BASE: u16 = 0x1400;
/// Base index of the RPDO mapping records.
pub const RPDO_MAP_BASE: u16 = 0x1600;
/// Base index of the TPDO communication parameter records.
pub const TPDO_COMM_BASE: u16 = 0x1800;
/// Base index of the TPDO mapping records.
pub const TPDO_MAP_BASE: u16 = 0x1A00;
/// COB-ID bit 31: the PDO does not exist / is not valid (CiA 301 Table 71, 72).
pub const PDO_COB_INVALID: u32 = 1 << 31;
/// Transmission type: synchronous, every SYNC (CiA 301 Table 71).
pub const PDO_TRANSMISSION_SYNC_EVERY: u8 = 1;

raw_enum! {
    /// NMT command specifiers (CiA 301 section 7.2.8.3.1).
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum NmtCommand: u8 {
        /// Start remote node: to Operational.
        Start = 0x01,
        /// Stop remote node: to Stopped.
        Stop = 0x02,
        /// Enter Pre-operational.
        EnterPreOperational = 0x80,
        /// Reset node (application and communication).
        ResetNode = 0x81,
        /// Reset communication.
        ResetCommunication = 0x82,
    }
}

/// The NMT node-control frame for `node` (`None` addresses all nodes).
pub fn nmt_frame(cmd: NmtCommand, node: Option<NodeId>) -> CanFrame {
    CanFrame::from_array(NMT_COB, [cmd as u8, node.map_or(0, NodeId::get)])
}

/// The SYNC frame (no counter).
pub const fn sync_frame() -> CanFrame {
    CanFrame::from_array(SYNC_COB, [])
}

raw_enum! {
    /// NMT states as carried by the heartbeat (CiA 301 Table 54).
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum NmtState: u8 {
        /// Boot-up (the one-shot boot-up message).
        BootUp = 0x00,
        /// Stopped.
        Stopped = 0x04,
        /// Operational.
        Operational = 0x05,
        /// Pre-operational.
        PreOperational = 0x7F,
    }
}

impl NmtState {
    /// Decodes a heartbeat byte: bit 7 is the toggle bit of node guarding, ignored
    /// ([`NmtState::from_raw`] takes the state alone).
    pub const fn from_heartbeat(v: u8) -> Option<Self> {
        Self::from_raw(v & 0x7F)
    }
}

/// The heartbeat (or boot-up, with [`NmtState::BootUp`]) frame of `node`.
pub fn heartbeat_frame(node: NodeId, state: NmtState) -> CanFrame {
    CanFrame::from_array(CobId::for_node(HEARTBEAT_FUNCTION, node), [state.raw()])
}

/// A decoded emergency message (CiA 301 section 7.2.7.3.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Emcy {
    /// The node that sent it.
    pub node: NodeId,
    /// Emergency error code (Table 21); 0x0000 = error reset or no error.
    pub code: u16,
    /// Error register 0x1001.
    pub register: u8,
    /// Manufacturer-specific error field.
    pub vendor: [u8; 5],
}

impl Emcy {
    /// Decodes an EMCY frame of `node`; `None` when shorter than the 8 bytes CiA 301 requires.
    pub fn decode(node: NodeId, data: &[u8]) -> Option<Self> {
        if data.len() < 8 {
            return None;
        }
        Some(Self {
            node,
            code: u16::from_le_bytes([data[0], data[1]]),
            register: data[2],
            vendor: [data[3], data[4], data[5], data[6], data[7]],
        })
    }
    /// The frame for this emergency.
    pub fn frame(&self) -> CanFrame {
        let c = self.code.to_le_bytes();
        let v = self.vendor;
        CanFrame::from_array(
            CobId::for_node(EMCY_FUNCTION, self.node),
            [c[0], c[1], self.register, v[0], v[1], v[2], v[3], v[4]],
        )
    }
    /// The error class of the code, CiA 301 Table 21.
    pub fn class(&self) -> &'static str {
        emcy_class(self.code)
    }
}

impl fmt::Display for Emcy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}: EMCY 0x{:04X} ({}), error register 0x{:02X}, vendor {:02X?}",
            self.node,
            self.code,
            self.class(),
            self.register,
            self.vendor
        )
    }
}

/// The error class of an emergency error code (CiA 301 Table 21, and the CiA 301 communication
/// codes 0x81xx / 0x82xx in detail).
pub fn emcy_class(code: u16) -> &'static str {
    match code {
        0x8110 => "CAN overrun (objects lost)",
        0x8120 => "CAN in error passive mode",
        0x8130 => "life guard or heartbeat error",
        0x8140 => "recovered from bus off",
        0x8150 => "CAN-ID collision",
        0x8210 => "PDO not processed due to length error",
        0x8220 => "PDO length exceeded",
        0x8240 => "unexpected SYNC data length",
        0x8250 => "RPDO timeout",
        _ => match code >> 8 {
            0x00 => "error reset or no error",
            0x10 => "generic error",
            0x20 => "current",
            0x21 => "current, device input side",
            0x22 => "current inside the device",
            0x23 => "current, device output side",
            0x30 => "voltage",
            0x31 => "mains voltage",
            0x32 => "voltage inside the device",
            0x33 => "output voltage",
            0x40 => "temperature",
            0x41 => "ambient temperature",
            0x42 => "device temperature",
            0x50 => "device hardware",
            0x60 => "device software",
            0x61 => "internal software",
            0x62 => "user software",
            0x63 => "data set",
            0x70 => "additional modules",
            0x80 => "monitoring",
            0x81 => "communication",
            0x82 => "protocol error",
            0x90 => "external error",
            0xF0 => "additional functions",
            0xFF => "device specific",
            _ => "reserved",
        },
    }
}

/// An SDO abort code (CiA 301 Table 22).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct AbortCode(pub u32);

impl AbortCode {
    /// Toggle bit not alternated.
    pub const TOGGLE_BIT: Self = Self(0x0503_0000);
    /// SDO protocol timed out.
    pub const TIMED_OUT: Self = Self(0x0504_0000);
    /// Client/server command specifier not valid or unknown.
    pub const BAD_COMMAND: Self = Self(0x0504_0001);
    /// Unsupported access to an object.
    pub const UNSUPPORTED_ACCESS: Self = Self(0x0601_0000);
    /// Attempt to read a write-only object.
    pub const WRITE_ONLY: Self = Self(0x0601_0001);
    /// Attempt to write a read-only object.
    pub const READ_ONLY: Self = Self(0x0601_0002);
    /// Object does not exist in the object dictionary.
    pub const NO_OBJECT: Self = Self(0x0602_0000);
    /// Object cannot be mapped to the PDO.
    pub const NOT_MAPPABLE: Self = Self(0x0604_0041);
    /// The number and length of the objects to be mapped would exceed the PDO length.
    pub const PDO_TOO_LONG: Self = Self(0x0604_0042);
    /// General parameter incompatibility.
    pub const PARAMETER_INCOMPATIBLE: Self = Self(0x0604_0043);
    /// Data type does not match, length of service parameter does not match.
    pub const LENGTH_MISMATCH: Self = Self(0x0607_0010);
    /// Sub-index does not exist.
    pub const NO_SUB: Self = Self(0x0609_0011);
    /// Invalid value for parameter (download only).
    pub const INVALID_VALUE: Self = Self(0x0609_0030);
    /// General error.
    pub const GENERAL: Self = Self(0x0800_0000);
    /// Data cannot be transferred or stored because of the present device state.
    pub const DEVICE_STATE: Self = Self(0x0800_0022);

    /// The text of CiA 301 Table 22 for this code.
    pub fn description(self) -> &'static str {
        match self.0 {
            0x0503_0000 => "toggle bit not alternated",
            0x0504_0000 => "SDO protocol timed out",
            0x0504_0001 => "client/server command specifier not valid or unknown",
            0x0504_0002 => "invalid block size",
            0x0504_0003 => "invalid sequence number",
            0x0504_0004 => "CRC error",
            0x0504_0005 => "out of memory",
            0x0601_0000 => "unsupported access to an object",
            0x0601_0001 => "attempt to read a write only object",
            0x0601_0002 => "attempt to write a read only object",
            0x0602_0000 => "object does not exist in the object dictionary",
            0x0604_0041 => "object cannot be mapped to the PDO",
            0x0604_0042 => {
                "the number and length of the objects to be mapped would exceed PDO length"
            }
            0x0604_0043 => "general parameter incompatibility reason",
            0x0604_0047 => "general internal incompatibility in the device",
            0x0606_0000 => "access failed due to a hardware error",
            0x0607_0010 => "data type does not match, length of service parameter does not match",
            0x0607_0012 => "data type does not match, length of service parameter too high",
            0x0607_0013 => "data type does not match, length of service parameter too low",
            0x0609_0011 => "sub-index does not exist",
            0x0609_0030 => "invalid value for parameter",
            0x0609_0031 => "value of parameter written too high",
            0x0609_0032 => "value of parameter written too low",
            0x0609_0036 => "maximum value is less than minimum value",
            0x060A_0023 => "resource not available: SDO connection",
            0x0800_0000 => "general error",
            0x0800_0020 => "data cannot be transferred or stored to the application",
            0x0800_0021 => {
                "data cannot be transferred or stored to the application because of local control"
            }
            0x0800_0022 => {
                "data cannot be transferred or stored to the application because of the present device state"
            }
            0x0800_0023 => {
                "object dictionary dynamic generation fails or no object dictionary is present"
            }
            0x0800_0024 => "no data available",
            _ => "unknown abort code",
        }
    }
}

impl fmt::Display for AbortCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "abort code 0x{:08X} ({})", self.0, self.description())
    }
}

/// Expedited SDO frames (CiA 301 section 7.2.4.3). Byte 0 is the command specifier; bytes 1..3
/// the index (LE) and sub-index; bytes 4..7 the data (LE, unused bytes 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sdo {
    /// Initiate download request, expedited, size indicated: ccs = 1, n = 4 - len, e = 1, s = 1.
    DownloadRequest {
        /// The object.
        object: ObjectIndex,
        /// Value bytes, little-endian.
        data: [u8; 4],
        /// 1..=4.
        len: u8,
    },
    /// Initiate download response: scs = 3 (0x60).
    DownloadResponse {
        /// The object.
        object: ObjectIndex,
    },
    /// Initiate upload request: ccs = 2 (0x40).
    UploadRequest {
        /// The object.
        object: ObjectIndex,
    },
    /// Initiate upload response, expedited: scs = 2, e = 1 (0x43/0x47/0x4B/0x4F, or 0x42 with
    /// the size not indicated, then 4 bytes are taken).
    UploadResponse {
        /// The object.
        object: ObjectIndex,
        /// Value bytes, little-endian.
        data: [u8; 4],
        /// 1..=4.
        len: u8,
    },
    /// A segmented (non-expedited) initiate upload response (scs = 2, e = 0): not supported by
    /// this client.
    UploadSegmented {
        /// The object.
        object: ObjectIndex,
    },
    /// Abort transfer: cs = 4 (0x80), u32 abort code.
    Abort {
        /// The object.
        object: ObjectIndex,
        /// The code.
        code: AbortCode,
    },
}

impl Sdo {
    /// Encodes on `cob` (0x600 + node for requests, 0x580 + node for responses).
    pub fn encode(&self, cob: CobId) -> CanFrame {
        let (cs, object, d) = match *self {
            Self::DownloadRequest { object, data, len } => {
                (0x23 | ((4 - len.clamp(1, 4)) << 2), object, data)
            }
            Self::DownloadResponse { object } => (0x60, object, [0; 4]),
            Self::UploadRequest { object } => (0x40, object, [0; 4]),
            Self::UploadResponse { object, data, len } => {
                (0x43 | ((4 - len.clamp(1, 4)) << 2), object, data)
            }
            Self::UploadSegmented { object } => (0x41, object, [0; 4]),
            Self::Abort { object, code } => (0x80, object, code.0.to_le_bytes()),
        };
        let i = object.index.to_le_bytes();
        CanFrame::from_array(cob, [cs, i[0], i[1], object.sub, d[0], d[1], d[2], d[3]])
    }

    /// Decodes a request (client to server) frame; `Err(object, code)` for one a server must abort.
    pub fn decode_request(data: &[u8]) -> Result<Self, (ObjectIndex, AbortCode)> {
        let (cs, object, d) =
            split(data).ok_or((ObjectIndex::new(0, 0), AbortCode::BAD_COMMAND))?;
        match cs >> 5 {
            // ccs 1: initiate download; expedited with size only.
            1 if cs & 0x03 == 0x03 => Ok(Self::DownloadRequest {
                object,
                data: d,
                len: 4 - ((cs >> 2) & 0x03),
            }),
            1 if cs & 0x02 == 0x02 => Ok(Self::DownloadRequest {
                object,
                data: d,
                len: 4,
            }),
            2 => Ok(Self::UploadRequest { object }),
            4 => Ok(Self::Abort {
                object,
                code: AbortCode(u32::from_le_bytes(d)),
            }),
            _ => Err((object, AbortCode::BAD_COMMAND)),
        }
    }

    /// Decodes a response (server to client) frame; `None` for an unknown command specifier.
    pub fn decode_response(data: &[u8]) -> Option<Self> {
        let (cs, object, d) = split(data)?;
        match cs >> 5 {
            3 => Some(Self::DownloadResponse { object }),
            2 if cs & 0x02 == 0 => Some(Self::UploadSegmented { object }),
            2 => Some(Self::UploadResponse {
                object,
                data: d,
                len: if cs & 0x01 == 0x01 {
                    4 - ((cs >> 2) & 0x03)
                } else {
                    4
                },
            }),
            4 => Some(Self::Abort {
                object,
                code: AbortCode(u32::from_le_bytes(d)),
            }),
            _ => None,
        }
    }

    /// The object the frame is about.
    pub fn object(&self) -> ObjectIndex {
        match *self {
            Self::DownloadRequest { object, .. }
            | Self::DownloadResponse { object }
            | Self::UploadRequest { object }
            | Self::UploadResponse { object, .. }
            | Self::UploadSegmented { object }
            | Self::Abort { object, .. } => object,
        }
    }
}

/// An SDO frame is always 8 bytes (CiA 301 section 7.2.4.3.3).
fn split(data: &[u8]) -> Option<(u8, ObjectIndex, [u8; 4])> {
    if data.len() != 8 {
        return None;
    }
    Some((
        data[0],
        ObjectIndex::new(u16::from_le_bytes([data[1], data[2]]), data[3]),
        [data[4], data[5], data[6], data[7]],
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sdo_response_round_trips() {
        let o = ObjectIndex::new(0x6061, 0);
        let cob = CobId::new(0x585).unwrap();
        for s in [
            Sdo::DownloadResponse { object: o },
            Sdo::UploadResponse {
                object: o,
                data: [8, 0, 0, 0],
                len: 1,
            },
            Sdo::Abort {
                object: o,
                code: AbortCode::NO_OBJECT,
            },
        ] {
            assert_eq!(Sdo::decode_response(s.encode(cob).data()), Some(s));
        }
        assert_eq!(
            Sdo::decode_response(&[0x41, 0x08, 0x10, 0, 20, 0, 0, 0]),
            Some(Sdo::UploadSegmented {
                object: ObjectIndex::new(0x1008, 0)
            })
        );
        assert_eq!(Sdo::decode_response(&[0x60, 0, 0]), None);
    }

    #[test]
    fn sdo_request_with_unknown_specifier_is_aborted_with_0x05040001() {
        let e = Sdo::decode_request(&[0xE0, 0x17, 0x10, 0, 0, 0, 0, 0]).unwrap_err();
        assert_eq!(e, (ObjectIndex::new(0x1017, 0), AbortCode::BAD_COMMAND));
    }

    #[test]
    fn emcy_short_frame_is_rejected_and_classes_are_named() {
        let n = NodeId::new(3).unwrap();
        assert!(Emcy::decode(n, &[0x10, 0x23, 0x02]).is_none());
        assert_eq!(emcy_class(0x2310), "current, device output side");
        assert_eq!(emcy_class(0x8130), "life guard or heartbeat error");
        assert_eq!(emcy_class(0x0000), "error reset or no error");
    }

    #[test]
    fn abort_code_text_is_from_table_22() {
        let s = AbortCode(0x0602_0000).to_string();
        assert_eq!(
            s,
            "abort code 0x06020000 (object does not exist in the object dictionary)"
        );
        assert_eq!(AbortCode(0x1234_5678).description(), "unknown abort code");
    }

    #[test]
    fn heartbeat_ignores_toggle_bit() {
        assert_eq!(NmtState::from_heartbeat(0x85), Some(NmtState::Operational));
        assert_eq!(NmtState::from_raw(0x85), None);
        assert_eq!(NmtState::from_heartbeat(0x03), None);
    }
}
