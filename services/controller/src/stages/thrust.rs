//! The thrust stage: the attitude PD on roll and pitch and the allocation to the four EDFs
//! ([`crate::attitude`]). It runs before the ERG: the ERG's prediction uses this tick's thrust.

use husky_config::Config;
use husky_model::Params;
use nalgebra::Vector3;

use super::Meas;
use crate::ControllerError;
use crate::attitude::{Allocator, AttitudePd};

/// The thrust stage (module docs).
#[derive(Debug, Clone)]
pub(crate) struct ThrustStage {
    pd: AttitudePd,
    allocator: Allocator,
    /// The thrust per EDF of the last control tick, N.
    pub thrust: [f64; 4],
    /// The wrench [F_z, M_x, M_y] requested of the allocation (zero when not controlling).
    pub wrench_req: Vector3<f64>,
}

impl ThrustStage {
    /// From `controller.attitude`, `controller.allocation` and the robot's thrusters.
    pub fn from_config(config: &Config, params: &Params) -> Result<Self, ControllerError> {
        let c = &config.controller;
        let allocator = Allocator::new(
            &params.thruster,
            params.max_thrust,
            c.allocation.bias_thrust_n,
        )
        .ok_or(ControllerError::Thrusters)?;
        Ok(Self {
            pd: AttitudePd {
                kp: c.attitude.kp_n_m_per_rad,
                kd: c.attitude.kd_n_m_s_per_rad,
            },
            allocator,
            thrust: [0.0; 4],
            wrench_req: Vector3::zeros(),
        })
    }

    /// The tick's thrust: level the body (roll and pitch to zero) on the bias collective.
    pub fn step(&mut self, m: &Meas) -> [f64; 4] {
        let mxy = self.pd.moments([-m.roll, -m.pitch], &m.w);
        let req = Vector3::new(self.allocator.bias_collective(), mxy[0], mxy[1]);
        let alloc = self.allocator.allocate(&req);
        self.wrench_req = req;
        self.thrust = alloc.thrust;
        alloc.thrust
    }

    /// Not controlling: nothing requested.
    pub fn hold(&mut self) {
        self.wrench_req = Vector3::zeros();
    }
}
