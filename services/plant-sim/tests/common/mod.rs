//! Commands and gaits shared by the plant's integration tests.
#![allow(dead_code)]

use std::f64::consts::PI;

use husky_config::Config;
use husky_model::{JOINTS, LEGS, Params};
use husky_plant_sim::{Plant, PlantOptions};
use ipc_types::{JointCommand, JointMode, Message, ThrustCommand};
use nalgebra::Vector3;

pub fn config() -> Config {
    Config::defaults()
}

pub fn plant() -> Plant {
    Plant::new(&config()).expect("the default configuration builds a plant")
}

pub fn plant_with(config: &Config, options: PlantOptions) -> Plant {
    Plant::with_options(config, options).expect("plant")
}

/// A plant in space: no gravity, no ground (for the drives alone).
pub fn free_plant() -> Plant {
    let options = PlantOptions {
        gravity: false,
        contact: false,
        ..Default::default()
    };
    plant_with(&config(), options)
}

pub fn hold() -> JointCommand {
    JointCommand::zeroed()
}

pub fn track(q: &[f64; JOINTS], qd: &[f64; JOINTS]) -> JointCommand {
    let mut c = JointCommand::zeroed();
    c.mode = JointMode::Track as u32;
    c.position = *q;
    c.velocity = *qd;
    c
}

pub fn no_thrust() -> ThrustCommand {
    ThrustCommand::zeroed()
}

pub fn thrust(t: [f64; 4]) -> ThrustCommand {
    let mut c = ThrustCommand::zeroed();
    c.armed = 1;
    c.thrust_n = t;
    c
}

/// A trot-like leg motion in the body frame, without any feedback: diagonal pairs (FR+BL,
/// FL+BR) in antiphase, each foot sweeping `x = -A cos(2 pi s)` about its hip and lifting
/// `h sin^2(2 pi s)` during the first half of its cycle (zero lift rate at lift-off and
/// touch-down), joint targets and rates by inverse kinematics. The amplitudes ramp in from the
/// standing pose with a smoothstep over `ramp_s`.
pub struct Trot {
    pub params: Params,
    pub height: f64,
    pub period_s: f64,
    pub sweep_m: f64,
    pub lift_m: f64,
    pub ramp_s: f64,
}

impl Trot {
    pub fn new(config: &Config) -> Trot {
        Trot {
            params: Params::from_config(config),
            height: config.controller.body_height_m,
            period_s: 0.6,
            sweep_m: 0.04,
            lift_m: 0.03,
            ramp_s: 0.3,
        }
    }

    /// Joint command at time `t` (s).
    pub fn command(&self, t: f64) -> JointCommand {
        let mut q = [0.0; JOINTS];
        let mut qd = [0.0; JOINTS];
        let w = 2.0 * PI / self.period_s;
        // Smoothstep ramp a(t) = 3u^2 - 2u^3, u = t / ramp.
        let u = (t / self.ramp_s).clamp(0.0, 1.0);
        let (a, ad) = (
            u * u * (3.0 - 2.0 * u),
            if u < 1.0 {
                6.0 * u * (1.0 - u) / self.ramp_s
            } else {
                0.0
            },
        );
        for leg in 0..LEGS {
            let offset = if leg == 0 || leg == 3 { 0.0 } else { 0.5 };
            let s = (t / self.period_s + offset).fract();
            let th = 2.0 * PI * s;
            let (x, xd) = (-self.sweep_m * th.cos(), self.sweep_m * w * th.sin());
            let (z, zd) = if s < 0.5 {
                (
                    self.lift_m * th.sin().powi(2),
                    self.lift_m * w * (2.0 * th).sin(),
                )
            } else {
                (0.0, 0.0)
            };
            let (x, xd) = (a * x, ad * x + a * xd);
            let (z, zd) = (a * z, ad * z + a * zd);
            let r = self.params.hip[leg] + Vector3::new(x, 0.0, z - self.height);
            let ql = self
                .params
                .leg_ik(leg, &r)
                .expect("the gait stays within reach");
            let j = self.params.leg_jacobian(leg, ql);
            let qdl = j.try_inverse().expect("non-singular leg") * Vector3::new(xd, 0.0, zd);
            for k in 0..3 {
                q[3 * leg + k] = ql[k];
                qd[3 * leg + k] = qdl[k];
            }
        }
        track(&q, &qd)
    }
}
