//! `husky plant-sim`: [`Plant::step`] on the channels the drivers use (docs/architecture.md,
//! "Channels", "Time", "Safety and the hot swap").
//!
//! - Publishes JointState, BodyState (source Sim, a new epoch per start) and SimTruth. The
//!   channels take one publisher each: a second plant (or a CAN driver) while one runs is
//!   refused at start with [`ProcessError::AnotherPlant`].
//! - Command watchdog: no JointCommand for `sim.command_timeout_ms` holds the joints
//!   (`JointMode::Hold`: where they were when the hold began); no ThrustCommand for as long
//!   zeroes and disarms the thrust. Counted (`watchdog_trips`) and shown in NodeStatus.
//! - E-stop: the safety channel (`husky/cmd/safety`) is drained every tick, every sample in
//!   order, into an [`EStopLatch`]. While it is latched the plant does what the drives and the
//!   autopilot do on an e-stop: the joints hold where they are (a quick stop), the fans go to
//!   zero and disarm, whatever the controller commands. Only an explicit clear releases it
//!   (`estop` in NodeStatus).
//! - Real-time mode (default): an absolute-deadline [`Cycle`] at `sim.rate_hz`; each tick takes
//!   the newest commands, brings a tracking JointCommand from its stamp to the tick's deadline
//!   along its velocity ([`at_instant`]), steps, and publishes with `stamp_ns = CLOCK_MONOTONIC`
//!   (the plant's own stamps are simulated time).
//! - Lockstep (`--lockstep`): publish state k (stamped with simulated time), notify
//!   [`LOCKSTEP_STATE_EVENT`], wait for a new JointCommand and ThrustCommand (woken by
//!   [`LOCKSTEP_COMMAND_EVENT`]), step. A controller that does not answer within
//!   [`LOCKSTEP_COMMAND_TIMEOUT`] does not hang the plant: it steps with the watchdog's hold
//!   commands and publishes the next state (so simulated time crawls at one tick per timeout
//!   until a controller answers again).
//! - Lockstep with a recorder (`husky record` publishes [`RecordProgress`]): before state k the
//!   plant waits while the recorder has taken fewer than k - [`RECORD_LAG_TICKS`] JointStates,
//!   so the recorder's 1024-sample buffers never overflow and the file has every tick however
//!   starved the recorder is. A recorder that does not move for [`RECORD_WAIT_TIMEOUT`] is
//!   not waited for again until it has caught up (logged; its loss is counted by the recorder).

use std::time::Duration;

use husky_config::Config;
use husky_plant_sim::{Plant, PlantError};
use husky_runtime::{
    CycleTask, NodeShell, NodeSpec, RuntimeError, StatusUpdate, Tick, monotonic_ns,
};
use ipc_types::{
    BodyState, ChannelError, Counter, EStopLatch, Health, JointCommand, JointMode, JointState,
    LOCKSTEP_COMMAND_EVENT, LOCKSTEP_STATE_EVENT, Message, Pub, REALTIME_BUFFER, RECORD_LAG_TICKS,
    RecordProgress, SafetyCommand, SimTruth, Source, Sub, ThrustCommand,
};

/// The node name (and `husky/status/plant-sim`).
pub const NODE_NAME: &str = "plant-sim";
/// Lockstep: longest wait for the controller's command k before stepping with hold commands.
pub const LOCKSTEP_COMMAND_TIMEOUT: Duration = Duration::from_secs(1);
/// Lockstep: the wait is sliced so that a stop request is seen at least this often.
const LOCKSTEP_POLL: Duration = Duration::from_millis(100);
/// Lockstep: longest wait for a recorder that is behind before the plant goes on without it.
pub const RECORD_WAIT_TIMEOUT: Duration = Duration::from_secs(5);

/// How the process runs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Options {
    /// Lockstep with the controller instead of the real-time cycle.
    pub lockstep: bool,
}

/// Why the process could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ProcessError {
    /// Another plant (or a hardware driver) publishes the plant channels.
    #[error("another plant is running: {0} (stop it first, e.g. `husky swap --to none`)")]
    AnotherPlant(ChannelError),
    /// Set-up of a runtime facility.
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    /// A channel or port.
    #[error(transparent)]
    Channel(#[from] ChannelError),
    /// The plant refused the configuration.
    #[error(transparent)]
    Plant(#[from] PlantError),
    /// Lockstep asked of a front end that runs in real time only.
    #[error("lockstep: this front end runs in real time only")]
    NoLockstep,
    /// The front end could not start (its transports, its configuration).
    #[error("{0}")]
    FrontEnd(String),
}

/// A publisher of a plant channel; a channel that has one already is [`ProcessError::AnotherPlant`].
pub fn plant_publisher<T: Message>(ch: &ipc_types::Channel<T>) -> Result<Pub<T>, ProcessError> {
    ipc_types::publisher(ch).map_err(|e| match e {
        ChannelError::PublisherTaken { .. } => ProcessError::AnotherPlant(e),
        other => ProcessError::Channel(other),
    })
}

/// The command side: newest commands and the watchdog.
#[derive(Debug)]
struct Commands {
    jc_sub: Sub<JointCommand>,
    tc_sub: Sub<ThrustCommand>,
    safety_sub: Sub<SafetyCommand>,
    latch: EStopLatch,
    jc: Option<JointCommand>,
    tc: Option<ThrustCommand>,
    jc_at_ns: Option<u64>,
    tc_at_ns: Option<u64>,
    timeout_ns: u64,
    hold_joints: JointCommand,
    zero_thrust: ThrustCommand,
    holding: bool,
    trips: u64,
    rejected: u64,
}

impl Commands {
    /// Drains both channels at `now_ns`; returns (new joint command, new thrust command).
    fn drain(&mut self, now_ns: u64) -> (bool, bool) {
        ipc_types::drain_safety(&self.safety_sub, &mut self.latch);
        let (dj, _) = ipc_types::drain_newest(&self.jc_sub, &mut self.jc);
        let (dt, _) = ipc_types::drain_newest(&self.tc_sub, &mut self.tc);
        self.rejected += u64::from(dj.rejected + dt.rejected);
        let new_j = dj.received > dj.rejected;
        let new_t = dt.received > dt.rejected;
        if new_j {
            self.jc_at_ns = Some(now_ns);
        }
        if new_t {
            self.tc_at_ns = Some(now_ns);
        }
        (new_j, new_t)
    }

    /// The commands to step with at `now_ns`: the newest, or the watchdog's; while the e-stop
    /// is latched, hold and zero thrust whatever was commanded.
    fn current(&mut self, now_ns: u64) -> (&JointCommand, &ThrustCommand) {
        let fresh =
            |at: Option<u64>| at.is_some_and(|t| now_ns.saturating_sub(t) <= self.timeout_ns);
        let (jf, tf) = (fresh(self.jc_at_ns), fresh(self.tc_at_ns));
        let holding = !(jf && tf);
        if holding && !self.holding {
            self.trips += 1;
        }
        self.holding = holding;
        if self.latch.latched() {
            return (&self.hold_joints, &self.zero_thrust);
        }
        let j = match (&self.jc, jf) {
            (Some(j), true) => j,
            _ => &self.hold_joints,
        };
        let t = match (&self.tc, tf) {
            (Some(t), true) => t,
            _ => &self.zero_thrust,
        };
        (j, t)
    }

    fn counters(&self, ticks: u64, epoch: u64) -> [Counter; 6] {
        [
            Counter::new("watchdog_trips", self.trips),
            Counter::new("holding", u64::from(self.holding)),
            Counter::new("estop", u64::from(self.latch.latched())),
            Counter::new("rejected", self.rejected),
            Counter::new("sim_ticks", ticks),
            Counter::new("epoch", epoch),
        ]
    }
}

struct Outputs {
    js: Pub<JointState>,
    bs: Pub<BodyState>,
    truth: Pub<SimTruth>,
    failures: u64,
}

impl Outputs {
    fn publish(&mut self, s: &(JointState, BodyState, SimTruth), stamp_ns: Option<u64>) {
        let (mut js, mut bs, mut tr) = *s;
        if let Some(t) = stamp_ns {
            js.header.stamp_ns = t;
            bs.header.stamp_ns = t;
            tr.header.stamp_ns = t;
        }
        let r = [
            ipc_types::send(&self.js, &js),
            ipc_types::send(&self.bs, &bs),
            ipc_types::send(&self.truth, &tr),
        ];
        self.failures += r.iter().filter(|r| r.is_err()).count() as u64;
    }
}

/// Lockstep: the wait for a recorder that is behind (see the module docs).
struct RecorderGate {
    channel: ipc_types::Channel<RecordProgress>,
    sub: Sub<RecordProgress>,
    newest: Option<RecordProgress>,
    /// Set after a wait timed out; cleared when the recorder has caught up.
    given_up: bool,
    /// Ticks the plant waited for the recorder.
    waits: u64,
}

impl RecorderGate {
    fn new(node: &iceoryx2::node::Node<ipc_types::Ipc>) -> Result<Self, ChannelError> {
        let channel = ipc_types::record_progress(node)?;
        let sub = ipc_types::subscriber(&channel, REALTIME_BUFFER)?;
        Ok(Self {
            channel,
            sub,
            newest: None,
            given_up: false,
            waits: 0,
        })
    }

    fn caught_up(&mut self, epoch: u64, seq: u64) -> bool {
        let _ = ipc_types::drain_newest(&self.sub, &mut self.newest);
        self.newest.is_some_and(|p| {
            p.joint_state_epoch == epoch && p.joint_state_seq + RECORD_LAG_TICKS >= seq
        })
    }

    /// Returns once a recorder (if any) has taken JointState `seq - RECORD_LAG_TICKS` of
    /// `epoch`, after [`RECORD_WAIT_TIMEOUT`], or on a stop request.
    fn wait(&mut self, epoch: u64, seq: u64, stop: &dyn Fn() -> bool) {
        use iceoryx2::service::port_factory::PortFactory;
        if seq < RECORD_LAG_TICKS || self.caught_up(epoch, seq) {
            self.given_up = false;
            return;
        }
        if self.given_up || self.channel.dynamic_config().number_of_publishers() == 0 {
            return;
        }
        self.waits += 1;
        let from = std::time::Instant::now();
        while !stop() {
            std::thread::sleep(Duration::from_micros(100));
            if self.caught_up(epoch, seq) {
                return;
            }
            if from.elapsed() >= RECORD_WAIT_TIMEOUT {
                tracing::warn!(
                    "lockstep: the recorder is more than {RECORD_LAG_TICKS} ticks behind for \
                     {RECORD_WAIT_TIMEOUT:?}; going on without waiting until it catches up \
                     (it counts what it loses)"
                );
                self.given_up = true;
                return;
            }
        }
    }
}

fn update<'a>(c: &Commands, counters: &'a [Counter]) -> StatusUpdate<'a> {
    if c.latch.latched() {
        StatusUpdate {
            health: Health::Warning,
            mode: 0,
            detail: "e-stop latched: joints held, fans zero (until an explicit clear)",
            counters,
        }
    } else if c.holding {
        StatusUpdate {
            health: Health::Warning,
            mode: 0,
            detail: "no command within sim.command_timeout_ms: joints held, thrust zero",
            counters,
        }
    } else {
        StatusUpdate {
            health: Health::Ok,
            mode: 0,
            detail: "",
            counters,
        }
    }
}

/// What the plant is connected to: the process shell ([`run_front_end`], on the runtime's
/// [`NodeShell`]) owns the node, the plant, the real-time cycle, the loop statistics,
/// NodeStatus, sd_notify, the watchdog and shutdown; a front end owns the plant's inputs and
/// outputs. `husky plant-sim` is the iceoryx2 front end of this module (JointCommand and
/// ThrustCommand in; JointState, BodyState and SimTruth out); `husky robot-sim` puts the
/// simulated robot's drives and autopilot there.
pub trait FrontEnd {
    /// Before the first tick (real time), at `now_ns`.
    fn start(&mut self, plant: &Plant, now_ns: u64);
    /// One real-time tick of the cycle (its deadline and its wake time): take the inputs, step
    /// the plant once, hand its outputs on. Must not allocate, log or block.
    fn tick(&mut self, plant: &mut Plant, tick: &Tick);
    /// The NodeStatus to publish now.
    fn status(&mut self, ticks: u64, epoch: u64) -> StatusUpdate<'_>;
    /// Every way out of the loop (a stop request, an error): leave nothing moving.
    fn stop(&mut self, plant: &mut Plant, now_ns: u64);
    /// Lockstep with the controller on the shell's lockstep wait; only the iceoryx2 front end
    /// has it.
    fn lockstep(&mut self, _shell: &mut NodeShell, _plant: &mut Plant) -> Result<(), ProcessError> {
        Err(ProcessError::NoLockstep)
    }
}

/// The iceoryx2 front end of `husky plant-sim` (module docs).
struct IpcFrontEnd {
    out: Outputs,
    cmd: Commands,
    counters: [Counter; 6],
    /// The tick, ns: the most a command is brought along its velocity ([`at_instant`]).
    period_ns: u64,
}

/// A tracking command brought from its stamp to `instant_ns` along its own velocity, by at
/// most one tick `period_ns` either way: the plant's tick stands for its deadline, and the
/// newest command is this tick's or, when the controller's tick fell just after the plant's,
/// the one before; taken as they come, the joints' references would be a tick apart in some
/// ticks and none in others (as the CAN driver's targets were, docs/hil.md "Targets at the
/// SYNC"). A Hold, an unstamped command and the watchdog's are left as they are.
fn at_instant(cmd: &mut JointCommand, instant_ns: u64, period_ns: u64) {
    if cmd.mode() != Some(JointMode::Track) || cmd.header.stamp_ns == 0 {
        return;
    }
    let p = period_ns as f64;
    let age = ((instant_ns as f64 - cmd.header.stamp_ns as f64).clamp(-p, p)) * 1e-9;
    for (q, qd) in cmd.position.iter_mut().zip(&cmd.velocity) {
        *q += qd * age;
    }
}

impl IpcFrontEnd {
    fn new(
        node: &iceoryx2::node::Node<ipc_types::Ipc>,
        config: &Config,
    ) -> Result<Self, ProcessError> {
        let out = Outputs {
            js: plant_publisher(&ipc_types::joint_state(node)?)?,
            bs: plant_publisher(&ipc_types::body_state(node)?)?,
            truth: plant_publisher(&ipc_types::sim_truth(node)?)?,
            failures: 0,
        };
        let mut hold_joints = JointCommand::zeroed();
        hold_joints.header.source = Source::Sim as u32;
        hold_joints.mode = JointMode::Hold as u32;
        let cmd = Commands {
            jc_sub: ipc_types::subscriber(&ipc_types::joint_command(node)?, REALTIME_BUFFER)?,
            tc_sub: ipc_types::subscriber(&ipc_types::thrust_command(node)?, REALTIME_BUFFER)?,
            safety_sub: ipc_types::subscriber(&ipc_types::safety_command(node)?, 64)?,
            latch: EStopLatch::new(),
            jc: None,
            tc: None,
            jc_at_ns: None,
            tc_at_ns: None,
            timeout_ns: (config.sim.command_timeout_ms * 1e6) as u64,
            hold_joints,
            zero_thrust: ThrustCommand::zeroed(),
            holding: true,
            trips: 0,
            rejected: 0,
        };
        let counters = cmd.counters(0, 0);
        Ok(Self {
            out,
            cmd,
            counters,
            period_ns: (1e9 / config.sim.rate_hz).round() as u64,
        })
    }
}

impl FrontEnd for IpcFrontEnd {
    fn start(&mut self, plant: &Plant, now_ns: u64) {
        // The initial state at once, so a controller sees the plant from the first tick.
        self.out.publish(&plant.sample(), Some(now_ns));
    }

    fn tick(&mut self, plant: &mut Plant, tick: &Tick) {
        let now_ns = tick.wake_ns;
        self.cmd.drain(now_ns);
        let (j, t) = self.cmd.current(now_ns);
        let (mut j, t) = (*j, *t);
        at_instant(&mut j, tick.deadline_ns, self.period_ns);
        let sample = plant.step(&j, &t);
        self.out.publish(&sample, Some(monotonic_ns()));
    }

    fn status(&mut self, ticks: u64, epoch: u64) -> StatusUpdate<'_> {
        self.counters = self.cmd.counters(ticks, epoch);
        update(&self.cmd, &self.counters)
    }

    fn stop(&mut self, plant: &mut Plant, _now_ns: u64) {
        tracing::info!(
            ticks = plant.tick(),
            watchdog_trips = self.cmd.trips,
            send_failures = self.out.failures,
            "plant-sim stopped"
        );
    }

    fn lockstep(&mut self, shell: &mut NodeShell, plant: &mut Plant) -> Result<(), ProcessError> {
        let epoch = shell.epoch();
        let (out, cmd) = (&mut self.out, &mut self.cmd);
        let mut gate = RecorderGate::new(shell.node())?;
        let mut sample = plant.sample();
        shell.run_lockstep(
            LOCKSTEP_COMMAND_EVENT,
            LOCKSTEP_STATE_EVENT,
            |ls| -> Result<(), ProcessError> {
                gate.wait(epoch, sample.0.header.seq, &|| ls.stop_requested());
                out.publish(&sample, None);
                ls.notify();
                let waited_from = monotonic_ns();
                let (mut got_j, mut got_t) = (false, false);
                // Lockstep time is the plant's: the watchdog judges commands by simulated time.
                let sim_now = sample.0.header.stamp_ns;
                while !(got_j && got_t) {
                    if ls.stop_requested() {
                        return Ok(());
                    }
                    let now = monotonic_ns();
                    if now.saturating_sub(waited_from) >= LOCKSTEP_COMMAND_TIMEOUT.as_nanos() as u64
                    {
                        break;
                    }
                    ls.wait(LOCKSTEP_POLL)?;
                    let (j, t) = cmd.drain(sim_now);
                    got_j |= j;
                    got_t |= t;
                }
                let t0 = monotonic_ns();
                if !(got_j && got_t) {
                    // The controller did not answer: its commands count as stale from now on.
                    cmd.jc_at_ns = None;
                    cmd.tc_at_ns = None;
                }
                let (j, t) = cmd.current(sim_now);
                let (j, t) = (*j, *t);
                sample = plant.step(&j, &t);
                ls.record_step(t0);
                let counters = cmd.counters(plant.tick(), epoch);
                ls.publish_status(monotonic_ns(), &update(cmd, &counters));
                Ok(())
            },
        )?;
        if gate.waits > 0 {
            tracing::info!(ticks = gate.waits, "lockstep: waited for the recorder");
        }
        Ok(())
    }
}

/// Runs the plant process until SIGINT/SIGTERM. Call with tracing already initialised.
pub fn run(config: &Config, opts: Options) -> Result<(), ProcessError> {
    run_with(config, opts, || {})
}

/// [`run`], calling `on_ready` once the plant owns its channels (before the loop starts).
pub fn run_with(
    config: &Config,
    opts: Options,
    on_ready: impl FnOnce(),
) -> Result<(), ProcessError> {
    run_front_end(
        config,
        opts,
        NODE_NAME,
        Source::Sim,
        |node, _plant, _epoch| IpcFrontEnd::new(node, config),
        on_ready,
    )
}

/// The process shell with the front end `make` builds (given the node, the plant and the
/// epoch of this start), under node and status name `node_name`; `on_ready` once the front end
/// exists (its channels are ours), before the loop starts. Runs until SIGINT/SIGTERM, then
/// [`FrontEnd::stop`] and a last NodeStatus (Stopping).
pub fn run_front_end<F: FrontEnd>(
    config: &Config,
    opts: Options,
    node_name: &'static str,
    source: Source,
    make: impl FnOnce(&iceoryx2::node::Node<ipc_types::Ipc>, &mut Plant, u64) -> Result<F, ProcessError>,
    on_ready: impl FnOnce(),
) -> Result<(), ProcessError> {
    let mut shell = NodeShell::start(
        config,
        NodeSpec {
            name: node_name,
            source,
            period: Some(Duration::from_secs_f64(1.0 / config.sim.rate_hz)),
            realtime: (!opts.lockstep).then_some(&config.realtime.plant),
        },
    )
    .map_err(|e| match e {
        // Its status channel has a publisher: a plant of this name runs already.
        RuntimeError::Channel(c @ ChannelError::PublisherTaken { .. }) => {
            ProcessError::AnotherPlant(c)
        }
        e => ProcessError::Runtime(e),
    })?;
    let epoch = shell.epoch();
    let mut plant = Plant::new(config)?;
    plant.set_epoch(epoch);
    let mut front = make(shell.node(), &mut plant, epoch)?;
    on_ready();
    let result = if opts.lockstep {
        front.lockstep(&mut shell, &mut plant)
    } else {
        shell.run_cycle(&mut RealTime {
            front: &mut front,
            plant: &mut plant,
            epoch,
        })
    };
    front.stop(&mut plant, monotonic_ns());
    let ticks = plant.tick();
    shell.stopping(0, front.status(ticks, epoch).counters);
    result
}

/// The real-time loop of [`run_front_end`]: one plant step per tick of the shell's cycle.
struct RealTime<'a, F> {
    front: &'a mut F,
    plant: &'a mut Plant,
    epoch: u64,
}

impl<F: FrontEnd> CycleTask for RealTime<'_, F> {
    type Error = ProcessError;

    fn start(&mut self, now_ns: u64) -> Result<(), ProcessError> {
        self.front.start(self.plant, now_ns);
        Ok(())
    }

    fn tick(&mut self, tick: &Tick) -> Result<(), ProcessError> {
        self.front.tick(self.plant, tick);
        Ok(())
    }

    fn status(&mut self) -> StatusUpdate<'_> {
        self.front.status(self.plant.tick(), self.epoch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn track(stamp_ns: u64) -> JointCommand {
        let mut c = JointCommand::zeroed();
        c.mode = JointMode::Track as u32;
        c.header.stamp_ns = stamp_ns;
        c.position = [0.5; ipc_types::JOINTS];
        c.velocity = [2.0; ipc_types::JOINTS];
        c
    }

    /// A command from 0.3 ms before the plant's tick moves on by 2 rad/s x 0.3 ms; one made
    /// 0.2 ms after it is taken back; an old one by one tick at most; a Hold and an unstamped
    /// command are left alone.
    #[test]
    fn a_command_is_brought_to_the_plants_tick_along_its_velocity() {
        const T: u64 = 500_000;
        let at = |stamp: u64| {
            let mut c = track(stamp);
            at_instant(&mut c, 10_000_000, T);
            c.position[0]
        };
        assert!((at(9_700_000) - (0.5 + 2.0 * 0.3e-3)).abs() < 1e-12);
        assert!((at(10_200_000) - (0.5 - 2.0 * 0.2e-3)).abs() < 1e-12);
        assert!((at(1_000_000) - (0.5 + 2.0 * 0.5e-3)).abs() < 1e-12);
        assert_eq!(at(0), 0.5);
        let mut hold = track(9_700_000);
        hold.mode = JointMode::Hold as u32;
        at_instant(&mut hold, 10_000_000, T);
        assert_eq!(hold.position, [0.5; ipc_types::JOINTS]);
    }
}
