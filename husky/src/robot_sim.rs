//! `husky robot-sim`: the simulated robot behind the robot's own protocols (docs/hil.md).
//!
//! The HROM plant of `husky plant-sim`, in the same process shell
//! ([`crate::node::plant_sim::run_front_end`]: node, plant, real-time cycle, loop statistics,
//! NodeStatus, sd_notify, watchdog, shutdown), with another front end:
//!
//! - **Joints**: one simulated ELMO drive per configured drive ([`husky_can_driver::sim`], the
//!   NMT/SDO/CiA 402 state machine, heartbeats and fault injection of `husky can-sim`) on the
//!   configured CAN transports, in [`Motion::External`]: each tick the drive's interpolated CSP
//!   target (0x60C2), its rate over the tick and the velocity offset 0x60B1 drive the plant's
//!   joint loop ([`husky_plant_sim::Plant::step_csp`]: a position loop with the velocity
//!   feed-forward when one is sent), and the plant's joint angle, rate and torque are the
//!   drive's actual position, velocity and torque. The drives power on at the plant's joint
//!   angles (a standing leg's, not zero), so a master that enables them finds the legs where
//!   they are.
//! - **Fans**: the plant's thrust comes from an [`Autopilot`] (the simulated Pixhawk on
//!   MAVLink, which turns the bridge's actuator commands back into Newtons), which is handed
//!   the plant's BodyState (attitude, rates, specific force, with the IMU model of `sim.imu`)
//!   every tick. Without one the fans never spin.
//! - **Truth**: SimTruth on iceoryx2, as `husky plant-sim` publishes it; JointState and
//!   BodyState are not published (the CAN driver and the MAVLink bridge do that, source
//!   Hardware). Another plant's SimTruth publisher refuses the start, as two plants are refused.
//!
//! Each tick, in order: every frame waiting on every bus goes to its drives (before the drives'
//! timers, so a stalled simulation does not take its own stall for a silent master), the
//! drives are polled (heartbeats, boot, faults) and their answers sent (on udp_multicast one
//! `recvmmsg` and one `sendmmsg` per bus and tick, not a system call per frame: they were most
//! of the tick); the plant steps with
//! the drives' references and the autopilot's thrust; the new joint state goes back into the
//! drives, the new body state into the autopilot, and SimTruth out. Nothing allocates; sockets
//! are non-blocking. The physics keeps the wall clock, as the robot's world does: a wake after
//! missed deadlines steps every tick it owes (up to 8, 4 ms at 2 kHz; `ticks_caught_up`), and
//! only a longer stall lets simulated time slip (`ticks_slipped`). Without it a loop that
//! overruns runs the world in slow motion under a controller and drives that keep real time.
//! The world's clock is the tick's deadline, not the wake-up: the frames are seen, the drives
//! polled and their references taken at it (each caught-up tick at its own deadline), so a
//! late wake does not sample the drives' trajectories off their instants (`physics_ticks`).
//!
//! Way out (SIGTERM, SIGINT, an error): every drive disables (Switch On Disabled, holding where
//! it is), the autopilot disarms and its fans stop, and one last tick runs with the joints held
//! and no thrust, so the last SimTruth shows the robot at rest. SIGUSR1 injects a drive fault
//! (EMCY 0x2310, over-current; a fault reset clears it) into the drive of joint `--fault-joint`:
//! the test of the controller's Hold on a faulted drive. SIGUSR2 silences the simulated Pixhawk
//! (nothing sent; the next SIGUSR2 ends it): the test of the Hold on a Pixhawk that stops talking.

use std::sync::atomic::{AtomicBool, Ordering};

use crate::node::plant_sim::{FrontEnd, Options, ProcessError, plant_publisher, run_front_end};
use husky_can_driver::sim::{Motion, SimDrive};
use husky_can_driver::transport::CanTransport;
use husky_can_driver::units::JointScaling;
use husky_can_driver::{Outbox, bus_configs, runner};
use husky_config::Config;
use husky_mavlink_bridge::sim_pixhawk::{PlantImu, SimPixhawkLink};
use husky_plant_sim::{CspTargets, Plant};
use husky_runtime::{StatusUpdate, Tick, monotonic_ns};
use ipc_types::{
    BodyState, ControllerTelemetry, Counter, Health, JOINTS, JointCommand, JointState, Message,
    Pub, SUBSCRIBER_MAX_BUFFER, SimTruth, Source, Sub, THRUSTERS, ThrustCommand,
};

use crate::latency::Probe;

/// The node name (and `husky/status/robot-sim`).
pub const NODE_NAME: &str = "robot-sim";
/// Room kept in the outbox for one frame's answers (a SYNC: two TPDOs from each of the bus's
/// drives); fuller, it is sent before the next frame is handled.
const ANSWER_ROOM: usize = 8;
/// Physics ticks one wake may step to catch up with the wall clock after the loop was late
/// (4 ms at 2 kHz). A longer stall is not made up: simulated time slips by the rest, counted.
const MAX_CATCH_UP_TICKS: u64 = 8;
/// The EMCY code of the fault SIGUSR1 injects (CiA 301 Table 21: continuous over-current).
pub const INJECTED_FAULT_EMCY: u16 = 0x2310;

/// The simulated drives' sync phase ([`husky_can_driver::sim::SimDriveParams::sync_phase_ns`]):
/// two physics ticks (1 ms at 2 kHz). A drive locks its cycle to each SYNC's arrival (robot-sim
/// hands it the kernel's receive stamp) and takes the set-points that came with it this long
/// after, but robot-sim sees a frame only at its next wake-up: up to a tick after the frame
/// arrived, plus that wake-up's lateness. Two ticks cover both; one tick did not, and a SYNC
/// that came just after a wake-up then started its segment before the drive knew the new
/// target (the reference's rate over that tick was the old segment's end, its position a step
/// later: 4.9-7.9 % cone against 1.05 % in lockstep with `--robot-race`; docs/hil.md, "The race
/// with the simulated robot"). The lockstep hardware path (`husky sim --hil`) uses the same
/// drives.
pub fn drive_sync_phase_ns(config: &Config) -> u64 {
    (2e9 / config.sim.rate_hz).round() as u64
}

/// The simulated autopilot as the robot sees it: the one place the Pixhawk side plugs in.
pub trait Autopilot {
    /// At `now_ns`, after the plant's tick: `body` is what its IMU and attitude estimate
    /// measure (the plant's BodyState). Returns the four fan thrusts for the next tick, N.
    fn poll(&mut self, now_ns: u64, body: &BodyState) -> [f64; THRUSTERS];
    /// The way out: disarmed, fans off.
    fn stop(&mut self, now_ns: u64);
    /// Datagrams received and send errors so far (NodeStatus).
    fn counters(&self) -> (u64, u64);
    /// For the latency probe ([`crate::latency`]): (ATTITUDE_QUATERNIONs sent, thrust messages
    /// decoded) so far and the thrust commanded now (before the fan lag), N. `None`: not known.
    fn probe_counters(&self) -> Option<(u64, u64, [f64; THRUSTERS])> {
        None
    }
}

/// The simulated Pixhawk on the counterpart of `mavlink.url`
/// ([`husky_mavlink_bridge::sim_pixhawk`], docs/sim-pixhawk.md): the plant's BodyState goes out as
/// ATTITUDE_QUATERNION and HIGHRES_IMU, the bridge's actuator commands come back as fan thrust.
pub struct SimPixhawkAutopilot(SimPixhawkLink);

impl std::fmt::Debug for SimPixhawkAutopilot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

impl SimPixhawkAutopilot {
    /// Opens the simulated Pixhawk of `config` (its `mavlink` section and `sim.fan_lag_ms`).
    pub fn open(config: &Config, now_ns: u64) -> Result<Self, String> {
        SimPixhawkLink::open(config, now_ns)
            .map(Self)
            .map_err(|e| format!("simulated Pixhawk: {e}"))
    }

    /// The boxed [`Autopilot`] for [`run`].
    pub fn make(
        config: &Config,
        _plant: &Plant,
        now_ns: u64,
    ) -> Result<Box<dyn Autopilot>, String> {
        Ok(Box::new(Self::open(config, now_ns)?))
    }
}

impl Autopilot for SimPixhawkAutopilot {
    fn poll(&mut self, now_ns: u64, body: &BodyState) -> [f64; THRUSTERS] {
        self.0.set_silent(AUTOPILOT_SILENT.load(Ordering::Acquire));
        self.0.poll(now_ns, &PlantImu::from_body_state(body))
    }

    fn stop(&mut self, now_ns: u64) {
        self.0.sim_mut().power_off(now_ns);
    }

    fn counters(&self) -> (u64, u64) {
        // Frames queued before the bridge first spoke are not errors (nobody to send them to).
        (self.0.rx_datagrams(), self.0.tx_socket_errors())
    }

    fn probe_counters(&self) -> Option<(u64, u64, [f64; THRUSTERS])> {
        let sim = self.0.sim();
        let c = sim.counters();
        Some((
            c.attitude_messages,
            c.thrust_messages,
            sim.commanded_thrust(),
        ))
    }
}

/// One bus of simulated drives.
struct SimBus {
    transport: Box<dyn CanTransport>,
    drives: Vec<SimDrive>,
    /// Per drive: its joint and scaling.
    joints: Vec<(usize, JointScaling)>,
    errors: u64,
    frames_rx: u64,
    /// The arrival instant of each frame of the tick's inbox, ns.
    arrivals: [u64; husky_can_driver::frame::OUTBOX_CAPACITY],
}

impl SimBus {
    /// Every frame waiting on the bus (one batch of system calls), to every drive at the
    /// instant it arrived (the kernel's receive stamp: a drive sees its SYNC on the wire, not at
    /// this loop's tick); the drives' answers and polls out in one batch, the polls at `now_ns`
    /// (the tick's deadline). `probe`: the latency probe and this bus's index in it.
    fn pump(
        &mut self,
        now_ns: u64,
        inbox: &mut Outbox,
        out: &mut Outbox,
        probe: Option<(&mut Probe, usize)>,
    ) {
        let mut probe = probe;
        inbox.clear();
        if self
            .transport
            .recv_waiting_stamped(inbox, &mut self.arrivals, monotonic_ns())
            .is_err()
        {
            self.errors += 1;
        }
        for (i, f) in inbox.frames().iter().enumerate() {
            let at = self.arrivals[i];
            self.frames_rx += 1;
            let before: u64 = self.drives.iter().map(SimDrive::rpdos_applied).sum();
            for d in &mut self.drives {
                d.handle_frame(f, at, out);
            }
            if out.frames().len() + ANSWER_ROOM > husky_can_driver::frame::OUTBOX_CAPACITY {
                self.send(out);
            }
            if let Some((p, bus)) = probe.as_mut() {
                let after: u64 = self.drives.iter().map(SimDrive::rpdos_applied).sum();
                if after > before {
                    // A SYNC actuated this bus's RPDOs: the drives follow these targets.
                    let targets = self
                        .drives
                        .iter()
                        .zip(&self.joints)
                        .map(|(d, (j, _))| (*j, d.target_counts()));
                    p.drive_targets(*bus, targets, monotonic_ns());
                }
            }
        }
        for d in &mut self.drives {
            d.poll(now_ns, out);
        }
        self.send(out);
    }

    fn send(&mut self, out: &mut Outbox) {
        // A lost frame is what a real bus does under errors; the master's timeouts cope.
        if self.transport.send_all(out.frames()).is_err() {
            self.errors += 1;
        }
        out.clear();
    }
}

/// Options of `husky robot-sim`.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RobotOptions {
    /// The joint whose drive faults on SIGUSR1.
    pub fault_joint: usize,
    /// Measure the latency of the command and attitude paths ([`crate::latency`]) and write
    /// the report here (JSON) at exit.
    pub latency_out: Option<std::path::PathBuf>,
}

static FAULT_REQUEST: AtomicBool = AtomicBool::new(false);
/// SIGUSR2: the simulated Pixhawk stops talking (and starts again on the next SIGUSR2).
static AUTOPILOT_SILENT: AtomicBool = AtomicBool::new(false);

extern "C" fn on_sigusr1(_: i32) {
    FAULT_REQUEST.store(true, Ordering::Release);
}

extern "C" fn on_sigusr2(_: i32) {
    AUTOPILOT_SILENT.fetch_xor(true, Ordering::AcqRel);
}

fn install_fault_signal() -> Result<(), ProcessError> {
    use husky_os::proc::{Signal, on_signal};
    // Both handlers only store to an atomic (async-signal-safe).
    on_signal(Signal::Usr1, on_sigusr1)
        .and_then(|()| on_signal(Signal::Usr2, on_sigusr2))
        .map_err(|e| {
            ProcessError::FrontEnd(format!("cannot install the SIGUSR1/SIGUSR2 handlers: {e}"))
        })
}

/// The passive subscribers and the bookkeeping of the latency probe.
struct Latency {
    probe: Probe,
    jc: Sub<JointCommand>,
    tc: Sub<ThrustCommand>,
    bs: Sub<BodyState>,
    tel: Sub<ControllerTelemetry>,
    out: std::path::PathBuf,
    /// The autopilot's (attitudes sent, thrust messages) at the last look.
    seen: (u64, u64),
}

impl Latency {
    /// The commands published since the last tick (before the buses' frames are taken).
    fn commands(&mut self) {
        while let Ok(Some(s)) = self.jc.receive() {
            self.probe.joint_command(s.payload());
        }
        while let Ok(Some(s)) = self.tc.receive() {
            self.probe.thrust_command(s.payload());
        }
    }

    /// After the autopilot's poll with the plant's `body`: what it sent and decoded; then the
    /// BodyStates the bridge published and the controller's ticks on them.
    fn autopilot(&mut self, a: Option<&dyn Autopilot>, body: &BodyState) {
        if let Some((att, thr, commanded)) = a.and_then(|a| a.probe_counters()) {
            let now = monotonic_ns();
            if att > self.seen.0 {
                self.probe.attitude_sent(body.orientation, now);
            }
            if thr > self.seen.1 {
                self.probe.thrust_decoded(commanded, now);
            }
            self.seen = (att, thr);
        }
        while let Ok(Some(s)) = self.bs.receive() {
            self.probe.body_state(s.payload());
        }
        while let Ok(Some(s)) = self.tel.receive() {
            self.probe.telemetry(s.payload());
        }
    }

    /// At exit: the report into its file.
    fn write(&self) {
        let r = self.probe.report();
        let text = serde_json::to_string_pretty(&r).unwrap_or_default() + "\n";
        if let Err(e) = std::fs::write(&self.out, text) {
            tracing::warn!("robot-sim: cannot write {}: {e}", self.out.display());
        }
    }
}

/// The plant's joint references for the step from `now_ns` (`step_ns` long) from the simulated
/// drives, each with its joint and scaling: the drive's interpolated CSP target, its rate over
/// the step and its velocity offset 0x60B1 (`husky_can_driver::sim::SimDrive::csp_reference`).
/// A joint without a drive holds where it is (`q`). Shared by `husky robot-sim` and the
/// lockstep hardware path ([`crate::hil_sim`]).
pub(crate) fn drive_references<'a>(
    drives: impl Iterator<Item = (&'a SimDrive, &'a (usize, JointScaling))>,
    q: &[f64; JOINTS],
    now_ns: u64,
    step_ns: u64,
    targets: &mut CspTargets,
) {
    targets.position = *q;
    targets.rate = [0.0; JOINTS];
    targets.feed_forward = [0.0; JOINTS];
    for (d, (j, s)) in drives {
        let r = d.csp_reference(now_ns, step_ns);
        targets.position[*j] = s.counts_f64_to_rad(r.position_counts);
        targets.rate[*j] = s.counts_per_s_to_rad_per_s(r.rate_counts_s);
        targets.feed_forward[*j] = s.counts_per_s_to_rad_per_s(r.velocity_offset_counts_s);
    }
}

/// The plant's joint angle, rate and torque of `js` as each simulated drive's actual position,
/// velocity and torque (what its TPDOs report).
pub(crate) fn feed_back_drives<'a>(
    drives: impl Iterator<Item = (&'a mut SimDrive, &'a (usize, JointScaling))>,
    js: &JointState,
) {
    for (d, (j, s)) in drives {
        d.set_actual(
            s.rad_to_counts_f64(js.position[*j]),
            s.rad_per_s_to_counts_per_s(js.velocity[*j]),
            s.nm_to_permille(js.torque[*j]),
        );
    }
}

/// The physics ticks a wake steps, and the ticks of wall time it gives up, from the previous
/// tick's deadline and this one's (`period_ns` apart when on time; the cycle skips the
/// deadlines a late wake has passed). The ticks stand for the deadlines, not the wake-up: the
/// drives' CSP references are taken at them (`t = deadline - k period`, k from `steps - 1`
/// down to 0), since a tick's physics step covers one period of the grid whatever its
/// wake-up's latency. A reference taken at the wake-up is the drive's trajectory sampled tens
/// of microseconds off its instant, differently each tick: at 100 us of mean wake-up latency
/// that took the hardware path's cone from 1.05 to 5.35 % in lockstep (docs/hil.md,
/// "Wake-up jitter"). The drives poll at the deadline too; they see each frame at its arrival
/// (`SimBus::pump`).
fn physics_ticks(last_deadline_ns: Option<u64>, deadline_ns: u64, period_ns: u64) -> (u64, u64) {
    let due = last_deadline_ns.map_or(1, |last| {
        (deadline_ns.saturating_sub(last) + period_ns / 2) / period_ns.max(1)
    });
    let steps = due.clamp(1, MAX_CATCH_UP_TICKS);
    (steps, due.saturating_sub(steps))
}

/// The simulated robot's front end (module docs).
struct Robot {
    latency: Option<Latency>,
    buses: Vec<SimBus>,
    autopilot: Option<Box<dyn Autopilot>>,
    truth: Pub<SimTruth>,
    /// The frames taken from one bus this tick: at most its capacity (64; a bus cycle is SYNC +
    /// 3 x 2 RPDOs, plus SDO and NMT during boot), so a flood cannot stall the physics.
    inbox: Outbox,
    out: Outbox,
    thrust: ThrustCommand,
    targets: CspTargets,
    period_ns: u64,
    fault_joint: usize,
    faults_injected: u64,
    send_failures: u64,
    /// The previous tick's deadline, ns (None before the first tick).
    last_deadline_ns: Option<u64>,
    /// Physics ticks stepped beyond one per wake, to keep up with the wall clock.
    ticks_caught_up: u64,
    /// Physics ticks of wall time never stepped (stalls longer than [`MAX_CATCH_UP_TICKS`]).
    ticks_slipped: u64,
    counters: [Counter; 12],
}

impl Robot {
    /// The drives' references for the tick from `now_ns`.
    fn references(&mut self, now_ns: u64, plant: &Plant) {
        drive_references(
            self.buses
                .iter()
                .flat_map(|b| b.drives.iter().zip(b.joints.iter())),
            plant.joint_positions(),
            now_ns,
            self.period_ns,
            &mut self.targets,
        );
    }

    fn feed_back(&mut self, js: &JointState) {
        feed_back_drives(
            self.buses
                .iter_mut()
                .flat_map(|b| b.drives.iter_mut().zip(b.joints.iter())),
            js,
        );
    }

    fn drives(&self) -> impl Iterator<Item = &SimDrive> {
        self.buses.iter().flat_map(|b| b.drives.iter())
    }
}

impl FrontEnd for Robot {
    fn start(&mut self, plant: &Plant, _now_ns: u64) {
        let (js, _, _) = plant.sample();
        self.feed_back(&js);
    }

    fn tick(&mut self, plant: &mut Plant, tick: &Tick) {
        // The simulated robot lives on its tick's grid, not on the host's wake-ups: the drives
        // poll, and the physics steps, at the deadline (`physics_ticks`); the frames that came
        // since the last tick reach the drives at their arrival (`SimBus::pump`).
        let now_ns = tick.deadline_ns;
        if FAULT_REQUEST.swap(false, Ordering::AcqRel) {
            let fj = self.fault_joint;
            for b in &mut self.buses {
                for (d, (j, _)) in b.drives.iter_mut().zip(&b.joints) {
                    if *j == fj {
                        d.inject_fault(INJECTED_FAULT_EMCY);
                        self.faults_injected += 1;
                    }
                }
            }
        }
        if let Some(l) = self.latency.as_mut() {
            l.commands();
        }
        for (i, b) in self.buses.iter_mut().enumerate() {
            let probe = self.latency.as_mut().map(|l| (&mut l.probe, i));
            b.pump(now_ns, &mut self.inbox, &mut self.out, probe);
        }
        // The physics keeps the wall clock: the robot's world does not pause when this loop is
        // late. A wake after missed deadlines steps every tick it owes (at most
        // MAX_CATCH_UP_TICKS), each at the deadline it stands for; the drives' interpolation
        // and the controller's gait run on the same clock.
        let (steps, slipped) = physics_ticks(self.last_deadline_ns, now_ns, self.period_ns);
        self.last_deadline_ns = Some(now_ns);
        self.ticks_caught_up += steps - 1;
        self.ticks_slipped += slipped;
        let mut body = None;
        for k in (0..steps).rev() {
            let t = now_ns.saturating_sub(k * self.period_ns);
            self.references(t, plant);
            let (js, bs, mut truth) = plant.step_csp(&self.targets, &self.thrust);
            self.feed_back(&js);
            truth.header.stamp_ns = if k == 0 { monotonic_ns() } else { t };
            if ipc_types::send(&self.truth, &truth).is_err() {
                self.send_failures += 1;
            }
            body = Some(bs);
        }
        if let (Some(a), Some(bs)) = (self.autopilot.as_mut(), body.as_ref()) {
            let t = a.poll(now_ns, bs);
            self.thrust.thrust_n = t;
            self.thrust.armed = 1;
        }
        if let (Some(l), Some(bs)) = (self.latency.as_mut(), body.as_ref()) {
            l.autopilot(self.autopilot.as_deref(), bs);
        }
    }

    fn status(&mut self, ticks: u64, epoch: u64) -> StatusUpdate<'_> {
        let total = self.drives().count() as u64;
        let enabled = self
            .drives()
            .filter(|d| d.state() == husky_can_driver::cia402::DriveState::OperationEnabled)
            .count() as u64;
        let faulted = self.drives().filter(|d| d.state().is_fault()).count() as u64;
        let rpdos: u64 = self.drives().map(SimDrive::rpdos_applied).sum();
        let frames: u64 = self.buses.iter().map(|b| b.frames_rx).sum();
        let errors: u64 = self.buses.iter().map(|b| b.errors).sum();
        let (mav_rx, mav_err) = self.autopilot.as_ref().map_or((0, 0), |a| a.counters());
        self.counters = [
            Counter::new("drives_enabled", enabled),
            Counter::new("drives_faulted", faulted),
            Counter::new("rpdos_applied", rpdos),
            Counter::new("can_frames_rx", frames),
            Counter::new("can_errors", errors),
            Counter::new("mavlink_rx", mav_rx),
            Counter::new("mavlink_errors", mav_err),
            Counter::new("faults_injected", self.faults_injected),
            Counter::new("sim_ticks", ticks),
            Counter::new("ticks_caught_up", self.ticks_caught_up),
            Counter::new("ticks_slipped", self.ticks_slipped),
            Counter::new("epoch", epoch),
        ];
        let (health, detail) = if faulted > 0 {
            (Health::Fault, "a simulated drive is in CiA 402 Fault")
        } else if errors > 0 || mav_err > 0 || self.send_failures > 0 {
            (Health::Warning, "transport errors (see the counters)")
        } else if enabled == total {
            (Health::Ok, "")
        } else {
            (
                Health::Starting,
                "waiting for a CAN master to enable the drives",
            )
        };
        StatusUpdate {
            health,
            mode: 0,
            detail,
            counters: &self.counters,
        }
    }

    fn stop(&mut self, plant: &mut Plant, now_ns: u64) {
        for b in &mut self.buses {
            for d in &mut b.drives {
                d.disable();
            }
        }
        if let Some(a) = self.autopilot.as_mut() {
            a.stop(now_ns);
        }
        self.thrust = ThrustCommand::zeroed();
        self.references(now_ns, plant);
        let (_, _, mut truth) = plant.step_csp(&self.targets, &self.thrust);
        truth.header.stamp_ns = monotonic_ns();
        let _ = ipc_types::send(&self.truth, &truth);
        if let Some(l) = &self.latency {
            l.write();
        }
        tracing::info!(
            ticks = plant.tick(),
            faults_injected = self.faults_injected,
            send_failures = self.send_failures,
            "robot-sim stopped: drives disabled, fans off"
        );
    }
}

/// The simulated robot's transports: every CAN bus on udp_multicast and the MAVLink URL on UDP,
/// or an error for `what` (`--hil`, `--to robot`) that says so. A simulated robot on the robot's
/// own buses (SocketCAN, the Pixhawk's serial port) would drive the real drives.
pub fn require_simulated_transports(
    config: &husky_config::Config,
    what: &str,
) -> Result<(), String> {
    let sim_buses = config
        .can
        .bus
        .iter()
        .all(|b| b.transport == husky_config::CanTransportKind::UdpMulticast);
    if !sim_buses || !config.mavlink.url.starts_with("udp") {
        return Err(format!(
            "{what} needs the CAN buses on udp_multicast and mavlink.url on UDP (this config: \
             {}, url {}); try --config config/hil.toml (docs/hil.md)",
            if sim_buses {
                "udp_multicast"
            } else {
                "not all udp_multicast"
            },
            config.mavlink.url
        ));
    }
    Ok(())
}

/// Builds the simulated autopilot once the plant exists (given the config, the plant and now).
pub type MakeAutopilot = dyn Fn(&Config, &Plant, u64) -> Result<Box<dyn Autopilot>, String>;

/// `husky robot-sim` until SIGINT/SIGTERM; `autopilot` makes the simulated autopilot once the
/// plant exists (given the config, the plant and now), `None`: no fans.
pub fn run(
    config: &Config,
    opts: RobotOptions,
    autopilot: Option<&MakeAutopilot>,
    on_ready: impl FnOnce(),
) -> Result<(), ProcessError> {
    if opts.fault_joint >= JOINTS {
        return Err(ProcessError::FrontEnd(format!(
            "--fault-joint {}: the joint must be 0..{}",
            opts.fault_joint,
            JOINTS - 1
        )));
    }
    install_fault_signal()?;
    let period_ns = (1e9 / config.sim.rate_hz).round() as u64;
    run_front_end(
        config,
        Options::default(),
        NODE_NAME,
        Source::Sim,
        |node, plant, _epoch| {
            let truth = plant_publisher(&ipc_types::sim_truth(node)?)?;
            let cfgs = bus_configs(config).map_err(|e| ProcessError::FrontEnd(e.to_string()))?;
            let q0 = *plant.joint_positions();
            let mut buses = Vec::with_capacity(cfgs.len());
            for cfg in &cfgs {
                let transport = runner::open_transport(cfg)
                    .map_err(|e| ProcessError::FrontEnd(e.to_string()))?;
                buses.push(SimBus {
                    transport,
                    drives: runner::sim_drives_with(
                        cfg,
                        &q0,
                        Motion::External,
                        drive_sync_phase_ns(config),
                    ),
                    joints: cfg
                        .drives
                        .iter()
                        .map(|d| (d.joint.get(), d.scaling))
                        .collect(),
                    errors: 0,
                    frames_rx: 0,
                    arrivals: [0; husky_can_driver::frame::OUTBOX_CAPACITY],
                });
            }
            let latency = match &opts.latency_out {
                Some(out) => {
                    let mut scaling = [None; JOINTS];
                    for b in &buses {
                        for (j, s) in &b.joints {
                            scaling[*j] = Some(*s);
                        }
                    }
                    let big = SUBSCRIBER_MAX_BUFFER;
                    Some(Latency {
                        probe: Probe::new(scaling, buses.len()),
                        jc: ipc_types::subscriber(&ipc_types::joint_command(node)?, big)?,
                        tc: ipc_types::subscriber(&ipc_types::thrust_command(node)?, big)?,
                        bs: ipc_types::subscriber(&ipc_types::body_state(node)?, big)?,
                        tel: ipc_types::subscriber(&ipc_types::controller_telemetry(node)?, big)?,
                        out: out.clone(),
                        seen: (0, 0),
                    })
                }
                None => None,
            };
            let autopilot = match autopilot {
                Some(make) => {
                    Some(make(config, plant, monotonic_ns()).map_err(ProcessError::FrontEnd)?)
                }
                None => None,
            };
            let drives: usize = buses.iter().map(|b| b.drives.len()).sum();
            tracing::info!(
                "robot-sim: {drives} simulated drives on {} buses at the plant's joint angles, {}",
                buses.len(),
                if autopilot.is_some() {
                    "simulated autopilot on MAVLink"
                } else {
                    "no autopilot (fans off)"
                }
            );
            Ok(Robot {
                latency,
                buses,
                autopilot,
                truth,
                inbox: Outbox::new(),
                out: Outbox::new(),
                thrust: ThrustCommand::zeroed(),
                targets: CspTargets {
                    position: q0,
                    rate: [0.0; JOINTS],
                    feed_forward: [0.0; JOINTS],
                },
                period_ns,
                fault_joint: opts.fault_joint,
                faults_injected: 0,
                send_failures: 0,
                last_deadline_ns: None,
                ticks_caught_up: 0,
                ticks_slipped: 0,
                counters: [Counter::new("epoch", 0); 12],
            })
        },
        on_ready,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: u64 = 500_000;

    #[test]
    fn the_physics_steps_the_deadlines_a_wake_owes_and_gives_up_the_rest() {
        // The first tick, and a tick on time: one step.
        assert_eq!(physics_ticks(None, 7 * P, P), (1, 0));
        assert_eq!(physics_ticks(Some(7 * P), 8 * P, P), (1, 0));
        // A wake after the cycle skipped two deadlines steps all three.
        assert_eq!(physics_ticks(Some(7 * P), 10 * P, P), (3, 0));
        // A stall of 20 ticks: MAX_CATCH_UP_TICKS stepped, the rest slipped.
        assert_eq!(
            physics_ticks(Some(7 * P), 27 * P, P),
            (MAX_CATCH_UP_TICKS, 20 - MAX_CATCH_UP_TICKS)
        );
        // A deadline that did not move (never from the cycle; kept safe): one step.
        assert_eq!(physics_ticks(Some(7 * P), 7 * P, P), (1, 0));
    }
}
