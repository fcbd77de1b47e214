//! Supervision: the inputs check (staleness, validity, sources, drives, the controller's own
//! clock, the plant's identity) and the mode machine's state. [`Supervisor::apply`] is the one
//! place the mode changes: every event of a tick goes through it to [`modes::transition`].

use husky_config::{Config, StateSource};
use ipc_types::{
    BodyState, ControllerMode, Header, JointMode, Message, OperatorMode, Source, body_valid,
    drive_status, hold_reason,
};

use super::Meas;
use crate::Inputs;
use crate::modes::{self, Action, Event};

/// The limits of `controller.safety` and where the body state comes from.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SupervisionParams {
    stale_after_ns: u64,
    body_stale_after_ns: u64,
    recover_ticks: u32,
    max_tilt: f64,
    /// `controller.state_source`, as configured.
    pub state_source: StateSource,
}

impl SupervisionParams {
    pub fn from_config(config: &Config) -> Self {
        let c = &config.controller;
        Self {
            stale_after_ns: (c.safety.stale_after_ms * 1e6) as u64,
            body_stale_after_ns: (c.safety.body_stale_after_ms * 1e6) as u64,
            recover_ticks: c.safety.recover_ticks,
            max_tilt: c.safety.max_tilt_rad,
            state_source: c.state_source,
        }
    }
}

/// The (source, epoch) of the two plant channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct PlantId {
    pub joint: (u32, u64),
    pub body: (u32, u64),
}

/// What the inputs check of one tick found.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Check {
    /// Hold reasons ([`hold_reason`]); the measurement adds a tilt.
    pub reason: u32,
    /// The plant's (source, epoch) is not the last one (or the first): re-initialise the ERG,
    /// the observer and the estimator.
    pub plant_changed: bool,
    /// ... after another plant: a swap.
    pub new_plant: bool,
}

/// The supervision stage (module docs).
#[derive(Debug, Clone)]
pub(crate) struct Supervisor {
    pub p: SupervisionParams,
    sm: modes::State,
    tick: u64,
    last_now_ns: Option<u64>,
    plant: Option<PlantId>,
    fresh_ticks: u32,
    hold_reason: u32,
    rejected_total: u64,
    last_operator: Option<(u64, u64)>,
    r: [f64; 2],
}

impl Supervisor {
    pub fn new(p: SupervisionParams) -> Self {
        Self {
            p,
            sm: modes::State::START,
            tick: 0,
            last_now_ns: None,
            plant: None,
            fresh_ticks: 0,
            hold_reason: 0,
            rejected_total: 0,
            last_operator: None,
            r: [0.0; 2],
        }
    }

    /// The one mode change: `event` through the transition table.
    pub fn apply(&mut self, event: Event) -> Action {
        let (next, action) = modes::transition(self.sm, event);
        self.sm = next;
        action
    }

    /// The mode machine's state.
    pub fn state(&self) -> modes::State {
        self.sm
    }

    pub fn mode(&self) -> ControllerMode {
        self.sm.mode
    }

    /// Walking or Stopping: the gait runs.
    pub fn walking(&self) -> bool {
        matches!(
            self.sm.mode,
            ControllerMode::Walking | ControllerMode::Stopping
        )
    }

    /// Ticks since start (this one included).
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// The operator's velocity r.
    pub fn r(&self) -> [f64; 2] {
        self.r
    }

    pub fn plant(&self) -> Option<PlantId> {
        self.plant
    }

    pub fn rejected_total(&self) -> u64 {
        self.rejected_total
    }

    /// The hold reason for telemetry: only in Hold and EStop.
    pub fn hold_reason(&self) -> u32 {
        if matches!(self.sm.mode, ControllerMode::Hold | ControllerMode::EStop) {
            self.hold_reason
        } else {
            0
        }
    }

    /// Whether the controller runs on its estimate for a body state like `bs`.
    pub fn uses_estimate(&self, bs: &BodyState) -> bool {
        let hardware = bs.header.source() == Some(Source::Hardware);
        self.p.state_source.resolve(hardware) == StateSource::Estimate
    }

    /// A tilt beyond `max_tilt_rad`.
    pub fn tilted(&self, m: &Meas) -> bool {
        m.roll.abs() > self.p.max_tilt || m.pitch.abs() > self.p.max_tilt
    }

    /// The tick's inputs check: counts the tick and the rejected samples, finds the hold
    /// reasons, a stall of the tick clock and a new plant.
    pub fn check(&mut self, inp: &Inputs) -> Check {
        self.tick += 1;
        self.rejected_total += u64::from(inp.rejected);
        let (mut reason, id) = self.check_inputs(inp);

        // The controller's own clock: a jump of more than the staleness limit between two
        // ticks is a stall (missed deadlines); what it computed before is out of date.
        if let Some(last) = self.last_now_ns
            && inp.now_ns.saturating_sub(last) > self.p.stale_after_ns
        {
            reason |= hold_reason::STALLED;
        }
        self.last_now_ns = Some(inp.now_ns);

        // A new (source, epoch) on a plant channel: a swap (or the first plant).
        let mut plant_changed = false;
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
            plant_changed = true;
        }
        Check {
            reason,
            plant_changed,
            new_plant,
        }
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
        if age(&js.header) > self.p.stale_after_ns {
            reason |= hold_reason::JOINT_STATE_STALE;
        }
        if age(&bs.header) > self.p.body_stale_after_ns {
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
        let source = self.p.state_source.resolve(hardware);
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

    /// The mode machine's events before the control law, in their order (modes module docs):
    /// e-stop or its clear, a new plant, a fault, the operator's event, the freshness of the
    /// inputs (`fresh`: a measurement without a hold reason). Returns the action of the last.
    pub fn events(&mut self, inp: &Inputs, check: &Check, fresh: bool) -> Action {
        if inp.estop {
            self.apply(Event::EStop);
        } else if self.sm.mode == ControllerMode::EStop {
            self.apply(Event::Clear);
        }
        if check.new_plant {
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
        self.operator(inp);
        let action = if fresh && self.fresh_ticks >= self.p.recover_ticks {
            self.apply(Event::Fresh)
        } else {
            Action::None
        };
        let reason = check.reason;
        self.hold_reason = match self.sm.mode {
            ControllerMode::EStop => hold_reason::ESTOP | (reason & !hold_reason::RECOVERING),
            ControllerMode::Hold if !fresh => reason,
            ControllerMode::Hold if self.fresh_ticks < self.p.recover_ticks => {
                hold_reason::RECOVERING
            }
            ControllerMode::Hold => hold_reason::AWAITING_STAND,
            _ => 0,
        };
        action
    }

    /// Operator: the velocity is a level, a mode request is an event (acted on once, by the
    /// command's header epoch and sequence number).
    fn operator(&mut self, inp: &Inputs) {
        let Some(op) = inp.operator.filter(|op| op.validate().is_ok()) else {
            return;
        };
        if op.sets_velocity() {
            self.r = op.velocity;
        }
        let key = (op.header.epoch, op.header.seq);
        if self.last_operator == Some(key) {
            return;
        }
        self.last_operator = Some(key);
        let event = match op.mode() {
            Some(OperatorMode::Stand) => Event::Stand,
            Some(OperatorMode::Stop) => Event::Stop,
            Some(OperatorMode::Walk) => Event::Walk,
            Some(OperatorMode::Keep) | None => return,
        };
        self.apply(event);
    }

    /// The mode commands the control law's joint tracking.
    pub fn tracking(&self) -> bool {
        modes::commands(self.sm.mode).joints == JointMode::Track
    }
}
