//! The controller's state, one struct per stage, in the order [`crate::Controller::step`] runs
//! them (crate docs): [`supervision`] (inputs check and the mode machine), the measurement
//! ([`Meas`]) and the estimator, then the control law's [`reference`], [`thrust`], [`gait`],
//! [`erg`] and [`legs`], and last the [`observer`]. Each stage owns its parameters (built once
//! from the configuration by its `from_config`) and its state, and reads the others' only
//! through what `Controller::step` hands it.

pub(crate) mod erg;
pub(crate) mod gait;
pub(crate) mod legs;
pub(crate) mod observer;
pub(crate) mod reference;
pub(crate) mod supervision;
pub(crate) mod thrust;

use husky_model::Params;
use husky_model::kinematics::{LegTrig, leg_offset_jacobian};
use ipc_types::{BodyState, JOINTS, JointState, LEGS};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};

/// Measured quantities of one tick.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Meas {
    pub p: Vector3<f64>,
    pub v: Vector3<f64>,
    pub q: UnitQuaternion<f64>,
    pub w: Vector3<f64>,
    pub roll: f64,
    pub pitch: f64,
    pub yaw: f64,
    pub joints: [f64; JOINTS],
    pub r_body: [Vector3<f64>; LEGS],
    pub r_dot: [Vector3<f64>; LEGS],
    pub specific_force: Vector3<f64>,
    /// Each foot's ground normal force from its joint torques, N
    /// ([`crate::estimator::normal_forces`]).
    pub normal_force: Option<[f64; LEGS]>,
    /// `p` and `v` are the estimator's (filled in by `Controller::estimate`).
    pub estimated: bool,
}

impl Meas {
    /// The tick's measurement from the newest samples; `estimated`: position and velocity are
    /// left to the estimator (zero here).
    pub fn new(params: &Params, js: &JointState, bs: &BodyState, estimated: bool) -> Self {
        let o = bs.orientation;
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(o[0], o[1], o[2], o[3]));
        let (roll, pitch, yaw) = q.euler_angles();
        let mut r_body = [Vector3::zeros(); LEGS];
        let mut r_dot = [Vector3::zeros(); LEGS];
        // One `sin_cos` per joint: the foot, its velocity and the normal forces share the
        // leg's offset and Jacobian (the same bits as `foot_in_body`, `foot_velocity_in_body`
        // and `leg_jacobian`, which would each take the sines again).
        let mut jacobians = [Matrix3::zeros(); LEGS];
        for leg in 0..LEGS {
            let j = 3 * leg;
            let qi = [js.position[j], js.position[j + 1], js.position[j + 2]];
            let qdi = Vector3::new(js.velocity[j], js.velocity[j + 1], js.velocity[j + 2]);
            let (d, jac) = leg_offset_jacobian(params.l1, params.l2, &LegTrig::new(qi));
            r_body[leg] = params.hip[leg] + d;
            r_dot[leg] = jac * qdi;
            jacobians[leg] = jac;
        }
        let normal_force = crate::estimator::normal_forces_with(&q, js, &jacobians);
        // Position and velocity: the plant's only for `truth`; `estimate` fills them in.
        let (p, v) = if estimated {
            (Vector3::zeros(), Vector3::zeros())
        } else {
            (Vector3::from(bs.position), Vector3::from(bs.velocity))
        };
        Meas {
            p,
            v,
            q,
            w: Vector3::from(bs.angular_velocity),
            roll,
            pitch,
            yaw,
            joints: js.position,
            r_body,
            r_dot,
            specific_force: Vector3::from(bs.specific_force),
            normal_force,
            estimated,
        }
    }
}
