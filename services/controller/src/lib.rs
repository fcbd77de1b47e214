//! The optimisation-free controller of Husky Carbon (paper Fig. 3; docs/model.md sections 8-11).
//!
//! [`Controller::step`] is a pure function of its inputs and its own state: the newest
//! JointState, BodyState and OperatorCommand and the tick time in; JointCommand, ThrustCommand,
//! GrfEstimate and ControllerTelemetry out. No I/O, no clock, no allocation (proved by a counting
//! allocator in the tests). The 2 kHz process around it is [`process`].
//!
//! Per tick, stage by stage (the controller's state is one struct per stage, in `stages/`):
//! 1. Supervision: the inputs check. An input older than `stale_after_ms` (a BodyState:
//!    `body_stale_after_ms`), an invalid sample, disagreeing sources, a drive fault, a tilt
//!    beyond `max_tilt_rad`, or a jump of the controller's own tick clock by more than
//!    `stale_after_ms` (a stall: it missed its deadlines) are hold reasons. A new (source,
//!    epoch) on a plant channel is a swap: the ERG, the observer and the estimator start again.
//! 2. Estimator ([`estimator`], below).
//! 3. The mode machine ([`modes`], docs/state-machine.md; every mode change goes through one
//!    function): a hold reason puts the controller in Hold (joints held, thrust zero,
//!    disarmed), a latched e-stop ([`Inputs::estop`]) in EStop (the same outputs) until the
//!    explicit clear, then Hold. Idle, Hold and EStop are passive: the controller leaves them
//!    only for an operator's Stand received after the entry, once the data has been fresh for
//!    `recover_ticks` ticks; it then stands up (the ERG and the observer re-initialised). A swap
//!    is a Hold and the same path. Operator modes are events, acted on once (by the command's
//!    header epoch and sequence number); the velocity is a level.
//! 4. Reference: one body reference pose (position advancing at v_w, level, fixed yaw) for
//!    every stance foot, so the stance commands are one rigid motion of the body over its feet
//!    (docs/model.md section 8.3); after a stand-up it ramps to the standing height.
//! 5. Thrust: attitude PD and thrust allocation ([`attitude`]).
//! 6. Gait ([`gait`]): the diagonal trot. A swing starts at the measured foot (not at the last
//!    stance command, which the drives' tracking error puts off it); a foot's anchor at
//!    touchdown is taken in the reference frame from the swing command, so the command is
//!    continuous through touchdown.
//! 7. The ERG on v_w ([`erg`]), with the thrust of this tick in its prediction; the reference
//!    advances at v_w and is kept within `max_ref_error_m` of the measured body.
//! 8. Legs: Raibert placement and swing paths in the world frame, stance feet from their
//!    anchors, inverse kinematics.
//! 9. The momentum observer ([`observer`]), its force split over the feet that carry load
//!    ([`contact`]: from the joint torques, with hysteresis), and the constrained-model baseline
//!    ([`constrained`]) on the gait's stance feet.
//!
//! Body position and velocity: the estimator ([`estimator`]) runs every tick that has valid
//! inputs, before the control law, from the IMU part of BodyState, the leg kinematics of the
//! feet in contact (last tick's stance mask and-ed with the observer's per-foot normal force
//! above `controller.observer.contact_threshold_n`) and each foot's sink into the ground under
//! its joint-torque load. With `state_source = "estimate"` the
//! controller uses its output and never reads BodyState's position or velocity; with `"truth"`
//! (simulation only: on a Hardware source the controller holds with
//! [`hold_reason::ESTIMATOR`]) it uses the plant's and the estimator runs beside it, so the
//! telemetry always carries the estimate and its covariance. `"auto"` (the default) is
//! `"truth"` on the simulated plant and `"estimate"` on hardware, decided on every BodyState's
//! source, so a hot swap needs no change of configuration.
//!
//! Parameters: each stage's are built once from the configuration by its own `from_config`
//! (e.g. [`erg::ErgParams::from_config`], [`estimator::EstimatorParams::from_config`]), beside
//! the code that uses them.

#![warn(missing_docs)]

pub mod attitude;
pub mod constrained;
pub mod contact;
pub mod erg;
pub mod estimator;
pub mod gait;
pub mod modes;
pub mod observer;
pub mod split;
mod stages;

use husky_config::{Config, StateSource};
use husky_model::Params;
use ipc_types::{
    BodyState, ControllerMode, ControllerTelemetry, GrfEstimate, Header, JointCommand, JointMode,
    JointState, LEGS, Message, OperatorCommand, Source, ThrustCommand, hold_reason,
};

use estimator::{Estimator, EstimatorParams, ImuLegs};
use modes::{Action, Event};
use stages::Meas;
use stages::erg::{ErgStage, prediction};
use stages::gait::{GaitParams, GaitStage};
use stages::legs::Legs;
use stages::observer::ObserverStage;
use stages::reference::{Reference, ReferenceParams};
use stages::supervision::{Check, SupervisionParams, Supervisor};
use stages::thrust::ThrustStage;

/// Why a controller could not be built from a configuration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ControllerError {
    /// The thruster layout cannot make roll and pitch moments.
    #[error("robot.thruster_position_m: the EDFs cannot make both roll and pitch moments")]
    Thrusters,
}

/// What the controller reads in one tick.
#[derive(Debug, Clone, Copy)]
pub struct Inputs<'a> {
    /// The tick's time, ns of CLOCK_MONOTONIC (simulated time in lockstep).
    pub now_ns: u64,
    /// Newest valid JointState, if one was ever received.
    pub joint_state: Option<&'a JointState>,
    /// Newest valid BodyState, if one was ever received.
    pub body_state: Option<&'a BodyState>,
    /// Newest valid OperatorCommand, if any (a command that fails validation here is ignored:
    /// the process drops and counts malformed ones before they get here).
    pub operator: Option<&'a OperatorCommand>,
    /// Plant samples rejected by validation since the last tick (any puts the controller in
    /// Hold).
    pub rejected: u32,
    /// The e-stop latch ([`ipc_types::EStopLatch::latched`]) is set: mode EStop until it is not.
    pub estop: bool,
}

/// What the controller writes in one tick.
#[derive(Debug, Clone, Copy)]
pub struct Outputs {
    /// Joint targets.
    pub joints: JointCommand,
    /// EDF thrusts.
    pub thrust: ThrustCommand,
    /// Ground-force estimates.
    pub grf: GrfEstimate,
    /// Telemetry.
    pub telemetry: ControllerTelemetry,
}

/// The controller (module docs).
#[derive(Debug, Clone)]
pub struct Controller {
    params: Params,
    ts: f64,
    epoch: u64,
    supervisor: Supervisor,
    estimator: Estimator,
    reference: Reference,
    thrust: ThrustStage,
    gait: GaitStage,
    erg: ErgStage,
    legs: Legs,
    observer: ObserverStage,
}

impl Controller {
    /// A controller in Idle, from a validated configuration.
    pub fn new(config: &Config) -> Result<Self, ControllerError> {
        let params = Params::from_config(config);
        Ok(Self {
            ts: 1.0 / config.controller.rate_hz,
            epoch: 1,
            supervisor: Supervisor::new(SupervisionParams::from_config(config)),
            estimator: Estimator::new(EstimatorParams::from_config(config)),
            reference: Reference::new(ReferenceParams::from_config(config)),
            thrust: ThrustStage::from_config(config, &params)?,
            gait: GaitStage::new(GaitParams::from_config(config)),
            erg: ErgStage::from_config(config),
            legs: Legs::new(),
            observer: ObserverStage::from_config(config, &params),
            params,
        })
    }

    /// Sets the epoch stamped on every output (new for every start of the process).
    pub fn set_epoch(&mut self, epoch: u64) {
        self.epoch = epoch;
    }

    /// The current mode.
    pub fn mode(&self) -> ControllerMode {
        self.supervisor.mode()
    }

    /// The mode machine's state (mode and pending operator requests).
    pub fn machine(&self) -> modes::State {
        self.supervisor.state()
    }

    /// The robot parameters the controller uses.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// Where the body position and velocity come from (`controller.state_source`, as configured:
    /// `Auto` stays `Auto`; see [`Controller::uses_estimate`]).
    pub fn state_source(&self) -> StateSource {
        self.supervisor.p.state_source
    }

    /// Whether the controller runs on its estimate for a body state like `bs` (`auto`: when it
    /// comes from hardware).
    pub fn uses_estimate(&self, bs: &BodyState) -> bool {
        self.supervisor.uses_estimate(bs)
    }

    /// The body position and velocity estimator.
    pub fn estimator(&self) -> &Estimator {
        &self.estimator
    }

    /// The applied velocity reference v_w.
    pub fn v_w(&self) -> [f64; 2] {
        self.erg.v_w()
    }

    /// One tick (module docs): the stages in their order. Allocation-free.
    pub fn step(&mut self, inp: &Inputs) -> Outputs {
        let mut check = self.supervisor.check(inp);
        if check.plant_changed {
            self.observer.reset();
            self.erg.reset();
            self.estimator.forget();
        }
        let meas = self.measure(inp, &mut check);
        let active = self.modes(inp, &check, meas);
        match &active {
            Some(m) => self.control(m),
            None => self.hold(inp.joint_state),
        }
        let mut grf = GrfEstimate::zeroed();
        self.observer.step(
            active.as_ref(),
            &self.params.thruster,
            self.gait.stance_mask,
            &self.thrust.applied,
            &mut grf,
        );
        self.outputs(inp, active.as_ref(), grf)
    }

    /// The measurement and the estimator's tick, when the inputs allow (else the estimator
    /// starts again from the kinematics); a tilt is a hold reason.
    fn measure(&mut self, inp: &Inputs, check: &mut Check) -> Option<Meas> {
        match (inp.joint_state, inp.body_state) {
            (Some(js), Some(bs)) if check.reason & !hold_reason::RECOVERING == 0 => {
                let mut m = Meas::new(&self.params, js, bs, self.supervisor.uses_estimate(bs));
                self.estimate(&mut m);
                if self.supervisor.tilted(&m) {
                    check.reason |= hold_reason::TILT;
                    None
                } else {
                    Some(m)
                }
            }
            _ => {
                // A data gap or a fault: the estimator starts again from the kinematics.
                self.estimator.reset();
                None
            }
        }
    }

    /// The estimator's tick; with `state_source = "estimate"` its output becomes the measurement.
    fn estimate(&mut self, m: &mut Meas) {
        self.estimator.update(&ImuLegs {
            q: &m.q,
            w: &m.w,
            specific_force: &m.specific_force,
            r: &m.r_body,
            r_dot: &m.r_dot,
            contact: self.observer.contacts(self.gait.stance_mask),
            normal_force: m.normal_force.as_ref(),
        });
        if m.estimated {
            m.p = self.estimator.position();
            m.v = self.estimator.velocity();
        }
    }

    /// The mode machine's events before the control law; the measurement if the mode controls.
    fn modes(&mut self, inp: &Inputs, check: &Check, meas: Option<Meas>) -> Option<Meas> {
        let fresh = meas.is_some() && check.reason & !hold_reason::RECOVERING == 0;
        let action = self.supervisor.events(inp, check, fresh);
        let m = meas.filter(|_| fresh)?;
        self.act(action, &m);
        self.supervisor.tracking().then_some(m)
    }

    /// What a transition does beyond the new mode (`modes::Action`).
    fn act(&mut self, action: Action, m: &Meas) {
        match action {
            Action::None => {}
            Action::EnterStanding => {
                let anchors = self.gait.stand(m);
                let t0 = self.supervisor.tick() as f64 * self.ts;
                self.reference.stand(m, &anchors, t0);
                self.erg.reset();
                self.observer.reset();
                self.legs.stand(m);
            }
            Action::StartGait => self.gait.start(),
            Action::EndGait => {
                self.gait.end();
                self.erg.reset();
            }
        }
    }

    /// The control law: reference, thrust, gait, ERG, legs.
    fn control(&mut self, m: &Meas) {
        let now = self.supervisor.tick() as f64 * self.ts;
        let stepping = self.supervisor.walking();
        if self.reference.ramp(now) && self.supervisor.mode() == ControllerMode::Standing {
            let action = self.supervisor.apply(Event::StoodUp);
            self.act(action, m);
        }
        let thrust = self.thrust.step(m);
        self.gait.stance_mask = if stepping { self.step_gait(m) } else { 0b1111 };
        let walking = self.supervisor.walking();
        let v_w_prev = self.erg.v_w();
        if walking {
            let pred = prediction(
                m,
                &thrust,
                &self.params.thruster,
                &self.gait,
                &self.reference,
                &self.legs.r_cmd,
            );
            let r = if self.supervisor.mode() == ControllerMode::Stopping
                || self.gait.in_stand_phase()
            {
                [0.0, 0.0]
            } else {
                self.supervisor.r()
            };
            self.erg.govern(&pred, r);
        } else {
            self.erg.rest();
        }
        let v_w = self.erg.v_w();
        self.reference
            .follow(m, walking.then_some((v_w, v_w_prev)), self.ts);
        let swing = self
            .gait
            .swing_feet(walking, v_w, m, &self.reference, &self.params.hip);
        self.legs.command(
            &self.params,
            m,
            walking.then_some(v_w),
            &self.reference,
            &self.gait.anchor,
            &swing,
        );
    }

    /// The gait's tick; the stance mask (all four feet when a stop ends the gait).
    fn step_gait(&mut self, m: &Meas) -> u32 {
        let landed = self
            .gait
            .advance(self.ts, m, &self.reference, &self.legs.r_cmd);
        let v_w = self.erg.v_w();
        if self.supervisor.mode() == ControllerMode::Stopping
            && landed
            && v_w[0].abs() < 5e-3
            && v_w[1].abs() < 5e-3
        {
            // The swinging pair has landed and the body has stopped: end the gait here,
            // before the other pair lifts (it is at most one tick into its swing).
            let action = self.supervisor.apply(Event::GaitEnded);
            self.act(action, m);
            if action == Action::EndGait {
                return 0b1111;
            }
        }
        self.gait.stance()
    }

    /// Not controlling: the leg targets kept, nothing requested of the thrusters or the ERG.
    fn hold(&mut self, js: Option<&JointState>) {
        self.legs.hold(js);
        // Not stepping: the estimator takes every foot as on the ground, not the last gait's
        // stance pair (in Idle, before the first control tick, it would run on the IMU alone).
        self.gait.stance_mask = 0b1111;
        self.thrust.hold();
        self.erg.idle();
    }

    fn header(&self, now_ns: u64) -> Header {
        Header::new(Source::Software, self.epoch, self.supervisor.tick(), now_ns)
    }

    fn outputs(&self, inp: &Inputs, m: Option<&Meas>, mut grf: GrfEstimate) -> Outputs {
        let hdr = self.header(inp.now_ns);
        let mode = self.supervisor.mode();
        // What the mode commands; the control law's values only with this tick's measurement.
        let c = modes::commands(mode);
        let running = m.is_some();
        let mut joints = JointCommand::zeroed();
        joints.header = hdr;
        joints.position = self.legs.q_cmd;
        if running && c.joints == JointMode::Track {
            joints.mode = JointMode::Track as u32;
            joints.velocity = self.legs.qd_cmd;
        } else if c.joints == JointMode::EStop {
            joints.mode = JointMode::EStop as u32;
        } else {
            joints.mode = JointMode::Hold as u32;
        }
        let mut thrust = ThrustCommand::zeroed();
        thrust.header = hdr;
        if running && c.thrust == modes::Thrust::Attitude {
            thrust.thrust_n = self.thrust.thrust;
        }
        thrust.armed = u32::from(running && c.armed);
        if mode == ControllerMode::EStop {
            thrust.flags = ipc_types::thrust_flags::ESTOP;
        }
        grf.header = hdr;
        Outputs {
            joints,
            thrust,
            grf,
            telemetry: self.telemetry(hdr, inp, m),
        }
    }

    fn telemetry(&self, hdr: Header, inp: &Inputs, m: Option<&Meas>) -> ControllerTelemetry {
        let mut t = ControllerTelemetry::zeroed();
        t.header = hdr;
        t.tick = self.supervisor.tick();
        t.mode = self.supervisor.mode() as u32;
        if let Some(id) = self.supervisor.plant() {
            t.plant_source = id.joint.0;
            t.plant_epoch = id.joint.1;
        }
        t.hold_reason = self.supervisor.hold_reason();
        t.stance_mask = if m.is_some() {
            self.gait.stance_mask
        } else {
            0
        };
        t.gait_phase = if self.supervisor.walking() {
            self.gait.phase()
        } else {
            0.0
        };
        t.v_w = self.erg.v_w();
        t.r = self.supervisor.r();
        t.erg_margin = self.erg.margin;
        t.erg_delta = self.erg.delta;
        if let Some(m) = m {
            let (_, _, yaw_ref) = self.reference.q_ref.euler_angles();
            t.attitude_error = [-m.roll, -m.pitch, yaw_ref - m.yaw];
        }
        if self.estimator.is_initialised() {
            let (p, v) = (self.estimator.position(), self.estimator.velocity());
            t.est_position = [p.x, p.y, p.z];
            t.est_velocity = [v.x, v.y, v.z];
            t.est_covariance = self.estimator.covariance_diag();
        }
        let w = self.thrust.wrench_req;
        t.wrench = [w.x, w.y, w.z];
        let p = self.reference.p_ref;
        t.body_ref = [p.x, p.y, p.z];
        t.rejected_inputs = self.supervisor.rejected_total();
        t.body_stamp_ns = inp.body_state.map_or(0, |b| b.header.stamp_ns);
        t
    }
}
