//! The legs stage: every foot's command in the body frame (a swing foot from its world path, a
//! stance foot from its anchor under the reference pose), then the joints by inverse kinematics
//! and their rates through the leg Jacobian.

use husky_model::Params;
use ipc_types::{JOINTS, JointState, LEGS};
use nalgebra::Vector3;

use super::Meas;
use super::gait::SwingFoot;
use super::reference::Reference;

/// The leg commands (module docs).
#[derive(Debug, Clone)]
pub(crate) struct Legs {
    /// Joint position targets, rad.
    pub q_cmd: [f64; JOINTS],
    /// Joint rate targets, rad/s.
    pub qd_cmd: [f64; JOINTS],
    /// Feet commanded (body frame), m.
    pub r_cmd: [Vector3<f64>; LEGS],
    /// A command was computed once.
    have_cmd: bool,
}

impl Legs {
    pub fn new() -> Self {
        Self {
            q_cmd: [0.0; JOINTS],
            qd_cmd: [0.0; JOINTS],
            r_cmd: [Vector3::zeros(); LEGS],
            have_cmd: false,
        }
    }

    /// Standing up: before any command the feet's commands are where they are.
    pub fn stand(&mut self, m: &Meas) {
        if !self.have_cmd {
            self.r_cmd = m.r_body;
        }
    }

    /// Not controlling: before any command the position targets are the measured joints.
    pub fn hold(&mut self, js: Option<&JointState>) {
        if !self.have_cmd
            && let Some(js) = js
        {
            self.q_cmd = js.position;
        }
    }

    /// The tick's commands: `swing` feet from their world paths, the others from their
    /// `anchors` under the reference, moving at `v_w` while walking.
    pub fn command(
        &mut self,
        params: &Params,
        m: &Meas,
        v_w: Option<[f64; 2]>,
        reference: &Reference,
        anchors: &[Vector3<f64>; LEGS],
        swing: &[SwingFoot; LEGS],
    ) {
        let v_ref = match v_w {
            Some(v_w) => Vector3::new(v_w[0], v_w[1], 0.0),
            None => Vector3::zeros(),
        };
        let q_ref_inv = reference.q_ref.inverse();
        let q_inv = m.q.inverse();
        for leg in 0..LEGS {
            let (r_cmd, rdot_cmd) = match swing[leg] {
                Some((pw, vw)) => {
                    let r = q_inv * (pw - m.p);
                    let rdot = q_inv * (vw - m.v) - m.w.cross(&r);
                    (r, rdot)
                }
                None => {
                    let r = q_ref_inv * (anchors[leg] - reference.p_ref);
                    let rdot = q_ref_inv * (-v_ref);
                    (r, rdot)
                }
            };
            self.r_cmd[leg] = r_cmd;
            let prev = [
                self.q_cmd[3 * leg],
                self.q_cmd[3 * leg + 1],
                self.q_cmd[3 * leg + 2],
            ];
            let (q_leg, jacobian) = match params.leg_ik_jacobian(leg, &r_cmd) {
                Some((q, _, j)) => (q, j),
                None => {
                    let q = if self.have_cmd {
                        prev
                    } else {
                        [
                            m.joints[3 * leg],
                            m.joints[3 * leg + 1],
                            m.joints[3 * leg + 2],
                        ]
                    };
                    (q, params.leg_jacobian(leg, q))
                }
            };
            let qd = jacobian
                .try_inverse()
                .map(|ji| ji * rdot_cmd)
                .unwrap_or_else(Vector3::zeros);
            for j in 0..3 {
                self.q_cmd[3 * leg + j] = q_leg[j];
                self.qd_cmd[3 * leg + j] = qd[j];
            }
        }
        self.have_cmd = true;
    }
}
