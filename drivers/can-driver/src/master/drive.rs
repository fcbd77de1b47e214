//! One drive as its bus master sees it: its boot, its heartbeat, its PDOs and its share of the
//! cycle (controlword and target).

use super::*;

impl Drive {
    pub(super) fn new(cfg: DriveConfig, plan: BootPlan, sdo_timeout_ms: u32) -> Self {
        Self {
            cfg,
            plan,
            sdo: SdoClient::new(cfg.node, sdo_timeout_ms),
            phase: DrivePhase::Booting,
            step: 0,
            step_started: false,
            step_deadline_ns: 0,
            attempt: 0,
            hb_active: false,
            hb_last_ns: 0,
            nmt: None,
            have_tpdo1: false,
            tpdo1_this_cycle: false,
            missed_cycles: 0,
            statusword: 0,
            state: None,
            position: 0,
            prev_position: None,
            velocity: 0.0,
            torque: 0,
            target: 0,
            velocity_offset: 0,
            controlword: 0,
            command: Target::None,
            enabled_tpdo: false,
            hold_target: None,
            enabled_at_ns: 0,
            reset_edge: ResetEdge::Idle,
            reset_requested: false,
            fault_persists: false,
            consumer_set: false,
            confirmed: false,
            frozen: false,
            reset_after_boot: false,
            last_emcy: None,
            problem: None,
        }
    }

    fn step(&self) -> Option<BootStep> {
        if self.phase == DrivePhase::Booting {
            self.plan.steps().get(self.step).copied()
        } else {
            None
        }
    }

    fn restart_boot(&mut self) {
        self.phase = DrivePhase::Booting;
        self.step = 0;
        self.step_started = false;
        self.sdo.cancel();
        self.hb_active = false;
        self.have_tpdo1 = false;
        self.prev_position = None;
        self.command = Target::None;
        self.enabled_tpdo = false;
        self.hold_target = None;
        self.consumer_set = false;
        self.reset_edge = ResetEdge::Idle;
    }

    fn fail(&mut self, error: BootError, p: &Params, c: &mut BusCounters) {
        c.boot_failures += 1;
        self.attempt += 1;
        if self.attempt < p.boot_retries {
            self.problem = Some(DriveProblem::BootRetry {
                attempt: self.attempt,
                error,
            });
            self.restart_boot();
        } else {
            self.problem = Some(DriveProblem::BootFailed {
                attempts: self.attempt,
                error,
            });
            self.phase = DrivePhase::Failed;
            self.sdo.cancel();
            self.hb_active = false;
        }
    }

    fn next_step(&mut self) {
        self.step += 1;
        self.step_started = false;
    }

    /// Runs boot steps that need no answer until one that waits.
    fn advance(&mut self, now: u64, p: &Params, c: &mut BusCounters, out: &mut Outbox) {
        if self.frozen {
            return;
        }
        while let Some(step) = self.step() {
            if self.step_started {
                return;
            }
            self.step_started = true;
            self.step_deadline_ns = now.saturating_add(p.boot_timeout_ns);
            match step {
                BootStep::Nmt(cmd) => {
                    out.push(nmt_frame(cmd, Some(self.cfg.node)));
                    if cmd == NmtCommand::ResetCommunication {
                        self.hb_active = false;
                        self.nmt = None;
                    }
                    self.next_step();
                }
                BootStep::WaitBootUp | BootStep::WaitTpdo | BootStep::Enable => return,
                BootStep::Write { object, value, len } => {
                    if let Err(e) = self.sdo.download(object, value, len, now, out) {
                        self.fail(BootError::Sdo(e), p, c);
                    }
                    return;
                }
                BootStep::Expect { object, .. } => {
                    if let Err(e) = self.sdo.upload(object, now, out) {
                        self.fail(BootError::Sdo(e), p, c);
                    }
                    return;
                }
            }
        }
    }

    pub(super) fn housekeeping(
        &mut self,
        now: u64,
        p: &Params,
        c: &mut BusCounters,
        out: &mut Outbox,
    ) {
        if let Some(e) = self.sdo.poll(now, out) {
            c.sdo_timeouts += 1;
            self.fail(BootError::Sdo(e), p, c);
        }
        match self.step() {
            Some(BootStep::WaitBootUp | BootStep::WaitTpdo | BootStep::Enable)
                if self.step_started && now >= self.step_deadline_ns =>
            {
                let err = match self.step() {
                    Some(BootStep::WaitBootUp) => BootError::NoBootUp {
                        node: self.cfg.node,
                        timeout_ms: p.boot_timeout_ns / 1_000_000,
                    },
                    Some(BootStep::WaitTpdo) => BootError::NoTpdo {
                        node: self.cfg.node,
                        timeout_ms: p.boot_timeout_ns / 1_000_000,
                    },
                    _ => BootError::NotEnabled {
                        node: self.cfg.node,
                        state: self.state,
                        timeout_ms: p.boot_timeout_ns / 1_000_000,
                    },
                };
                self.fail(err, p, c);
            }
            _ => {}
        }
        if self.hb_active && now.saturating_sub(self.hb_last_ns) > p.heartbeat_timeout_ns {
            c.heartbeat_losses += 1;
            self.hb_active = false;
            let node = self.cfg.node;
            let timeout_ms = p.heartbeat_timeout_ns / 1_000_000;
            if self.phase == DrivePhase::Booting {
                self.fail(BootError::HeartbeatLost { node, timeout_ms }, p, c);
            } else {
                self.phase = DrivePhase::Lost;
                self.problem = Some(DriveProblem::HeartbeatLost { node, timeout_ms });
            }
        }
        if matches!(self.phase, DrivePhase::Lost | DrivePhase::Failed) && self.reset_requested {
            // A new boot; a fault found at its end is reset as part of the same request.
            self.reset_requested = false;
            self.reset_after_boot = true;
            self.attempt = 0;
            self.restart_boot();
        }
        self.advance(now, p, c, out);
    }

    pub(super) fn on_heartbeat(
        &mut self,
        data: &[u8],
        now: u64,
        p: &Params,
        c: &mut BusCounters,
        out: &mut Outbox,
    ) {
        let Some(st) = data.first().and_then(|b| NmtState::from_heartbeat(*b)) else {
            c.pdo_length_errors += 1;
            return;
        };
        self.nmt = Some(st);
        self.hb_last_ns = now;
        let node = self.cfg.node;
        match (self.phase, st) {
            (DrivePhase::Booting, NmtState::BootUp)
                if self.step() == Some(BootStep::WaitBootUp) && self.step_started =>
            {
                self.next_step();
                self.advance(now, p, c, out);
            }
            (DrivePhase::Running, NmtState::BootUp) => {
                self.phase = DrivePhase::Lost;
                self.hb_active = false;
                self.problem = Some(DriveProblem::NodeReset { node });
            }
            (DrivePhase::Running, NmtState::Stopped | NmtState::PreOperational) => {
                self.phase = DrivePhase::Lost;
                self.hb_active = false;
                self.problem = Some(DriveProblem::LeftOperational { node, state: st });
            }
            // A lost drive that shows life again waits for the operator's reset
            // (request_fault_reset), like a faulted one.
            _ => {}
        }
    }

    pub(super) fn on_sdo(
        &mut self,
        data: &[u8],
        now: u64,
        p: &Params,
        c: &mut BusCounters,
        out: &mut Outbox,
    ) {
        let Some(result) = self.sdo.handle_response(data, out) else {
            c.frames_ignored += 1;
            return;
        };
        let step = self.step();
        match (result, step) {
            (Ok(SdoDone::Downloaded(o)), Some(BootStep::Write { object, .. })) if o == object => {
                if object == crate::cia301::OD_HEARTBEAT_TIME {
                    self.hb_active = true;
                    self.hb_last_ns = now;
                }
                if object == crate::cia301::OD_HEARTBEAT_CONSUMER_1 {
                    self.consumer_set = true;
                }
                self.next_step();
            }
            (
                Ok(SdoDone::Uploaded(o, v, _)),
                Some(BootStep::Expect {
                    object,
                    value,
                    mask,
                }),
            ) if o == object => {
                if v & mask == value & mask {
                    self.next_step();
                } else {
                    self.fail(
                        BootError::Readback {
                            node: self.cfg.node,
                            object,
                            expected: value & mask,
                            got: v & mask,
                        },
                        p,
                        c,
                    );
                    return;
                }
            }
            (Ok(_), _) => {
                // A response for a transfer no step is waiting for any more.
                c.frames_ignored += 1;
                return;
            }
            (Err(e), _) => {
                if matches!(e, crate::sdo::SdoError::Abort { .. }) {
                    c.sdo_aborts += 1;
                }
                self.fail(BootError::Sdo(e), p, c);
                return;
            }
        }
        self.advance(now, p, c, out);
    }

    pub(super) fn on_tpdo1(
        &mut self,
        data: &[u8],
        now: u64,
        p: &Params,
        c: &mut BusCounters,
        out: &mut Outbox,
    ) {
        if data.len() < crate::busload::TPDO1_BYTES {
            c.pdo_length_errors += 1;
            return;
        }
        let sw = u16::from_le_bytes([data[0], data[1]]);
        let pos = i32::from_le_bytes([data[2], data[3], data[4], data[5]]);
        let state = DriveState::from_statusword(sw);
        if state.is_some_and(DriveState::is_fault) && !self.state.is_some_and(DriveState::is_fault)
        {
            c.faults += 1;
        }
        if !p.tpdo2 {
            if let Some(prev) = self.prev_position {
                self.velocity = f64::from(pos.wrapping_sub(prev)) * 1e9 / p.period_ns as f64;
            }
            self.prev_position = Some(pos);
        }
        self.statusword = sw;
        self.state = state;
        self.position = pos;
        // Only a TPDO1 that reports Operation Enabled may give the hold target.
        self.enabled_tpdo = state == Some(DriveState::OperationEnabled);
        if !self.enabled_tpdo {
            self.hold_target = None;
        }
        self.have_tpdo1 = true;
        self.tpdo1_this_cycle = true;
        if self.step() == Some(BootStep::WaitTpdo) && self.step_started {
            self.target = pos;
            self.next_step();
            self.advance(now, p, c, out);
        }
    }

    pub(super) fn on_tpdo2(&mut self, data: &[u8], c: &mut BusCounters) {
        if data.len() < crate::busload::TPDO2_BYTES {
            c.pdo_length_errors += 1;
            return;
        }
        self.velocity = f64::from(i32::from_le_bytes([data[0], data[1], data[2], data[3]]));
        self.torque = i16::from_le_bytes([data[4], data[5]]);
    }

    /// Whether this drive's RPDO1 is in the cycle: after its first TPDO1 in this boot (so the
    /// first target is its actual position), and while running or lost.
    pub(super) fn in_cycle(&self) -> bool {
        match self.phase {
            DrivePhase::Booting => self.step() == Some(BootStep::Enable),
            DrivePhase::Running | DrivePhase::Lost => self.have_tpdo1,
            DrivePhase::Failed => false,
        }
    }

    /// Whether the drive is stopped: not enabled, and (in Quick Stop Active) slower than
    /// [`STOPPED_RAD_S`].
    fn stopped(&self) -> bool {
        match self.state {
            Some(DriveState::OperationEnabled) | None => false,
            Some(DriveState::QuickStopActive) => {
                self.cfg
                    .scaling
                    .counts_per_s_to_rad_per_s(self.velocity)
                    .abs()
                    < STOPPED_RAD_S
            }
            Some(_) => true,
        }
    }

    fn disabled(&self) -> bool {
        matches!(
            self.state,
            Some(
                DriveState::SwitchOnDisabled
                    | DriveState::NotReadyToSwitchOn
                    | DriveState::Fault
                    | DriveState::FaultReactionActive
            )
        )
    }

    /// The controlword for a drive in Fault: disable voltage, and the fault-reset edge (low,
    /// then bit 7 high for [`FAULT_RESET_HOLD_CYCLES`]) only when the operator asked for it.
    fn fault_controlword(&mut self, c: &mut BusCounters) -> u16 {
        match self.reset_edge {
            ResetEdge::Idle if self.reset_requested => {
                self.reset_requested = false;
                self.reset_edge = ResetEdge::Low;
                controlword::DISABLE_VOLTAGE
            }
            ResetEdge::Idle => controlword::DISABLE_VOLTAGE,
            ResetEdge::Low => {
                c.fault_resets += 1;
                self.reset_edge = ResetEdge::High(0);
                controlword::FAULT_RESET
            }
            ResetEdge::High(n) if n + 1 >= FAULT_RESET_HOLD_CYCLES => {
                // Still in Fault after the edge: the cause is not gone.
                self.reset_edge = ResetEdge::Idle;
                self.fault_persists = true;
                controlword::DISABLE_VOLTAGE
            }
            ResetEdge::High(n) => {
                self.reset_edge = ResetEdge::High(n + 1);
                controlword::FAULT_RESET
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    pub(super) fn cycle(
        &mut self,
        now: u64,
        sync_ns: u64,
        wd: Watchdog,
        stop: StopMode,
        p: &Params,
        c: &mut BusCounters,
        out: &mut Outbox,
    ) {
        if self.phase == DrivePhase::Running {
            if self.tpdo1_this_cycle {
                self.missed_cycles = 0;
            } else {
                self.missed_cycles = self.missed_cycles.saturating_add(1);
                c.tpdo_missed += 1;
            }
        }
        self.tpdo1_this_cycle = false;
        if !self.in_cycle() {
            return;
        }
        let state = self.state;
        let faulted = state.is_some_and(DriveState::is_fault);
        // The boot ends in Operation Enabled; in Fault (left for the operator's reset); or
        // disabled, under a latched e-stop or the exit.
        if self.phase == DrivePhase::Booting
            && (state == Some(DriveState::OperationEnabled) || faulted || stop != StopMode::No)
        {
            self.finish_boot(now, faulted);
        }
        let booting = self.phase == DrivePhase::Booting;
        // A lost drive is quick-stopped; so is every drive the watchdog finds without commands.
        let watchdog_stop = match self.phase {
            DrivePhase::Lost => true,
            DrivePhase::Running => wd == Watchdog::QuickStop,
            _ => false,
        };
        let cw = if faulted {
            if !booting {
                self.problem = Some(DriveProblem::Fault {
                    node: self.cfg.node,
                    emcy: self.last_emcy,
                    persists: self.fault_persists,
                });
            }
            self.confirmed = true;
            self.fault_controlword(c)
        } else {
            self.reset_edge = ResetEdge::Idle;
            self.reset_requested = false;
            self.fault_persists = false;
            if matches!(self.problem, Some(DriveProblem::Fault { .. })) {
                self.problem = None;
            }
            match stop {
                StopMode::QuickStop => {
                    self.confirmed = self.stopped();
                    controlword::QUICK_STOP
                }
                StopMode::Disable => {
                    self.confirmed = self.disabled();
                    controlword::DISABLE_VOLTAGE
                }
                StopMode::EStop if !self.confirmed => {
                    // Quick stop until stopped, then disable voltage for as long as latched.
                    self.confirmed = self.stopped();
                    controlword::QUICK_STOP
                }
                StopMode::EStop => controlword::DISABLE_VOLTAGE,
                StopMode::No if watchdog_stop => controlword::QUICK_STOP,
                StopMode::No => state
                    .and_then(controlword_towards_enabled)
                    .unwrap_or(controlword::DISABLE_VOLTAGE),
            }
        };
        // Targets: the actual position until the drive is enabled, booted and free to move
        // (enabling never jumps); then the command while it is fresh, or the hold target
        // latched from a TPDO1 that reported Operation Enabled.
        let free = state == Some(DriveState::OperationEnabled)
            && !booting
            && !watchdog_stop
            && stop == StopMode::No;
        self.update_target(free, wd, sync_ns, p.period_ns);
        self.controlword = cw;
        let t = self.target.to_le_bytes();
        let w = cw.to_le_bytes();
        out.push(CanFrame::from_array(
            CobId::for_node(RPDO_FUNCTION[0], self.cfg.node),
            [w[0], w[1], t[0], t[1], t[2], t[3]],
        ));
        if p.velocity_offset {
            out.push(CanFrame::from_array(
                CobId::for_node(RPDO_FUNCTION[1], self.cfg.node),
                self.velocity_offset.to_le_bytes(),
            ));
        }
    }

    /// The end of a boot (in [`Drive::cycle`]): the drive is in the cycle from `now`.
    fn finish_boot(&mut self, now: u64, faulted: bool) {
        self.phase = DrivePhase::Running;
        self.step = self.plan.steps().len();
        self.enabled_at_ns = now;
        self.problem = None;
        self.attempt = 0;
        self.missed_cycles = 0;
        if faulted && self.reset_after_boot {
            self.reset_requested = true;
        }
        self.reset_after_boot = false;
    }

    /// The target and velocity offset of this cycle's RPDOs (in [`Drive::cycle`], for the
    /// cycle's scheduled instant `sync_ns`): the actual position unless the drive is `free` to
    /// move; then the command while `wd` finds it fresh, brought to `sync_ns` along its
    /// velocity (by its age, within one cycle `period_ns` either way: a command made after the
    /// scheduled instant is taken back to it; module docs, "Targets at the SYNC"), or the hold
    /// target.
    fn update_target(&mut self, free: bool, wd: Watchdog, sync_ns: u64, period_ns: u64) {
        // The velocity offset is the command's only while its target is followed.
        self.velocity_offset = 0;
        if !free {
            self.target = self.position;
        } else {
            match self.command {
                Target::Track {
                    counts,
                    offset,
                    rate,
                    stamp_ns,
                } if wd == Watchdog::Fresh => {
                    let period = period_ns as f64;
                    let age = stamp_ns
                        .map_or(0.0, |s| (sync_ns as f64 - s as f64).clamp(-period, period));
                    let t = f64::from(counts) + rate * age * 1e-9;
                    self.target = t.round().clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32;
                    self.velocity_offset = offset;
                }
                Target::Track { .. } => {}
                Target::None | Target::Hold => {
                    if self.hold_target.is_none() && self.enabled_tpdo {
                        self.hold_target = Some(self.position);
                    }
                    self.target = self.hold_target.unwrap_or(self.position);
                }
            }
        }
    }

    pub(super) fn flags(&self) -> u32 {
        let mut f = 0;
        let s = self.state;
        match self.phase {
            DrivePhase::Running => {
                if s == Some(DriveState::OperationEnabled) {
                    f |= drive_status::ENABLED;
                }
                if self.missed_cycles >= STALE_AFTER_CYCLES {
                    f |= drive_status::STALE;
                }
            }
            DrivePhase::Booting => f |= drive_status::STALE,
            DrivePhase::Lost | DrivePhase::Failed => f |= drive_status::FAULT | drive_status::STALE,
        }
        if s.is_some_and(DriveState::is_fault) {
            f |= drive_status::FAULT;
        }
        if s == Some(DriveState::QuickStopActive) {
            f |= drive_status::QUICK_STOP;
        }
        if self.statusword & STATUS_WARNING != 0 {
            f |= drive_status::WARNING;
        }
        if self.statusword & STATUS_INTERNAL_LIMIT != 0 {
            f |= drive_status::AT_LIMIT;
        }
        f
    }

    pub(super) fn status(&self) -> DriveStatus {
        DriveStatus {
            config: self.cfg,
            phase: self.phase,
            state: self.state,
            statusword: self.statusword,
            nmt: self.nmt,
            position_counts: self.position,
            velocity_counts_s: self.velocity,
            torque_permille: self.torque,
            target_counts: self.target,
            velocity_offset_counts_s: self.velocity_offset,
            controlword: self.controlword,
            last_emcy: self.last_emcy,
            problem: self.problem,
            flags: self.flags(),
        }
    }
}
