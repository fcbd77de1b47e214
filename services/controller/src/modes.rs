//! The controller's mode machine, written down once: [`transition`] is every transition,
//! [`commands`] what each mode commands. `docs/state-machine.md` is the same table in prose;
//! `Controller::step` only detects the events and calls these two functions.
//!
//! The state is the mode and two pending operator requests: a Stand waiting for fresh inputs
//! (passive modes) and a Walk waiting for the stand-up ramp to end (Standing, Stopping).
//!
//! Operator authority: nothing leaves a passive mode (Idle, Hold, EStop) but an operator's
//! Stand received after the entry into it. A Stand received while the inputs are not yet fresh
//! for `recover_ticks` is kept pending until they are (a fault of the data meanwhile keeps it),
//! and cancelled by a new plant epoch, an e-stop or a Stop. A Walk
//! never stands the robot up. An e-stop wins over everything and is left only by the explicit
//! clear, into Hold (passive: a Stand is needed again).
//!
//! The events of one tick are applied in this order: e-stop or its clear, a new plant, a fault,
//! the operator's event, the freshness of the inputs; inside the control law the end of the
//! stand-up ramp and the end of the gait.

use ipc_types::{ControllerMode, JointMode};

/// One event of the mode machine (module docs for the order within a tick).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Event {
    /// The e-stop latch is set (every tick while it is).
    EStop,
    /// The e-stop latch was released by an explicit clear (the first tick it is not set).
    Clear,
    /// A new (source, epoch) on a plant channel after another one: a swap or a plant restart.
    NewPlant,
    /// The inputs give a hold reason this tick (stale, invalid, mismatched sources, drive fault,
    /// tilt, estimator, a stall of the controller's own clock), with a plant seen before.
    Fault,
    /// An operator's Stand (a new OperatorCommand with mode Stand).
    Stand,
    /// An operator's Stop (a new OperatorCommand with mode Stop).
    Stop,
    /// An operator's Walk (a new OperatorCommand with mode Walk).
    Walk,
    /// The inputs have been fault-free for `recover_ticks` ticks (every such tick).
    Fresh,
    /// Standing, the stand-up ramp is over (every such tick).
    StoodUp,
    /// Stopping, the swinging pair has landed and the body has stopped.
    GaitEnded,
}

impl Event {
    /// Every event, in the order of a tick.
    pub const ALL: [Self; 10] = [
        Self::EStop,
        Self::Clear,
        Self::NewPlant,
        Self::Fault,
        Self::Stand,
        Self::Stop,
        Self::Walk,
        Self::Fresh,
        Self::StoodUp,
        Self::GaitEnded,
    ];
}

/// The machine's state: the mode and the pending operator requests.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct State {
    /// The mode.
    pub mode: ControllerMode,
    /// A Stand waiting for fresh inputs (only in Idle and Hold).
    pub stand_pending: bool,
    /// A Walk waiting for the end of the stand-up ramp (only in Standing and Stopping).
    pub walk_pending: bool,
}

impl State {
    /// At start: Idle, nothing pending.
    pub const START: Self = Self {
        mode: ControllerMode::Idle,
        stand_pending: false,
        walk_pending: false,
    };

    fn passive(mode: ControllerMode) -> Self {
        Self {
            mode,
            stand_pending: false,
            walk_pending: false,
        }
    }
}

/// What the controller does on a transition, beyond the new mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Action {
    /// Nothing.
    None,
    /// Stand up: take the feet where they are as the stance, start the stand-up ramp from the
    /// measured pose, re-initialise the ERG and the observer.
    EnterStanding,
    /// Start the gait clock (the trot begins with its four-foot stand phase).
    StartGait,
    /// End the gait: the feet where they stand become the stance, the ERG is reset.
    EndGait,
}

/// The one transition function: the state after `event` in `state`, and what to do.
pub fn transition(state: State, event: Event) -> (State, Action) {
    use ControllerMode::*;
    let s = state;
    let same = (s, Action::None);
    match (s.mode, event) {
        // The e-stop wins everywhere; only the clear leaves it, into passive Hold.
        (_, Event::EStop) => (State::passive(EStop), Action::None),
        (EStop, Event::Clear) => (State::passive(Hold), Action::None),
        (EStop, _) => same,
        (_, Event::Clear) => same,

        // A new plant or a fault: passive. In a passive mode a fault keeps a pending Stand (it
        // waits for fresh inputs), a new plant cancels it.
        (Idle, Event::NewPlant) => (State::passive(Idle), Action::None),
        (_, Event::NewPlant) => (State::passive(Hold), Action::None),
        (Idle | Hold, Event::Fault) => (State { mode: Hold, ..s }, Action::None),
        (_, Event::Fault) => (State::passive(Hold), Action::None),

        // Passive: a Stand is kept until the inputs are fresh; a Stop cancels it; a Walk
        // is not a Stand.
        (Idle | Hold, Event::Stand) => (
            State {
                stand_pending: true,
                ..s
            },
            Action::None,
        ),
        (Idle | Hold, Event::Stop) => (
            State {
                stand_pending: false,
                ..s
            },
            Action::None,
        ),
        (Idle | Hold, Event::Fresh) if s.stand_pending => {
            (State::passive(Standing), Action::EnterStanding)
        }

        // Running.
        (Standing | Stopping, Event::Walk) => (
            State {
                walk_pending: true,
                ..s
            },
            Action::None,
        ),
        (Standing | Stopping, Event::Stand | Event::Stop) => (
            State {
                walk_pending: false,
                ..s
            },
            Action::None,
        ),
        (Walking, Event::Stand | Event::Stop) => (State::passive(Stopping), Action::None),
        (Standing, Event::StoodUp) if s.walk_pending => {
            (State::passive(Walking), Action::StartGait)
        }
        (Stopping, Event::GaitEnded) => (
            State {
                mode: Standing,
                ..s
            },
            Action::EndGait,
        ),
        _ => same,
    }
}

/// What the thrusters get in a mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Thrust {
    /// Zero on every EDF.
    Zero,
    /// The attitude PD's allocation.
    Attitude,
}

/// What a mode commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Commands {
    /// The JointCommand's mode: Track (positions and velocities of the control law), Hold
    /// (the drives hold where they are; the targets are ignored) or EStop (the drives quick
    /// stop and disable; the targets are ignored).
    pub joints: JointMode,
    /// The ThrustCommand's setpoints.
    pub thrust: Thrust,
    /// The ThrustCommand's `armed`.
    pub armed: bool,
}

/// What `mode` commands: only Standing, Walking and Stopping move anything.
pub fn commands(mode: ControllerMode) -> Commands {
    use ControllerMode::*;
    match mode {
        Standing | Walking | Stopping => Commands {
            joints: JointMode::Track,
            thrust: Thrust::Attitude,
            armed: true,
        },
        Idle | Hold => Commands {
            joints: JointMode::Hold,
            thrust: Thrust::Zero,
            armed: false,
        },
        EStop => Commands {
            joints: JointMode::EStop,
            thrust: Thrust::Zero,
            armed: false,
        },
    }
}
