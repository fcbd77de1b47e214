//! Robot parameters (docs/model.md section 2), taken from the `robot` and `ground` tables of the
//! configuration. Nothing is hard-coded: the lab replaces the plausible defaults of
//! `config/husky.toml` with measured values.

use husky_config::Config;
use nalgebra::{Matrix3, Vector3};

use crate::LEGS;
use crate::ground::GroundParams;

/// Mass, inertia, geometry and the ground of one robot. All vectors are in the body frame
/// (origin at the CoM) unless a name says otherwise.
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    /// Total mass m, kg (the legs are massless).
    pub mass: f64,
    /// Body inertia I_B about the CoM, kg m^2.
    pub inertia: Matrix3<f64>,
    /// I_B^-1, precomputed.
    pub inertia_inv: Matrix3<f64>,
    /// Gravity in the world frame, `[0, 0, -g]`, m/s^2.
    pub gravity: Vector3<f64>,
    /// Hip positions p_h,i, m, legs FR, FL, BR, BL.
    pub hip: [Vector3<f64>; LEGS],
    /// Thruster positions p_t,j, m, same order. Thrust acts along body +z only.
    pub thruster: [Vector3<f64>; LEGS],
    /// Thigh length l1, m.
    pub l1: f64,
    /// Shank length l2, m.
    pub l2: f64,
    /// Nominal virtual leg length, m.
    pub leg_nominal: f64,
    /// Shortest virtual leg length used, m.
    pub leg_min: f64,
    /// Longest virtual leg length used, m.
    pub leg_max: f64,
    /// Motor-space joint ranges `[min, max]`, rad, for HF, HS and K (the same for every leg).
    pub joint_range: [[f64; 2]; 3],
    /// Joint rate limit, rad/s.
    pub max_joint_rate: f64,
    /// Largest thrust of one EDF, N.
    pub max_thrust: f64,
    /// The ground under the robot (the plant's truth; the controller has its own belief of mu).
    pub ground: GroundParams,
}

impl Params {
    /// Parameters from the `robot` and `ground` sections of a configuration.
    ///
    /// The configuration is expected to be validated (`Config::validate`); an inertia that is
    /// not invertible gives a non-finite `inertia_inv`.
    pub fn from_config(config: &Config) -> Params {
        let r = &config.robot;
        let inertia = Matrix3::from_diagonal(&Vector3::from(r.inertia_kg_m2));
        let inertia_inv = inertia
            .try_inverse()
            .unwrap_or_else(|| Matrix3::from_element(f64::NAN));
        let v3 = |p: &[f64; 3]| Vector3::new(p[0], p[1], p[2]);
        Params {
            mass: r.mass_kg,
            inertia,
            inertia_inv,
            gravity: Vector3::new(0.0, 0.0, -r.gravity_m_s2),
            hip: r.hip_position_m.each_ref().map(v3),
            thruster: r.thruster_position_m.each_ref().map(v3),
            l1: r.thigh_m,
            l2: r.shank_m,
            leg_nominal: r.leg_length_nominal_m,
            leg_min: r.leg_length_min_m,
            leg_max: r.leg_length_max_m,
            joint_range: [
                r.hip_frontal_range_rad,
                r.hip_sagittal_range_rad,
                r.knee_range_rad,
            ],
            max_joint_rate: r.max_joint_rate_rad_s,
            max_thrust: r.max_thrust_n,
            ground: GroundParams::from_config(config),
        }
    }

    /// The magnitude of gravity g, m/s^2.
    pub fn g(&self) -> f64 {
        -self.gravity.z
    }

    /// The robot's weight m g, N.
    pub fn weight(&self) -> f64 {
        self.mass * self.g()
    }
}
