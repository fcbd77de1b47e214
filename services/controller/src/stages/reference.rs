//! The body reference pose: one pose (position advancing at v_w, level, fixed yaw) for every
//! stance foot, so the stance commands are one rigid motion of the body over its feet
//! (docs/model.md section 8.3). From the measured pose it ramps to the standing height over
//! `stand_up_time_s`; it is kept within `max_ref_error_m` of the measured body.

use husky_config::Config;
use ipc_types::LEGS;
use nalgebra::{UnitQuaternion, Vector3};

use super::Meas;
use crate::gait;

/// `controller.body_height_m`, `controller.stand_up_time_s`, `controller.safety.max_ref_error_m`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ReferenceParams {
    body_height: f64,
    stand_up_s: f64,
    max_ref_error: f64,
}

impl ReferenceParams {
    pub fn from_config(config: &Config) -> Self {
        let c = &config.controller;
        Self {
            body_height: c.body_height_m,
            stand_up_s: c.stand_up_time_s,
            max_ref_error: c.safety.max_ref_error_m,
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct StandRamp {
    t0: f64,
    p0: Vector3<f64>,
    q0: UnitQuaternion<f64>,
    p1: Vector3<f64>,
    q1: UnitQuaternion<f64>,
}

/// The reference stage (module docs).
#[derive(Debug, Clone)]
pub(crate) struct Reference {
    p: ReferenceParams,
    ramp: Option<StandRamp>,
    /// Reference position (world), m.
    pub p_ref: Vector3<f64>,
    /// Reference orientation.
    pub q_ref: UnitQuaternion<f64>,
    /// The ground level under the stance taken at the stand-up, m.
    pub ground_z: f64,
}

fn yaw_only(yaw: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(0.0, 0.0, yaw)
}

fn smooth(x: f64) -> f64 {
    gait::blend(x).0
}

impl Reference {
    pub fn new(p: ReferenceParams) -> Self {
        Self {
            p,
            ramp: None,
            p_ref: Vector3::zeros(),
            q_ref: UnitQuaternion::identity(),
            ground_z: 0.0,
        }
    }

    /// Stand up at `t0` (s): the ground under the feet at `anchors`, a ramp from the measured
    /// pose to level at the standing height.
    pub fn stand(&mut self, m: &Meas, anchors: &[Vector3<f64>; LEGS], t0: f64) {
        self.ground_z = anchors.iter().map(|a| a.z).sum::<f64>() / LEGS as f64;
        let target_q = yaw_only(m.yaw);
        let target_p = Vector3::new(m.p.x, m.p.y, self.ground_z + self.p.body_height);
        self.ramp = Some(StandRamp {
            t0,
            p0: m.p,
            q0: m.q,
            p1: target_p,
            q1: target_q,
        });
        self.p_ref = m.p;
        self.q_ref = m.q;
    }

    /// The stand-up ramp at `now` (s); true when there is none (any more).
    pub fn ramp(&mut self, now: f64) -> bool {
        if let Some(ramp) = self.ramp {
            let s = ((now - ramp.t0) / self.p.stand_up_s).clamp(0.0, 1.0);
            let b = smooth(s);
            self.p_ref = ramp.p0 + (ramp.p1 - ramp.p0) * b;
            self.q_ref = ramp.q0.slerp(&ramp.q1, b);
            if s >= 1.0 {
                self.ramp = None;
            }
        }
        self.ramp.is_none()
    }

    /// Advance the position with the applied velocity `v_w` (from `v_w_prev` of the last tick,
    /// trapezoid over the tick `ts`) while walking; then keep it near the measured body.
    pub fn follow(&mut self, m: &Meas, walking: Option<([f64; 2], [f64; 2])>, ts: f64) {
        if let Some((v_w, v_w_prev)) = walking {
            self.p_ref.x += 0.5 * (v_w[0] + v_w_prev[0]) * ts;
            self.p_ref.y += 0.5 * (v_w[1] + v_w_prev[1]) * ts;
            self.p_ref.z = self.ground_z + self.p.body_height;
        }
        if self.ramp.is_none() {
            // Keep the reference near the measured body so a slip does not wind up.
            for ax in 0..2 {
                let d = self.p_ref[ax] - m.p[ax];
                self.p_ref[ax] = m.p[ax] + d.clamp(-self.p.max_ref_error, self.p.max_ref_error);
            }
        }
    }
}
