//! A simulated ELMO joint drive: a CANopen slave (CiA 301) with the CiA 402 power state machine,
//! sans-I/O like the master (frames and time in, frames out).
//!
//! What it models, and from where:
//! - NMT slave (CiA 301 section 7.3.2.2, Figure 48): Initialisation -> boot-up message ->
//!   Pre-operational; Start/Stop/Pre-operational/Reset node/Reset communication. SDO in
//!   Pre-operational and Operational, PDO in Operational only; Stopped answers NMT only.
//! - Heartbeat producer at 0x1017 ms (section 7.2.8.3.2).
//! - Heartbeat consumer 0x1016:01 (section 7.2.8.3.2 and 7.4.8.10): it guards the producer
//!   named there from its first heartbeat after the entry was written, in every NMT state but
//!   Initialisation; silent for longer than the consumer time, it is a heartbeat event: EMCY
//!   0x8130 ("life guard or heartbeat error", Table 21) with error register bit 4
//!   (communication), the communication error behaviour 0x1029:01 (0, the default: Operational
//!   -> Pre-operational; 1 no change; 2 Stopped), and the CiA 402 abort connection option 0x6007
//!   (section 6.3: 1 fault signal -> Fault Reaction Active -> Fault; 2 disable voltage;
//!   3 quick stop; 0 nothing). The fault's cause is gone once the producer's heartbeat is heard
//!   again (or the consumer is reset with the communication objects); until then a fault reset
//!   leaves the drive in Fault, as an ELMO does with an active fault.
//! - An object dictionary with the CiA 301 communication objects and the CiA 402 objects the
//!   master uses; an expedited SDO server (section 7.2.4.3) with the abort codes of Table 22 for
//!   missing objects and sub-indices, access and length errors, and PDO changes out of the
//!   bit-31 sequence of section 7.4.8 (a valid PDO's mapping, or a mapping entry while sub-index 0
//!   is not 0, is refused with 0x06040043; a valid PDO's COB-ID cannot change: 0x06090030).
//! - PDOs per mapping: synchronous RPDOs are actuated at the next SYNC, synchronous TPDOs are
//!   sampled and sent at every n-th SYNC (section 7.2.2.2). Event-driven TPDO types (254, 255)
//!   are not produced by the simulation. An RPDO shorter than its mapping is ignored and answered
//!   with EMCY 0x8210 (Table 21).
//! - The CiA 402 state machine (Figure 13, Table 28 commands, Table 30 statusword), quick-stop
//!   option code 6 (stay in Quick Stop Active, transition 16 allowed), fault reset on the rising
//!   edge of controlword bit 7.
//! - SYNC: the drive's cycle is locked to the SYNC as a servo drive's PLL locks it
//!   (`sim/sync.rs`: 1/16 of each arrival's error, at most 2 us a cycle), and the set-points
//!   that a SYNC actuates take effect `SimDriveParams::sync_phase_ns` after the locked instant,
//!   not at the instant the frame happened to be seen: a SYNC seen late or early by the host's
//!   jitter, or by the simulated robot's tick, starts its segment on the drive's own cycle.
//! - Motion: in CSP the drive interpolates linearly from the previous target to the new one over
//!   the interpolation period 0x60C2 (CiA 402 section 9.3.2, linear interpolation), each segment
//!   from the drive's cycle (above; a target written by SDO or an asynchronous RPDO at once).
//!   Two models of what follows that target ([`Motion`]):
//!   - [`Motion::Lag`] (the default, for the protocol tests): in Operation Enabled the position
//!     follows the interpolated target with a first-order lag of time constant `lag_s` (exact
//!     discretisation `1 - exp(-dt / lag)`); torque is proportional to the following error.
//!   - [`Motion::External`] (the simulated robot, `husky robot-sim`): the drive moves nothing
//!     itself. [`SimDrive::csp_reference`] hands the interpolated target, its rate over the
//!     caller's step and the velocity offset 0x60B1 (the CSP velocity feed-forward, CiA 402
//!     section 9.3) to a physics model of the joint, which runs the drive's position loop on them
//!     and gives the actual position, velocity and torque back with [`SimDrive::set_actual`].
//!     Outside Operation Enabled the reference is the position the drive stopped at, with no
//!     rate and no feed-forward (a disabled or quick-stopped joint is held where it is).
//! - ELMO specifics: vendor id 0x9A, ELMO's default RPDO2/TPDO2 mapping of the binary
//!   interpreter (0x2012/0x2013, docs/drivers.md).
//! - Injection for tests: an EMCY, a fault (Fault Reaction Active -> Fault, with its EMCY) whose
//!   cause is gone at once or persists until cleared, a warning, silence of the heartbeat, or
//!   silence of everything.

use crate::cia301::{
    EMCY_FUNCTION, Emcy, HEARTBEAT_FUNCTION, NMT_COB, NmtCommand, NmtState, PDO_COB_INVALID,
    RPDO_COMM_BASE, RPDO_MAP_BASE, SDO_RX_FUNCTION, SYNC_COB, TPDO_COMM_BASE, TPDO_MAP_BASE,
    heartbeat_frame,
};
use crate::cia402::{DriveState, STATUS_WARNING, controlword};
use crate::frame::{CanFrame, CobId, NodeId, ObjectIndex, Outbox};

mod od;
mod sync;

use od::{Entry, default_od};
use sync::SyncLock;

/// ELMO Motion Control's CANopen vendor id (0x1018:01).
pub const ELMO_VENDOR_ID: u32 = 0x0000_009A;
/// Device type 0x1000 of a CiA 402 servo drive: profile 402 (0x0192), additional info 0x0002.
pub const DEVICE_TYPE_SERVO: u32 = 0x0002_0192;
/// Statusword bit 9: remote (the drive is controlled over the network).
const STATUS_REMOTE: u16 = 1 << 9;
/// Statusword bit 12 in CSP: the drive follows the target.
const STATUS_CSP_FOLLOWING: u16 = 1 << 12;
/// Statusword bit 10: target reached.
const STATUS_TARGET_REACHED: u16 = 1 << 10;

/// What moves a simulated drive's position (module docs, "Motion").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Motion {
    /// A first-order lag behind the interpolated target, computed by the drive itself.
    #[default]
    Lag,
    /// A physics model outside: [`SimDrive::csp_reference`] out, [`SimDrive::set_actual`] in.
    External,
}

/// What a drive in CSP asks of its joint over the next step ([`SimDrive::csp_reference`]),
/// counts and counts/s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CspReference {
    /// The drive is in Operation Enabled (its position loop acts on the target).
    pub enabled: bool,
    /// The interpolated target position now (the hold position when not enabled).
    pub position_counts: f64,
    /// The interpolated target's rate over the step (its chord: exact at both ends), counts/s.
    pub rate_counts_s: f64,
    /// The velocity offset 0x60B1 in force (0 when not enabled), counts/s.
    pub velocity_offset_counts_s: f64,
}

/// Parameters of a simulated drive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimDriveParams {
    /// Position at power-on, counts (the encoder is absolute).
    pub initial_position_counts: i32,
    /// Time constant of the position lag, s.
    pub lag_s: f64,
    /// From power-on or reset to the boot-up message, ns.
    pub boot_delay_ns: u64,
    /// Torque per count of following error, per mille.
    pub torque_permille_per_count: f64,
    /// Rated torque 0x6076, mN m.
    pub rated_torque_mnm: u32,
    /// What moves the position.
    pub motion: Motion,
    /// The sync phase: how long after its locked SYNC instant the drive takes the set-points
    /// that came with the SYNC, ns (module docs, "SYNC"). The simulated robot sets it to its
    /// tick, which rounds every frame's arrival up to a tick; 0 takes them at the instant.
    pub sync_phase_ns: u64,
}

impl Default for SimDriveParams {
    fn default() -> Self {
        Self {
            initial_position_counts: 0,
            lag_s: 0.005,
            boot_delay_ns: 2_000_000,
            torque_permille_per_count: 0.05,
            rated_torque_mnm: 1000,
            motion: Motion::Lag,
            sync_phase_ns: 0,
        }
    }
}

/// One simulated drive.
#[derive(Debug, Clone)]
pub struct SimDrive {
    node: NodeId,
    params: SimDriveParams,
    od: Vec<Entry>,
    /// `None` while initialising.
    nmt: Option<NmtState>,
    boot_at_ns: Option<u64>,
    powered: bool,
    state: DriveState,
    controlword: u16,
    position: f64,
    velocity: f64,
    torque: i16,
    target: i32,
    /// Interpolation: from this target, starting at `interp_start_ns`, to `target`.
    interp_from: f64,
    interp_start_ns: u64,
    /// The segment before it: (from, to, start). It still holds before `interp_start_ns`,
    /// which can lie ahead of now by the sync phase.
    interp_prev: (f64, f64, u64),
    /// The drive's cycle locked to the SYNC.
    sync_lock: SyncLock,
    /// While a SYNC actuates its RPDOs: the instant their set-points take effect.
    actuate_at_ns: Option<u64>,
    last_ns: Option<u64>,
    next_heartbeat_ns: u64,
    heartbeat_on: bool,
    silent: bool,
    warning: bool,
    pending_rpdo: [Option<CanFrame>; 4],
    sync_count: u32,
    pending_emcy: Option<Emcy>,
    fault_at_ns: Option<u64>,
    rpdos_applied: u64,
    /// The consumed producer's last heartbeat; `None` while not guarding.
    consumer_last_ns: Option<u64>,
    /// Heartbeat events so far.
    consumer_events: u64,
    /// The fault's cause: the consumed heartbeat is missing.
    cause_heartbeat: bool,
    /// The fault's cause: injected, persists until [`SimDrive::clear_fault_cause`].
    cause_injected: bool,
}

impl SimDrive {
    /// A powered-off drive; it boots at its first [`SimDrive::poll`].
    pub fn new(node: NodeId, params: SimDriveParams) -> Self {
        Self {
            node,
            params,
            od: default_od(node, &params),
            nmt: None,
            boot_at_ns: None,
            powered: false,
            state: DriveState::NotReadyToSwitchOn,
            controlword: 0,
            position: f64::from(params.initial_position_counts),
            velocity: 0.0,
            torque: 0,
            target: params.initial_position_counts,
            interp_from: f64::from(params.initial_position_counts),
            interp_start_ns: 0,
            interp_prev: (
                f64::from(params.initial_position_counts),
                f64::from(params.initial_position_counts),
                0,
            ),
            sync_lock: SyncLock::default(),
            actuate_at_ns: None,
            last_ns: None,
            next_heartbeat_ns: 0,
            heartbeat_on: true,
            silent: false,
            warning: false,
            pending_rpdo: [None; 4],
            sync_count: 0,
            pending_emcy: None,
            fault_at_ns: None,
            rpdos_applied: 0,
            consumer_last_ns: None,
            consumer_events: 0,
            cause_heartbeat: false,
            cause_injected: false,
        }
    }

    /// The node id.
    pub fn node(&self) -> NodeId {
        self.node
    }
    /// NMT state (`None` while initialising).
    pub fn nmt(&self) -> Option<NmtState> {
        self.nmt
    }
    /// CiA 402 state.
    pub fn state(&self) -> DriveState {
        self.state
    }
    /// Actual position, counts.
    pub fn position_counts(&self) -> i32 {
        self.position.round() as i32
    }
    /// The target being followed, counts.
    pub fn target_counts(&self) -> i32 {
        self.target
    }
    /// The last controlword applied.
    pub fn controlword(&self) -> u16 {
        self.controlword
    }
    /// RPDOs actuated so far.
    pub fn rpdos_applied(&self) -> u64 {
        self.rpdos_applied
    }
    /// The velocity offset 0x60B1 last written, counts/s.
    pub fn velocity_offset_counts_s(&self) -> i32 {
        self.get(ObjectIndex::new(0x60B1, 0)) as i32
    }

    /// [`Motion::External`]: what the drive's position loop acts on from `now_ns` to
    /// `now_ns + step_ns` (module docs). In [`Motion::Lag`] the same, for inspection.
    pub fn csp_reference(&self, now_ns: u64, step_ns: u64) -> CspReference {
        if self.state != DriveState::OperationEnabled {
            return CspReference {
                enabled: false,
                position_counts: f64::from(self.target),
                rate_counts_s: 0.0,
                velocity_offset_counts_s: 0.0,
            };
        }
        let a = self.interpolated_target(now_ns);
        let b = self.interpolated_target(now_ns.saturating_add(step_ns));
        CspReference {
            enabled: true,
            position_counts: a,
            rate_counts_s: if step_ns == 0 {
                0.0
            } else {
                (b - a) * 1e9 / step_ns as f64
            },
            velocity_offset_counts_s: f64::from(self.velocity_offset_counts_s()),
        }
    }

    /// [`Motion::External`]: the joint's actual position (counts, not rounded: the encoder
    /// reports it rounded), velocity (counts/s) and torque (per mille of rated torque) now.
    /// Ignored in [`Motion::Lag`].
    pub fn set_actual(
        &mut self,
        position_counts: f64,
        velocity_counts_s: f64,
        torque_permille: i16,
    ) {
        if self.params.motion != Motion::External || !position_counts.is_finite() {
            return;
        }
        self.position = position_counts;
        self.velocity = if velocity_counts_s.is_finite() {
            velocity_counts_s
        } else {
            0.0
        };
        self.torque = torque_permille;
    }

    /// The motion model.
    pub fn motion(&self) -> Motion {
        self.params.motion
    }

    /// The drive's own disable (its enable input dropped, the power stage off): Switch On
    /// Disabled from any state but Fault, holding where it is. For the simulated robot's way out.
    pub fn disable(&mut self) {
        if !self.state.is_fault() {
            self.state = DriveState::SwitchOnDisabled;
        }
        self.hold_position();
    }
    /// A value of the object dictionary, as the SDO server would upload it.
    pub fn od_value(&self, obj: ObjectIndex) -> Option<u32> {
        let mut me = self.clone();
        me.refresh_od();
        me.find(obj).map(|i| me.od[i].value)
    }

    /// Sends an EMCY at the next poll.
    pub fn inject_emcy(&mut self, code: u16, register: u8, vendor: [u8; 5]) {
        self.pending_emcy = Some(Emcy {
            node: self.node,
            code,
            register,
            vendor,
        });
    }
    /// A drive fault: Fault Reaction Active, then Fault at the next poll; sends the EMCY `code`.
    pub fn inject_fault(&mut self, code: u16) {
        self.state = DriveState::FaultReactionActive;
        self.fault_at_ns = Some(0);
        self.set(ObjectIndex::new(0x1001, 0), 0x01);
        self.inject_emcy(code, 0x01, [0; 5]);
    }
    /// A fault whose cause persists: like [`SimDrive::inject_fault`], but a fault reset leaves
    /// the drive in Fault until [`SimDrive::clear_fault_cause`].
    pub fn inject_fault_persistent(&mut self, code: u16) {
        self.inject_fault(code);
        self.cause_injected = true;
    }
    /// The injected fault's cause is gone: a fault reset now succeeds.
    pub fn clear_fault_cause(&mut self) {
        self.cause_injected = false;
    }
    /// Heartbeat consumer events (timeouts) so far.
    pub fn heartbeat_events(&self) -> u64 {
        self.consumer_events
    }
    /// Removes an object-dictionary entry (a drive model without it): SDO access then aborts.
    pub fn remove_object(&mut self, obj: ObjectIndex) {
        if let Some(i) = self.find(obj) {
            self.od.remove(i);
        }
    }
    /// Sets or clears the statusword warning bit.
    pub fn set_warning(&mut self, on: bool) {
        self.warning = on;
    }
    /// Stops (or restarts) the heartbeat only; everything else goes on.
    pub fn set_heartbeat_enabled(&mut self, on: bool) {
        self.heartbeat_on = on;
    }
    /// Stops (or restarts) every transmission: a dead or unplugged drive.
    pub fn set_silent(&mut self, silent: bool) {
        self.silent = silent;
    }

    fn statusword(&self) -> u16 {
        let mut sw = self.state.statusword_bits() | STATUS_REMOTE;
        if self.state == DriveState::OperationEnabled {
            sw |= STATUS_CSP_FOLLOWING;
            if (self.position - f64::from(self.target)).abs() < 1.0 {
                sw |= STATUS_TARGET_REACHED;
            }
        }
        if self.warning {
            sw |= STATUS_WARNING;
        }
        sw
    }

    fn refresh_od(&mut self) {
        let sw = self.statusword();
        self.set(ObjectIndex::new(0x6041, 0), u32::from(sw));
        self.set(ObjectIndex::new(0x6064, 0), self.position_counts() as u32);
        self.set(
            ObjectIndex::new(0x606C, 0),
            (self.velocity.round() as i32) as u32,
        );
        self.set(ObjectIndex::new(0x6077, 0), self.torque as u16 as u32);
        self.set(ObjectIndex::new(0x6078, 0), self.torque as u16 as u32);
        let mode = self.get(ObjectIndex::new(0x6060, 0));
        self.set(ObjectIndex::new(0x6061, 0), mode);
    }

    fn reset_communication(&mut self, now: u64) {
        let fresh = default_od(self.node, &self.params);
        for e in &mut self.od {
            if (0x1000..0x2000).contains(&e.obj.index)
                && let Ok(i) = fresh.binary_search_by_key(&e.obj, |f| f.obj)
            {
                e.value = fresh[i].value;
            }
        }
        self.nmt = None;
        self.pending_rpdo = [None; 4];
        self.sync_count = 0;
        self.sync_lock.reset();
        self.boot_at_ns = Some(now + self.params.boot_delay_ns);
        // 0x1016 is back to its default (off): nothing is guarded, a lost heartbeat is no
        // longer a cause.
        self.consumer_last_ns = None;
        self.cause_heartbeat = false;
    }

    fn reset_node(&mut self, now: u64) {
        let pos = self.position;
        self.od = default_od(self.node, &self.params);
        self.position = pos;
        self.hold_position();
        self.state = DriveState::NotReadyToSwitchOn;
        self.controlword = 0;
        self.reset_communication(now);
    }

    fn integrate(&mut self, now: u64) {
        let Some(last) = self.last_ns else {
            self.last_ns = Some(now);
            return;
        };
        if now <= last {
            return;
        }
        let dt = (now - last) as f64 * 1e-9;
        self.last_ns = Some(now);
        if self.params.motion == Motion::External {
            // Position, velocity and torque come from the physics (set_actual).
            return;
        }
        let before = self.position;
        let target = self.interpolated_target(now);
        if self.state == DriveState::OperationEnabled {
            let a = 1.0 - (-dt / self.params.lag_s.max(1e-6)).exp();
            self.position += (target - self.position) * a;
        }
        self.velocity = (self.position - before) / dt;
        let err = target - self.position;
        self.torque = if self.state == DriveState::OperationEnabled {
            (err * self.params.torque_permille_per_count)
                .round()
                .clamp(-3000.0, 3000.0) as i16
        } else {
            0
        };
    }

    /// The interpolation period 0x60C2 in ns (value * 10^index s).
    fn interpolation_ns(&self) -> f64 {
        let v = f64::from(self.get(ObjectIndex::new(0x60C2, 1)) as u8);
        let i = self.get(ObjectIndex::new(0x60C2, 2)) as u8 as i8;
        v * 10f64.powi(i32::from(i)) * 1e9
    }

    fn interpolated_target(&self, now: u64) -> f64 {
        let period = self.interpolation_ns();
        let to = f64::from(self.target);
        if period <= 0.0 {
            return to;
        }
        let (from, to, start) = if now < self.interp_start_ns {
            self.interp_prev
        } else {
            (self.interp_from, to, self.interp_start_ns)
        };
        let k = (now.saturating_sub(start) as f64 / period).min(1.0);
        from + (to - from) * k
    }

    /// A new target whose segment starts at `start` (now, or the locked SYNC instant plus the
    /// sync phase), from where the current path is then.
    fn set_target(&mut self, t: i32, start: u64) {
        let from = self.interpolated_target(start);
        self.interp_prev = (
            self.interp_from,
            f64::from(self.target),
            self.interp_start_ns,
        );
        self.interp_from = from;
        self.interp_start_ns = start;
        self.target = t;
    }

    fn hold_position(&mut self) {
        self.target = self.position_counts();
        self.interp_from = f64::from(self.target);
        self.interp_prev = (self.interp_from, self.interp_from, 0);
        self.interp_start_ns = 0;
    }

    /// Restarts of the drive's SYNC lock (a phase jump of the master's schedule).
    pub fn sync_relocks(&self) -> u64 {
        self.sync_lock.relocks()
    }

    /// CiA 402 Figure 13 transitions for controlword `cw` (commands per Table 28).
    fn apply_controlword(&mut self, cw: u16) {
        use DriveState::*;
        let rising_reset =
            cw & controlword::FAULT_RESET != 0 && self.controlword & controlword::FAULT_RESET == 0;
        self.controlword = cw;
        let was_fault = self.state == DriveState::Fault;
        let shutdown = cw & 0x87 == 0x06;
        let switch_on = cw & 0x8F == 0x07;
        let enable = cw & 0x8F == 0x0F;
        let disable_voltage = cw & 0x82 == 0x00;
        let quick_stop = cw & 0x86 == 0x02;
        let cause = self.cause_heartbeat || self.cause_injected;
        self.state = match self.state {
            Fault if rising_reset && !cause => SwitchOnDisabled,
            SwitchOnDisabled if shutdown => ReadyToSwitchOn,
            ReadyToSwitchOn | SwitchedOn if disable_voltage || quick_stop => SwitchOnDisabled,
            ReadyToSwitchOn if switch_on => SwitchedOn,
            ReadyToSwitchOn | SwitchedOn if enable => OperationEnabled,
            SwitchedOn if shutdown => ReadyToSwitchOn,
            OperationEnabled if disable_voltage => SwitchOnDisabled,
            OperationEnabled if quick_stop => QuickStopActive,
            OperationEnabled if shutdown => ReadyToSwitchOn,
            OperationEnabled if switch_on => SwitchedOn,
            QuickStopActive if disable_voltage => SwitchOnDisabled,
            QuickStopActive if enable => OperationEnabled,
            s => s,
        };
        if self.state != OperationEnabled {
            // A disabled or stopping drive holds where it is.
            self.hold_position();
        }
        if was_fault && self.state == SwitchOnDisabled {
            self.set(ObjectIndex::new(0x1001, 0), 0);
        }
    }

    fn send(&self, out: &mut Outbox, f: CanFrame) {
        if !self.silent {
            out.push(f);
        }
    }

    fn actuate_rpdo(&mut self, k: usize, f: &CanFrame, out: &mut Outbox) {
        let (objs, bits, n) = self.mapping(RPDO_MAP_BASE + k as u16);
        let need: usize = bits[..n].iter().map(|b| *b as usize / 8).sum();
        if f.dlc() < need {
            self.send(
                out,
                Emcy {
                    node: self.node,
                    code: 0x8210,
                    register: 0x10,
                    vendor: [0; 5],
                }
                .frame(),
            );
            return;
        }
        let mut at = 0;
        for s in 0..n {
            let len = bits[s] / 8;
            let mut b = [0u8; 4];
            b[..len as usize].copy_from_slice(&f.data()[at..at + len as usize]);
            at += len as usize;
            // Objects of other PDO layouts (the binary interpreter) are not simulated.
            let _ = self.write(objs[s], u32::from_le_bytes(b), len, false);
        }
        self.rpdos_applied += 1;
    }

    fn on_sync(&mut self, now: u64, out: &mut Outbox) {
        self.integrate(now);
        let period = self.interpolation_ns().round() as u64;
        let locked = self.sync_lock.on_sync(now, period);
        self.actuate_at_ns = Some(locked + self.params.sync_phase_ns);
        for k in 0..4 {
            if let Some(f) = self.pending_rpdo[k].take() {
                self.actuate_rpdo(k, &f, out);
            }
        }
        self.actuate_at_ns = None;
        self.sync_count = self.sync_count.wrapping_add(1);
        self.refresh_od();
        for k in 0..4u16 {
            let cob = self.get(ObjectIndex::new(TPDO_COMM_BASE + k, 1));
            let ty = self.get(ObjectIndex::new(TPDO_COMM_BASE + k, 2));
            if cob & PDO_COB_INVALID != 0
                || !(1..=240).contains(&ty)
                || !self.sync_count.is_multiple_of(ty)
            {
                continue;
            }
            let (objs, bits, n) = self.mapping(TPDO_MAP_BASE + k);
            let mut data = [0u8; 8];
            let mut at = 0;
            for s in 0..n {
                let len = (bits[s] / 8) as usize;
                if at + len > 8 {
                    break;
                }
                let v = self.get(objs[s]).to_le_bytes();
                data[at..at + len].copy_from_slice(&v[..len]);
                at += len;
            }
            if let Some(id) = CobId::new((cob & 0x7FF) as u16)
                && let Some(frame) = CanFrame::new(id, &data[..at])
            {
                self.send(out, frame);
            }
        }
    }

    /// Hands a bus frame to the drive; answers go into `out`.
    pub fn handle_frame(&mut self, frame: &CanFrame, now: u64, out: &mut Outbox) {
        if !self.powered {
            return;
        }
        let id = frame.id();
        let data = frame.data();
        if id == NMT_COB {
            if data.len() == 2
                && (data[1] == 0 || data[1] == self.node.get())
                && let Some(cmd) = NmtCommand::from_raw(data[0])
            {
                self.on_nmt(cmd, now);
            }
            return;
        }
        let Some(nmt) = self.nmt else { return };
        let consumed = self.get(crate::cia301::OD_HEARTBEAT_CONSUMER_1);
        if consumed & 0xFFFF != 0
            && id.function() == HEARTBEAT_FUNCTION
            && id.node().map(NodeId::get) == Some((consumed >> 16) as u8)
            && !data.is_empty()
        {
            // Guarding starts at the first heartbeat; a heard heartbeat ends the cause.
            self.consumer_last_ns = Some(now);
            self.cause_heartbeat = false;
        }
        if nmt == NmtState::Stopped {
            return;
        }
        if id == SYNC_COB {
            if nmt == NmtState::Operational {
                self.on_sync(now, out);
            }
            return;
        }
        if id == CobId::for_node(SDO_RX_FUNCTION, self.node) {
            self.on_sdo(data, out);
            return;
        }
        if nmt != NmtState::Operational {
            return;
        }
        for k in 0..4u16 {
            let cob = self.get(ObjectIndex::new(RPDO_COMM_BASE + k, 1));
            if cob & PDO_COB_INVALID == 0 && (cob & 0x7FF) as u16 == id.raw() {
                let ty = self.get(ObjectIndex::new(RPDO_COMM_BASE + k, 2));
                if ty <= 240 {
                    self.pending_rpdo[k as usize] = Some(*frame);
                } else {
                    self.integrate(now);
                    self.actuate_rpdo(k as usize, frame, out);
                }
            }
        }
    }

    /// The heartbeat consumer's timeout: the heartbeat event (module docs).
    fn guard_heartbeat(&mut self, now: u64) {
        let entry = self.get(crate::cia301::OD_HEARTBEAT_CONSUMER_1);
        let time_ns = u64::from(entry & 0xFFFF) * 1_000_000;
        let Some(last) = self.consumer_last_ns else {
            return;
        };
        if time_ns == 0 || self.nmt.is_none() || now.saturating_sub(last) <= time_ns {
            return;
        }
        self.consumer_last_ns = None;
        self.consumer_events += 1;
        self.cause_heartbeat = true;
        let reg = (self.get(ObjectIndex::new(0x1001, 0)) as u8) | 0x11;
        self.set(ObjectIndex::new(0x1001, 0), u32::from(reg));
        self.inject_emcy(crate::cia301::EMCY_HEARTBEAT, reg, [0; 5]);
        match self.get(crate::cia301::OD_ERROR_BEHAVIOUR_COMM) {
            0 if self.nmt == Some(NmtState::Operational) => {
                self.nmt = Some(NmtState::PreOperational);
            }
            2 => self.nmt = Some(NmtState::Stopped),
            _ => {}
        }
        use DriveState::*;
        match self.get(crate::cia402::ABORT_CONNECTION_OPTION) as u16 as i16 {
            1 if !self.state.is_fault() => {
                self.state = FaultReactionActive;
                self.fault_at_ns = Some(now);
            }
            2 if matches!(
                self.state,
                ReadyToSwitchOn | SwitchedOn | OperationEnabled | QuickStopActive
            ) =>
            {
                self.state = SwitchOnDisabled;
                self.hold_position();
            }
            3 if self.state == OperationEnabled => {
                self.state = QuickStopActive;
                self.hold_position();
            }
            _ => {}
        }
    }

    fn on_nmt(&mut self, cmd: NmtCommand, now: u64) {
        match cmd {
            NmtCommand::ResetCommunication => self.reset_communication(now),
            NmtCommand::ResetNode => self.reset_node(now),
            _ if self.nmt.is_none() => {}
            NmtCommand::Start => self.nmt = Some(NmtState::Operational),
            NmtCommand::Stop => self.nmt = Some(NmtState::Stopped),
            NmtCommand::EnterPreOperational => self.nmt = Some(NmtState::PreOperational),
        }
    }

    /// Advances time: power-on and boot-up, faults, motion, heartbeat, injected EMCYs.
    pub fn poll(&mut self, now: u64, out: &mut Outbox) {
        if !self.powered {
            self.powered = true;
            self.boot_at_ns = Some(now + self.params.boot_delay_ns);
        }
        self.integrate(now);
        if let Some(t) = self.boot_at_ns
            && now >= t
        {
            self.boot_at_ns = None;
            self.nmt = Some(NmtState::PreOperational);
            if self.state == DriveState::NotReadyToSwitchOn {
                self.state = DriveState::SwitchOnDisabled;
            }
            self.send(out, heartbeat_frame(self.node, NmtState::BootUp));
            let hb = u64::from(self.get(ObjectIndex::new(0x1017, 0)));
            self.next_heartbeat_ns = now + hb * 1_000_000;
        }
        self.guard_heartbeat(now);
        if self.fault_at_ns.take().is_some() {
            self.state = DriveState::Fault;
            self.hold_position();
        }
        if let Some(e) = self.pending_emcy.take() {
            self.send(out, e.frame());
        }
        let hb = u64::from(self.get(ObjectIndex::new(0x1017, 0)));
        if let Some(nmt) = self.nmt
            && hb > 0
            && now >= self.next_heartbeat_ns
        {
            self.next_heartbeat_ns = now + hb * 1_000_000;
            if self.heartbeat_on {
                self.send(out, heartbeat_frame(self.node, nmt));
            }
        }
    }
}

/// The EMCY COB-ID of `node` (for tests that watch the bus).
pub fn emcy_cob(node: NodeId) -> CobId {
    CobId::for_node(EMCY_FUNCTION, node)
}

/// The heartbeat COB-ID of `node`.
pub fn heartbeat_cob(node: NodeId) -> CobId {
    CobId::for_node(HEARTBEAT_FUNCTION, node)
}
