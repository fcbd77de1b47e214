//! The optimisation-free controller of Husky Carbon (paper Fig. 3; docs/model.md sections 8-11).
//!
//! [`Controller::step`] is a pure function of its inputs and its own state: the newest
//! JointState, BodyState and OperatorCommand and the tick time in; JointCommand, ThrustCommand,
//! GrfEstimate and ControllerTelemetry out. No I/O, no clock, no allocation (proved by a counting
//! allocator in the tests). The 2 kHz process around it lives in the `husky` binary.
//!
//! Per tick:
//! 1. Supervision and the mode machine ([`modes`], docs/state-machine.md): an input older than
//!    `stale_after_ms` (a BodyState: `body_stale_after_ms`), an invalid sample, disagreeing
//!    sources, a drive fault, a tilt beyond `max_tilt_rad`, or a jump of the controller's own
//!    tick clock by more than `stale_after_ms` (a stall: it missed its deadlines) put the
//!    controller in Hold (joints held, thrust zero, disarmed). A latched e-stop
//!    ([`Inputs::estop`]) puts it in EStop (the same outputs) until the explicit clear, then Hold.
//!    Idle, Hold and EStop are passive: the controller leaves them only for an operator's Stand
//!    received after the entry, once the data has been fresh for `recover_ticks` ticks; it then
//!    stands up (the ERG and the observer re-initialised). A new (source, epoch) on a plant
//!    channel is a swap: Hold, and the same path. Operator modes are events, acted on once
//!    (by the command's header epoch and sequence number); the velocity is a level.
//! 2. Gait ([`gait`]): the diagonal trot, Raibert placement, swing paths in the world frame. A
//!    swing starts at the measured foot (not at the last stance command, which the drives'
//!    tracking error puts off it).
//! 3. Stance legs by inverse kinematics from one body reference pose (position advancing at v_w,
//!    level, fixed yaw) for every stance foot, so the stance commands are one rigid motion of the
//!    body over its feet (docs/model.md section 8.3); the reference is kept within `max_ref_error_m` of
//!    the measured body. A foot's anchor at touchdown is taken in the reference frame from the
//!    swing command, so the command is continuous through touchdown.
//! 4. Attitude PD and thrust allocation ([`attitude`]).
//! 5. The ERG on v_w ([`erg`]), with the thrust of this tick in its prediction.
//! 6. The momentum observer ([`observer`]) and the constrained-model baseline ([`constrained`]).
//!
//! Body position and velocity: the estimator ([`estimator`]) runs every tick that has valid
//! inputs, before everything above, from the IMU part of BodyState and the leg kinematics of
//! the feet in contact (last tick's stance mask and-ed with the observer's per-foot normal force
//! above `controller.observer.contact_threshold_n`). With `state_source = "estimate"` the
//! controller uses its output and never reads BodyState's position or velocity; with `"truth"`
//! (simulation only: on a Hardware source the controller holds with
//! [`hold_reason::ESTIMATOR`]) it uses the plant's and the estimator runs beside it, so the
//! telemetry always carries the estimate and its covariance. `"auto"` (the default) is
//! `"truth"` on the simulated plant and `"estimate"` on hardware, decided on every BodyState's
//! source, so a hot swap needs no change of configuration.

#![warn(missing_docs)]

pub mod attitude;
pub mod constrained;
pub mod erg;
pub mod estimator;
pub mod gait;
pub mod modes;
pub mod observer;
pub mod split;

use husky_config::{Config, StateSource};
use husky_model::Params;
use ipc_types::{
    BodyState, ControllerMode, ControllerTelemetry, GrfEstimate, Header, JOINTS, JointCommand,
    JointMode, JointState, LEGS, Message, OperatorCommand, OperatorMode, Source, ThrustCommand,
    body_valid, drive_status, hold_reason,
};
use nalgebra::{UnitQuaternion, Vector3, Vector6};

use attitude::{Allocator, AttitudePd};
use constrained::ConstrainedModel;
use erg::{Erg, ErgParams, PredFoot, PredState};
use estimator::{Estimator, EstimatorParams, ImuLegs};
use gait::{GaitTiming, Landing, LegPhase, Placement};
use observer::{MomentumObserver, thrust_wrench};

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

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct PlantId {
    joint: (u32, u64),
    body: (u32, u64),
}

#[derive(Debug, Clone, Copy)]
struct StandRamp {
    t0: f64,
    p0: Vector3<f64>,
    q0: UnitQuaternion<f64>,
    p1: Vector3<f64>,
    q1: UnitQuaternion<f64>,
}

#[derive(Debug, Clone, Copy)]
struct SwingLeg {
    start: Vector3<f64>,
    target: Vector3<f64>,
}

/// Measured quantities of one tick.
#[derive(Debug, Clone, Copy)]
struct Meas {
    p: Vector3<f64>,
    v: Vector3<f64>,
    q: UnitQuaternion<f64>,
    w: Vector3<f64>,
    roll: f64,
    pitch: f64,
    yaw: f64,
    joints: [f64; JOINTS],
    r_body: [Vector3<f64>; LEGS],
    r_dot: [Vector3<f64>; LEGS],
    specific_force: Vector3<f64>,
    /// `p` and `v` are the estimator's (filled in by [`Controller::estimate`]).
    estimated: bool,
}

/// The controller (module docs).
#[derive(Debug, Clone)]
pub struct Controller {
    params: Params,
    ts: f64,
    body_height: f64,
    stand_up_s: f64,
    state_source: StateSource,
    timing: GaitTiming,
    placement: Placement,
    swing_height: f64,
    touchdown_depth: f64,
    landing: Landing,
    stale_after_ns: u64,
    body_stale_after_ns: u64,
    recover_ticks: u32,
    max_tilt: f64,
    max_ref_error: f64,
    pd: AttitudePd,
    allocator: Allocator,
    erg: Erg,
    observer: MomentumObserver,
    constrained: ConstrainedModel,
    estimator: Estimator,
    contact_threshold: f64,
    /// Observer updates since its last reset, and its last per-foot normal forces.
    observer_ticks: u32,
    observer_fz: [f64; LEGS],
    epoch: u64,

    sm: modes::State,
    tick: u64,
    last_now_ns: Option<u64>,
    plant: Option<PlantId>,
    fresh_ticks: u32,
    hold_reason: u32,
    rejected_total: u64,
    last_operator: Option<(u64, u64)>,
    r: [f64; 2],

    ramp: Option<StandRamp>,
    p_ref: Vector3<f64>,
    q_ref: UnitQuaternion<f64>,
    ground_z: f64,
    anchor: [Vector3<f64>; LEGS],
    swing: [Option<SwingLeg>; LEGS],
    t_walk: f64,
    phase_prev: [LegPhase; LEGS],

    q_cmd: [f64; JOINTS],
    qd_cmd: [f64; JOINTS],
    r_cmd: [Vector3<f64>; LEGS],
    stance_mask: u32,
    thrust_now: [f64; 4],
    have_cmd: bool,
    thrust_prev: [f64; 4],
    erg_margin: f64,
    erg_delta: f64,
    wrench_req: Vector3<f64>,
}

fn yaw_only(yaw: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(0.0, 0.0, yaw)
}

fn smooth(x: f64) -> f64 {
    gait::blend(x).0
}

impl Controller {
    /// A controller in Idle, from a validated configuration.
    pub fn new(config: &Config) -> Result<Self, ControllerError> {
        let params = Params::from_config(config);
        let c = &config.controller;
        let ts = 1.0 / c.rate_hz;
        let timing = GaitTiming {
            swing_s: c.gait.step_time_s,
            duty: c.gait.duty,
            stand_phase_s: c.gait.stand_phase_s,
        };
        let allocator = Allocator::new(
            &params.thruster,
            params.max_thrust,
            c.allocation.bias_thrust_n,
        )
        .ok_or(ControllerError::Thrusters)?;
        let erg = Erg::new(
            ErgParams {
                kappa: c.erg.kappa,
                eta: c.erg.eta,
                zeta: c.erg.zeta,
                delta_box: c.erg.delta_box,
                delta_n: c.erg.delta_n,
                horizon_s: c.erg.horizon_s,
                step_s: c.erg.prediction_step_s,
                v_max: c.erg.v_max_m_s,
                mu: c.mu,
                uz_min: c.erg.min_normal_force_n,
                omega: 2.0 * core::f64::consts::PI * c.erg.tracking_bandwidth_hz,
                zeta_t: c.erg.tracking_damping,
                mass: params.mass,
                gravity: params.gravity,
                ts,
            },
            c.erg.enabled,
        );
        let observer = MomentumObserver::new(
            c.observer.gain,
            ts,
            params.mass,
            params.inertia,
            params.gravity,
        );
        let constrained =
            ConstrainedModel::new(params.mass, &Vector3::from(config.robot.inertia_kg_m2));
        Ok(Self {
            placement: Placement {
                k_v: c.gait.raibert_gain_s,
                k_roll: c.gait.roll_gain_m_per_rad,
                max_step: c.gait.max_step_m,
                stance_s: timing.stance_s(),
            },
            timing,
            swing_height: c.gait.swing_height_m,
            touchdown_depth: c.gait.touchdown_depth_m,
            landing: Landing {
                share: c.gait.landing_share,
                speed: c.gait.landing_speed_m_s,
            },
            stale_after_ns: (c.safety.stale_after_ms * 1e6) as u64,
            body_stale_after_ns: (c.safety.body_stale_after_ms * 1e6) as u64,
            recover_ticks: c.safety.recover_ticks,
            max_tilt: c.safety.max_tilt_rad,
            max_ref_error: c.safety.max_ref_error_m,
            pd: AttitudePd {
                kp: c.attitude.kp_n_m_per_rad,
                kd: c.attitude.kd_n_m_s_per_rad,
            },
            allocator,
            erg,
            observer,
            constrained,
            estimator: Estimator::new(EstimatorParams::from_config(config)),
            contact_threshold: c.observer.contact_threshold_n,
            observer_ticks: 0,
            observer_fz: [0.0; LEGS],
            ts,
            body_height: c.body_height_m,
            stand_up_s: c.stand_up_time_s,
            state_source: c.state_source,
            params,
            epoch: 1,
            sm: modes::State::START,
            tick: 0,
            last_now_ns: None,
            plant: None,
            fresh_ticks: 0,
            hold_reason: 0,
            rejected_total: 0,
            last_operator: None,
            r: [0.0; 2],
            ramp: None,
            p_ref: Vector3::zeros(),
            q_ref: UnitQuaternion::identity(),
            ground_z: 0.0,
            anchor: [Vector3::zeros(); LEGS],
            swing: [None; LEGS],
            t_walk: 0.0,
            phase_prev: [LegPhase::Stance(0.0); LEGS],
            q_cmd: [0.0; JOINTS],
            qd_cmd: [0.0; JOINTS],
            r_cmd: [Vector3::zeros(); LEGS],
            // Idle and Hold: the feet are taken to be on the ground (the estimator's contacts).
            stance_mask: 0b1111,
            thrust_now: [0.0; 4],
            have_cmd: false,
            thrust_prev: [0.0; 4],
            erg_margin: f64::INFINITY,
            erg_delta: 0.0,
            wrench_req: Vector3::zeros(),
        })
    }

    /// Sets the epoch stamped on every output (new for every start of the process).
    pub fn set_epoch(&mut self, epoch: u64) {
        self.epoch = epoch;
    }

    /// The current mode.
    pub fn mode(&self) -> ControllerMode {
        self.sm.mode
    }

    /// The mode machine's state (mode and pending operator requests).
    pub fn machine(&self) -> modes::State {
        self.sm
    }

    fn apply(&mut self, event: modes::Event) -> modes::Action {
        let (next, action) = modes::transition(self.sm, event);
        self.sm = next;
        action
    }

    /// The robot parameters the controller uses.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// Where the body position and velocity come from (`controller.state_source`, as configured:
    /// `Auto` stays `Auto`; see [`Controller::uses_estimate`]).
    pub fn state_source(&self) -> StateSource {
        self.state_source
    }

    /// Whether the controller runs on its estimate for a body state like `bs` (`auto`: when it
    /// comes from hardware).
    pub fn uses_estimate(&self, bs: &BodyState) -> bool {
        let hardware = bs.header.source() == Some(Source::Hardware);
        self.state_source.resolve(hardware) == StateSource::Estimate
    }

    /// The body position and velocity estimator.
    pub fn estimator(&self) -> &Estimator {
        &self.estimator
    }

    /// The applied velocity reference v_w.
    pub fn v_w(&self) -> [f64; 2] {
        self.erg.v_w()
    }

    fn check_inputs(&self, inp: &Inputs) -> (u32, Option<PlantId>) {
        let mut reason = 0;
        if inp.rejected > 0 {
            reason |= hold_reason::INVALID_INPUT;
        }
        let (Some(js), Some(bs)) = (inp.joint_state, inp.body_state) else {
            if inp.joint_state.is_none() {
                reason |= hold_reason::JOINT_STATE_STALE;
            }
            if inp.body_state.is_none() {
                reason |= hold_reason::BODY_STATE_STALE;
            }
            return (reason, None);
        };
        let age = |h: &Header| inp.now_ns.saturating_sub(h.stamp_ns);
        if age(&js.header) > self.stale_after_ns {
            reason |= hold_reason::JOINT_STATE_STALE;
        }
        if age(&bs.header) > self.body_stale_after_ns {
            reason |= hold_reason::BODY_STATE_STALE;
        }
        let src_ok = |s: Option<Source>| matches!(s, Some(Source::Sim) | Some(Source::Hardware));
        if js.header.source != bs.header.source
            || !src_ok(js.header.source())
            || !src_ok(bs.header.source())
        {
            reason |= hold_reason::SOURCE_MISMATCH;
        }
        if js
            .status
            .iter()
            .any(|s| s & drive_status::FAULT != 0 || s & drive_status::ENABLED == 0)
        {
            reason |= hold_reason::DRIVE_FAULT;
        }
        let hardware = bs.header.source() == Some(Source::Hardware);
        let source = self.state_source.resolve(hardware);
        let need = match source {
            StateSource::Estimate => body_valid::IMU,
            _ => body_valid::ALL,
        };
        if bs.valid & need != need || (source == StateSource::Truth && hardware) {
            reason |= hold_reason::ESTIMATOR;
        }
        let id = PlantId {
            joint: (js.header.source, js.header.epoch),
            body: (bs.header.source, bs.header.epoch),
        };
        (reason, Some(id))
    }

    fn measure(&self, js: &JointState, bs: &BodyState) -> Meas {
        let o = bs.orientation;
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(o[0], o[1], o[2], o[3]));
        let (roll, pitch, yaw) = q.euler_angles();
        let mut r_body = [Vector3::zeros(); LEGS];
        let mut r_dot = [Vector3::zeros(); LEGS];
        for leg in 0..LEGS {
            let j = 3 * leg;
            let qi = [js.position[j], js.position[j + 1], js.position[j + 2]];
            let qdi = [js.velocity[j], js.velocity[j + 1], js.velocity[j + 2]];
            r_body[leg] = self.params.foot_in_body(leg, qi);
            r_dot[leg] = self.params.foot_velocity_in_body(leg, qi, qdi);
        }
        // Position and velocity: the plant's only for `truth`; `estimate` fills them in.
        let estimated = self.uses_estimate(bs);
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
            estimated,
        }
    }

    /// The estimator's tick; with `state_source = "estimate"` its output becomes the measurement.
    fn estimate(&mut self, m: &mut Meas) {
        // The observer's forces are trusted once it has settled (its error halves every tick).
        const OBSERVER_SETTLE_TICKS: u32 = 10;
        let mut contact = self.stance_mask;
        if self.observer_ticks >= OBSERVER_SETTLE_TICKS {
            for leg in 0..LEGS {
                if self.observer_fz[leg] <= self.contact_threshold {
                    contact &= !(1 << leg);
                }
            }
        }
        self.estimator.update(&ImuLegs {
            q: &m.q,
            w: &m.w,
            specific_force: &m.specific_force,
            r: &m.r_body,
            r_dot: &m.r_dot,
            contact,
        });
        if m.estimated {
            m.p = self.estimator.position();
            m.v = self.estimator.velocity();
        }
    }

    fn enter_standing(&mut self, m: &Meas) {
        for leg in 0..LEGS {
            self.anchor[leg] = m.p + m.q * m.r_body[leg];
        }
        self.ground_z = self.anchor.iter().map(|a| a.z).sum::<f64>() / LEGS as f64;
        let target_q = yaw_only(m.yaw);
        let target_p = Vector3::new(m.p.x, m.p.y, self.ground_z + self.body_height);
        self.ramp = Some(StandRamp {
            t0: self.tick as f64 * self.ts,
            p0: m.p,
            q0: m.q,
            p1: target_p,
            q1: target_q,
        });
        self.p_ref = m.p;
        self.q_ref = m.q;
        self.swing = [None; LEGS];
        self.phase_prev = [LegPhase::Stance(0.0); LEGS];
        self.t_walk = 0.0;
        self.erg.reset([0.0, 0.0]);
        self.observer.reset();
        self.observer_ticks = 0;
        if !self.have_cmd {
            self.r_cmd = m.r_body;
        }
    }

    fn hold_outputs(&mut self, js: Option<&JointState>) {
        if !self.have_cmd
            && let Some(js) = js
        {
            self.q_cmd = js.position;
        }
        self.thrust_prev = [0.0; 4];
        // Not stepping: the estimator takes every foot as on the ground, not the last gait's
        // stance pair (in Idle, before the first control tick, it would run on the IMU alone).
        self.stance_mask = 0b1111;
        self.wrench_req = Vector3::zeros();
        self.erg_margin = f64::INFINITY;
        self.erg_delta = 0.0;
    }

    fn header(&self, now_ns: u64) -> Header {
        Header::new(Source::Software, self.epoch, self.tick, now_ns)
    }

    /// One tick (module docs). Allocation-free.
    pub fn step(&mut self, inp: &Inputs) -> Outputs {
        use modes::{Action, Event};
        self.tick += 1;
        self.rejected_total += u64::from(inp.rejected);
        let (mut reason, id) = self.check_inputs(inp);

        // The controller's own clock: a jump of more than the staleness limit between two
        // ticks is a stall (missed deadlines); what it computed before is out of date.
        if let Some(last) = self.last_now_ns
            && inp.now_ns.saturating_sub(last) > self.stale_after_ns
        {
            reason |= hold_reason::STALLED;
        }
        self.last_now_ns = Some(inp.now_ns);

        // A new (source, epoch) on a plant channel: a swap (or the first plant).
        let mut new_plant = false;
        if let Some(id) = id
            && self.plant != Some(id)
        {
            if self.plant.is_some() {
                reason |= hold_reason::RECOVERING;
                new_plant = true;
            }
            self.plant = Some(id);
            self.fresh_ticks = 0;
            self.observer.reset();
            self.observer_ticks = 0;
            self.erg.reset([0.0, 0.0]);
            self.estimator.forget();
        }

        let meas = match (inp.joint_state, inp.body_state) {
            (Some(js), Some(bs)) if reason & !hold_reason::RECOVERING == 0 => {
                let mut m = self.measure(js, bs);
                self.estimate(&mut m);
                if m.roll.abs() > self.max_tilt || m.pitch.abs() > self.max_tilt {
                    reason |= hold_reason::TILT;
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
        };
        let fresh = meas.is_some() && reason & !hold_reason::RECOVERING == 0;

        // The mode machine's events, in their order (modes module docs).
        if inp.estop {
            self.apply(Event::EStop);
        } else if self.sm.mode == ControllerMode::EStop {
            self.apply(Event::Clear);
        }
        if new_plant {
            self.apply(Event::NewPlant);
        }
        if fresh {
            self.fresh_ticks = self.fresh_ticks.saturating_add(1);
        } else {
            self.fresh_ticks = 0;
            if self.plant.is_some() {
                self.apply(Event::Fault);
            }
        }
        // Operator: the velocity is a level, a mode request is an event (acted on once).
        if let Some(op) = inp.operator.filter(|op| op.validate().is_ok()) {
            if op.sets_velocity() {
                self.r = op.velocity;
            }
            let key = (op.header.epoch, op.header.seq);
            if self.last_operator != Some(key) {
                self.last_operator = Some(key);
                match op.mode() {
                    Some(OperatorMode::Stand) => {
                        self.apply(Event::Stand);
                    }
                    Some(OperatorMode::Stop) => {
                        self.apply(Event::Stop);
                    }
                    Some(OperatorMode::Walk) => {
                        self.apply(Event::Walk);
                    }
                    Some(OperatorMode::Keep) | None => {}
                }
            }
        }
        let mut active = None;
        if let Some(m) = meas.filter(|_| fresh) {
            if self.fresh_ticks >= self.recover_ticks
                && self.apply(Event::Fresh) == Action::EnterStanding
            {
                self.enter_standing(&m);
            }
            if modes::commands(self.sm.mode).joints == JointMode::Track {
                active = Some(m);
            }
        }
        self.hold_reason = match self.sm.mode {
            ControllerMode::EStop => hold_reason::ESTOP | (reason & !hold_reason::RECOVERING),
            ControllerMode::Hold if !fresh => reason,
            ControllerMode::Hold if self.fresh_ticks < self.recover_ticks => {
                hold_reason::RECOVERING
            }
            ControllerMode::Hold => hold_reason::AWAITING_STAND,
            _ => 0,
        };

        match active {
            Some(m) => self.control(&m),
            None => self.hold_outputs(inp.joint_state),
        }
        self.outputs(inp, active.as_ref())
    }

    /// Time from now until `leg` lifts off (infinite while not walking or when stopping ends it).
    fn pred_foot(&self, leg: usize, walking: bool) -> PredFoot {
        if !walking {
            return PredFoot {
                pos: self.anchor[leg],
                from_s: 0.0,
                until_s: f64::INFINITY,
            };
        }
        let t = self.t_walk;
        match self.timing.leg_phase(leg, t) {
            LegPhase::Stance(prog) => {
                let until = if t < self.timing.stand_phase_s {
                    let off = if gait::PAIR_A & (1 << leg) != 0 {
                        0.0
                    } else {
                        self.timing.stance_s()
                    };
                    self.timing.stand_phase_s - t + off
                } else {
                    (1.0 - prog) * self.timing.stance_s()
                };
                PredFoot {
                    pos: self.anchor[leg],
                    from_s: 0.0,
                    until_s: until,
                }
            }
            LegPhase::Swing(_) => {
                let from = self.timing.time_to_touchdown(leg, t);
                let pos = self.swing[leg]
                    .map(|s| s.target)
                    .unwrap_or(self.anchor[leg]);
                PredFoot {
                    pos,
                    from_s: from,
                    until_s: from + self.timing.stance_s(),
                }
            }
        }
    }

    /// The ERG's tracking error E (docs/model.md section 9): how far the stance legs have yet to
    /// carry the body: the mean over the stance feet of `R r_meas - R_ref r_cmd` (the measured foot
    /// vector in the world less the one its last command puts under the reference pose,
    /// horizontal), which is `(p_ref - p) + (foot - anchor)`. With every anchor exactly under its
    /// foot this is `p_ref - p` (the pitch of the body rocking on the ground included); unlike
    /// `p_ref - p` it does not count an offset the anchors were taken with (a touchdown anchor is
    /// the swing command in the reference frame, so a reference running ahead of the body, as
    /// after a raw step of r, carries into the anchors and stays there without loading any foot).
    fn stance_tracking_error(&self, m: &Meas) -> [f64; 2] {
        let mut e = [0.0; 2];
        let mut n = 0.0;
        for leg in 0..LEGS {
            if self.swing[leg].is_some() {
                continue;
            }
            let d = m.q * m.r_body[leg] - self.q_ref * self.r_cmd[leg];
            e[0] += d.x;
            e[1] += d.y;
            n += 1.0;
        }
        if n > 0.0 {
            [e[0] / n, e[1] / n]
        } else {
            [self.p_ref.x - m.p.x, self.p_ref.y - m.p.y]
        }
    }

    fn control(&mut self, m: &Meas) {
        // Stance anchors settle to the stance level after touchdown (time constant, s).
        const ANCHOR_SETTLE_S: f64 = 0.05;
        let now = self.tick as f64 * self.ts;
        let walking = matches!(
            self.sm.mode,
            ControllerMode::Walking | ControllerMode::Stopping
        );

        // --- reference pose ---
        if let Some(ramp) = self.ramp {
            let s = ((now - ramp.t0) / self.stand_up_s).clamp(0.0, 1.0);
            let b = smooth(s);
            self.p_ref = ramp.p0 + (ramp.p1 - ramp.p0) * b;
            self.q_ref = ramp.q0.slerp(&ramp.q1, b);
            if s >= 1.0 {
                self.ramp = None;
            }
        }
        if self.sm.mode == ControllerMode::Standing
            && self.ramp.is_none()
            && self.apply(modes::Event::StoodUp) == modes::Action::StartGait
        {
            self.t_walk = 0.0;
            self.phase_prev = [LegPhase::Stance(0.0); LEGS];
        }

        // --- attitude PD and allocation (before the ERG: its prediction uses this thrust) ---
        let mxy = self.pd.moments([-m.roll, -m.pitch], &m.w);
        let req = Vector3::new(self.allocator.bias_collective(), mxy[0], mxy[1]);
        let alloc = self.allocator.allocate(&req);
        let thrust = alloc.thrust;
        self.wrench_req = req;

        // --- gait bookkeeping ---
        let mut stance_mask = 0b1111u32;
        if walking {
            self.t_walk += self.ts;
            let mut landed = false;
            for leg in 0..LEGS {
                let ph = self.timing.leg_phase(leg, self.t_walk);
                match (self.phase_prev[leg], ph) {
                    (LegPhase::Stance(_), LegPhase::Swing(_)) => {
                        // The swing is planned in the world with the measured pose: start it
                        // where the foot is (the measured leg), not where the stance command
                        // put it. The command leads the measured leg by the drives' tracking
                        // error (~0.2 mrad per joint); a swing from the command makes the joint
                        // loops close that gap while the foot still carries ~mg/4, which drags
                        // it over the ground and squeezes the landing pair (husky's test
                        // `lift_off_starts_the_swing_at_the_measured_foot`).
                        let start = m.p + m.q * m.r_body[leg];
                        self.swing[leg] = Some(SwingLeg {
                            start,
                            target: start,
                        });
                    }
                    (LegPhase::Swing(_), LegPhase::Stance(_)) => {
                        // Anchor in the reference frame from the last swing command: continuous.
                        self.anchor[leg] = self.p_ref + self.q_ref * self.r_cmd[leg];
                        self.swing[leg] = None;
                        landed = true;
                    }
                    (LegPhase::Stance(_), LegPhase::Stance(_)) => {
                        let a = &mut self.anchor[leg];
                        a.z += (self.ground_z - a.z) * (self.ts / ANCHOR_SETTLE_S).min(1.0);
                    }
                    _ => {}
                }
                self.phase_prev[leg] = ph;
            }
            let v_w = self.erg.v_w();
            if self.sm.mode == ControllerMode::Stopping
                && landed
                && v_w[0].abs() < 5e-3
                && v_w[1].abs() < 5e-3
                && self.apply(modes::Event::GaitEnded) == modes::Action::EndGait
            {
                // The swinging pair has landed and the body has stopped: end the gait here,
                // before the other pair lifts (it is at most one tick into its swing).
                for leg in 0..LEGS {
                    if let Some(sw) = self.swing[leg].take() {
                        self.anchor[leg] = sw.start;
                    }
                }
                self.erg.reset([0.0, 0.0]);
            } else {
                stance_mask = 0;
                for leg in 0..LEGS {
                    if self.swing[leg].is_none() {
                        stance_mask |= 1 << leg;
                    }
                }
            }
        }
        let walking = matches!(
            self.sm.mode,
            ControllerMode::Walking | ControllerMode::Stopping
        );

        // --- ERG ---
        let v_w_prev = self.erg.v_w();
        if walking {
            let e = self.stance_tracking_error(m);
            let tw = thrust_wrench(&m.q, &self.params.thruster, &thrust);
            let pred = PredState {
                p: m.p,
                v: [m.v.x, m.v.y],
                e,
                thrust_force: Vector3::new(tw[0], tw[1], tw[2]),
                thrust_moment: m.q * Vector3::new(tw[3], tw[4], tw[5]),
                feet: core::array::from_fn(|leg| self.pred_foot(leg, true)),
            };
            let r = if self.sm.mode == ControllerMode::Stopping
                || self.t_walk < self.timing.stand_phase_s
            {
                [0.0, 0.0]
            } else {
                self.r
            };
            let out = self.erg.update(&pred, r);
            self.erg_margin = out.margin;
            self.erg_delta = out.delta;
        } else {
            self.erg.reset([0.0, 0.0]);
            self.erg_margin = f64::INFINITY;
            self.erg_delta = 0.0;
        }
        let v_w = self.erg.v_w();
        if walking {
            // Advance the body reference with the applied velocity (trapezoid over the tick).
            self.p_ref.x += 0.5 * (v_w[0] + v_w_prev[0]) * self.ts;
            self.p_ref.y += 0.5 * (v_w[1] + v_w_prev[1]) * self.ts;
            self.p_ref.z = self.ground_z + self.body_height;
        }
        if self.ramp.is_none() {
            // Keep the reference near the measured body so a slip does not wind up.
            for ax in 0..2 {
                let d = self.p_ref[ax] - m.p[ax];
                self.p_ref[ax] = m.p[ax] + d.clamp(-self.max_ref_error, self.max_ref_error);
            }
        }

        // --- legs ---
        let v_ref = if walking {
            Vector3::new(v_w[0], v_w[1], 0.0)
        } else {
            Vector3::zeros()
        };
        let q_ref_inv = self.q_ref.inverse();
        let q_inv = m.q.inverse();
        for leg in 0..LEGS {
            let (r_cmd, rdot_cmd) = match (walking, self.swing[leg]) {
                (true, Some(mut sw)) => {
                    // A swing record exists only during the swing phase of the same schedule.
                    let s = match self.timing.leg_phase(leg, self.t_walk) {
                        LegPhase::Swing(s) => s,
                        LegPhase::Stance(_) => 1.0,
                    };
                    if s < gait::TARGET_FREEZE * (1.0 - self.landing.share) {
                        let ttd = self.timing.time_to_touchdown(leg, self.t_walk);
                        let hip = self.p_ref
                            + Vector3::new(v_w[0], v_w[1], 0.0) * ttd
                            + self.q_ref * self.params.hip[leg];
                        let off = self.placement.offset([m.v.x, m.v.y], v_w, m.roll);
                        sw.target = Vector3::new(
                            hip.x + off[0],
                            hip.y + off[1],
                            self.ground_z - self.touchdown_depth,
                        );
                        self.swing[leg] = Some(sw);
                    }
                    let (pw, vw) = gait::swing_point(
                        &sw.start,
                        &sw.target,
                        s,
                        self.swing_height,
                        self.timing.swing_s,
                        &self.landing,
                    );
                    let r = q_inv * (pw - m.p);
                    let rdot = q_inv * (vw - m.v) - m.w.cross(&r);
                    (r, rdot)
                }
                _ => {
                    let r = q_ref_inv * (self.anchor[leg] - self.p_ref);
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
            let q_leg = self
                .params
                .leg_ik_clamped(leg, &r_cmd)
                .map(|(q, _)| q)
                .unwrap_or(if self.have_cmd {
                    prev
                } else {
                    [
                        m.joints[3 * leg],
                        m.joints[3 * leg + 1],
                        m.joints[3 * leg + 2],
                    ]
                });
            let qd = self
                .params
                .leg_jacobian(leg, q_leg)
                .try_inverse()
                .map(|ji| ji * rdot_cmd)
                .unwrap_or_else(Vector3::zeros);
            for j in 0..3 {
                self.q_cmd[3 * leg + j] = q_leg[j];
                self.qd_cmd[3 * leg + j] = qd[j];
            }
        }
        self.have_cmd = true;
        self.stance_mask = stance_mask;
        self.thrust_now = thrust;
    }

    fn outputs(&mut self, inp: &Inputs, m: Option<&Meas>) -> Outputs {
        let now_ns = inp.now_ns;
        let hdr = self.header(now_ns);
        // What the mode commands; the control law's values only with this tick's measurement.
        let c = modes::commands(self.sm.mode);
        let running = m.is_some();
        let mut joints = JointCommand::zeroed();
        joints.header = hdr;
        joints.position = self.q_cmd;
        if running && c.joints == JointMode::Track {
            joints.mode = JointMode::Track as u32;
            joints.velocity = self.qd_cmd;
        } else if c.joints == JointMode::EStop {
            joints.mode = JointMode::EStop as u32;
        } else {
            joints.mode = JointMode::Hold as u32;
        }
        let mut thrust = ThrustCommand::zeroed();
        thrust.header = hdr;
        if running && c.thrust == modes::Thrust::Attitude {
            thrust.thrust_n = self.thrust_now;
        }
        thrust.armed = u32::from(running && c.armed);
        if self.sm.mode == ControllerMode::EStop {
            thrust.flags = ipc_types::thrust_flags::ESTOP;
        }

        let mut grf = GrfEstimate::zeroed();
        grf.header = hdr;
        if let Some(m) = m {
            // Observer: the thrust applied since the last tick, the velocities now.
            let u_t = thrust_wrench(&m.q, &self.params.thruster, &self.thrust_prev);
            let r = self.observer.update(&m.v, &m.w, &u_t);
            let mask = self.stance_mask;
            let f_obs = self.observer.foot_forces(&m.q, &m.r_body, mask);
            let h = self.observer.bias(&m.w);
            let v6 = Vector6::new(m.v.x, m.v.y, m.v.z, m.w.x, m.w.y, m.w.z);
            let f_con = self
                .constrained
                .estimate(&m.q, &m.r_body, mask, &u_t, &h, &v6);
            grf.observer_wrench = [r[0], r[1], r[2], r[3], r[4], r[5]];
            for i in 0..LEGS {
                grf.observer_force[i] = [f_obs[i].x, f_obs[i].y, f_obs[i].z];
                grf.constrained_force[i] = [f_con[i].x, f_con[i].y, f_con[i].z];
            }
            grf.contact_mask = mask;
            self.thrust_prev = self.thrust_now;
            self.observer_ticks = self.observer_ticks.saturating_add(1);
            self.observer_fz = f_obs.map(|f| f.z);
        } else {
            self.observer.reset();
            self.observer_ticks = 0;
            self.thrust_prev = [0.0; 4];
        }

        let mut t = ControllerTelemetry::zeroed();
        t.header = hdr;
        t.tick = self.tick;
        t.mode = self.sm.mode as u32;
        if let Some(id) = self.plant {
            t.plant_source = id.joint.0;
            t.plant_epoch = id.joint.1;
        }
        t.hold_reason = if matches!(self.sm.mode, ControllerMode::Hold | ControllerMode::EStop) {
            self.hold_reason
        } else {
            0
        };
        t.stance_mask = if running { self.stance_mask } else { 0 };
        t.gait_phase = if matches!(
            self.sm.mode,
            ControllerMode::Walking | ControllerMode::Stopping
        ) {
            self.timing.phase(self.t_walk)
        } else {
            0.0
        };
        t.v_w = self.erg.v_w();
        t.r = self.r;
        t.erg_margin = self.erg_margin;
        t.erg_delta = self.erg_delta;
        if let Some(m) = m {
            let (_, _, yaw_ref) = self.q_ref.euler_angles();
            t.attitude_error = [-m.roll, -m.pitch, yaw_ref - m.yaw];
        }
        if self.estimator.is_initialised() {
            let (p, v) = (self.estimator.position(), self.estimator.velocity());
            t.est_position = [p.x, p.y, p.z];
            t.est_velocity = [v.x, v.y, v.z];
            t.est_covariance = self.estimator.covariance_diag();
        }
        t.wrench = [self.wrench_req.x, self.wrench_req.y, self.wrench_req.z];
        t.body_ref = [self.p_ref.x, self.p_ref.y, self.p_ref.z];
        t.rejected_inputs = self.rejected_total;
        t.body_stamp_ns = inp.body_state.map_or(0, |b| b.header.stamp_ns);
        Outputs {
            joints,
            thrust,
            grf,
            telemetry: t,
        }
    }
}
