//! The joint drives of the simulated plant (docs/model.md section 5, paper eq. (6)).
//!
//! Each joint is an ideal position loop, `q_ddot = Kp (q_ref - q) + Kd (qd_ref - q_dot)`, with
//! `Kp = w^2`, `Kd = 2 zeta w`, `w = 2 pi sim.drive_bandwidth_hz`, `zeta = sim.drive_damping_ratio`
//! (critically damped at the defaults). The legs are massless, so the ground load never slows a
//! drive: the 12 joints are a linear system of their own, independent of the body.
//!
//! - **Reference.** A command holds for one tick as a first-order hold: `q_ref(t) = q_cmd +
//!   qd_cmd (t - t_k)`, `qd_ref = qd_cmd` (a drive's interpolated-position mode). A controller
//!   that sends consistent (position, velocity) pairs is tracked without lag; with `qd_cmd = 0` it is
//!   a plain step.
//! - **CSP drives** (the simulated robot, `husky robot-sim`): the position reference is the
//!   drive's interpolated target, `q_ref(t) = q0 + s (t - t_k)` with `s` its rate, and the rate
//!   reference is the velocity offset the master sent, `qd_ref = v_ff` (0 when none is sent):
//!   `q_ddot = Kp (q_ref - q) + Kd (v_ff - q_dot)`. With `v_ff = s` this is the plant-sim loop
//!   above. Otherwise the error `e = q - q_ref` obeys `e_ddot = -Kp e - Kd e_dot + Kd (v_ff - s)`,
//!   whose constant forcing shifts the equilibrium to `e* = Kd (v_ff - s) / Kp`: a drive given
//!   no feed-forward lags a target moving at `s` by `2 zeta s / w` (the following error of a
//!   position loop). Advanced exactly as `e* + exp(A tau) (e - e*, e_dot)`. `torque_ff` has no meaning for an ideal position loop on a massless leg and is
//!   ignored. `JointMode::Hold`, `JointMode::EStop` (and an unknown mode) hold the positions latched when the
//!   hold began.
//! - **Integration.** The tracking error `e = q - q_ref` obeys `e_ddot = -Kp e - Kd e_dot`, so the
//!   plant advances it exactly with the matrix exponential `exp(A tau)`, precomputed for the half
//!   and the full sub-step. The body's RK4 samples the joints at its stage times from this exact
//!   solution, which keeps the body integration fourth order (RK4 on a time-varying input).
//! - **Limits.** Position (config joint ranges) and rate (`max_joint_rate_rad_s`) limits are
//!   enforced by projection at every sample: a joint past a limit is put on it with its outward
//!   velocity removed, and the rate is clamped. This is first order while a limit is active
//!   (it is an inequality, not smooth dynamics); a reference outside the range is clamped into it
//!   first, as a drive's software limits would.

use husky_model::{JOINTS, JOINTS_PER_LEG, Params};
use nalgebra::Matrix2;

/// The 12 drive loops and their exact discretisation for one sub-step.
#[derive(Debug, Clone)]
pub(crate) struct Drives {
    /// `exp(A h/2)`.
    phi_half: Matrix2<f64>,
    /// `exp(A h)`.
    phi_full: Matrix2<f64>,
    /// `Kd / Kp`: the equilibrium error per unit of `v_ff - s`.
    kd_over_kp: f64,
    q_min: [f64; JOINTS],
    q_max: [f64; JOINTS],
    rate_max: f64,
}

/// Joint positions and rates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct JointSample {
    pub q: [f64; JOINTS],
    pub qd: [f64; JOINTS],
}

/// The reference of one tick: `q_ref(t) = q0 + qd (t - t_k)`, rate reference `ff`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Reference {
    pub q0: [f64; JOINTS],
    pub qd: [f64; JOINTS],
    pub ff: [f64; JOINTS],
}

impl Drives {
    pub(crate) fn new(params: &Params, bandwidth_hz: f64, damping_ratio: f64, h: f64) -> Drives {
        let w = 2.0 * core::f64::consts::PI * bandwidth_hz;
        let kp = w * w;
        let kd = 2.0 * damping_ratio * w;
        let a = Matrix2::new(0.0, 1.0, -kp, -kd);
        let mut q_min = [0.0; JOINTS];
        let mut q_max = [0.0; JOINTS];
        for j in 0..JOINTS {
            let [lo, hi] = params.joint_range[j % JOINTS_PER_LEG];
            q_min[j] = lo;
            q_max[j] = hi;
        }
        Drives {
            phi_half: (a * (0.5 * h)).exp(),
            phi_full: (a * h).exp(),
            kd_over_kp: kd / kp,
            q_min,
            q_max,
            rate_max: params.max_joint_rate,
        }
    }

    /// The reference clamped into the joint ranges and rate limit.
    pub(crate) fn clamp_reference(&self, r: &Reference) -> Reference {
        let mut out = *r;
        for j in 0..JOINTS {
            out.q0[j] = r.q0[j].clamp(self.q_min[j], self.q_max[j]);
            out.qd[j] = r.qd[j].clamp(-self.rate_max, self.rate_max);
            out.ff[j] = r.ff[j].clamp(-self.rate_max, self.rate_max);
        }
        out
    }

    /// The joints `h/2` (into `mid`) and `h` (into `end`) after `x`, which is at time `t` since
    /// the tick's command; both projected onto the limits.
    #[inline(always)]
    pub(crate) fn advance(
        &self,
        x: &JointSample,
        r: &Reference,
        t: f64,
        h: f64,
        mid: &mut JointSample,
        end: &mut JointSample,
    ) {
        let (p, f) = (&self.phi_half, &self.phi_full);
        let (p00, p01, p10, p11) = (p[(0, 0)], p[(0, 1)], p[(1, 0)], p[(1, 1)]);
        let (f00, f01, f10, f11) = (f[(0, 0)], f[(0, 1)], f[(1, 0)], f[(1, 1)]);
        let (tm, te) = (t + 0.5 * h, t + h);
        // Local arrays: nothing can alias them, so the loops vectorise.
        let (x_q, x_qd, q0, qd0, ff) = (x.q, x.qd, r.q0, r.qd, r.ff);
        let c = self.kd_over_kp;
        let mut m = JointSample {
            q: [0.0; JOINTS],
            qd: [0.0; JOINTS],
        };
        let mut n = m;
        for j in 0..JOINTS {
            // The equilibrium error (exactly 0 when ff == qd, the plant-sim reference).
            let es = c * (ff[j] - qd0[j]);
            let e = x_q[j] - (q0[j] + qd0[j] * t) - es;
            let ed = x_qd[j] - qd0[j];
            m.q[j] = q0[j] + qd0[j] * tm + (es + (p00 * e + p01 * ed));
            m.qd[j] = qd0[j] + (p10 * e + p11 * ed);
            n.q[j] = q0[j] + qd0[j] * te + (es + (f00 * e + f01 * ed));
            n.qd[j] = qd0[j] + (f10 * e + f11 * ed);
        }
        self.project(&mut m);
        self.project(&mut n);
        *mid = m;
        *end = n;
    }

    /// Projection onto the limits, branch-free: a joint past a limit is put on it and loses its
    /// outward rate; every rate is clamped to the rate limit.
    #[inline(always)]
    fn project(&self, x: &mut JointSample) {
        for j in 0..JOINTS {
            let q = x.q[j];
            let qd = x.qd[j].max(-self.rate_max).min(self.rate_max);
            let qd = if q >= self.q_max[j] { qd.min(0.0) } else { qd };
            let qd = if q <= self.q_min[j] { qd.max(0.0) } else { qd };
            x.q[j] = q.max(self.q_min[j]).min(self.q_max[j]);
            x.qd[j] = qd;
        }
    }

    /// Whether joint `j` is at one of its position limits.
    pub(crate) fn at_limit(&self, j: usize, q: f64) -> bool {
        q <= self.q_min[j] || q >= self.q_max[j]
    }
}
