//! What `husky run` makes of the stack's telemetry while it runs: telemetry paired with the truth
//! and the estimate of the same tick, the summary, the telemetry hash, the holds, the live line,
//! and the Walk when the stand is over.

use std::collections::VecDeque;
use std::io::IsTerminal;
use std::time::{Duration, Instant};

use husky_controller::Outputs;
use iceoryx2::port::update_connections::UpdateConnections;
use ipc_types::{
    ControllerMode, ControllerTelemetry, GrfEstimate, JointCommand, Message, NodeStatus,
    OperatorCommand, OperatorMode, SUBSCRIBER_MAX_BUFFER, SimTruth, ThrustCommand, hold_reason,
};

use super::RunArgs;
use super::child::{Proc, operator};
use crate::scenario::Row;
use crate::summary::SummaryBuilder;

/// FNV-1a over the deterministic fields of the telemetry (everything but epochs and
/// `compute_ns`): equal for two lockstep runs of the same config.
#[derive(Debug, Clone, Copy)]
pub struct TelemetryHash(u64);

impl Default for TelemetryHash {
    fn default() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }
}

impl TelemetryHash {
    fn word(&mut self, w: u64) {
        for b in w.to_le_bytes() {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
        }
    }
    /// Adds one message.
    pub fn push(&mut self, t: &ControllerTelemetry) {
        for w in [
            t.header.seq,
            t.header.stamp_ns,
            t.tick,
            u64::from(t.plant_source),
            u64::from(t.mode),
            u64::from(t.hold_reason),
            u64::from(t.stance_mask),
            t.rejected_inputs,
        ] {
            self.word(w);
        }
        let floats = [t.gait_phase, t.erg_margin, t.erg_delta]
            .into_iter()
            .chain(t.v_w)
            .chain(t.r)
            .chain(t.attitude_error)
            .chain(t.wrench)
            .chain(t.body_ref)
            .chain(t.est_position)
            .chain(t.est_velocity)
            .chain(t.est_covariance);
        for f in floats {
            self.word(f.to_bits());
        }
    }
    /// The hash.
    pub fn value(&self) -> u64 {
        self.0
    }
}

/// Pairs telemetry with the truth and the estimate of the same tick.
#[derive(Debug, Default)]
pub(super) struct Pairing {
    truth: VecDeque<SimTruth>,
    grf: VecDeque<GrfEstimate>,
    last_seq: Option<u64>,
    /// Telemetry samples missed (gaps in its sequence numbers).
    pub(super) missed: u64,
}

impl Pairing {
    fn pair(&mut self, tel: &ControllerTelemetry) -> Option<(SimTruth, GrfEstimate)> {
        if let Some(s) = self.last_seq
            && tel.header.seq > s + 1
        {
            self.missed += tel.header.seq - s - 1;
        }
        self.last_seq = Some(tel.header.seq);
        let stamp = tel.header.stamp_ns;
        while self.truth.len() > 1 && self.truth[1].header.stamp_ns <= stamp {
            self.truth.pop_front();
        }
        while self
            .grf
            .front()
            .is_some_and(|g| g.header.seq < tel.header.seq)
        {
            self.grf.pop_front();
        }
        let truth = *self.truth.front().filter(|t| t.header.stamp_ns <= stamp)?;
        let grf = *self
            .grf
            .front()
            .filter(|g| g.header.seq == tel.header.seq)?;
        Some((truth, grf))
    }
}

/// The subscriptions and the operator publisher of the run.
pub(super) struct Taps {
    pub(super) op_pub: ipc_types::Pub<OperatorCommand>,
    tel_sub: ipc_types::Sub<ControllerTelemetry>,
    grf_sub: ipc_types::Sub<GrfEstimate>,
    truth_sub: ipc_types::Sub<SimTruth>,
    pub(super) ctrl_status: ipc_types::Sub<NodeStatus>,
    pub(super) plant_status: ipc_types::Sub<NodeStatus>,
    pub(super) record_status: ipc_types::Sub<NodeStatus>,
    // Last: the ports above are dropped before their node.
    _node: iceoryx2::node::Node<ipc_types::Ipc>,
}

impl Taps {
    /// Opens the run's node and ports; the plant's status is `plant_name`'s.
    pub(super) fn open(config: &husky_config::Config, plant_name: &str) -> anyhow::Result<Self> {
        let node =
            husky_runtime::create_node(config, &format!("husky-run-{}", std::process::id()))?;
        let big = SUBSCRIBER_MAX_BUFFER;
        Ok(Self {
            op_pub: ipc_types::publisher(&ipc_types::operator_command(&node)?)?,
            tel_sub: ipc_types::subscriber(&ipc_types::controller_telemetry(&node)?, big)?,
            grf_sub: ipc_types::subscriber(&ipc_types::grf_estimate(&node)?, big)?,
            truth_sub: ipc_types::subscriber(&ipc_types::sim_truth(&node)?, big)?,
            ctrl_status: ipc_types::subscriber(&ipc_types::node_status(&node, "controller")?, 4)?,
            plant_status: ipc_types::subscriber(&ipc_types::node_status(&node, plant_name)?, 4)?,
            record_status: ipc_types::subscriber(
                &ipc_types::node_status(&node, crate::record::NODE_NAME)?,
                4,
            )?,
            _node: node,
        })
    }
}

/// The run's view of the scenario while it runs.
pub(super) struct Follow {
    /// The operator commands' sequence number (the Stand was 1).
    pub(super) seq: u64,
    pub(super) summary: SummaryBuilder,
    pub(super) hash: TelemetryHash,
    pub(super) pairing: Pairing,
    /// Every entry into Hold during the scenario: (t, hold_reason).
    pub(super) holds: Vec<(f64, u32)>,
    tel_buf: Vec<ControllerTelemetry>,
    t0_ns: Option<u64>,
    total_ns: u64,
    walk_sent: bool,
    done: bool,
    ctrl_st: Option<NodeStatus>,
    plant_st: Option<NodeStatus>,
    /// The controller's and the plant's loops over the run.
    pub(super) loops: [super::loops::LoopStats; 2],
    tty: bool,
    next_line: Instant,
    last_row: Option<(f64, ControllerTelemetry, SimTruth)>,
    prev_mode: Option<ControllerMode>,
}

impl Follow {
    pub(super) fn new(a: &RunArgs, summary: SummaryBuilder, dt: f64) -> Self {
        Self {
            seq: 1,
            summary,
            hash: TelemetryHash::default(),
            pairing: Pairing::default(),
            holds: Vec::new(),
            tel_buf: Vec::with_capacity(SUBSCRIBER_MAX_BUFFER),
            t0_ns: None,
            total_ns: ((a.stand + a.duration) / dt).round() as u64 * (dt * 1e9).round() as u64,
            walk_sent: a.lockstep,
            done: false,
            ctrl_st: None,
            plant_st: None,
            loops: Default::default(),
            tty: std::io::stderr().is_terminal(),
            next_line: Instant::now(),
            last_row: None,
            prev_mode: None,
        }
    }

    /// Follows the scenario until its end, a stop request, or a child that failed or exited
    /// (then true: a child failed).
    pub(super) fn run(
        &mut self,
        a: &RunArgs,
        taps: &Taps,
        procs: &mut [Proc],
        shutdown: &husky_runtime::Shutdown,
    ) -> anyhow::Result<bool> {
        let mut failed = false;
        while !self.done && !shutdown.requested() {
            for p in procs.iter_mut() {
                if let Some(s) = p.poll()
                    && !s.success()
                {
                    crate::errln!("husky run: {} failed ({s})", p.name);
                    failed = true;
                }
            }
            if failed || procs.iter_mut().all(|p| p.poll().is_some()) {
                break;
            }
            // Delivers the history (the Stand) to a subscriber that connected after it.
            let _ = taps.op_pub.update_connections();
            self.drain(a, taps);
            self.take_telemetry(a, taps)?;
            ipc_types::drain_newest(&taps.ctrl_status, &mut self.ctrl_st);
            ipc_types::drain_newest(&taps.plant_status, &mut self.plant_st);
            for (l, s) in self.loops.iter_mut().zip([&self.ctrl_st, &self.plant_st]) {
                if let Some(s) = s {
                    l.take(s);
                }
            }
            self.live_line();
            if self.tel_buf.is_empty() {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        if self.tty {
            crate::errln!();
        }
        Ok(failed)
    }

    /// Telemetry first: its partners were published before it.
    fn drain(&mut self, a: &RunArgs, taps: &Taps) {
        self.tel_buf.clear();
        while self.tel_buf.len() < self.tel_buf.capacity() {
            match taps.tel_sub.receive() {
                Ok(Some(s)) => self.tel_buf.push(*s.payload()),
                _ => break,
            }
        }
        while let Ok(Some(s)) = taps.grf_sub.receive() {
            self.pairing.grf.push_back(*s.payload());
        }
        while let Ok(Some(s)) = taps.truth_sub.receive() {
            let tr = *s.payload();
            if self.t0_ns.is_none() && !a.hil {
                self.t0_ns = Some(if a.lockstep { 0 } else { tr.header.stamp_ns });
            }
            self.pairing.truth.push_back(tr);
        }
        if a.hil && self.t0_ns.is_none() {
            // The scenario starts with the stand-up (module docs): the first tick that is not
            // passive (the Hold while the drivers' first inputs are not yet fresh is not it).
            self.t0_ns = self
                .tel_buf
                .iter()
                .find(|t| t.mode().is_some_and(|m| !m.is_passive()))
                .map(|t| t.header.stamp_ns);
        }
    }

    /// Every telemetry sample of the scenario into the summary and the hash; a hold is said at
    /// once; the Walk goes out when the stand is over.
    fn take_telemetry(&mut self, a: &RunArgs, taps: &Taps) -> anyhow::Result<()> {
        for i in 0..self.tel_buf.len() {
            let tel = self.tel_buf[i];
            let Some(t0) = self.t0_ns else { continue };
            if tel.header.stamp_ns < t0 {
                continue;
            }
            let rel_ns = tel.header.stamp_ns - t0;
            if rel_ns >= self.total_ns {
                self.done = true;
                break;
            }
            let Some((truth, grf)) = self.pairing.pair(&tel) else {
                continue;
            };
            if tel.mode() == Some(ControllerMode::Idle) && !a.lockstep {
                continue;
            }
            self.hash.push(&tel);
            let t = rel_ns as f64 * 1e-9;
            let row = Row {
                t,
                truth,
                out: Outputs {
                    joints: JointCommand::zeroed(),
                    thrust: ThrustCommand::zeroed(),
                    grf,
                    telemetry: tel,
                },
            };
            self.summary.push(&row.record());
            self.last_row = Some((t, tel, truth));
            self.note_hold(t, &tel);
            if !self.walk_sent && t >= a.stand {
                self.seq += 1;
                let now = husky_runtime::monotonic_ns();
                let walk = operator(OperatorMode::Walk, a.vx, self.seq, now);
                ipc_types::send(&taps.op_pub, &walk)?;
                self.walk_sent = true;
            }
        }
        Ok(())
    }

    fn note_hold(&mut self, t: f64, tel: &ControllerTelemetry) {
        let mode = tel.mode();
        if mode == Some(ControllerMode::Hold) && self.prev_mode != Some(ControllerMode::Hold) {
            self.holds.push((t, tel.hold_reason));
            if self.tty {
                crate::errln!();
            }
            crate::errln!(
                "husky run: t {t:.2} s: the controller holds ({})",
                hold_reason::describe(tel.hold_reason)
            );
        }
        self.prev_mode = mode;
    }

    /// The live line, twice a second: in place on a terminal, one line each otherwise.
    fn live_line(&mut self) {
        if Instant::now() < self.next_line {
            return;
        }
        let Some((t, tel, truth)) = &self.last_row else {
            return;
        };
        self.next_line += Duration::from_millis(500);
        let p99 = |s: &Option<NodeStatus>| {
            s.map_or("-".to_string(), |s| {
                format!("{:.0}", s.period_ns[1] as f64 / 1e3)
            })
        };
        let line = format!(
            "t {:6.2} s  {:<8}  speed {:6.3} m/s  v_w {:5.3} m/s  loop p99 us: controller {} plant {}",
            t,
            tel.mode().map_or("?", |m| m.name()),
            truth.velocity[0],
            tel.v_w[0],
            p99(&self.ctrl_st),
            p99(&self.plant_st)
        );
        if self.tty {
            crate::err!("\r{line}   ");
        } else {
            crate::errln!("{line}");
        }
    }
}
