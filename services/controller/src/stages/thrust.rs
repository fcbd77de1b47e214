//! The thrust stage: the attitude PD on roll and pitch and the allocation to the four EDFs
//! ([`crate::attitude`]). It runs before the ERG: the ERG's prediction uses this tick's thrust.
//!
//! The EDFs' lag. A ducted fan does not make its new thrust at once: it spins up and down with
//! a first-order lag (`sim.fan_lag_ms` in the simulated Pixhawk; measure the robot's at
//! bring-up). With `controller.attitude.fan_lag_ms` = `tau` > 0 the PD's moments pass through
//! the lead `(tau s + 1) / (tau_f s + 1)` (`tau_f` = `fan_lead_filter_ms`) before the
//! allocation, so the fans' moments follow the PD as through the filter `1 / (tau_f s + 1)`
//! instead of the lag; and the thrust the observer takes to have acted on the body over the tick
//! is the commanded thrust through the lag model `tau a' = T - a` (what the fans make), not the
//! command. The belief must be the plant's: `husky plant-sim` has no fan lag (the paper's
//! model; the default 0), the simulated robot's fans lag by `sim.fan_lag_ms` (`config/hil.toml`
//! sets the belief to it) and the robot's by what bring-up measures (docs/bring-up.md). With the
//! belief 50 ms on plant-sim the observer's error grows 5x where the fans work hardest (the raw
//! reference at 0.4-0.5 m/s).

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
    /// The thrust per EDF the fans make by the lag model, N (the command when no lag): the
    /// observer's.
    pub applied: [f64; 4],
    lag: FanLag,
}

/// The lead on the moments and the lag model of the fans (module docs).
#[derive(Debug, Clone, Copy)]
struct FanLag {
    /// `tau / tau_f`; 0 when no lag is compensated.
    lead_ratio: f64,
    /// Per tick: `1 - exp(-Ts / tau_f)` and `1 - exp(-Ts / tau)`.
    filter_step: f64,
    lag_step: f64,
    /// The lead's filter state per moment axis; `None` until the first controlling tick.
    filtered: Option<[f64; 2]>,
}

impl FanLag {
    fn new(lag_s: f64, filter_s: f64, ts: f64) -> Self {
        let on = lag_s > 0.0;
        Self {
            lead_ratio: if on { lag_s / filter_s } else { 0.0 },
            filter_step: if on {
                1.0 - (-ts / filter_s).exp()
            } else {
                1.0
            },
            lag_step: if on { 1.0 - (-ts / lag_s).exp() } else { 1.0 },
            filtered: None,
        }
    }

    /// The moments through the lead: `z + (tau / tau_f) (x - z)`, `z` the filtered `x`.
    fn lead(&mut self, m: [f64; 2]) -> [f64; 2] {
        if self.lead_ratio == 0.0 {
            return m;
        }
        let z = self.filtered.get_or_insert(m);
        let mut out = [0.0; 2];
        for i in 0..2 {
            out[i] = z[i] + self.lead_ratio * (m[i] - z[i]);
            z[i] += (m[i] - z[i]) * self.filter_step;
        }
        out
    }

    /// The fans' thrust after a tick of command `cmd` from `applied`.
    fn apply(&self, applied: &mut [f64; 4], cmd: &[f64; 4]) {
        if self.lead_ratio == 0.0 {
            *applied = *cmd;
            return;
        }
        for j in 0..4 {
            applied[j] += (cmd[j] - applied[j]) * self.lag_step;
        }
    }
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
            applied: [0.0; 4],
            lag: FanLag::new(
                c.attitude.fan_lag_ms * 1e-3,
                c.attitude.fan_lead_filter_ms * 1e-3,
                1.0 / c.rate_hz,
            ),
        })
    }

    /// The tick's thrust command: level the body (roll and pitch to zero) on the bias
    /// collective. Returns the command, which the ERG predicts with (measured against the lag
    /// model's thrust, [`Self::applied`]: through the hardware path in lockstep 1.02 against
    /// 1.03 % cone; with a 50 ms belief on plant-sim the prediction's 95th percentile error at
    /// 0.2 m/s 4.3 against 4.5 N).
    pub fn step(&mut self, m: &Meas) -> [f64; 4] {
        let mxy = self.lag.lead(self.pd.moments([-m.roll, -m.pitch], &m.w));
        let req = Vector3::new(self.allocator.bias_collective(), mxy[0], mxy[1]);
        let alloc = self.allocator.allocate(&req);
        self.wrench_req = req;
        self.thrust = alloc.thrust;
        self.lag.apply(&mut self.applied, &alloc.thrust);
        alloc.thrust
    }

    /// Not controlling: nothing requested, the fans commanded to zero (their lag model decays
    /// with them), the lead starts afresh.
    pub fn hold(&mut self) {
        self.wrench_req = Vector3::zeros();
        self.lag.filtered = None;
        self.lag.apply(&mut self.applied, &[0.0; 4]);
    }
}

#[cfg(test)]
mod tests {
    use super::FanLag;

    const TS: f64 = 0.0005;

    /// A fan of time constant `tau`: `tau a' = u - a`, exact for `u` held over each tick.
    fn fan(a: &mut f64, u: f64, tau: f64) {
        *a += (u - *a) * (1.0 - (-TS / tau).exp());
    }

    /// The lead times the fans' lag is the filter `1 / (tau_f s + 1)`: after a step of the PD's
    /// moment the fans' moment rises as `1 - exp(-t / tau_f)` (10 ms), not as the lag's
    /// `1 - exp(-t / tau)` (50 ms), to within the tick's discretisation.
    #[test]
    fn through_the_lead_lagging_fans_follow_a_step_at_the_filters_pace() {
        let (tau, tau_f) = (0.05, 0.01);
        let mut lag = FanLag::new(tau, tau_f, TS);
        let (mut with, mut without) = (0.0, 0.0);
        for _ in 0..100 {
            let y = lag.lead([0.0, 0.0]);
            fan(&mut with, y[0], tau);
        }
        let mut worst = 0.0f64;
        for k in 1..=400 {
            let y = lag.lead([1.0, -1.0]);
            assert!((y[0] + y[1]).abs() < 1e-12, "the axes are alike: {y:?}");
            fan(&mut with, y[0], tau);
            fan(&mut without, 1.0, tau);
            let t = k as f64 * TS;
            let ideal = 1.0 - (-t / tau_f).exp();
            worst = worst.max((with - ideal).abs());
            if k == 40 {
                // 20 ms after the step: 0.86 through the lead, 0.33 through the lag alone.
                assert!(with > 0.8 && without < 0.35, "{with} {without}");
            }
        }
        assert!(worst < 0.03, "off the filter's response by {worst}");
    }

    /// The thrust the observer and the ERG take is the command through the lag model, exact at
    /// every tick for a command held from rest; with no lag it is the command.
    #[test]
    fn the_lag_model_is_the_fans_first_order_response() {
        let tau = 0.05;
        let lag = FanLag::new(tau, 0.01, TS);
        let mut applied = [0.0; 4];
        let cmd = [4.0, 3.0, 2.0, 1.0];
        for k in 1..=200 {
            lag.apply(&mut applied, &cmd);
            let s = 1.0 - (-(k as f64) * TS / tau).exp();
            for j in 0..4 {
                assert!((applied[j] - cmd[j] * s).abs() < 1e-12, "tick {k}, fan {j}");
            }
        }
        let mut off = FanLag::new(0.0, 0.01, TS);
        let mut applied = [9.0; 4];
        off.apply(&mut applied, &cmd);
        assert_eq!(applied, cmd);
        assert_eq!(off.lead([0.3, -0.2]), [0.3, -0.2]);
    }
}
