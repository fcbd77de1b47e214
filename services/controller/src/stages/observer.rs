//! The observer stage: the momentum observer ([`crate::observer`]) with its force split over
//! the feet that carry load ([`crate::contact`]; the gait's stance when no joint torques are
//! reported), the constrained-model baseline ([`crate::constrained`]) on the feet the gait takes
//! to be on the ground (the paper's), and the contacts the estimator gets from them.

use husky_config::Config;
use husky_model::Params;
use ipc_types::{GrfEstimate, LEGS};
use nalgebra::{Vector3, Vector6};

use super::Meas;
use crate::constrained::ConstrainedModel;
use crate::contact::{ContactDetector, ContactParams};
use crate::observer::{MomentumObserver, thrust_wrench};

/// The observer's forces are trusted once it has settled (its error halves every tick).
const OBSERVER_SETTLE_TICKS: u32 = 10;

/// The observer stage (module docs).
#[derive(Debug, Clone)]
pub(crate) struct ObserverStage {
    observer: MomentumObserver,
    constrained: ConstrainedModel,
    loaded: ContactDetector,
    contact_threshold: f64,
    /// Observer updates since its last reset, and its last per-foot normal forces.
    ticks: u32,
    fz: [f64; LEGS],
    /// The thrust commanded for the interval up to the next update, N.
    thrust_prev: [f64; 4],
}

impl ObserverStage {
    /// From `controller.observer`, the rate and the robot's mass and inertia.
    pub fn from_config(config: &Config, params: &Params) -> Self {
        let c = &config.controller;
        Self {
            observer: MomentumObserver::new(
                c.observer.gain,
                1.0 / c.rate_hz,
                params.mass,
                params.inertia,
                params.gravity,
            ),
            constrained: ConstrainedModel::new(
                params.mass,
                &Vector3::from(config.robot.inertia_kg_m2),
            ),
            loaded: ContactDetector::new(ContactParams::from_config(config)),
            contact_threshold: c.observer.contact_threshold_n,
            ticks: 0,
            fz: [0.0; LEGS],
            thrust_prev: [0.0; 4],
        }
    }

    /// Re-initialise the observer (a new plant, a stand-up).
    pub fn reset(&mut self) {
        self.observer.reset();
        self.loaded.reset();
        self.ticks = 0;
    }

    /// The feet in contact for the estimator: the gait's `stance_mask` less the feet the settled
    /// observer sees carrying no more than `contact_threshold_n`.
    pub fn contacts(&self, stance_mask: u32) -> u32 {
        let mut contact = stance_mask;
        if self.ticks >= OBSERVER_SETTLE_TICKS {
            for leg in 0..LEGS {
                if self.fz[leg] <= self.contact_threshold {
                    contact &= !(1 << leg);
                }
            }
        }
        contact
    }

    /// One tick: with this tick's measurement (`None`: not controlling, re-initialise) the
    /// estimates into `grf`, the observer's split over the loaded feet, the constrained model
    /// on the gait's stance `mask`; `thrust` is commanded from now on
    /// (`thruster`: body positions of the EDFs).
    pub fn step(
        &mut self,
        m: Option<&Meas>,
        thruster: &[Vector3<f64>; 4],
        mask: u32,
        thrust: &[f64; 4],
        grf: &mut GrfEstimate,
    ) {
        let Some(m) = m else {
            self.reset();
            self.thrust_prev = [0.0; 4];
            return;
        };
        // The thrust applied since the last tick, the velocities now.
        let u_t = thrust_wrench(&m.q, thruster, &self.thrust_prev);
        let r = self.observer.update(&m.v, &m.w, &u_t);
        let loaded = self.loaded.update(m.normal_force.as_ref(), mask);
        let f_obs = self.observer.foot_forces(&m.q, &m.r_body, loaded);
        let h = self.observer.bias(&m.w);
        let v6 = Vector6::new(m.v.x, m.v.y, m.v.z, m.w.x, m.w.y, m.w.z);
        let f_con = self
            .constrained
            .estimate(&m.q, &m.r_body, mask, &u_t, &h, &v6);
        grf.observer_wrench = [r[0], r[1], r[2], r[3], r[4], r[5]];
        for i in 0..LEGS {
            grf.observer_force[i] = [f_obs[i].x, f_obs[i].y, f_obs[i].z];
            grf.constrained_force[i] = [f_con[i].x, f_con[i].y, f_con[i].z];
        }
        grf.contact_mask = loaded;
        self.thrust_prev = *thrust;
        self.ticks = self.ticks.saturating_add(1);
        self.fz = f_obs.map(|f| f.z);
    }
}
