//! `husky sim --hil`: the robot's own path in lockstep (docs/hil.md, "Lockstep").
//!
//! The same cores as `husky run --hil`, in one process on the simulated clock, with no IPC,
//! no sockets and no scheduler between them: the controller ([`Controller`]), per CAN bus the
//! CAN driver's [`BusMaster`] and the simulated ELMO drives of `husky robot-sim`
//! ([`SimDrive`] in [`Motion::External`]), the MAVLink bridge's [`Bridge`] and the simulated
//! Pixhawk ([`SimPixhawk`]) joined by the MAVLink 2 codec, and the plant stepping with the
//! drives' CSP references ([`Plant::step_csp`]) and the Pixhawk's fan thrust. What is left of
//! the hardware path is the protocols' own timing, exactly as the drivers implement it:
//!
//! - joints: the controller's JointCommand reaches the buses each tick (the CAN driver forwards
//!   the newest one each 2 kHz tick), a bus runs its CSP cycle when its master says it is due
//!   (`can.bus.cycle_hz`, 500 Hz: SYNC, then one RPDO per drive), a drive takes an RPDO's target
//!   at the next SYNC and interpolates it over 0x60C2, and answers each SYNC with the TPDOs of
//!   its actual position; the JointState the controller sees is the masters' newest, one per
//!   bus cycle, source Hardware.
//! - fans and attitude: the controller's ThrustCommand goes to the bridge each tick, the bridge
//!   sends its setpoint every `mavlink.thrust_rate_hz` (DO_SET_ACTUATOR / RC_CHANNELS_OVERRIDE),
//!   the Pixhawk turns it back into thrust through the calibration and the fan lag
//!   `sim.fan_lag_ms`, and streams ATTITUDE_QUATERNION and HIGHRES_IMU at the intervals the
//!   bridge asked for; the BodyState the controller sees is the bridge's (attitude, rates,
//!   specific force; no position or velocity: the controller runs on its estimator).
//! - boot: the masters boot the drives (NMT, SDO configuration, CiA 402 enable) and the bridge
//!   sets the Pixhawk's failsafe parameters and streams; the scenario's clock starts at the
//!   first tick the controller stands (its Stand answered once the inputs are fresh), as in
//!   `husky run --hil`.
//!
//! The buses deliver every frame at once and in order (no arbitration, no bit time), the MAVLink
//! link every byte at once; the CAN driver's and the bridge's loops run at the tick's instants
//! (a 0.5 ms grid) rather than at their own wake-ups. So this is the protocols' effect on the
//! closed loop without the machine's: a real-time run that differs from it differs by its
//! scheduling (docs/hil.md).
//!
//! Tick k at `t_k`, in order: the controller steps on the newest JointState and BodyState; its
//! commands go to the masters and the bridge; each bus polls its master (cycle when due) and
//! exchanges frames until the bus is quiet, then polls its drives; the bridge's due messages go
//! to the Pixhawk; the plant steps over the tick with the drives' references and the fans'
//! thrust; at `t_k+1` the drives take the plant's joints as their actual position, the
//! Pixhawk samples the plant's IMU and its answers go to the bridge, which makes a BodyState
//! when new telemetry came.
//!
//! Wake-up jitter (`husky sim --hil --jitter-us J`, [`Jitter`]): the scheduler's part of a
//! real-time run, reproducibly. Each tick the controller wakes `d_c` after the tick's instant
//! and each bus's worker `d_b` after it, every delay drawn from an exponential distribution of
//! mean `J` (cut at the tick's end, seeded from `sim.seed`): the controller's commands are
//! stamped with the tick's instant, as `husky controller` stamps them with its deadline, and
//! reach the buses at its wake-up; a bus polls its master at its own wake-up and, woken before
//! the controller, cycles on the command of the tick before; its frames reach the drives when
//! sent. With `--robot-race` ([`Jitter::with_robot`]) the simulated robot wakes too,
//! `d_r` after the tick's instant, as `husky robot-sim` does: it takes every frame sent before
//! that at once, a frame sent after it at the next tick, and its drives see each at the
//! instant it was sent (robot-sim hands them the kernel's receive stamp) and poll at the
//! tick's instant (robot-sim's clock is its tick's deadline); the master's answers to their
//! frames wait for the next tick too (robot-sim takes its frames once a tick). The drives take
//! a SYNC's set-points two ticks after it ([`crate::robot_sim::drive_sync_phase_ns`]), so a
//! SYNC seen a tick late still starts its segment on time; what the race cost before that is
//! in docs/hil.md ("The race with the simulated robot"). The plant, the bridge and the Pixhawk
//! stay on the grid; robot-sim's catch-up ticks (a wake more than a tick late) are not
//! emulated (the delays are cut at a tick).

use husky_can_driver::cia402::DriveState;
use husky_can_driver::frame::OUTBOX_CAPACITY;
use husky_can_driver::master::{BusMaster, DriveProblem};
use husky_can_driver::sim::{Motion, SimDrive};
use husky_can_driver::units::JointScaling;
use husky_can_driver::{Outbox, bus_configs, runner};
use husky_config::Config;
use husky_controller::Inputs;
use husky_mavlink_bridge::bridge::{Bridge, BridgeConfig};
use husky_mavlink_bridge::codec::{DecodeCounters, Decoder, DecoderConfig, Encoder};
use husky_mavlink_bridge::link::LinkSettings;
use husky_mavlink_bridge::signing::signing_timestamp_now;
use husky_mavlink_bridge::sim_pixhawk::{PlantImu, SimPixhawk, SimPixhawkConfig};
use husky_plant_sim::{CspTargets, Plant};
use ipc_types::{BodyState, Header, JOINTS, JointMode, JointState, Message, Source, ThrustCommand};

use crate::robot_sim::{drive_references, feed_back_drives};
use crate::scenario::{Operator, Row, RunError, Scenario, lockstep_parts};
use crate::summary::Summary;

/// The longest the hardware path may take to come up (drives enabled, attitude flowing, the
/// controller standing) before the scenario starts, simulated s.
pub const BRING_UP_MAX_S: f64 = 10.0;
/// Rounds of frame exchange on one bus in one tick at most (a boot step answers in one round;
/// a bus that never goes quiet is a bug, not a reason to hang).
const MAX_EXCHANGE_ROUNDS: usize = 16;
/// The epoch of the drivers' channels (one start of each, as on the robot).
const EPOCH: u64 = 1;

/// What the hardware path counted over a run (the drivers' and the simulated side's counters
/// that the process tests also judge).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct HilCounts {
    /// Simulated time from the first tick to the controller's first tick standing, s.
    pub bring_up_s: f64,
    /// CSP cycles over all buses.
    pub can_cycles: u64,
    /// JointStates the controller was given (one per bus cycle).
    pub joint_states: u64,
    /// BodyStates the bridge made (one per new attitude sample).
    pub body_states: u64,
    /// Errors the masters counted (SDO aborts and timeouts, boot failures, PDO length errors,
    /// missed TPDOs, lost heartbeats, EMCYs, faults, refused commands, dropped frames).
    pub can_errors: u64,
    /// Thrust setpoints the bridge sent.
    pub thrust_sent: u64,
    /// Frames the Pixhawk's or the bridge's decoder refused (CRC, length, signature), and the
    /// bridge's command timeouts, invalid thrust commands and telemetry, link losses.
    pub mavlink_errors: u64,
}

/// One bus: its master, its drives, the frames in flight each way.
struct LockstepBus {
    master: BusMaster,
    drives: Vec<SimDrive>,
    joints: Vec<(usize, JointScaling)>,
    to_drives: Outbox,
    /// When each frame in `to_drives` was sent (what robot-sim's kernel stamps as its arrival).
    to_drives_sent: [u64; OUTBOX_CAPACITY],
    to_master: Outbox,
    cycles_seen: u64,
}

/// Wake-up jitter (module docs).
#[derive(Debug, Clone)]
pub struct Jitter {
    mean_ns: f64,
    max_ns: f64,
    rng: husky_plant_sim::Rng,
    /// The simulated robot's wake-ups too, and the race of its drives' frames with the buses'
    /// (module docs; off by default): their own stream, so the others' delays stay the same.
    robot: Option<husky_plant_sim::Rng>,
    seed: u64,
}

impl Jitter {
    /// Delays of mean `mean_us` (> 0), each under one tick of `tick_ns`, from `seed`.
    pub fn new(mean_us: f64, tick_ns: u64, seed: u64) -> Self {
        Self {
            mean_ns: mean_us * 1e3,
            max_ns: tick_ns.saturating_sub(1_000) as f64,
            rng: husky_plant_sim::Rng::new(seed ^ 0x4A49_5454_4552),
            robot: None,
            seed,
        }
    }

    /// The simulated robot wakes with jitter too, and its drives take the frames sent before
    /// its wake-up at the tick, those after it at the next (module docs).
    pub fn with_robot(mut self) -> Self {
        self.robot = Some(husky_plant_sim::Rng::new(self.seed ^ 0x0052_4F42_4F54));
        self
    }

    /// The simulated robot's wake-up delay this tick, ns, if it is emulated.
    fn draw_robot(&mut self) -> Option<u64> {
        let (mean, max) = (self.mean_ns, self.max_ns);
        self.robot.as_mut().map(|r| exponential(r, mean, max))
    }

    /// One wake-up delay, ns.
    fn draw(&mut self) -> u64 {
        exponential(&mut self.rng, self.mean_ns, self.max_ns)
    }
}

/// An exponentially distributed delay of mean `mean_ns`, cut at `max_ns`, ns.
fn exponential(rng: &mut husky_plant_sim::Rng, mean_ns: f64, max_ns: f64) -> u64 {
    (-mean_ns * rng.uniform().ln()).min(max_ns) as u64
}

impl LockstepBus {
    /// The master's poll when due, the frames until the bus is quiet, the drives' poll.
    fn run(&mut self, now_ns: u64) {
        if self.master.next_deadline_ns().is_none_or(|d| now_ns >= d) {
            self.master.poll(now_ns, &mut self.to_drives);
        }
        self.exchange(now_ns);
        for d in &mut self.drives {
            d.poll(now_ns, &mut self.to_master);
        }
        self.exchange(now_ns);
    }

    /// [`LockstepBus::run`] as the real-time processes race (with jitter): the master polls at
    /// its worker's wake-up `bus_ns`; the simulated robot, woken at `robot_ns`, takes every
    /// frame sent before that at once, a frame sent after it at the next tick, and its drives
    /// see each at the instant it was sent (robot-sim hands them the kernel's receive stamp);
    /// they poll at the tick's instant `grid_ns` (robot-sim's clock is its tick's deadline);
    /// the drives' answers reach the master when sent, and what the master sends back waits
    /// for the robot's next tick too (robot-sim takes its frames once a tick).
    fn run_raced(&mut self, grid_ns: u64, bus_ns: u64, robot_ns: u64) {
        let due = |m: &BusMaster| m.next_deadline_ns().is_none_or(|d| bus_ns >= d);
        if bus_ns <= robot_ns && due(&self.master) {
            self.poll_master(bus_ns);
        }
        for (f, &sent) in self.to_drives.frames().iter().zip(&self.to_drives_sent) {
            for d in &mut self.drives {
                d.handle_frame(f, sent, &mut self.to_master);
            }
        }
        self.to_drives.clear();
        for d in &mut self.drives {
            d.poll(grid_ns, &mut self.to_master);
        }
        let from = self.to_drives.frames().len();
        for f in self.to_master.frames() {
            self.master.handle_frame(f, robot_ns, &mut self.to_drives);
        }
        self.stamp_sent(from, robot_ns);
        self.to_master.clear();
        if bus_ns > robot_ns && due(&self.master) {
            self.poll_master(bus_ns);
        }
    }

    /// The master's poll at `now_ns`, its frames stamped with it.
    fn poll_master(&mut self, now_ns: u64) {
        let from = self.to_drives.frames().len();
        self.master.poll(now_ns, &mut self.to_drives);
        self.stamp_sent(from, now_ns);
    }

    /// The frames of `to_drives` from `from` on were sent at `now_ns`.
    fn stamp_sent(&mut self, from: usize, now_ns: u64) {
        let to = self.to_drives.frames().len();
        self.to_drives_sent[from..to].fill(now_ns);
    }

    fn exchange(&mut self, now_ns: u64) {
        for _ in 0..MAX_EXCHANGE_ROUNDS {
            if self.to_drives.frames().is_empty() && self.to_master.frames().is_empty() {
                return;
            }
            for f in self.to_drives.frames() {
                for d in &mut self.drives {
                    d.handle_frame(f, now_ns, &mut self.to_master);
                }
            }
            self.to_drives.clear();
            for f in self.to_master.frames() {
                self.master.handle_frame(f, now_ns, &mut self.to_drives);
            }
            self.to_master.clear();
        }
    }

    fn errors(&self) -> u64 {
        let c = self.master.counters();
        c.sdo_aborts
            + c.sdo_timeouts
            + c.pdo_length_errors
            + c.tpdo_missed
            + c.boot_failures
            + c.heartbeat_losses
            + c.emcy
            + c.faults
            + c.rejected_commands
            + c.outbox_dropped
            + self.to_drives.dropped()
            + self.to_master.dropped()
    }
}

/// The hardware path around the plant: buses, bridge and Pixhawk, and what the controller
/// reads from them.
struct HardwarePath {
    buses: Vec<LockstepBus>,
    bridge: Bridge,
    pixhawk: SimPixhawk,
    /// The bridge's encoder and the Pixhawk-to-bridge decoder (the bridge's link).
    encoder: Encoder,
    decoder: Decoder,
    signing_base: u64,
    targets: CspTargets,
    fans: ThrustCommand,
    period_ns: u64,
    joint_state: JointState,
    body_state: Option<BodyState>,
    counts: HilCounts,
}

impl HardwarePath {
    fn new(config: &Config, plant: &Plant) -> Result<Self, RunError> {
        let hw = |e: String| RunError::Plant(format!("hardware path: {e}"));
        let cfgs = bus_configs(config).map_err(|e| hw(e.to_string()))?;
        let q0 = *plant.joint_positions();
        let mut buses = Vec::with_capacity(cfgs.len());
        for cfg in &cfgs {
            buses.push(LockstepBus {
                master: BusMaster::new(cfg).map_err(|e| hw(e.to_string()))?,
                drives: runner::sim_drives_with(
                    cfg,
                    &q0,
                    Motion::External,
                    crate::robot_sim::drive_sync_phase_ns(config),
                ),
                joints: cfg
                    .drives
                    .iter()
                    .map(|d| (d.joint.get(), d.scaling))
                    .collect(),
                to_drives: Outbox::new(),
                to_drives_sent: [0; OUTBOX_CAPACITY],
                to_master: Outbox::new(),
                cycles_seen: 0,
            });
        }
        let bridge_cfg =
            BridgeConfig::from_config(&config.mavlink).map_err(|e| hw(e.to_string()))?;
        let link = LinkSettings::from_config(&config.mavlink).map_err(|e| hw(e.to_string()))?;
        let px_cfg = SimPixhawkConfig::from_config(config).map_err(|e| hw(e.to_string()))?;
        let signing_base = signing_timestamp_now();
        let key = link.signing.as_ref().map(|(k, _)| k.clone());
        let mut joint_state = JointState::zeroed();
        joint_state.header = Header::new(Source::Hardware, EPOCH, 0, 0);
        Ok(Self {
            buses,
            bridge: Bridge::new(bridge_cfg, EPOCH, 0),
            pixhawk: SimPixhawk::new(px_cfg, 0, signing_base),
            encoder: Encoder::new(link.system_id, link.component_id, link.signing),
            decoder: Decoder::new(DecoderConfig {
                expected_system: link.target_system,
                signing: key,
            }),
            signing_base,
            targets: CspTargets {
                position: q0,
                rate: [0.0; JOINTS],
                feed_forward: [0.0; JOINTS],
            },
            fans: ThrustCommand::zeroed(),
            period_ns: (1e9 / config.sim.rate_hz).round() as u64,
            joint_state,
            body_state: None,
            counts: HilCounts::default(),
        })
    }

    /// The MAVLink signing clock (10 us units) at simulated `now_ns`.
    fn signing_clock(&self, now_ns: u64) -> u64 {
        self.signing_base + now_ns / 10_000
    }

    /// The controller's commands, made at `now_ns + woke_ns`, into the drivers, and the
    /// drivers' cycles (each bus woken by `jitter` after `now_ns`, or at it).
    fn command(
        &mut self,
        out: &husky_controller::Outputs,
        now_ns: u64,
        woke_ns: u64,
        jitter: Option<&mut Jitter>,
    ) {
        // As the CAN driver's loop: an EStop command latches the buses' e-stop first.
        let estop = out.joints.mode() == Some(JointMode::EStop);
        let made = now_ns + woke_ns;
        let mut jitter = jitter;
        // The simulated robot's wake-up this tick (with jitter): its drives see the frames sent
        // before it.
        let robot_ns = jitter
            .as_mut()
            .and_then(|j| j.draw_robot())
            .map(|d| now_ns + d);
        for b in &mut self.buses {
            let bus_ns = now_ns + jitter.as_mut().map_or(woke_ns, |j| j.draw());
            b.master.set_estop(estop);
            let cycle = |b: &mut LockstepBus| match robot_ns {
                Some(r) => b.run_raced(now_ns, bus_ns, r),
                None => b.run(bus_ns),
            };
            if bus_ns < made {
                // Woken before the controller: this cycle has the command of the tick before.
                cycle(b);
            }
            // A refused command is counted by the master; the previous one stays in force.
            let _ = b.master.set_command(&out.joints, made.max(bus_ns));
            if bus_ns >= made {
                cycle(b);
            }
        }
        // Invalid commands are counted by the bridge.
        let _ = self.bridge.on_thrust_command(&out.thrust, now_ns);
        let clock = self.signing_clock(now_ns);
        let sent = self.bridge.poll(now_ns);
        for m in sent.iter() {
            let frame = self.encoder.encode(m, clock);
            self.pixhawk.receive(frame, now_ns);
        }
    }

    /// One plant step over the tick from `now_ns` with the drives' references and the fans.
    fn step_plant(&mut self, plant: &mut Plant, now_ns: u64) -> ipc_types::SimTruth {
        drive_references(
            self.buses
                .iter()
                .flat_map(|b| b.drives.iter().zip(b.joints.iter())),
            plant.joint_positions(),
            now_ns,
            self.period_ns,
            &mut self.targets,
        );
        let (js, bs, truth) = plant.step_csp(&self.targets, &self.fans);
        let now_ns = now_ns + self.period_ns;
        feed_back_drives(
            self.buses
                .iter_mut()
                .flat_map(|b| b.drives.iter_mut().zip(b.joints.iter())),
            &js,
        );
        self.fans.thrust_n = self.pixhawk.tick(now_ns, &PlantImu::from_body_state(&bs));
        self.fans.armed = 1;
        let clock = self.signing_clock(now_ns);
        let (decoder, bridge) = (&mut self.decoder, &mut self.bridge);
        self.pixhawk.drain(|frame| {
            decoder.push_datagram(frame);
        });
        while let Some((h, m)) = decoder.next_message(clock) {
            bridge.on_mavlink(&h, &m, now_ns);
        }
        truth
    }

    /// What the controller reads at `now_ns`: the newest JointState (a new one when a bus
    /// cycled) and the newest BodyState (a new one when new telemetry came).
    fn inputs(&mut self, now_ns: u64) {
        let mut cycled = false;
        for b in &mut self.buses {
            let c = b.master.counters().cycles;
            if c != b.cycles_seen {
                b.cycles_seen = c;
                cycled = true;
                self.counts.can_cycles += 1;
            }
        }
        if cycled {
            for b in &self.buses {
                b.master.write_joint_state(&mut self.joint_state);
            }
            self.joint_state.header.seq += 1;
            self.joint_state.header.stamp_ns = now_ns;
            self.counts.joint_states += 1;
        }
        if let Some(b) = self.bridge.body_state(now_ns) {
            self.body_state = Some(b);
            self.counts.body_states += 1;
        }
    }

    /// What keeps the path from coming up, for the error of a bring-up that timed out.
    fn not_up(&self) -> String {
        let enabled = self
            .buses
            .iter()
            .flat_map(|b| b.drives.iter())
            .filter(|d| d.state() == DriveState::OperationEnabled)
            .count();
        let total: usize = self.buses.iter().map(|b| b.drives.len()).sum();
        let problem: Option<DriveProblem> = self.buses.iter().find_map(|b| b.master.problem());
        format!(
            "{enabled} of {total} drives enabled, {} BodyStates from the bridge, problem: {problem:?}",
            self.counts.body_states
        )
    }

    fn finish(&mut self) -> HilCounts {
        let mut c = self.counts.clone();
        c.can_errors = self.buses.iter().map(LockstepBus::errors).sum();
        c.thrust_sent = self.bridge.counters().thrust_sent;
        let b = self.bridge.counters();
        c.mavlink_errors = decode_errors(self.decoder.counters())
            + decode_errors(self.pixhawk.decode_counters())
            + b.cmd_timeout
            + b.thrust_invalid
            + b.telemetry_invalid
            + b.link_lost;
        c
    }
}

/// Frames a decoder refused: bad CRC, truncated, unsigned or badly signed, bad payload.
fn decode_errors(c: &DecodeCounters) -> u64 {
    c.bad_crc + c.truncated + c.unsigned + c.bad_signature + c.bad_payload
}

/// Runs `scenario` through the hardware path in lockstep; `sink` sees every row of the
/// scenario (from the controller's first tick standing). Returns the summary (the same
/// definitions as `husky sim`) and the drivers' counts.
pub fn run(
    config: &Config,
    scenario: &Scenario,
    mut jitter: Option<Jitter>,
    mut sink: impl FnMut(&Row),
) -> Result<(Summary, HilCounts), RunError> {
    let (mut plant, mut ctrl, mut summary) = lockstep_parts(config)?;
    let mut path = HardwarePath::new(config, &plant)?;
    let dt = 1.0 / config.controller.rate_hz;
    let tick_ns = (dt * 1e9).round() as u64;
    let (_, _, mut truth) = plant.sample();
    let ticks = (scenario.duration_s() / dt).round() as u64;
    let bring_up_ticks = (BRING_UP_MAX_S / dt).round() as u64;
    let mut operator = Operator::default();
    let mut start: Option<u64> = None;
    for k in 0.. {
        let now_ns = k * tick_ns;
        let t = start.map(|s| (k - s) as f64 * dt);
        if t.is_none() && k >= bring_up_ticks {
            return Err(RunError::Plant(format!(
                "the hardware path did not come up in {BRING_UP_MAX_S} s: {}",
                path.not_up()
            )));
        }
        if start.is_some_and(|s| k - s >= ticks) {
            break;
        }
        // Before the scenario's clock starts, the operator asks for a Stand (it stands when
        // the drivers are up), as `husky run` does.
        let op = operator.at(scenario, t.unwrap_or(0.0), now_ns);
        path.inputs(now_ns);
        // The controller steps on its tick's instant (as `husky controller` does) and its
        // commands reach the buses when it has woken and computed them.
        let woke_ns = jitter.as_mut().map_or(0, Jitter::draw);
        let out = ctrl.step(&Inputs {
            now_ns,
            joint_state: (path.joint_state.header.seq > 0).then_some(&path.joint_state),
            body_state: path.body_state.as_ref(),
            operator: Some(op),
            rejected: 0,
            estop: false,
        });
        if start.is_none() && out.telemetry.mode().is_some_and(|m| !m.is_passive()) {
            start = Some(k);
            path.counts.bring_up_s = k as f64 * dt;
        }
        if let Some(t) = start.map(|s| (k - s) as f64 * dt) {
            let row = Row { t, truth, out };
            summary.push(&row.record());
            sink(&row);
        }
        path.command(&out, now_ns, woke_ns, jitter.as_mut());
        truth = path.step_plant(&mut plant, now_ns);
    }
    Ok((summary.summary(), path.finish()))
}
