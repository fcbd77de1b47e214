//! The simulated Husky Carbon plant: the HROM with compliant ground and Stribeck friction
//! (docs/model.md sections 4-7), standing in for all the hardware.
//!
//! [`Plant::step`] takes the controller's [`JointCommand`] and [`ThrustCommand`] and advances one
//! tick (`1 / sim.rate_hz`, 0.5 ms) in fixed sub-steps, then returns what the drives, the IMU and
//! the truth channel publish. It is a pure core: no I/O, no clock, no allocation; the
//! `husky plant-sim` process wires it to iceoryx2 and a timer.
//!
//! # Two integrators (`sim.integrator`, `docs/contact.md`)
//! - `"rk4"`, the reference: the smoothed law (`tanh(v / eps)`) in `sim.substeps` RK4 sub-steps.
//!   Everything below about the sub-step bound, [`Plant::stiffness_ratio`] and the RK4 stages
//!   is about this one.
//! - `"stick-slip"`, the default: the set-valued Coulomb law with the static peak, in
//!   `sim.stick_slip_substeps` (1) sub-steps of [`husky_model::contact::step`], or
//!   `sim.stick_slip_touchdown_substeps` (2) in a tick in which a foot is about to touch down
//!   and in the three after a foot's first loaded tick (the ground damper's loading transient,
//!   which one kick a tick misplaces: docs/contact.md, "One sub-step a tick"): RK4 drifts of the
//!   smooth dynamics over `h/2`, a contact kick at the midpoint with the feet there (heights
//!   and places: the mean of the sub-step's first and last feet, second order in `h`) and the
//!   legs at the end (foot offsets and velocities), and the Stribeck
//!   coefficient lagged at the foot velocities of the sub-step's start. Adjacent sub-steps join
//!   their half drifts into one drift of `h` (so that start is the tick's start for the first
//!   sub-step and the previous kick's predicted end for the others). Tick truth: the force is
//!   the sum of the kicks' impulses over the tick divided by `Ts` (exactly what was applied),
//!   the slip the trapezoid of the tangential foot speed at each sub-step's start and end while in
//!   contact. The start state is the step's own equilibrium (`g h^2 / 8` above RK4's, the sag of
//!   the first half drift), so a settled plant does not move. [`Plant::new`] refuses a sub-step
//!   with `h omega_n > 1` ([`PlantError::ContactSubstepTooLong`]).
//!
//! # State and integration
//! The body (`p, v, q, w`, [`husky_model::BodyState`]) and the 12 motor angles and rates. The
//! drives are ideal position loops on massless legs, a linear system independent of the body,
//! advanced exactly (see `drive.rs`); RK4 integrates the body with the leg kinematics sampled at
//! its stage times. Per stage and foot: the foot position and velocity (the leg's own motion
//! included, `p_F_dot = v + R (w x r + d_dot)`), the ground force of paper eq. (7), and the sums
//! `sum f_i` and `sum r_i x R^T f_i` into the Newton-Euler equations.
//!
//! # The sub-step
//! The stiff part of this model is the smoothed friction (see `husky_model::ground`): at the
//! default 0.48 m stance the largest eigenvalue of the friction loop is ~7.9e4 1/s, so RK4 is
//! stable only below ~35 us (docs/model.md's ~70 us counts one foot; all stance feet slide together on
//! the same ~0.3 kg roll-sway mode). [`Plant::new`] computes the bound from the parameters
//! ([`husky_model::ground::stance_substep_bound`] at the standing height, static load) and
//! refuses a sub-step above it ([`PlantError::SubstepTooLong`]). The shipped default is 20
//! sub-steps (25 us): [`Plant::substep_margin`] = 1.4, so stance loads up to 1.4 m g (or legs up
//! to 0.57 m) stay inside the region; 12 sub-steps (41.7 us), the first default, is past it.
//!
//! The bound scales with the total normal load, and touchdowns overshoot it: an open-loop trot
//! with 1.5 cm steps reaches 1.25 times the limit for a few tens of ticks per second (the
//! 20 and 40 sub-step runs still agree within 5e-6 m over 1 s), a 0.3 m/s touchdown several
//! times. Every tick the plant evaluates `h lambda / 2.785` from its average foot loads
//! ([`Plant::stiffness_ratio`]) and counts the ticks above 1 ([`Plant::stiff_ticks`]); a gait
//! that keeps that counter climbing needs more sub-steps (or the semi-implicit friction step that
//! docs/model.md section 7 names as the better answer). The process should warn when
//! [`Plant::substep_margin`] is below 1.25 and publish the counter.
//!
//! Cost: about 80 rate evaluations per tick. The four feet are computed as arrays of four
//! (structure of arrays) so that they vectorise, `exp`/`tanh` come from `husky_model::fmath`,
//! the leg trig is advanced by increments (`trig.rs`), and on x86-64 CPUs with AVX2 the step runs
//! a copy compiled for it. All paths give the same bits (tested).
//!
//! # Outputs
//! - [`JointState`]: motor angles and rates at the end of the tick; `torque = J_leg^T (R^T f)`, the
//!   torque the tick-averaged ground force `f` exerts about each joint (body-frame leg Jacobian
//!   and R at the end of the tick). A drive holding the leg applies the opposite torque. Status:
//!   `ENABLED`, plus `AT_LIMIT` on a joint at a position limit.
//! - [`BodyState`]: orientation, body rates, truth position and velocity (`valid` = all flags),
//!   and the IMU's specific force: the tick's mean acceleration minus gravity, in the body frame
//!   at the end of the tick, `R^T ((v_k+1 - v_k) / Ts - g)`. With `sim.imu.noise` the
//!   orientation, rates and specific force carry a seeded IMU's noise and biases (`imu.rs`);
//!   position and velocity stay truth (a controller with `state_source = "estimate"` never reads them).
//! - [`SimTruth`]: body state; per foot the position and velocity at the end of the tick, the
//!   force averaged over the tick (impulse / Ts, the RK4 quadrature of the force, which is exactly
//!   what the step applied to the momentum), the mean slip speed (tangential foot speed while in
//!   contact, averaged over the tick the same way), `contact_mask` (bit i: foot i carried a
//!   normal force during the tick) and the mechanical energy at the end of the tick
//!   (kinetic + gravitational + `k z^2 / 2` of each penetrating foot; the drives do work on it).
//! - Headers: source `Sim`, `seq` = tick index (0 for the initial state, +1 per step),
//!   `stamp_ns` = simulated time (the process overwrites it with `CLOCK_MONOTONIC`), `epoch` from
//!   [`Plant::set_epoch`] (default 1).
//!
//! Deterministic: the same configuration and the same commands give the same bits.
//!
//! # Layout
//! This file: the plant, its construction and settling, the commands' references and the
//! accessors. `tick.rs`: one tick (sub-steps, RK4 or stick-slip, the rate function and the
//! kick); `kin.rs`: the leg kinematics as the rate function reads them; `sample.rs`: the
//! published samples and the energy; `drive.rs`, `trig.rs`, `imu.rs` as above.

#![warn(missing_docs)]

mod drive;
mod imu;
mod kin;
mod sample;
mod tick;
mod trig;

use husky_config::{Config, Integrator};
use husky_model::contact::{self, ContactSolver, VERLET_STABILITY_LIMIT};
use husky_model::ground::{GroundKernel, SubstepBound, foot_mobility, stance_substep_bound};
use husky_model::{JOINTS, LEGS, Params};
use ipc_types::{BodyState, JointCommand, JointMode, JointState, SimTruth, ThrustCommand};
use nalgebra::Vector3;

use drive::{Drives, JointSample, Reference};
use husky_model::fmath::avx2_available;
use imu::ImuNoise;
use kin::LegSample;

pub use husky_model::BodyState as RigidBodyState;
pub use imu::Rng;

/// The joint references of CSP drives for one tick ([`Plant::step_csp`]), joint units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CspTargets {
    /// The interpolated target at the tick's start, rad.
    pub position: [f64; JOINTS],
    /// The interpolated target's rate over the tick, rad/s.
    pub rate: [f64; JOINTS],
    /// The velocity feed-forward (the drive's velocity offset), rad/s.
    pub feed_forward: [f64; JOINTS],
}

/// Switches for the physics tests: what a configuration cannot express.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlantOptions {
    /// Gravity on (default). Off: a free body in space (the torque-free tests).
    pub gravity: bool,
    /// Ground contact on (default). Off: the feet pass through the ground.
    pub contact: bool,
    /// Accept a sub-step above the RK4 stiffness bound (default false: [`Plant::new`] refuses it).
    /// Only for showing what breaks.
    pub allow_unstable_substep: bool,
    /// Use AVX2 where the CPU has it (default true). The results are the same bits either way
    /// (no FMA, no reassociation); off exists to test exactly that.
    pub avx2: bool,
}

impl Default for PlantOptions {
    fn default() -> Self {
        PlantOptions {
            gravity: true,
            contact: true,
            allow_unstable_substep: false,
            avx2: true,
        }
    }
}

/// Why a plant could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlantError {
    /// The configuration fails its own validation.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
    /// The RK4 sub-step is above the friction stiffness bound.
    #[error(
        "sim.substeps = {substeps}: sub-step {h_us:.1} us exceeds the RK4 stability bound {bound_us:.1} us \
         of the smoothed friction (stance mask {stance_mask:#06b}, lambda {lambda:.3e} 1/s); use at least {min_substeps}"
    )]
    SubstepTooLong {
        /// Configured sub-steps per tick.
        substeps: u32,
        /// The resulting sub-step, us.
        h_us: f64,
        /// The largest stable sub-step, us.
        bound_us: f64,
        /// The stance that sets the bound.
        stance_mask: u32,
        /// Its eigenvalue, 1/s.
        lambda: f64,
        /// The fewest sub-steps per tick that satisfy the bound.
        min_substeps: u32,
    },
    /// The stick-slip sub-step is too long for the ground spring (Stormer-Verlet accuracy).
    #[error(
        "sim.stick_slip_substeps = {substeps}: sub-step {h_us:.1} us exceeds 1 / omega_n = {bound_us:.1} us \
         of the ground springs (omega_n {omega:.3e} rad/s; stable below 2 / omega_n); use at least {min_substeps}"
    )]
    ContactSubstepTooLong {
        /// Configured sub-steps per tick.
        substeps: u32,
        /// The resulting sub-step, us.
        h_us: f64,
        /// The longest accepted sub-step, `1 / omega_n`, us.
        bound_us: f64,
        /// The highest natural frequency of the ground springs, rad/s.
        omega: f64,
        /// The fewest sub-steps per tick that satisfy the bound.
        min_substeps: u32,
    },
}

/// A stick-slip tick's finer sub-steps for the ticks in which a foot touches down.
#[derive(Debug, Clone)]
struct Refined {
    substeps: u32,
    h: f64,
    drives: Drives,
}

impl Refined {
    /// The refinement `config` asks for (`sim.stick_slip_touchdown_substeps`), or none.
    fn new(config: &Config, params: &Params, ts: f64) -> Option<Refined> {
        let substeps = config.sim.integrator_touchdown_substeps()?;
        let h = ts / f64::from(substeps);
        let s = &config.sim;
        let drives = Drives::new(params, s.drive_bandwidth_hz, s.drive_damping_ratio, h);
        Some(Refined {
            substeps,
            h,
            drives,
        })
    }
}

/// The simulated plant. See the crate docs.
#[derive(Debug, Clone)]
pub struct Plant {
    params: Params,
    kernel: GroundKernel,
    options: PlantOptions,
    gravity: Vector3<f64>,
    inv_mass: f64,
    ts: f64,
    h: f64,
    substeps: u32,
    period_ns: u64,
    bound: SubstepBound,
    /// Foot mobilities at the standing pose, for the per-tick stiffness check.
    mobility: [f64; LEGS],
    /// `h lambda / 2.785` of the last tick (from its average loads), and how many ticks exceeded 1.
    stiffness_ratio: f64,
    stiff_ticks: u64,
    drives: Drives,
    /// The stick-slip ticks in which a foot touches down, in more sub-steps
    /// (`sim.stick_slip_touchdown_substeps`), or none.
    touchdown: Option<Refined>,
    /// Ticks advanced in the touchdown's sub-steps.
    refined_ticks: u64,
    /// Consecutive ticks each foot has been loaded (saturating; `u32::MAX` for a foot loaded in
    /// the start state or one that was set).
    loaded_ticks: [u32; LEGS],
    body: husky_model::BodyState,
    /// The joints now, with exact trig and kinematics.
    legs: LegSample,
    holding: bool,
    hold_target: [f64; JOINTS],
    ext_force: Vector3<f64>,
    tick: u64,
    epoch: u64,
    /// AVX2 present and allowed (read only on x86-64).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    avx2: bool,
    /// `sim.integrator`.
    integrator: Integrator,
    /// The stick-slip kick's solver (its warm start is state).
    solver: ContactSolver,
    /// Highest natural frequency of the ground springs at the standing pose, rad/s.
    omega_n: f64,
    /// Gauss-Seidel sweeps of the last tick (stick-slip), summed over its sub-steps.
    sweeps: u32,
    /// Kicks since start whose solver stopped at the sweep cap.
    unconverged: u64,
    // Truth of the last tick (or of the current state after `new` / `set_*`).
    foot_force: [Vector3<f64>; LEGS],
    slip: [f64; LEGS],
    specific_force: Vector3<f64>,
    /// The IMU's errors on BodyState (`sim.imu.noise`), or none.
    imu: Option<ImuNoise>,
}

impl Plant {
    /// A plant standing on four feet, settled, with default options.
    pub fn new(config: &Config) -> Result<Plant, PlantError> {
        Self::with_options(config, PlantOptions::default())
    }

    /// A plant standing on four feet, settled: body level at rest, legs straight down at
    /// `controller.body_height_m`, the CoM at the height where the four ground springs carry `m g`
    /// (each foot `m g / (4 k)` deep), drives holding. This is the equilibrium (computed, not
    /// simulated): the forces balance and nothing moves until a command or a push says otherwise.
    pub fn with_options(config: &Config, options: PlantOptions) -> Result<Plant, PlantError> {
        let issues = config.validate();
        if let Some(first) = issues.first() {
            return Err(PlantError::InvalidConfig(first.to_string()));
        }
        let params = Params::from_config(config);
        let ts = 1.0 / config.sim.rate_hz;
        let integrator = config.sim.integrator;
        let substeps = match integrator {
            Integrator::Rk4 => config.sim.substeps,
            Integrator::StickSlip => config.sim.stick_slip_substeps,
        };
        let h = ts / f64::from(substeps);
        let stand = config.controller.body_height_m;
        let bound = stance_substep_bound(&params, stand, 1.0);
        let level = nalgebra::UnitQuaternion::identity();
        let standing_feet = params.hip.map(|p| p + Vector3::new(0.0, 0.0, -stand));
        let omega_n = contact::normal_frequency(&params, &level, &standing_feet);
        let check = options.contact && !options.allow_unstable_substep;
        // Half the stability limit: at least ~6 sub-steps per period of the stiffest spring mode.
        if check
            && integrator == Integrator::StickSlip
            && h * omega_n > 0.5 * VERLET_STABILITY_LIMIT
        {
            return Err(PlantError::ContactSubstepTooLong {
                substeps,
                h_us: h * 1e6,
                bound_us: 1e6 / omega_n,
                omega: omega_n,
                min_substeps: (ts * omega_n).ceil() as u32,
            });
        }
        if check && integrator == Integrator::Rk4 && h > bound.h_max {
            return Err(PlantError::SubstepTooLong {
                substeps,
                h_us: h * 1e6,
                bound_us: bound.h_max * 1e6,
                stance_mask: bound.stance_mask,
                lambda: bound.lambda,
                min_substeps: (ts / bound.h_max).ceil() as u32,
            });
        }
        let drives = Drives::new(
            &params,
            config.sim.drive_bandwidth_hz,
            config.sim.drive_damping_ratio,
            h,
        );
        let touchdown = Refined::new(config, &params, ts);
        let leg = params.vertical_leg(stand);
        let mut q = [0.0; JOINTS];
        for i in 0..LEGS {
            q[3 * i..3 * i + 3].copy_from_slice(&leg);
        }
        let legs = LegSample::exact(
            &params,
            JointSample {
                q,
                qd: [0.0; JOINTS],
            },
        );
        let mobility: [f64; LEGS] =
            core::array::from_fn(|i| foot_mobility(&params, &level, &legs.kin.foot(i)));
        let gravity = if options.gravity {
            params.gravity
        } else {
            Vector3::zeros()
        };
        let mut plant = Plant {
            kernel: params.ground.kernel(),
            gravity,
            inv_mass: 1.0 / params.mass,
            ts,
            h,
            substeps,
            period_ns: (ts * 1e9).round() as u64,
            bound,
            mobility,
            stiffness_ratio: 0.0,
            stiff_ticks: 0,
            drives,
            touchdown,
            refined_ticks: 0,
            loaded_ticks: [0; LEGS],
            body: husky_model::BodyState::at_rest(Vector3::zeros()),
            legs,
            holding: true,
            hold_target: q,
            ext_force: Vector3::zeros(),
            tick: 0,
            epoch: 1,
            avx2: options.avx2 && avx2_available(),
            integrator,
            solver: ContactSolver::new(&params.ground, params.mass),
            omega_n,
            sweeps: 0,
            unconverged: 0,
            foot_force: [Vector3::zeros(); LEGS],
            slip: [0.0; LEGS],
            specific_force: -gravity,
            imu: config
                .sim
                .imu
                .noise
                .then(|| ImuNoise::new(&config.sim.imu, config.sim.seed, ts)),
            options,
            params,
        };
        plant.settle();
        Ok(plant)
    }

    /// Puts the level body at rest at the height where the four springs carry the weight.
    fn settle(&mut self) {
        let kin = &self.legs.kin;
        let depth = -kin.r[2].iter().sum::<f64>() / LEGS as f64;
        let g = -self.gravity.z;
        let sink = if self.options.contact {
            let spring = self.params.mass * g / (LEGS as f64 * self.params.ground.k);
            match self.integrator {
                Integrator::Rk4 => spring,
                // The stick-slip step's spring acts at the sub-step's midpoint, after a drift of
                // h/2 that sinks the body g h^2 / 8: its equilibrium starts that much higher.
                Integrator::StickSlip => spring - g * self.h * self.h / 8.0,
            }
        } else {
            0.0
        };
        self.body = husky_model::BodyState::at_rest(Vector3::new(0.0, 0.0, depth - sink));
        self.refresh_instantaneous();
    }

    /// Truth of the current state (forces not averaged), for the initial sample and after `set_*`.
    fn refresh_instantaneous(&mut self) {
        let kin = self.legs.kin;
        for i in 0..LEGS {
            let (r, rd) = (kin.foot(i), kin.foot_rate(i));
            let pf = self.body.point_to_world(&r);
            let vf = self.body.point_velocity(&r, &rd);
            self.foot_force[i] = if self.options.contact {
                self.params.ground.force(pf.z, &vf)
            } else {
                Vector3::zeros()
            };
            self.slip[i] = if self.foot_force[i].z > 0.0 {
                vf.xy().norm()
            } else {
                0.0
            };
            // A foot loaded in a state that was set is not touching down: no refinement for it.
            self.loaded_ticks[i] = if self.foot_force[i].z > 0.0 {
                u32::MAX
            } else {
                0
            };
        }
        let total: Vector3<f64> = self.foot_force.iter().sum::<Vector3<f64>>() + self.ext_force;
        self.specific_force = self
            .body
            .q
            .inverse_transform_vector(&(total * self.inv_mass));
    }

    /// Advances one tick under the given commands and returns the new sample.
    ///
    /// Joint commands in `Track` mode are followed (positions clamped into the joint ranges);
    /// `Hold`, an unknown mode or a command with a non-finite value holds the joints where they
    /// were when the hold began. Thrust is applied only when `armed == 1`, each EDF clamped to
    /// `[0, max_thrust]` (non-finite: 0).
    pub fn step(
        &mut self,
        joints: &JointCommand,
        thrust: &ThrustCommand,
    ) -> (JointState, BodyState, SimTruth) {
        self.advance(joints, thrust);
        self.sample()
    }

    /// [`Plant::step`] without building the outputs.
    pub fn advance(&mut self, joints: &JointCommand, thrust: &ThrustCommand) {
        let reference = self.reference(joints);
        self.advance_reference(&reference, thrust);
    }

    /// Advances one tick with the joints driven by CSP drives (the simulated robot): per joint
    /// the drive's interpolated target and its rate, and the velocity feed-forward (the
    /// velocity offset; 0 when none is sent). See `drive.rs` for the loop. Non-finite values
    /// hold the joint where it is. Returns the new sample.
    pub fn step_csp(
        &mut self,
        targets: &CspTargets,
        thrust: &ThrustCommand,
    ) -> (JointState, BodyState, SimTruth) {
        let mut r = Reference {
            q0: targets.position,
            qd: targets.rate,
            ff: targets.feed_forward,
        };
        for j in 0..JOINTS {
            if !(r.q0[j].is_finite() && r.qd[j].is_finite() && r.ff[j].is_finite()) {
                r.q0[j] = self.legs.joints.q[j];
                r.qd[j] = 0.0;
                r.ff[j] = 0.0;
            }
        }
        // A later JointCommand Hold latches afresh.
        self.holding = false;
        let r = self.drives.clamp_reference(&r);
        self.advance_reference(&r, thrust);
        self.sample()
    }

    fn reference(&mut self, cmd: &JointCommand) -> Reference {
        let finite = cmd
            .position
            .iter()
            .chain(&cmd.velocity)
            .all(|x| x.is_finite());
        match cmd.mode() {
            Some(JointMode::Track) if finite => {
                self.holding = false;
                self.drives.clamp_reference(&Reference {
                    q0: cmd.position,
                    qd: cmd.velocity,
                    ff: cmd.velocity,
                })
            }
            _ => {
                if !self.holding {
                    self.holding = true;
                    self.hold_target = self.legs.joints.q;
                }
                Reference {
                    q0: self.hold_target,
                    qd: [0.0; JOINTS],
                    ff: [0.0; JOINTS],
                }
            }
        }
    }

    /// The rigid-body state.
    pub fn state(&self) -> &husky_model::BodyState {
        &self.body
    }

    /// Replaces the rigid-body state (the quaternion is used as given: it is unit by type).
    pub fn set_state(&mut self, state: husky_model::BodyState) {
        self.body = state;
        self.solver.reset();
        self.refresh_instantaneous();
    }

    /// Motor angles, rad (leg-major: FR HF, FR HS, FR K, FL HF, ...).
    pub fn joint_positions(&self) -> &[f64; JOINTS] {
        &self.legs.joints.q
    }

    /// Motor rates, rad/s.
    pub fn joint_velocities(&self) -> &[f64; JOINTS] {
        &self.legs.joints.qd
    }

    /// Replaces the joint state (clamped into the ranges and the rate limit); a following
    /// `Hold` latches these positions.
    pub fn set_joints(&mut self, q: &[f64; JOINTS], qd: &[f64; JOINTS]) {
        let r = self.drives.clamp_reference(&Reference {
            q0: *q,
            qd: *qd,
            ff: *qd,
        });
        self.legs = LegSample::exact(&self.params, JointSample { q: r.q0, qd: r.qd });
        self.holding = false;
        self.solver.reset();
        self.refresh_instantaneous();
    }

    /// A constant external force on the CoM, world frame, N (kept until changed).
    pub fn set_external_force(&mut self, force: Vector3<f64>) {
        self.ext_force = force;
    }

    /// The epoch written into every header.
    pub fn set_epoch(&mut self, epoch: u64) {
        self.epoch = epoch;
    }

    /// Simulated time since start, s.
    pub fn time_s(&self) -> f64 {
        self.tick as f64 * self.ts
    }

    /// Ticks since start.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// The model parameters.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// The options it was built with.
    pub fn options(&self) -> &PlantOptions {
        &self.options
    }

    /// Tick period, s.
    pub fn period_s(&self) -> f64 {
        self.ts
    }

    /// Sub-steps per tick of the configured integrator (`sim.substeps` for RK4,
    /// `sim.stick_slip_substeps` for the stick-slip step).
    pub fn substeps(&self) -> u32 {
        self.substeps
    }

    /// Sub-steps of the ticks in which a foot touches down, when the plant refines them
    /// (`sim.stick_slip_touchdown_substeps`).
    pub fn touchdown_substeps(&self) -> Option<u32> {
        self.touchdown.as_ref().map(|t| t.substeps)
    }

    /// Ticks since start advanced in the touchdown's finer sub-steps
    /// (`sim.stick_slip_touchdown_substeps`; 0 when it does not refine).
    pub fn refined_ticks(&self) -> u64 {
        self.refined_ticks
    }

    /// The integrator that runs (`sim.integrator`).
    pub fn integrator(&self) -> Integrator {
        self.integrator
    }

    /// Highest natural frequency of the ground springs at the standing pose, rad/s
    /// ([`husky_model::contact::normal_frequency`]); the stick-slip step needs `h omega_n <= 1`.
    pub fn normal_frequency(&self) -> f64 {
        self.omega_n
    }

    /// Gauss-Seidel sweeps of the contact solver in the last tick, over all its sub-steps
    /// (stick-slip; 0 for RK4).
    pub fn contact_sweeps(&self) -> u32 {
        self.sweeps
    }

    /// Kicks since start whose contact solver stopped at its sweep cap before its tolerance.
    pub fn unconverged_kicks(&self) -> u64 {
        self.unconverged
    }

    /// The sub-step, s.
    pub fn substep_s(&self) -> f64 {
        self.h
    }

    /// The friction stiffness bound at the standing height and static load.
    pub fn substep_bound(&self) -> &SubstepBound {
        &self.bound
    }

    /// `h_max / h`: the factor by which the stance load may exceed `m g` before the configured
    /// sub-step leaves the RK4 stability region (below 1 only with `allow_unstable_substep`).
    pub fn substep_margin(&self) -> f64 {
        self.bound.h_max / self.h
    }

    /// `h lambda / 2.785` over the last tick, from its average foot loads
    /// ([`husky_model::ground::contact_eigenvalue_bound`]): above 1 the friction loop was outside
    /// RK4's stability region (load peaks beyond [`Plant::substep_margin`] times `m g`, e.g. hard
    /// touchdowns) and the feet chattered. Tick averages hide the first instants of an impact,
    /// so this can read a little low during one.
    pub fn stiffness_ratio(&self) -> f64 {
        self.stiffness_ratio
    }

    /// Ticks since start whose [`Plant::stiffness_ratio`] exceeded 1 (a counter for status).
    pub fn stiff_ticks(&self) -> u64 {
        self.stiff_ticks
    }

    /// Foot positions, world frame, now.
    pub fn foot_positions(&self) -> [Vector3<f64>; LEGS] {
        core::array::from_fn(|i| self.body.point_to_world(&self.legs.kin.foot(i)))
    }

    /// Foot positions in the body frame now (`r_i = p_h,i + d_i`).
    pub fn feet_in_body(&self) -> [Vector3<f64>; LEGS] {
        core::array::from_fn(|i| self.legs.kin.foot(i))
    }
}
