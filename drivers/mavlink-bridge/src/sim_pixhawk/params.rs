//! The firmware's parameter table (PX4 or ArduPilot defaults) and the PARAM_SET / PARAM_VALUE
//! side of the simulated Pixhawk.

use husky_config::MavBackend;
use mavlink::dialects::common::*;
use mavlink::types::CharArray;

use super::{MAX_SIM_PARAMS, SimPixhawk};

/// One parameter of the firmware's table.
#[derive(Debug, Clone, Copy)]
pub(super) struct SimParam {
    pub(super) id: [u8; 16],
    pub(super) ty: MavParamType,
    /// The value as a number (6 for the integer 6).
    pub(super) value: f32,
}

fn id16(name: &str) -> [u8; 16] {
    let mut id = [0u8; 16];
    let n = name.len().min(16);
    id[..n].copy_from_slice(&name.as_bytes()[..n]);
    id
}

/// Ids compare up to the first NUL (a 16-character id has none).
fn same_id(a: &[u8; 16], b: &[u8; 16]) -> bool {
    let len = |x: &[u8; 16]| x.iter().position(|c| *c == 0).unwrap_or(16);
    a[..len(a)] == b[..len(b)]
}

/// The firmware defaults (PX4 v1.14 parameter reference; ArduPilot Copter 4.5), as the fake
/// autopilot of the tests has them.
pub(super) fn default_params(backend: MavBackend) -> ([SimParam; MAX_SIM_PARAMS], usize) {
    use MavParamType::*;
    let p = |name: &str, ty, value| SimParam {
        id: id16(name),
        ty,
        value,
    };
    let none = p("", MAV_PARAM_TYPE_INT32, 0.0);
    let mut t = [none; MAX_SIM_PARAMS];
    let list: &[SimParam] = match backend {
        MavBackend::Px4 => &[
            p("NAV_DLL_ACT", MAV_PARAM_TYPE_INT32, 0.0),
            p("COM_DL_LOSS_T", MAV_PARAM_TYPE_INT32, 10.0),
            p("COM_DLL_EXCEPT", MAV_PARAM_TYPE_INT32, 0.0),
            p("COM_FAIL_ACT_T", MAV_PARAM_TYPE_REAL32, 5.0),
            p("COM_PREARM_MODE", MAV_PARAM_TYPE_INT32, 1.0),
        ],
        MavBackend::Ardupilot => &[
            p("SYSID_MYGCS", MAV_PARAM_TYPE_INT16, 255.0),
            p("RC_OVERRIDE_TIME", MAV_PARAM_TYPE_REAL32, 3.0),
            p("FS_THR_ENABLE", MAV_PARAM_TYPE_INT8, 1.0),
            p("SERVO_RC_FS_MSK", MAV_PARAM_TYPE_INT32, 0.0),
        ],
    };
    t[..list.len()].copy_from_slice(list);
    (t, list.len())
}

// Indices into the tables of `default_params`.
pub(super) const PX4_NAV_DLL_ACT: usize = 0;
pub(super) const PX4_COM_DL_LOSS_T: usize = 1;
pub(super) const PX4_COM_FAIL_ACT_T: usize = 3;
pub(super) const PX4_COM_PREARM_MODE: usize = 4;
pub(super) const AP_SYSID_MYGCS: usize = 0;
pub(super) const AP_RC_OVERRIDE_TIME: usize = 1;
pub(super) const AP_FS_THR_ENABLE: usize = 2;
pub(super) const AP_SERVO_RC_FS_MSK: usize = 3;

impl SimPixhawk {
    /// A parameter's value (as a number), `None` when the firmware table has no such name.
    pub fn param(&self, name: &str) -> Option<f32> {
        self.find_param(&id16(name)).map(|i| self.params[i].value)
    }

    /// Sets a parameter as if it had been stored before boot (tests: another firmware default).
    /// Returns false for an unknown name.
    pub fn set_param(&mut self, name: &str, value: f32) -> bool {
        match self.find_param(&id16(name)) {
            Some(i) => {
                self.params[i].value = value;
                true
            }
            None => false,
        }
    }

    pub(super) fn find_param(&self, id: &[u8; 16]) -> Option<usize> {
        self.params[..self.n_params]
            .iter()
            .position(|p| same_id(&p.id, id))
    }

    pub(super) fn p(&self, i: usize) -> f32 {
        self.params[i].value
    }

    /// The number a PARAM_SET value stands for, in the firmware's encoding of the parameter's type.
    pub(super) fn decode_param(&self, i: usize, raw: f32) -> f32 {
        let ty = self.params[i].ty;
        if ty == MavParamType::MAV_PARAM_TYPE_REAL32 {
            return raw;
        }
        match self.cfg.backend {
            MavBackend::Px4 => crate::params::decode(MavBackend::Px4, raw, ty),
            MavBackend::Ardupilot => raw.round(),
        }
    }

    pub(super) fn send_param(&mut self, i: usize, now_ns: u64) {
        let p = self.params[i];
        let raw = match (self.cfg.backend, p.ty) {
            (_, MavParamType::MAV_PARAM_TYPE_REAL32) => p.value,
            // PX4 is bytewise: the integer's bytes in the float field.
            (MavBackend::Px4, _) => f32::from_bits((p.value as i32) as u32),
            (MavBackend::Ardupilot, _) => p.value,
        };
        let msg = MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: raw,
            param_count: self.n_params as u16,
            param_index: i as u16,
            param_id: CharArray::new(p.id),
            param_type: p.ty,
        });
        self.send(&msg, now_ns);
    }
}
