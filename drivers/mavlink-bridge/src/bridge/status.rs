//! The bridge's health, its status detail line and its NodeStatus counters.

use ipc_types::{Counter, Health};

use super::{Bridge, BridgeCounters, FAILURE_WARNING_NS, Failsafe};
use crate::params::ParamState;

impl Bridge {
    /// Health now: Starting until the first autopilot heartbeat (Fault if none within
    /// `heartbeat_timeout_ms`), Fault when it is lost, Warning after a command failure (for
    /// [`FAILURE_WARNING_NS`]), during a thrust failsafe, or while the autopilot's armed flag
    /// disagrees with ours for longer than the command retries take.
    pub fn health(&self, now_ns: u64) -> Health {
        self.assess(now_ns).0
    }

    /// Health and the one-line detail (also written into NodeStatus by [`Bridge::fill_status`]).
    pub fn status(&mut self, now_ns: u64) -> (Health, &str) {
        let (h, reason) = self.assess(now_ns);
        match reason {
            Reason::None => self.detail.set(format_args!("")),
            Reason::NoHeartbeat => self.detail.set(format_args!(
                "no autopilot heartbeat from {}/{} for {} ms",
                self.cfg.target_system,
                self.cfg.target_component,
                self.cfg.heartbeat_timeout_ns / 1_000_000
            )),
            Reason::Failure => {
                let f = self.failure;
                self.detail.set(format_args!("{}", f.as_str()));
            }
            Reason::Failsafe(Failsafe::Disarmed) => self.detail.set(format_args!(
                "no ThrustCommand for {} ms: disarmed",
                self.cfg.disarm_timeout_ns / 1_000_000
            )),
            Reason::Failsafe(_) => self.detail.set(format_args!(
                "no ThrustCommand for {} ms: zero thrust",
                self.cfg.thrust_timeout_ns / 1_000_000
            )),
            Reason::EStop => self.detail.set(format_args!(
                "e-stop latched: zero thrust, disarmed; clear, then arm again"
            )),
            Reason::ParamsFailed(f) => self.detail.set(format_args!("arm refused: {f}")),
            Reason::ParamsChecking(n) => self.detail.set(format_args!(
                "arm waits: {n} of {} autopilot failsafe parameters confirmed",
                self.params.len()
            )),
            Reason::ArmMismatch(want) => self.detail.set(format_args!(
                "autopilot {} but the controller asks {}",
                if want { "disarmed" } else { "armed" },
                if want { "armed" } else { "disarmed" }
            )),
        }
        (h, self.detail.as_str())
    }

    fn assess(&self, now_ns: u64) -> (Health, Reason) {
        if !self.link_alive(now_ns) {
            let grace = self.last_heartbeat_ns.is_none()
                && now_ns.saturating_sub(self.started_ns) < self.cfg.heartbeat_timeout_ns;
            return if grace {
                (Health::Starting, Reason::None)
            } else {
                (Health::Fault, Reason::NoHeartbeat)
            };
        }
        if self.estop {
            return (Health::Warning, Reason::EStop);
        }
        let requested = self.newest.is_some_and(|c| c.armed == 1);
        match self.params.state() {
            ParamState::Failed(f) => return (Health::Fault, Reason::ParamsFailed(f)),
            ParamState::Checking { confirmed } if requested => {
                return (Health::Warning, Reason::ParamsChecking(confirmed));
            }
            _ => {}
        }
        if self
            .failure_ns
            .is_some_and(|t| now_ns.saturating_sub(t) < FAILURE_WARNING_NS)
        {
            return (Health::Warning, Reason::Failure);
        }
        if self.failsafe != Failsafe::None && self.newest.is_some() {
            return (Health::Warning, Reason::Failsafe(self.failsafe));
        }
        let settle = self.cfg.ack_timeout_ns * (u64::from(self.cfg.command_retries) + 2);
        let settled = now_ns.saturating_sub(self.last_command_ns.max(self.started_ns)) > settle
            && self.arm.is_none();
        if settled
            && self.autopilot_armed.is_some_and(|a| a != self.want_armed)
            && self.newest.is_some()
        {
            return (Health::Warning, Reason::ArmMismatch(self.want_armed));
        }
        (Health::Ok, Reason::None)
    }
}

#[derive(Debug, Clone, Copy)]
enum Reason {
    None,
    NoHeartbeat,
    Failure,
    Failsafe(Failsafe),
    ArmMismatch(bool),
    EStop,
    ParamsFailed(crate::params::ParamFailure),
    ParamsChecking(usize),
}

/// The NodeStatus counters of the bridge process: link drops, bridge events, send errors, and
/// `estop` (1 while the e-stop is latched: `husky estop` reads it as the bridge's
/// confirmation). Twelve slots (`ipc_types::STATUS_COUNTERS`); the full sets stay available
/// from [`crate::Decoder::counters`] and [`Bridge::counters`].
pub fn status_counters(
    rx: &crate::DecodeCounters,
    b: &BridgeCounters,
    tx_errors: u64,
    estop: bool,
) -> [Counter; ipc_types::STATUS_COUNTERS] {
    [
        Counter::new("rx_frames", rx.frames),
        Counter::new("rx_bad_crc", rx.bad_crc + rx.truncated),
        Counter::new("rx_garbage_bytes", rx.garbage_bytes + rx.overflow_bytes),
        // Frames dropped as not ours: MAVLink 1, or from another system.
        Counter::new("rx_ignored", rx.mavlink1 + rx.wrong_system),
        Counter::new("estop", u64::from(estop)),
        Counter::new("rx_unsigned", rx.unsigned),
        Counter::new("rx_bad_signature", rx.bad_signature),
        Counter::new("rx_bad_data", rx.bad_payload + b.telemetry_invalid),
        Counter::new("thrust_invalid", b.thrust_invalid),
        Counter::new(
            "cmd_failed",
            b.cmd_refused + b.cmd_timeout + b.thrust_refused,
        ),
        Counter::new(
            "failsafes",
            b.failsafe_zero + b.failsafe_disarm + b.link_lost,
        ),
        Counter::new("tx_errors", tx_errors),
    ]
}

impl Bridge {
    /// Writes health, detail and the counters into `status` (the process adds its loop statistics).
    pub fn fill_status(
        &mut self,
        now_ns: u64,
        rx: &crate::DecodeCounters,
        tx_errors: u64,
        status: &mut ipc_types::NodeStatus,
    ) {
        let counters = status_counters(rx, &self.counters, tx_errors, self.estop);
        let (health, detail) = self.status(now_ns);
        status.health = health as u32;
        status.set_detail(detail);
        status.counters = counters;
    }
}
