//! Fixed-step classical Runge-Kutta (RK4) for the rigid body, with the orientation kept on the
//! unit quaternion sphere (docs/model.md section 7; the paper integrates with RK4).
//!
//! The quaternion is integrated as `q_dot = q (x) [0, w] / 2` in R^4 and renormalised: every
//! stage state is normalised before its rate is evaluated, and the step's result is normalised
//! again. Since `q . q_dot = 0`, a stage `q + c h k` leaves the sphere only by `O(h^2)` along `q`
//! itself, which normalising removes without touching the rotation, so the step keeps RK4's
//! fourth order. Never Euler angles.
//!
//! The caller's rate function is told which stage it evaluates (`0..4`, at times
//! `t + RK4_NODES[stage] h`) so that it can use inputs sampled at those times (the plant's leg
//! kinematics) and accumulate quadratures with [`RK4_WEIGHTS`] (the plant's foot impulses:
//! `sum_stages w_s f_s h` is exactly the impulse the step applies to the momentum).

use nalgebra::UnitQuaternion;

use crate::dynamics::{BodyRate, BodyState};

/// Stage times as fractions of the step: `c = [0, 1/2, 1/2, 1]`.
pub const RK4_NODES: [f64; 4] = [0.0, 0.5, 0.5, 1.0];
/// Stage weights: `b = [1/6, 1/3, 1/3, 1/6]`.
pub const RK4_WEIGHTS: [f64; 4] = [1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0];

/// `s + h r` with the quaternion renormalised.
#[inline(always)]
pub fn advance(s: &BodyState, r: &BodyRate, h: f64) -> BodyState {
    BodyState {
        p: s.p + r.p * h,
        v: s.v + r.v * h,
        q: UnitQuaternion::new_normalize(s.q.quaternion() + r.q * h),
        w: s.w + r.w * h,
    }
}

/// One RK4 step of length `h`. `rate(stage, state)` returns the state's derivative at stage
/// `stage` (time `t + RK4_NODES[stage] h`).
#[inline(always)]
pub fn rk4_step<F>(s: &BodyState, h: f64, mut rate: F) -> BodyState
where
    F: FnMut(usize, &BodyState) -> BodyRate,
{
    let k1 = rate(0, s);
    let k2 = rate(1, &advance(s, &k1, 0.5 * h));
    let k3 = rate(2, &advance(s, &k2, 0.5 * h));
    let k4 = rate(3, &advance(s, &k3, h));
    let [b1, b2, b3, b4] = RK4_WEIGHTS;
    let sum = BodyRate {
        p: k1.p * b1 + k2.p * b2 + k3.p * b3 + k4.p * b4,
        v: k1.v * b1 + k2.v * b2 + k3.v * b3 + k4.v * b4,
        q: k1.q * b1 + k2.q * b2 + k3.q * b3 + k4.q * b4,
        w: k1.w * b1 + k2.w * b2 + k3.w * b3 + k4.w * b4,
    };
    advance(s, &sum, h)
}
