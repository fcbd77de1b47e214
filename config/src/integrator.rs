//! The simulated plant's integrator (`sim.integrator`) and the sub-steps each one runs.

use serde::{Deserialize, Serialize};

use crate::Sim;

/// The simulated plant's integrator (`sim.integrator`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Integrator {
    /// Classical RK4 on the smoothed (`tanh`) Stribeck law: the reference.
    Rk4,
    /// The semi-implicit contact step with set-valued (true) Coulomb friction and a static peak.
    StickSlip,
}

impl Integrator {
    /// The name as written in the configuration.
    pub fn name(self) -> &'static str {
        match self {
            Integrator::Rk4 => "rk4",
            Integrator::StickSlip => "stick-slip",
        }
    }
}

impl Sim {
    /// Sub-steps per tick of the configured integrator.
    pub fn integrator_substeps(&self) -> u32 {
        match self.integrator {
            Integrator::Rk4 => self.substeps,
            Integrator::StickSlip => self.stick_slip_substeps,
        }
    }

    /// Sub-steps of the ticks in which a foot touches down, when the configured integrator
    /// refines them (the stick-slip step with `stick_slip_touchdown_substeps` above
    /// `stick_slip_substeps`); otherwise none.
    pub fn integrator_touchdown_substeps(&self) -> Option<u32> {
        (self.integrator == Integrator::StickSlip
            && self.stick_slip_touchdown_substeps > self.stick_slip_substeps)
            .then_some(self.stick_slip_touchdown_substeps)
    }
}
