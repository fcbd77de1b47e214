//! The legs' kinematics at one time, as the body's rate function reads them: feet and their
//! velocities relative to the body, structure of arrays so that the four feet vectorise.

use husky_model::kinematics::{LegTrig, leg_offset_jacobian, leg_offset_trig};
use husky_model::{JOINTS, LEGS, Params};
use nalgebra::Vector3;

use crate::drive::JointSample;
use crate::trig;

/// Leg kinematics sampled at one time, structure of arrays (`[axis][leg]`): feet in the body
/// frame and their velocities relative to the body.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Kin {
    pub(crate) r: [[f64; LEGS]; 3],
    pub(crate) rd: [[f64; LEGS]; 3],
}

impl Kin {
    #[inline(always)]
    pub(crate) fn fill(&mut self, params: &Params, trig: &[LegTrig; LEGS], qd: &[f64; JOINTS]) {
        for i in 0..LEGS {
            let (d, j) = leg_offset_jacobian(params.l1, params.l2, &trig[i]);
            let rd = j * Vector3::new(qd[3 * i], qd[3 * i + 1], qd[3 * i + 2]);
            for a in 0..3 {
                self.r[a][i] = params.hip[i][a] + d[a];
                self.rd[a][i] = rd[a];
            }
        }
    }

    /// The feet alone (`r`); `rd` keeps what it held. For the stick-slip step's midpoint, whose
    /// kick reads only the feet's heights there.
    #[inline(always)]
    pub(crate) fn fill_feet(&mut self, params: &Params, trig: &[LegTrig; LEGS]) {
        for i in 0..LEGS {
            let d = leg_offset_trig(params.l1, params.l2, &trig[i]);
            for a in 0..3 {
                self.r[a][i] = params.hip[i][a] + d[a];
            }
        }
    }

    pub(crate) fn new(params: &Params, trig: &[LegTrig; LEGS], qd: &[f64; JOINTS]) -> Kin {
        let mut k = Kin::default();
        k.fill(params, trig, qd);
        k
    }

    pub(crate) fn foot(&self, i: usize) -> Vector3<f64> {
        Vector3::new(self.r[0][i], self.r[1][i], self.r[2][i])
    }

    pub(crate) fn foot_rate(&self, i: usize) -> Vector3<f64> {
        Vector3::new(self.rd[0][i], self.rd[1][i], self.rd[2][i])
    }
}

/// One value per leg.
pub(crate) type Lanes = [f64; LEGS];

/// The joints at one time, with what the body's rate function needs of them.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LegSample {
    pub(crate) joints: JointSample,
    pub(crate) trig: [LegTrig; LEGS],
    pub(crate) kin: Kin,
}

impl LegSample {
    pub(crate) fn exact(params: &Params, joints: JointSample) -> LegSample {
        let trig = trig::exact(&joints.q);
        let kin = Kin::new(params, &trig, &joints.qd);
        LegSample { joints, trig, kin }
    }
}

#[cfg(test)]
mod tests {
    use husky_config::Config;

    use super::*;

    #[test]
    fn lane_kinematics_are_the_model_kinematics() {
        let params = Params::from_config(&Config::defaults());
        let mut q = [0.0; JOINTS];
        let mut qd = [0.0; JOINTS];
        for j in 0..JOINTS {
            q[j] = [0.3, -0.6, 1.2][j % 3] + 0.05 * j as f64;
            qd[j] = 1.5 - 0.3 * j as f64;
        }
        let kin = Kin::new(&params, &trig::exact(&q), &qd);
        let mut feet = Kin::default();
        feet.fill_feet(&params, &trig::exact(&q));
        assert_eq!(feet.r, kin.r, "the feet alone are the same bits");
        for i in 0..LEGS {
            let ql = [q[3 * i], q[3 * i + 1], q[3 * i + 2]];
            let qdl = [qd[3 * i], qd[3 * i + 1], qd[3 * i + 2]];
            let r = params.foot_in_body(i, ql);
            let rd = params.foot_velocity_in_body(i, ql, qdl);
            assert!((kin.foot(i) - r).norm() < 1e-15, "{i}");
            assert!((kin.foot_rate(i) - rd).norm() < 1e-14, "{i}");
        }
    }
}
