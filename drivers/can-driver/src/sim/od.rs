//! The simulated drive's object dictionary: its entries, and the SDO server that reads and
//! writes them (with the side effects of a write, and the PDO mapping rules of CiA 301).

use super::{DEVICE_TYPE_SERVO, ELMO_VENDOR_ID, SimDrive, SimDriveParams};
use crate::cia301::{
    AbortCode, PDO_COB_INVALID, RPDO_COMM_BASE, RPDO_FUNCTION, RPDO_MAP_BASE, SDO_TX_FUNCTION, Sdo,
    TPDO_COMM_BASE, TPDO_FUNCTION, TPDO_MAP_BASE,
};
use crate::cia402::DriveState;
use crate::frame::{CobId, NodeId, ObjectIndex, Outbox};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Access {
    Ro,
    Rw,
}

#[derive(Debug, Clone, Copy)]
pub(super) struct Entry {
    pub(super) obj: ObjectIndex,
    pub(super) len: u8,
    pub(super) access: Access,
    pub(super) mappable: bool,
    pub(super) value: u32,
}

pub(super) const fn e(
    index: u16,
    sub: u8,
    len: u8,
    access: Access,
    mappable: bool,
    value: u32,
) -> Entry {
    Entry {
        obj: ObjectIndex::new(index, sub),
        len,
        access,
        mappable,
        value,
    }
}

pub(super) fn default_od(node: NodeId, p: &SimDriveParams) -> Vec<Entry> {
    use Access::{Ro, Rw};
    let n = u32::from(node.get());
    let mut od = vec![
        e(0x1000, 0, 4, Ro, false, DEVICE_TYPE_SERVO),
        e(0x1001, 0, 1, Ro, false, 0),
        e(0x1016, 0, 1, Ro, false, 1),
        e(0x1016, 1, 4, Rw, false, 0),
        e(0x1017, 0, 2, Rw, false, 0),
        e(0x1018, 0, 1, Ro, false, 4),
        e(0x1018, 1, 4, Ro, false, ELMO_VENDOR_ID),
        e(0x1018, 2, 4, Ro, false, 0x0001_0000),
        e(0x1018, 3, 4, Ro, false, 0x0001_0001),
        e(0x1018, 4, 4, Ro, false, 0x1000 + n),
        e(0x1029, 0, 1, Ro, false, 1),
        e(0x1029, 1, 1, Rw, false, 0),
    ];
    // PDO defaults: RPDO1/TPDO1 and ELMO's binary-interpreter RPDO2/TPDO2 valid, 3 and 4 not.
    for k in 0..4u16 {
        let invalid = if k >= 2 { PDO_COB_INVALID } else { 0 };
        let rcob = u32::from(RPDO_FUNCTION[k as usize]) + n;
        let tcob = u32::from(TPDO_FUNCTION[k as usize]) + n;
        od.push(e(RPDO_COMM_BASE + k, 0, 1, Ro, false, 2));
        od.push(e(RPDO_COMM_BASE + k, 1, 4, Rw, false, invalid | rcob));
        od.push(e(RPDO_COMM_BASE + k, 2, 1, Rw, false, 255));
        od.push(e(TPDO_COMM_BASE + k, 0, 1, Ro, false, 2));
        od.push(e(TPDO_COMM_BASE + k, 1, 4, Rw, false, invalid | tcob));
        od.push(e(TPDO_COMM_BASE + k, 2, 1, Rw, false, 255));
        let (rmap, tmap) = match k {
            0 => (0x6040_0010, 0x6041_0010),
            1 => (0x2012_0040, 0x2013_0040),
            _ => (0, 0),
        };
        od.push(e(RPDO_MAP_BASE + k, 0, 1, Rw, false, u32::from(k < 2)));
        od.push(e(TPDO_MAP_BASE + k, 0, 1, Rw, false, u32::from(k < 2)));
        for s in 1..=8u8 {
            let (r, t) = if s == 1 { (rmap, tmap) } else { (0, 0) };
            od.push(e(RPDO_MAP_BASE + k, s, 4, Rw, false, r));
            od.push(e(TPDO_MAP_BASE + k, s, 4, Rw, false, t));
        }
    }
    let pos = p.initial_position_counts as u32;
    od.extend([
        e(0x6007, 0, 2, Rw, false, 1),
        e(0x6040, 0, 2, Rw, true, 0),
        e(0x6041, 0, 2, Ro, true, 0),
        e(0x605A, 0, 2, Rw, false, 6),
        e(0x6060, 0, 1, Rw, false, 1),
        e(0x6061, 0, 1, Ro, false, 1),
        e(0x6064, 0, 4, Ro, true, pos),
        e(0x606C, 0, 4, Ro, true, 0),
        e(0x6071, 0, 2, Rw, true, 0),
        e(0x6075, 0, 4, Rw, false, 5000),
        e(0x6076, 0, 4, Rw, false, p.rated_torque_mnm),
        e(0x6077, 0, 2, Ro, true, 0),
        e(0x6078, 0, 2, Ro, true, 0),
        e(0x607A, 0, 4, Rw, true, pos),
        e(0x60B1, 0, 4, Rw, true, 0),
        e(0x60C2, 0, 1, Ro, false, 2),
        e(0x60C2, 1, 1, Rw, false, 1),
        e(0x60C2, 2, 1, Rw, false, (-3i8) as u8 as u32),
        e(0x60FF, 0, 4, Rw, true, 0),
    ]);
    od.sort_by_key(|e| e.obj);
    od
}

impl SimDrive {
    pub(super) fn find(&self, obj: ObjectIndex) -> Option<usize> {
        self.od.binary_search_by_key(&obj, |e| e.obj).ok()
    }

    pub(super) fn get(&self, obj: ObjectIndex) -> u32 {
        self.find(obj).map_or(0, |i| self.od[i].value)
    }

    pub(super) fn set(&mut self, obj: ObjectIndex, v: u32) {
        if let Some(i) = self.find(obj) {
            self.od[i].value = v;
        }
    }

    /// Writes `v` to `obj` as an SDO download or an RPDO would, with the object's side effects.
    pub(super) fn write(
        &mut self,
        obj: ObjectIndex,
        v: u32,
        len: u8,
        from_sdo: bool,
    ) -> Result<(), AbortCode> {
        let Some(i) = self.find(obj) else {
            return Err(if self.od.iter().any(|e| e.obj.index == obj.index) {
                AbortCode::NO_SUB
            } else {
                AbortCode::NO_OBJECT
            });
        };
        let ent = self.od[i];
        if ent.access == Access::Ro {
            return Err(AbortCode::READ_ONLY);
        }
        if from_sdo && len != ent.len {
            return Err(AbortCode::LENGTH_MISMATCH);
        }
        let mask = if ent.len >= 4 {
            u32::MAX
        } else {
            (1u32 << (8 * ent.len)) - 1
        };
        let v = v & mask;
        let idx = obj.index;
        let pdo_comm = (RPDO_COMM_BASE..RPDO_COMM_BASE + 4).contains(&idx)
            || (TPDO_COMM_BASE..TPDO_COMM_BASE + 4).contains(&idx);
        let pdo_map = (RPDO_MAP_BASE..RPDO_MAP_BASE + 4).contains(&idx)
            || (TPDO_MAP_BASE..TPDO_MAP_BASE + 4).contains(&idx);
        if pdo_comm && obj.sub == 1 {
            let valid_now = ent.value & PDO_COB_INVALID == 0;
            let valid_new = v & PDO_COB_INVALID == 0;
            if valid_now && valid_new && (ent.value & 0x7FF) != (v & 0x7FF) {
                return Err(AbortCode::INVALID_VALUE);
            }
        }
        if pdo_map {
            let comm = if idx >= TPDO_MAP_BASE {
                idx - TPDO_MAP_BASE + TPDO_COMM_BASE
            } else {
                idx - RPDO_MAP_BASE + RPDO_COMM_BASE
            };
            if self.get(ObjectIndex::new(comm, 1)) & PDO_COB_INVALID == 0 {
                return Err(AbortCode::PARAMETER_INCOMPATIBLE);
            }
            if obj.sub == 0 {
                if v > 8 {
                    return Err(AbortCode::PDO_TOO_LONG);
                }
                let mut bits = 0u32;
                for s in 1..=v as u8 {
                    bits += self.get(ObjectIndex::new(idx, s)) & 0xFF;
                }
                if bits > 64 {
                    return Err(AbortCode::PDO_TOO_LONG);
                }
            } else {
                if self.get(ObjectIndex::new(idx, 0)) != 0 {
                    return Err(AbortCode::PARAMETER_INCOMPATIBLE);
                }
                let target = ObjectIndex::new((v >> 16) as u16, (v >> 8) as u8);
                let bits = (v & 0xFF) as u8;
                match self.find(target) {
                    Some(t) if self.od[t].mappable && self.od[t].len * 8 == bits => {}
                    _ => return Err(AbortCode::NOT_MAPPABLE),
                }
            }
        }
        match (idx, obj.sub) {
            (0x6040, 0) => self.apply_controlword(v as u16),
            (0x607A, 0) if self.state == DriveState::OperationEnabled => {
                // A SYNC's set-points at the drive's cycle; any other write at once.
                let start = self.actuate_at_ns.unwrap_or(self.last_ns.unwrap_or(0));
                self.set_target(v as i32, start);
            }
            // CSP, CSV and CST are the cyclic modes an ELMO drive offers over CANopen.
            (0x6060, 0) if !matches!(v as u8 as i8, 8..=10) => {
                return Err(AbortCode::INVALID_VALUE);
            }
            (0x1016, 1) => self.consumer_last_ns = None,
            (0x1017, 0) => {
                if let Some(t) = self.last_ns {
                    self.next_heartbeat_ns = t + u64::from(v) * 1_000_000;
                }
            }
            _ => {}
        }
        self.od[i].value = v;
        Ok(())
    }

    pub(super) fn upload(&mut self, obj: ObjectIndex) -> Result<(u32, u8), AbortCode> {
        self.refresh_od();
        match self.find(obj) {
            Some(i) => Ok((self.od[i].value, self.od[i].len)),
            None if self.od.iter().any(|e| e.obj.index == obj.index) => Err(AbortCode::NO_SUB),
            None => Err(AbortCode::NO_OBJECT),
        }
    }

    pub(super) fn mapping(&self, map_index: u16) -> ([ObjectIndex; 8], [u8; 8], usize) {
        let n = (self.get(ObjectIndex::new(map_index, 0)) as usize).min(8);
        let mut objs = [ObjectIndex::new(0, 0); 8];
        let mut bits = [0u8; 8];
        for s in 0..n {
            let m = self.get(ObjectIndex::new(map_index, s as u8 + 1));
            objs[s] = ObjectIndex::new((m >> 16) as u16, (m >> 8) as u8);
            bits[s] = m as u8;
        }
        (objs, bits, n)
    }

    pub(super) fn on_sdo(&mut self, data: &[u8], out: &mut Outbox) {
        let cob = CobId::for_node(SDO_TX_FUNCTION, self.node);
        let resp = match Sdo::decode_request(data) {
            Ok(Sdo::DownloadRequest { object, data, len }) => {
                match self.write(object, u32::from_le_bytes(data), len, true) {
                    Ok(()) => Sdo::DownloadResponse { object },
                    Err(code) => Sdo::Abort { object, code },
                }
            }
            Ok(Sdo::UploadRequest { object }) => match self.upload(object) {
                Ok((v, len)) => Sdo::UploadResponse {
                    object,
                    data: v.to_le_bytes(),
                    len,
                },
                Err(code) => Sdo::Abort { object, code },
            },
            // The client gave up on a transfer: nothing to answer.
            Ok(_) => return,
            Err((object, code)) => Sdo::Abort { object, code },
        };
        self.send(out, resp.encode(cob));
    }
}
