//! `husky controller`: [`Controller::step`](husky_controller::Controller::step) at `controller.rate_hz` on the iceoryx2 channels
//! (docs/architecture.md, "Channels" and "Time").
//!
//! Real-time mode (default): an absolute-deadline [`Cycle`](husky_runtime::Cycle); every tick takes the newest valid
//! sample of each plant input ([`ipc_types::drain_newest`], rejected samples counted and passed
//! to the controller, which holds on them), steps with `now` = the tick's deadline on
//! `CLOCK_MONOTONIC` (after a stall the cycle skips the deadlines gone, the controller sees its
//! clock jump and holds, `hold_reason` STALLED), and publishes JointCommand, ThrustCommand,
//! GrfEstimate and ControllerTelemetry (with `compute_ns`). Every output is stamped with that
//! deadline, not with the wake-up after it: a tick's trajectory point stands for its deadline
//! (the controller's clock advances one period a tick), and the CAN driver brings each command
//! from its stamp to the instant of its bus cycle along the command's velocity, so a stamp off
//! by the wake-up's latency (tens of microseconds, varying) moved every target by the joint's
//! rate times that latency (docs/hil.md, "Wake-up jitter").
//!
//! The safety channel (`husky/cmd/safety`) is drained every tick, every sample in order, into
//! an [`EStopLatch`] ([`ipc_types::drain_safety`]) before the step; the controller gets the
//! latch's state ([`Inputs::estop`](husky_controller::Inputs::estop)).
//!
//! Operator commands (`husky/cmd/operator`, several publishers) are read every one, in order of
//! arrival, into a queue of [`OPERATOR_QUEUE`] commands. A malformed one (unknown mode, NaN or
//! out-of-range velocity, bad header) is dropped and counted (`operator_rejected` in
//! NodeStatus; the last valid command stays in force): the operator's channel is not the
//! robot, and a fault there must not end a walk (docs/state-machine.md). A full queue drops its
//! oldest command (`operator_dropped`). In real-time mode a command stamped before this process
//! started is dropped too (`operator_stale`): a publisher's history would otherwise replay a
//! Stand given to a previous controller to a restarted one, which would then stand up with
//! nobody asking since its start.
//!
//! Lockstep mode (`--lockstep`): wait on [`LOCKSTEP_STATE_EVENT`] (or a 100 ms timeout, so a
//! missed event or a stop request is noticed), and step once for every new plant state (a new
//! (epoch, seq) on both plant channels), with `now` = the state's stamp (the plant's simulated
//! clock); then publish and notify [`LOCKSTEP_COMMAND_EVENT`]. Lockstep runs at normal scheduling.
//!
//! Operator commands take effect at their stamp: a command stamped in the future (on the plant's
//! clock in lockstep, which is how `husky run --lockstep` schedules the stand and the walk)
//! waits in the queue until `now` reaches it. In real-time mode every command is stamped with
//! `CLOCK_MONOTONIC` when sent and so applies at the next tick. One command becomes current per
//! tick (the earliest received of those due), so two commands that arrive together are two
//! events, 0.5 ms apart.
//!
//! Every entry into Hold is counted (`holds` in NodeStatus) and its reason at the tick it
//! was entered kept (`last_hold_reason`): telemetry's `hold_reason` turns to RECOVERING and
//! AWAITING_STAND once the inputs are fresh again, and a stall's cause is gone by then. After
//! that tick's outputs are out the hold is logged once, a warning with its reason's names.
//!
//! Inside the loop nothing allocates (other than the small `Arc` iceoryx2 0.10 allocates per
//! published sample, documented by husky-runtime's tests), logs or blocks other than the
//! cycle's sleep or the lockstep wait. Loop statistics are logged at 1 Hz by husky-runtime's
//! collector thread; NodeStatus goes out at `ipc.status_rate_hz`.

use std::time::Duration;

use husky_config::{Config, StateSource};
use husky_controller::{Controller, ControllerError, Inputs, Outputs};
use husky_runtime::{
    CycleTask, NodeShell, NodeSpec, RuntimeError, StatusUpdate, Tick, monotonic_ns,
};
use ipc_types::{
    BodyState, ChannelError, ControllerMode, Counter, EStopLatch, Health, JointState,
    LOCKSTEP_COMMAND_EVENT, LOCKSTEP_STATE_EVENT, Message, OperatorCommand, REALTIME_BUFFER,
    SafetyCommand, Source, Sub, hold_reason,
};

/// The node name (and `husky/status/controller`).
pub const NODE_NAME: &str = "controller";
/// Longest lockstep wait before the loop looks at its subscribers and the stop flag again.
pub const LOCKSTEP_POLL: Duration = Duration::from_millis(100);
/// Operator commands waiting for their stamp (module docs).
pub const OPERATOR_QUEUE: usize = 8;
/// Buffer of the operator and safety subscribers: every sample is read, none may be lost to
/// the newest-only buffer of the plant channels.
pub const COMMAND_BUFFER: usize = 64;

/// Operator commands in order of arrival, each applied once its stamp is reached. Fixed
/// capacity, allocation-free.
#[derive(Debug, Clone, Copy)]
pub struct OperatorQueue {
    items: [Option<OperatorCommand>; OPERATOR_QUEUE],
    dropped: u64,
}

impl Default for OperatorQueue {
    fn default() -> Self {
        Self {
            items: [None; OPERATOR_QUEUE],
            dropped: 0,
        }
    }
}

impl OperatorQueue {
    /// Appends `op`; a full queue drops its oldest command (counted).
    pub fn push(&mut self, op: OperatorCommand) {
        if self.items[OPERATOR_QUEUE - 1].is_some() {
            self.items.rotate_left(1);
            self.items[OPERATOR_QUEUE - 1] = None;
            self.dropped += 1;
        }
        if let Some(slot) = self.items.iter_mut().find(|s| s.is_none()) {
            *slot = Some(op);
        }
    }
    /// Removes and returns the earliest received command whose stamp is at most `now_ns`.
    pub fn pop_due(&mut self, now_ns: u64) -> Option<OperatorCommand> {
        let i = self
            .items
            .iter()
            .position(|s| s.is_some_and(|o| o.header.stamp_ns <= now_ns))?;
        let op = self.items[i].take();
        self.items[i..].rotate_left(1);
        op
    }
    /// Commands dropped because the queue was full.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

/// How the process runs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Options {
    /// Lockstep with the plant instead of the real-time cycle.
    pub lockstep: bool,
}

/// Why the process could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ProcessError {
    /// Set-up of a runtime facility.
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    /// A channel or port.
    #[error(transparent)]
    Channel(#[from] ChannelError),
    /// The controller refused the configuration.
    #[error(transparent)]
    Controller(#[from] ControllerError),
}

struct Ports {
    js: Sub<JointState>,
    bs: Sub<BodyState>,
    op: Sub<OperatorCommand>,
    safety: Sub<SafetyCommand>,
    jc: ipc_types::Pub<ipc_types::JointCommand>,
    tc: ipc_types::Pub<ipc_types::ThrustCommand>,
    grf: ipc_types::Pub<ipc_types::GrfEstimate>,
    tel: ipc_types::Pub<ipc_types::ControllerTelemetry>,
}

/// The controller's status counters (see [`Loop::counters`]).
const COUNTERS: usize = 11;

/// The newest inputs and the counters of the loop.
struct Loop {
    ctrl: Controller,
    js: Option<JointState>,
    bs: Option<BodyState>,
    op_queue: OperatorQueue,
    op: Option<OperatorCommand>,
    latch: EStopLatch,
    received: u64,
    rejected: u64,
    operator_rejected: u64,
    /// Real time: operator commands stamped before this (the process start) are dropped.
    operator_since_ns: u64,
    operator_stale: u64,
    send_failures: u64,
    /// The state-source refusal has been logged (once per process).
    state_source_logged: bool,
    /// The plant (JointState epoch, BodyState epoch) whose state source was last logged.
    logged_plant: Option<(u64, u64)>,
    /// The newest plant sample refused since the last warning about it.
    last_rejection: Option<ipc_types::ValidationError>,
    /// When that warning was last given (at most one a second), and the refusals counted then.
    rejection_logged: Option<(u64, u64)>,
    /// The holds entered (from any other mode than Hold).
    holds: u64,
    /// The reason of the newest hold at the tick it was entered (telemetry's `hold_reason`
    /// reads AWAITING_STAND once the inputs are fresh again, and the cause is gone).
    last_hold_reason: u32,
    /// The mode of the tick before, and a hold entered but not yet logged (its previous mode).
    prev_mode: Option<ControllerMode>,
    hold_to_log: Option<Option<ControllerMode>>,
}

impl Loop {
    /// Drains every input (the safety channel first, into the latch); returns the plant
    /// samples rejected in this drain.
    fn drain(&mut self, p: &Ports) -> u32 {
        let ds = ipc_types::drain_safety(&p.safety, &mut self.latch);
        let (dj, ej) = ipc_types::drain_newest(&p.js, &mut self.js);
        let (db, eb) = ipc_types::drain_newest(&p.bs, &mut self.bs);
        if let Some(e) = eb.or(ej) {
            self.last_rejection = Some(e);
        }
        let mut dop = 0u32;
        while let Ok(Some(sample)) = p.op.receive() {
            dop += 1;
            let op: OperatorCommand = *sample.payload();
            if op.validate().is_err() {
                self.operator_rejected += 1;
            } else if op.header.stamp_ns < self.operator_since_ns {
                self.operator_stale += 1;
            } else {
                self.op_queue.push(op);
            }
        }
        let rejected = dj.rejected + db.rejected;
        self.received += u64::from(ds + dj.received + db.received + dop);
        self.rejected += u64::from(rejected);
        rejected
    }

    fn step(&mut self, p: &Ports, now_ns: u64, rejected: u32, started_ns: u64) -> Outputs {
        if let Some(o) = self.op_queue.pop_due(now_ns) {
            self.op = Some(o);
        }
        let mut out = self.ctrl.step(&Inputs {
            now_ns,
            joint_state: self.js.as_ref(),
            body_state: self.bs.as_ref(),
            operator: self.op.as_ref(),
            rejected,
            estop: self.latch.latched(),
        });
        out.telemetry.compute_ns = monotonic_ns().saturating_sub(started_ns);
        let sent = [
            ipc_types::send(&p.jc, &out.joints),
            ipc_types::send(&p.tc, &out.thrust),
            ipc_types::send(&p.grf, &out.grf),
            ipc_types::send(&p.tel, &out.telemetry),
        ];
        self.send_failures += sent.iter().filter(|r| r.is_err()).count() as u64;
        let mode = out.telemetry.mode();
        if mode == Some(ControllerMode::Hold) && self.prev_mode != mode {
            self.holds += 1;
            self.last_hold_reason = out.telemetry.hold_reason;
            self.hold_to_log = Some(self.prev_mode);
        }
        self.prev_mode = mode;
        out
    }

    /// After the tick's outputs are out: a warning for a hold entered in it, with its reason.
    fn log_hold(&mut self) {
        let Some(from) = self.hold_to_log.take() else {
            return;
        };
        let from = from.map_or("-", |m| m.name());
        tracing::warn!(
            holds = self.holds,
            "hold (from {from}): {}",
            hold_reason::describe(self.last_hold_reason)
        );
    }

    /// Says once, after the tick, why the controller holds when its state source cannot work,
    /// and, once per plant (its JointState and BodyState epochs), where the body position and
    /// velocity come from.
    /// After the tick's outputs are out: a warning naming the newest refused plant sample's
    /// field and value (the Hold's INVALID_INPUT), at most once a second.
    fn log_rejection(&mut self, now_ns: u64) {
        let Some(e) = self.last_rejection else {
            return;
        };
        if self
            .rejection_logged
            .is_some_and(|(t, _)| now_ns.saturating_sub(t) < 1_000_000_000)
        {
            return;
        }
        let since = self.rejected - self.rejection_logged.map_or(0, |(_, n)| n);
        self.rejection_logged = Some((now_ns, self.rejected));
        self.last_rejection = None;
        tracing::warn!(
            refused = since,
            "plant sample refused (hold: invalid input): {e}"
        );
    }

    fn log_state_source(&mut self, out: &Outputs) {
        let t = &out.telemetry;
        // A plant is the JointState's (source, epoch) of the telemetry and the BodyState's: the
        // two come from different processes on hardware, and one may arrive before the other.
        if let Some(bs) = self.bs.as_ref()
            && t.plant_epoch != 0
            && t.plant_source == bs.header.source
            && self.logged_plant != Some((t.plant_epoch, bs.header.epoch))
        {
            let plant = (t.plant_epoch, bs.header.epoch);
            self.logged_plant = Some(plant);
            let from = if self.ctrl.uses_estimate(bs) {
                "the estimator"
            } else {
                "the plant's truth"
            };
            tracing::info!(
                plant_source = ?bs.header.source(),
                plant_epoch = t.plant_epoch,
                state_source = ?self.ctrl.state_source(),
                "new plant: body position and velocity from {from}"
            );
        }
        if self.state_source_logged || t.hold_reason & hold_reason::ESTIMATOR == 0 {
            return;
        }
        self.state_source_logged = true;
        let hardware = self
            .bs
            .as_ref()
            .is_some_and(|b| b.header.source() == Some(Source::Hardware));
        if hardware && self.ctrl.state_source() == StateSource::Truth {
            tracing::error!(
                "holding: controller.state_source = \"truth\" is refused on hardware (no one measures \
                 the body's true position and velocity); set controller.state_source = \"auto\" \
                 (the estimate on hardware, truth on the simulated plant) or \"estimate\""
            );
        } else {
            tracing::error!(
                state_source = ?self.ctrl.state_source(),
                "holding: the body state lacks what controller.state_source needs (hold_reason ESTIMATOR)"
            );
        }
    }

    fn counters(&self, out: Option<&Outputs>) -> [Counter; COUNTERS] {
        let (hold, plant) = out.map_or((0, 0), |o| {
            (o.telemetry.hold_reason, o.telemetry.plant_epoch)
        });
        [
            Counter::new("received", self.received),
            Counter::new("rejected", self.rejected),
            Counter::new("send_failures", self.send_failures),
            Counter::new("hold_reason", u64::from(hold)),
            Counter::new("plant_epoch", plant),
            Counter::new("operator_rejected", self.operator_rejected),
            Counter::new("operator_dropped", self.op_queue.dropped()),
            Counter::new("operator_stale", self.operator_stale),
            Counter::new("estops", self.latch.estops()),
            Counter::new("holds", self.holds),
            Counter::new("last_hold_reason", u64::from(self.last_hold_reason)),
        ]
    }
}

fn health(out: Option<&Outputs>) -> (Health, &'static str, u32) {
    let Some(out) = out else {
        return (Health::Starting, "no tick yet", ControllerMode::Idle as u32);
    };
    let reason = out.telemetry.hold_reason;
    let (h, d) = match out.telemetry.mode() {
        Some(ControllerMode::EStop) => (
            Health::Warning,
            "e-stop latched: joints held, thrust zero; `husky estop --clear`, then a Stand",
        ),
        Some(ControllerMode::Hold) if reason & hold_reason::ESTIMATOR != 0 => (
            Health::Warning,
            "hold: controller.state_source cannot run on this body state (truth on hardware?)",
        ),
        Some(ControllerMode::Hold) if reason == hold_reason::AWAITING_STAND => (
            Health::Ok,
            "passive: inputs fresh, waiting for an operator's Stand",
        ),
        Some(ControllerMode::Hold) => (Health::Warning, "hold (see hold_reason)"),
        Some(ControllerMode::Idle) if out.telemetry.plant_epoch == 0 => {
            (Health::Ok, "idle: no plant")
        }
        Some(ControllerMode::Idle) => (Health::Ok, "idle: waiting for an operator's Stand"),
        _ => (Health::Ok, ""),
    };
    (h, d, out.telemetry.mode)
}

/// The real-time loop of [`run`]: one [`Loop`] step per tick of the shell's cycle.
struct RealTime<'a> {
    lp: &'a mut Loop,
    ports: &'a Ports,
    last: &'a mut Option<Outputs>,
    counters: [Counter; COUNTERS],
}

impl CycleTask for RealTime<'_> {
    type Error = ProcessError;

    fn tick(&mut self, tick: &Tick) -> Result<(), ProcessError> {
        let rejected = self.lp.drain(self.ports);
        let out = self
            .lp
            .step(self.ports, tick.deadline_ns, rejected, tick.wake_ns);
        *self.last = Some(out);
        Ok(())
    }

    fn after_tick(&mut self, tick: &Tick) {
        if let Some(out) = self.last.as_ref() {
            self.lp.log_state_source(out);
        }
        self.lp.log_hold();
        self.lp.log_rejection(tick.wake_ns);
    }

    fn status(&mut self) -> StatusUpdate<'_> {
        status_update(self.lp, self.last.as_ref(), &mut self.counters)
    }
}

fn status_update<'c>(
    lp: &Loop,
    last: Option<&Outputs>,
    counters: &'c mut [Counter; COUNTERS],
) -> StatusUpdate<'c> {
    let (health, detail, mode) = health(last);
    *counters = lp.counters(last);
    StatusUpdate {
        health,
        mode,
        detail,
        counters,
    }
}

/// The lockstep loop of [`run`]: a step for every new plant state (module docs).
fn lockstep(
    shell: &mut NodeShell,
    lp: &mut Loop,
    ports: &Ports,
    last: &mut Option<Outputs>,
) -> Result<(), ProcessError> {
    let mut stepped: Option<(u64, u64)> = None;
    let mut stepped_estop = false;
    let mut counters = lp.counters(None);
    shell.run_lockstep(
        LOCKSTEP_STATE_EVENT,
        LOCKSTEP_COMMAND_EVENT,
        |ls| -> Result<(), ProcessError> {
            ls.wait(LOCKSTEP_POLL)?;
            let rejected = lp.drain(ports);
            let now_mono = monotonic_ns();
            let state = match (&lp.js, &lp.bs) {
                (Some(js), Some(bs))
                    if js.header.seq == bs.header.seq && js.header.epoch == bs.header.epoch =>
                {
                    Some((js.header.epoch, js.header.seq, js.header.stamp_ns))
                }
                _ => None,
            };
            if let Some((e, s, stamp)) = state
                && stepped != Some((e, s))
            {
                stepped = Some((e, s));
                let out = lp.step(ports, stamp, rejected, now_mono);
                lp.log_state_source(&out);
                *last = Some(out);
                ls.notify();
                ls.record_step(now_mono);
            } else if rejected > 0 || lp.latch.latched() != stepped_estop {
                // An invalid sample or an e-stop (or its clear) with no new state: the
                // controller acts on it now.
                *last = Some(lp.step(ports, monotonic_ns(), rejected, now_mono));
            }
            stepped_estop = lp.latch.latched();
            lp.log_hold();
            lp.log_rejection(now_mono);
            ls.publish_status(now_mono, &status_update(lp, last.as_ref(), &mut counters));
            Ok(())
        },
    )
}

/// Runs the controller process until SIGINT/SIGTERM. Call with tracing already initialised.
pub fn run(config: &Config, opts: Options) -> Result<(), ProcessError> {
    let period = Duration::from_secs_f64(config.controller_period_s());
    let mut shell = NodeShell::start(
        config,
        NodeSpec {
            name: NODE_NAME,
            source: Source::Software,
            period: Some(period),
            realtime: (!opts.lockstep).then_some(&config.realtime.controller),
        },
    )?;
    let node = shell.node();
    let mut ctrl = Controller::new(config)?;
    ctrl.set_epoch(shell.epoch());
    let ports = Ports {
        js: ipc_types::subscriber(&ipc_types::joint_state(node)?, REALTIME_BUFFER)?,
        bs: ipc_types::subscriber(&ipc_types::body_state(node)?, REALTIME_BUFFER)?,
        op: ipc_types::subscriber(&ipc_types::operator_command(node)?, COMMAND_BUFFER)?,
        safety: ipc_types::subscriber(&ipc_types::safety_command(node)?, COMMAND_BUFFER)?,
        jc: ipc_types::publisher(&ipc_types::joint_command(node)?)?,
        tc: ipc_types::publisher(&ipc_types::thrust_command(node)?)?,
        grf: ipc_types::publisher(&ipc_types::grf_estimate(node)?)?,
        tel: ipc_types::publisher(&ipc_types::controller_telemetry(node)?)?,
    };
    let mut lp = Loop {
        ctrl,
        js: None,
        bs: None,
        op_queue: OperatorQueue::default(),
        op: None,
        latch: EStopLatch::new(),
        received: 0,
        rejected: 0,
        operator_rejected: 0,
        // Lockstep stamps are the plant's simulated time: no start-time filter there.
        operator_since_ns: if opts.lockstep { 0 } else { monotonic_ns() },
        operator_stale: 0,
        send_failures: 0,
        state_source_logged: false,
        logged_plant: None,
        last_rejection: None,
        rejection_logged: None,
        holds: 0,
        last_hold_reason: 0,
        prev_mode: None,
        hold_to_log: None,
    };
    let mut last: Option<Outputs> = None;
    let result = if opts.lockstep {
        lockstep(&mut shell, &mut lp, &ports, &mut last)
    } else {
        let counters = lp.counters(None);
        shell.run_cycle(&mut RealTime {
            lp: &mut lp,
            ports: &ports,
            last: &mut last,
            counters,
        })
    };
    let (_, _, mode) = health(last.as_ref());
    shell.stopping(mode, &lp.counters(last.as_ref()));
    tracing::info!(
        received = lp.received,
        rejected = lp.rejected,
        send_failures = lp.send_failures,
        "controller stopped"
    );
    result
}
