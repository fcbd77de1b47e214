//! Types that cannot be wrong: node ids, COB-IDs, object-dictionary indices and CAN frames.
//!
//! CiA 301 section 7.2.2 (communication object identifiers): a node id is 1..127 (0 addresses
//! every node in NMT only); a COB-ID of the predefined connection set is a function code plus the
//! node id and fits the 11-bit identifier of a CAN 2.0A base frame (ISO 11898-1). An object is
//! addressed by a 16-bit index and an 8-bit sub-index (CiA 301 section 7.4).

use core::fmt;

/// Largest 11-bit identifier (ISO 11898-1 base frame format).
pub const MAX_STANDARD_ID: u16 = 0x7FF;

/// A CANopen node id, 1..127 (CiA 301 section 7.2.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct NodeId(u8);

impl NodeId {
    /// `Some` for 1..=127.
    pub const fn new(id: u8) -> Option<Self> {
        if id >= 1 && id <= 127 {
            Some(Self(id))
        } else {
            None
        }
    }
    /// The raw id.
    pub const fn get(self) -> u8 {
        self.0
    }
}

impl fmt::Display for NodeId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "node {}", self.0)
    }
}

/// An 11-bit CAN identifier as used for a CANopen communication object.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct CobId(u16);

impl CobId {
    /// `Some` for identifiers that fit 11 bits.
    pub const fn new(id: u16) -> Option<Self> {
        if id <= MAX_STANDARD_ID {
            Some(Self(id))
        } else {
            None
        }
    }
    /// Function code + node id; both fit 11 bits by construction (function codes are < 0x780).
    pub const fn for_node(function: u16, node: NodeId) -> Self {
        Self((function & 0x780) | node.0 as u16)
    }
    /// The raw identifier.
    pub const fn raw(self) -> u16 {
        self.0
    }
    /// The function code (bits 10..7), CiA 301 Table 43.
    pub const fn function(self) -> u16 {
        self.0 & 0x780
    }
    /// The node id part (bits 6..0), `None` when 0.
    pub const fn node(self) -> Option<NodeId> {
        NodeId::new((self.0 & 0x7F) as u8)
    }
}

/// A COB-ID from a constant of the standard; out-of-range values fail at compile time when used
/// in a `const` item (all uses in this crate are).
pub(crate) const fn cob(id: u16) -> CobId {
    assert!(id <= MAX_STANDARD_ID, "COB-ID must fit 11 bits");
    CobId(id)
}

impl fmt::Display for CobId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "0x{:03X}", self.0)
    }
}

/// An object-dictionary entry address: index and sub-index (CiA 301 section 7.4.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ObjectIndex {
    /// 16-bit index.
    pub index: u16,
    /// 8-bit sub-index.
    pub sub: u8,
}

impl ObjectIndex {
    /// `index:sub`.
    pub const fn new(index: u16, sub: u8) -> Self {
        Self { index, sub }
    }
    /// The PDO mapping entry value for this object with `bits` (CiA 301 section 7.4.8.3:
    /// index << 16 | sub << 8 | length in bits).
    pub const fn mapping(self, bits: u8) -> u32 {
        ((self.index as u32) << 16) | ((self.sub as u32) << 8) | bits as u32
    }
}

impl fmt::Display for ObjectIndex {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "0x{:04X}:{:02X}", self.index, self.sub)
    }
}

/// A classic CAN 2.0A data frame: 11-bit identifier and 0..8 data bytes.
///
/// Remote, error and extended (29-bit) frames are not CANopen traffic of this master; the
/// transports drop them and count them.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct CanFrame {
    id: CobId,
    len: u8,
    data: [u8; 8],
}

impl CanFrame {
    /// A frame with `data` (at most 8 bytes), `None` when longer.
    pub fn new(id: CobId, data: &[u8]) -> Option<Self> {
        if data.len() > 8 {
            return None;
        }
        let mut buf = [0u8; 8];
        buf[..data.len()].copy_from_slice(data);
        Some(Self {
            id,
            len: data.len() as u8,
            data: buf,
        })
    }
    /// A frame with exactly `N <= 8` bytes: cannot fail (checked at compile time).
    pub const fn from_array<const N: usize>(id: CobId, data: [u8; N]) -> Self {
        const { assert!(N <= 8) };
        let mut buf = [0u8; 8];
        let mut i = 0;
        while i < N {
            buf[i] = data[i];
            i += 1;
        }
        Self {
            id,
            len: N as u8,
            data: buf,
        }
    }
    /// The identifier.
    pub const fn id(&self) -> CobId {
        self.id
    }
    /// The data bytes.
    pub fn data(&self) -> &[u8] {
        &self.data[..self.len as usize]
    }
    /// Data length code (0..8).
    pub const fn dlc(&self) -> usize {
        self.len as usize
    }
}

impl fmt::Debug for CanFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} [{}]", self.id, self.len)?;
        for b in self.data() {
            write!(f, " {b:02X}")?;
        }
        Ok(())
    }
}

impl fmt::Display for CanFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(self, f)
    }
}

/// Frames a core wants sent, in order: a fixed-capacity queue, so a cycle never allocates.
///
/// A full outbox drops the frame and counts it in [`Outbox::dropped`].
#[derive(Debug, Clone)]
pub struct Outbox {
    frames: [CanFrame; OUTBOX_CAPACITY],
    len: usize,
    dropped: u64,
}

/// Frames an [`Outbox`] holds: a cycle of 12 drives is 1 SYNC + 12 RPDOs, plus one SDO or NMT
/// frame per drive during boot; 64 leaves room for several such bursts between drains.
pub const OUTBOX_CAPACITY: usize = 64;

impl Default for Outbox {
    fn default() -> Self {
        Self::new()
    }
}

impl Outbox {
    /// An empty outbox.
    pub const fn new() -> Self {
        const EMPTY: CanFrame = CanFrame::from_array(CobId(0), []);
        Self {
            frames: [EMPTY; OUTBOX_CAPACITY],
            len: 0,
            dropped: 0,
        }
    }
    /// Queues `frame`; drops and counts it when full.
    pub fn push(&mut self, frame: CanFrame) {
        if self.len < OUTBOX_CAPACITY {
            self.frames[self.len] = frame;
            self.len += 1;
        } else {
            self.dropped += 1;
        }
    }
    /// The queued frames, oldest first.
    pub fn frames(&self) -> &[CanFrame] {
        &self.frames[..self.len]
    }
    /// Number of queued frames.
    pub fn len(&self) -> usize {
        self.len
    }
    /// True when nothing is queued.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Forgets the queued frames (after they were sent).
    pub fn clear(&mut self) {
        self.len = 0;
    }
    /// Frames dropped because the outbox was full, since creation.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn node_id_range_is_1_to_127() {
        assert!(NodeId::new(0).is_none());
        assert_eq!(NodeId::new(1).map(NodeId::get), Some(1));
        assert_eq!(NodeId::new(127).map(NodeId::get), Some(127));
        assert!(NodeId::new(128).is_none());
    }

    #[test]
    fn cob_id_is_11_bits_and_splits_into_function_and_node() {
        assert!(CobId::new(0x800).is_none());
        let n = NodeId::new(5).unwrap();
        let c = CobId::for_node(0x580, n);
        assert_eq!(c.raw(), 0x585);
        assert_eq!(c.function(), 0x580);
        assert_eq!(c.node(), Some(n));
        assert_eq!(CobId::new(0x80).unwrap().node(), None);
    }

    #[test]
    fn frame_longer_than_8_bytes_is_refused() {
        let id = CobId::new(0x181).unwrap();
        assert!(CanFrame::new(id, &[0; 9]).is_none());
        let f = CanFrame::new(id, &[1, 2, 3]).unwrap();
        assert_eq!(f.data(), &[1, 2, 3]);
        assert_eq!(format!("{f}"), "0x181 [3] 01 02 03");
    }

    #[test]
    fn mapping_value_packs_index_sub_and_bits() {
        assert_eq!(ObjectIndex::new(0x6040, 0).mapping(16), 0x6040_0010);
        assert_eq!(ObjectIndex::new(0x607A, 0).mapping(32), 0x607A_0020);
    }

    #[test]
    fn outbox_drops_and_counts_when_full() {
        let mut o = Outbox::new();
        let f = CanFrame::from_array(CobId::new(0x80).unwrap(), []);
        for _ in 0..OUTBOX_CAPACITY + 3 {
            o.push(f);
        }
        assert_eq!(o.len(), OUTBOX_CAPACITY);
        assert_eq!(o.dropped(), 3);
        o.clear();
        assert!(o.is_empty());
    }
}
