//! The legs' kinematics at one time, as the body's rate function reads them: feet and their
//! velocities relative to the body, structure of arrays so that the four feet vectorise.

use husky_model::kinematics::{LegTrig, leg_offset_jacobian};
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

    /// The feet alone (`r`) as the mean of `a`'s and `b`'s; `rd` keeps what it held. For the
    /// stick-slip step's midpoint, whose kick reads only the feet there.
    #[inline(always)]
    pub(crate) fn mean_feet(&mut self, a: &Kin, b: &Kin) {
        for ax in 0..3 {
            self.r[ax] = core::array::from_fn(|i| 0.5 * (a.r[ax][i] + b.r[ax][i]));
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
        for i in 0..LEGS {
            let ql = [q[3 * i], q[3 * i + 1], q[3 * i + 2]];
            let qdl = [qd[3 * i], qd[3 * i + 1], qd[3 * i + 2]];
            let r = params.foot_in_body(i, ql);
            let rd = params.foot_velocity_in_body(i, ql, qdl);
            assert!((kin.foot(i) - r).norm() < 1e-15, "{i}");
            assert!((kin.foot_rate(i) - rd).norm() < 1e-14, "{i}");
        }
    }

    #[test]
    fn the_mean_of_a_substeps_feet_is_its_midpoints_to_second_order() {
        // A stick-slip sub-step (0.25 ms) of joints moving at up to 1.8 rad/s: the feet's mean
        // is the midpoint's feet to `|r''| h^2 / 8` (2e-8 m), while either end is ~1e-5 m
        // away, and halving the sub-step quarters the error.
        let params = Params::from_config(&Config::defaults());
        let qd = [0.0; JOINTS];
        let kin = |q: &[f64; JOINTS]| Kin::new(&params, &trig::exact(q), &qd);
        let errors = |h: f64| {
            let (mut q0, mut q1, mut qm) = ([0.0; JOINTS], [0.0; JOINTS], [0.0; JOINTS]);
            for j in 0..JOINTS {
                qm[j] = [0.3, -0.6, 1.2][j % 3] + 0.05 * j as f64;
                let rate = 1.5 - 0.3 * j as f64;
                q0[j] = qm[j] - 0.5 * h * rate;
                q1[j] = qm[j] + 0.5 * h * rate;
            }
            let (a, b, m) = (kin(&q0), kin(&q1), kin(&qm));
            let mut mean = Kin::default();
            mean.mean_feet(&a, &b);
            let (mut err, mut end) = (0.0f64, f64::INFINITY);
            for i in 0..LEGS {
                err = err.max((mean.foot(i) - m.foot(i)).norm());
                end = end.min((a.foot(i) - m.foot(i)).norm());
            }
            (err, end)
        };
        let (err, end) = errors(2.5e-4);
        let (half, _) = errors(1.25e-4);
        assert!(err < 3e-8 && end > 5e-6, "{err:e} m, the ends {end:e} m");
        let ratio = err / half;
        assert!(
            (3.5..4.5).contains(&ratio),
            "order: {err:e} / {half:e} = {ratio}"
        );
    }
}
