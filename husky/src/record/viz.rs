//! The robot for Foxglove's 3D panel, derived by the recorder (docs/recording.md, "3D"):
//! `foxglove.FrameTransform` world -> body from BodyState, and a `foxglove.SceneUpdate` with
//! the body as a box, the feet as spheres (leg kinematics of JointState, placed with the body
//! pose) and the observer's ground reaction forces as arrows from the feet. At most
//! [`VIZ_HZ`] a second (by log time, on the BodyState that makes a frame due); protobuf
//! recordings only.
//!
//! Frames: `world` is the stack's world frame (x north at zero yaw, y west, z up; the ground at
//! z = 0), `body` the body frame (x forward, y left, z up, origin the CoM).

use foxglove::messages::{
    ArrowPrimitive, Color, CubePrimitive, FrameTransform, Pose, Quaternion, SceneEntity,
    SceneUpdate, SpherePrimitive, Timestamp, Vector3 as FVec,
};
use husky_model::Params;
use ipc_types::{BodyState, GrfEstimate, JointState, LEGS, body_valid};
use nalgebra::{UnitQuaternion, Vector3};

use super::AnyMsg;

/// The topic of the world -> body transform.
pub const TF_TOPIC: &str = "husky/viz/transform";
/// The topic of the robot's scene.
pub const SCENE_TOPIC: &str = "husky/viz/scene";
/// The world frame's id.
pub const WORLD_FRAME: &str = "world";
/// The body frame's id.
pub const BODY_FRAME: &str = "body";
/// Largest rate of both channels, Hz.
pub const VIZ_HZ: u64 = 50;
/// Arrow length per newton, m/N (the robot's weight, about 100 N, is 0.2 m).
pub const ARROW_M_PER_N: f64 = 0.002;
/// Diameter of a foot's sphere, m.
pub const FOOT_DIAMETER: f64 = 0.04;

/// The latest inputs and when the next frame is due.
pub(crate) struct Viz {
    params: Params,
    js: Option<JointState>,
    grf: Option<GrfEstimate>,
    est_position: Option<[f64; 3]>,
    next_ns: u64,
}

/// One frame: the transform, the scene, and the BodyState stamp they are of.
pub(crate) struct Frame {
    pub transform: FrameTransform,
    pub scene: SceneUpdate,
    pub stamp_ns: u64,
}

fn v(p: [f64; 3]) -> FVec {
    FVec {
        x: p[0],
        y: p[1],
        z: p[2],
    }
}

fn q(r: &UnitQuaternion<f64>) -> Quaternion {
    Quaternion {
        x: r.i,
        y: r.j,
        z: r.k,
        w: r.w,
    }
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Option<Color> {
    Some(Color { r, g, b, a })
}

fn timestamp(unix_ns: u64) -> Timestamp {
    let sec = u32::try_from(unix_ns / 1_000_000_000).unwrap_or(u32::MAX);
    Timestamp::new(sec, (unix_ns % 1_000_000_000) as u32)
}

impl Viz {
    pub fn new(config: &husky_config::Config) -> Self {
        Self {
            params: Params::from_config(config),
            js: None,
            grf: None,
            est_position: None,
            next_ns: 0,
        }
    }

    /// Takes one recorded message (logged at `log_time`); a frame when it is a BodyState and
    /// one is due.
    pub fn take(&mut self, msg: &AnyMsg, log_time: u64) -> Option<Frame> {
        match msg {
            AnyMsg::JointState(m) => self.js = Some(*m),
            AnyMsg::GrfEstimate(m) => self.grf = Some(*m),
            AnyMsg::ControllerTelemetry(t) => self.est_position = Some(t.est_position),
            AnyMsg::BodyState(bs) if log_time >= self.next_ns => {
                self.next_ns = log_time + 1_000_000_000 / VIZ_HZ;
                return Some(self.frame(bs, log_time));
            }
            _ => {}
        }
        None
    }

    /// The body position: BodyState's where it has one, else the controller's estimate.
    fn position(&self, bs: &BodyState) -> [f64; 3] {
        if bs.valid & body_valid::POSITION != 0 {
            bs.position
        } else {
            self.est_position.unwrap_or([0.0; 3])
        }
    }

    fn frame(&self, bs: &BodyState, log_time: u64) -> Frame {
        let o = bs.orientation;
        let r = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(o[0], o[1], o[2], o[3]));
        let p = self.position(bs);
        let t = timestamp(log_time);
        // The BodyState's quaternion as it is (the kinematics use it normalised).
        let rotation = Quaternion {
            w: o[0],
            x: o[1],
            y: o[2],
            z: o[3],
        };
        let transform = FrameTransform {
            timestamp: Some(t),
            parent_frame_id: WORLD_FRAME.into(),
            child_frame_id: BODY_FRAME.into(),
            translation: Some(v(p)),
            rotation: Some(rotation),
        };
        let mut entity = SceneEntity {
            timestamp: Some(t),
            frame_id: WORLD_FRAME.into(),
            id: "robot".into(),
            cubes: vec![self.body_box(p, &r)],
            ..Default::default()
        };
        if let Some(js) = &self.js {
            let pb = Vector3::from(p);
            for leg in 0..LEGS {
                let qm = [
                    js.position[3 * leg],
                    js.position[3 * leg + 1],
                    js.position[3 * leg + 2],
                ];
                let foot = pb + r * self.params.foot_in_body(leg, qm);
                entity.spheres.push(SpherePrimitive {
                    pose: Some(Pose {
                        position: Some(v(foot.into())),
                        orientation: Some(q(&UnitQuaternion::identity())),
                    }),
                    size: Some(v([FOOT_DIAMETER; 3])),
                    color: color(0.2, 0.4, 1.0, 1.0),
                });
                if let Some(g) = &self.grf {
                    entity
                        .arrows
                        .push(arrow(foot, Vector3::from(g.observer_force[leg])));
                }
            }
        }
        Frame {
            transform,
            scene: SceneUpdate {
                deletions: Vec::new(),
                entities: vec![entity],
            },
            stamp_ns: bs.header.stamp_ns,
        }
    }

    /// The body as a box through the hips (x, y) and 8 cm high, at the CoM.
    fn body_box(&self, p: [f64; 3], r: &UnitQuaternion<f64>) -> CubePrimitive {
        let hx = self
            .params
            .hip
            .iter()
            .map(|h| h.x.abs())
            .fold(0.05, f64::max);
        let hy = self
            .params
            .hip
            .iter()
            .map(|h| h.y.abs())
            .fold(0.05, f64::max);
        CubePrimitive {
            pose: Some(Pose {
                position: Some(v(p)),
                orientation: Some(q(r)),
            }),
            size: Some(v([2.0 * hx, 2.0 * hy, 0.08])),
            color: color(0.8, 0.8, 0.8, 0.8),
        }
    }
}

/// A ground reaction force `f` (world, N) as an arrow from the foot; its pose's x axis is
/// the force's direction (Foxglove draws arrows along +x).
fn arrow(foot: Vector3<f64>, f: Vector3<f64>) -> ArrowPrimitive {
    let len = f.norm() * ARROW_M_PER_N;
    let dir = UnitQuaternion::rotation_between(&Vector3::x(), &f).unwrap_or_else(|| {
        // Opposite to +x (or zero): half a turn about z, or no rotation for a zero force.
        if f.x < 0.0 {
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI)
        } else {
            UnitQuaternion::identity()
        }
    });
    ArrowPrimitive {
        pose: Some(Pose {
            position: Some(v(foot.into())),
            orientation: Some(q(&dir)),
        }),
        shaft_length: len * 0.8,
        shaft_diameter: 0.01,
        head_length: len * 0.2,
        head_diameter: 0.025,
        color: color(1.0, 0.3, 0.1, 1.0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::Message;

    #[test]
    fn an_arrow_points_along_its_force_and_scales_with_it() {
        let a = arrow(Vector3::new(1.0, 2.0, 0.0), Vector3::new(0.0, 0.0, 100.0));
        let o = a.pose.unwrap().orientation.unwrap();
        let r = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(o.w, o.x, o.y, o.z));
        let x = r * Vector3::x();
        assert!((x - Vector3::z()).norm() < 1e-12, "{x}");
        assert!((a.shaft_length + a.head_length - 0.2).abs() < 1e-12);
        let back = arrow(Vector3::zeros(), Vector3::new(-5.0, 0.0, 0.0));
        let o = back.pose.unwrap().orientation.unwrap();
        let r = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(o.w, o.x, o.y, o.z));
        assert!((r * Vector3::x() + Vector3::x()).norm() < 1e-12);
    }

    #[test]
    fn frames_come_at_most_at_the_rate_with_the_body_pose() {
        let mut viz = Viz::new(&husky_config::Config::defaults());
        let mut bs = BodyState::zeroed();
        bs.valid = body_valid::POSITION | body_valid::ORIENTATION;
        bs.position = [1.0, 2.0, 0.3];
        let msg = AnyMsg::BodyState(bs);
        let period = 1_000_000_000 / VIZ_HZ;
        let f = viz.take(&msg, 1_000).expect("the first is due");
        assert_eq!(f.transform.translation, Some(v([1.0, 2.0, 0.3])));
        assert_eq!(f.transform.child_frame_id, BODY_FRAME);
        assert!(viz.take(&msg, 1_000 + period - 1).is_none());
        assert!(viz.take(&msg, 1_000 + period).is_some());
        // With a JointState: four feet below the body, with an arrow each once a GRF came.
        viz.take(&AnyMsg::JointState(JointState::zeroed()), 0);
        viz.take(&AnyMsg::GrfEstimate(GrfEstimate::zeroed()), 0);
        let f = viz.take(&msg, 10 * period).expect("due");
        let e = &f.scene.entities[0];
        assert_eq!((e.spheres.len(), e.arrows.len(), e.cubes.len()), (4, 4, 1));
        for s in &e.spheres {
            let z = s.pose.unwrap().position.unwrap().z;
            assert!(z < 0.3, "a foot at z = {z}, not below the body");
        }
    }
}
