//! The ERG stage: the governor on v_w ([`crate::erg`]) while walking, with the prediction's
//! start state from this tick's measurement, thrust, tracking error and gait schedule.

use husky_config::Config;
use ipc_types::LEGS;
use nalgebra::Vector3;

use super::Meas;
use super::gait::GaitStage;
use super::reference::Reference;
use crate::erg::{Erg, ErgParams, PredState};
use crate::observer::thrust_wrench;

/// The ERG stage (module docs).
#[derive(Debug, Clone)]
pub(crate) struct ErgStage {
    erg: Erg,
    /// The last update's smallest predicted margin, N (+inf when not walking).
    pub margin: f64,
    /// The last update's dynamic safety margin Delta, m/s^2 (0 when not walking).
    pub delta: f64,
}

impl ErgStage {
    /// From `controller.erg` (`enabled = false`: r is applied directly).
    pub fn from_config(config: &Config) -> Self {
        Self {
            erg: Erg::new(
                ErgParams::from_config(config),
                config.controller.erg.enabled,
            ),
            margin: f64::INFINITY,
            delta: 0.0,
        }
    }

    /// The applied reference v_w.
    pub fn v_w(&self) -> [f64; 2] {
        self.erg.v_w()
    }

    /// v_w back to zero (a new plant, a stand-up, the end of the gait).
    pub fn reset(&mut self) {
        self.erg.reset([0.0, 0.0]);
    }

    /// Not walking: v_w zero, no margin.
    pub fn rest(&mut self) {
        self.reset();
        self.idle();
    }

    /// Not controlling: no margin (v_w kept).
    pub fn idle(&mut self) {
        self.margin = f64::INFINITY;
        self.delta = 0.0;
    }

    /// One update toward `r` from the prediction's start state `pred`.
    pub fn govern(&mut self, pred: &PredState, r: [f64; 2]) {
        let out = self.erg.update(pred, r);
        self.margin = out.margin;
        self.delta = out.delta;
    }
}

/// The prediction's start state: the measured body, the tracking error, the thrust of this
/// tick (`thruster`: body positions of the EDFs) and the gait's feet.
pub(crate) fn prediction(
    m: &Meas,
    thrust: &[f64; 4],
    thruster: &[Vector3<f64>; 4],
    gait: &GaitStage,
    reference: &Reference,
    r_cmd: &[Vector3<f64>; LEGS],
) -> PredState {
    let e = stance_tracking_error(m, gait, reference, r_cmd);
    let tw = thrust_wrench(&m.q, thruster, thrust);
    PredState {
        p: m.p,
        v: [m.v.x, m.v.y],
        e,
        thrust_force: Vector3::new(tw[0], tw[1], tw[2]),
        thrust_moment: m.q * Vector3::new(tw[3], tw[4], tw[5]),
        feet: gait.pred_feet(),
    }
}

/// The ERG's tracking error E (docs/model.md section 9): how far the stance legs have yet to
/// carry the body: the mean over the stance feet of `R r_meas - R_ref r_cmd` (the measured foot
/// vector in the world less the one its last command puts under the reference pose,
/// horizontal), which is `(p_ref - p) + (foot - anchor)`. With every anchor exactly under its
/// foot this is `p_ref - p` (the pitch of the body rocking on the ground included); unlike
/// `p_ref - p` it does not count an offset the anchors were taken with (a touchdown anchor is
/// the swing command in the reference frame, so a reference running ahead of the body, as
/// after a raw step of r, carries into the anchors and stays there without loading any foot).
fn stance_tracking_error(
    m: &Meas,
    gait: &GaitStage,
    reference: &Reference,
    r_cmd: &[Vector3<f64>; LEGS],
) -> [f64; 2] {
    let mut e = [0.0; 2];
    let mut n = 0.0;
    for leg in 0..LEGS {
        if gait.swing[leg].is_some() {
            continue;
        }
        let d = m.q * m.r_body[leg] - reference.q_ref * r_cmd[leg];
        e[0] += d.x;
        e[1] += d.y;
        n += 1.0;
    }
    if n > 0.0 {
        [e[0] / n, e[1] / n]
    } else {
        [reference.p_ref.x - m.p.x, reference.p_ref.y - m.p.y]
    }
}
