//! Latency of the robot's command and attitude paths, measured inside `husky robot-sim` when
//! `husky run --hil` asks for it (`--latency-out FILE`; docs/hil.md, "Latency").
//!
//! Three paths, each from a stamp to the moment the simulated robot acts on the value:
//!
//! 1. **JointCommand -> drive target**: from the instant a target stands for to the SYNC at
//!    which a simulated drive actuates the RPDO carrying it (CiA 402 CSP: a synchronous RPDO
//!    takes effect at the next SYNC). The CAN driver sends a moving joint's command brought
//!    forward to its cycle's instant along the command's velocity (`q + qd age`, the age at
//!    most a cycle; can-driver master docs, "Targets at the SYNC"), so a target stands for the
//!    commanded trajectory at `stamp + age`. Per bus, the targets of the bus's drives, in
//!    counts, are matched to the commands' positions and velocities converted with each
//!    drive's scaling (as the CAN driver converts them): a command matches when one age in
//!    `0..=`[`MAX_AGE_NS`] brings every joint of the bus to its target within
//!    [`FIT_COUNTS`]; the age comes from the bus's fastest joint. On a steady ramp several
//!    consecutive commands match, each with its own age, and all name the same instant (to
//!    within [`INSTANT_TOL_NS`], else `ambiguous`); the newest command's is taken. A bus whose
//!    joints all stand still (none moves [`FIT_COUNTS`] in [`MAX_AGE_NS`]) has no age to find:
//!    its targets are matched to the commands' positions exactly, and the latency counts from
//!    the stamp of the run's first command, as path 3's values do.
//! 2. **Attitude -> tick**: the simulated Pixhawk's ATTITUDE_QUATERNION (the time it went to
//!    the socket) to the end of the first controller tick that stepped on a BodyState carrying
//!    that attitude (the tick's stamp plus its `compute_ns`; the tick names its BodyState by
//!    stamp, `ControllerTelemetry::body_stamp_ns`). The BodyState the bridge publishes is matched
//!    to the sent quaternion by value.
//! 3. **ThrustCommand -> fan setpoint**: the command's header stamp to the simulated Pixhawk's
//!    decoding of the thrust message that carries it (its commanded thrust, before the fan lag),
//!    matched by value.
//!
//! Path 3 (and path 1 on a bus standing still) measures the latency of a commanded value: from the
//! first command that carries it to the robot's acting on it. The controller holds values over
//! several ticks (its thrust changes with each new BodyState, at 250 Hz, so about every 8th
//! command), and the CAN driver (500 Hz) and the bridge (100 Hz) forward the newest command when
//! they run: a value is matched to the one run of consecutive commands that carries it, and the
//! latency counts from the run's first command. It includes the wait for the driver's or the
//! bridge's next cycle where the value lived long enough to wait (a value replaced before the next
//! cycle is never sent: it has no latency). A value that two separate runs in the ring share, or a
//! run that may have begun before the ring's oldest entry, is `ambiguous` and left out. Path 2
//! matches each BodyState to the one sent quaternion of its value (several: `ambiguous`). An
//! arrival that matches nothing is `unmatched` (Hold targets, the drives' own hold, a value older
//! than the ring), a later arrival of a value already counted (the CAN driver resends a standing
//! joint's target every cycle, the bridge its newest thrust) `repeated`. Only the first arrival is
//! a latency.
//!
//! Everything is preallocated at start: the rings of recent commands and the histograms (fixed
//! [`BIN_NS`] bins up to [`BINS`] x [`BIN_NS`] = 100 ms, and an overflow bin). Recording and
//! matching never allocate, log or block; the report is built and written once, at exit.

use husky_can_driver::units::JointScaling;
use ipc_types::{BodyState, ControllerTelemetry, JOINTS, JointCommand, JointMode, THRUSTERS};
use ipc_types::{Message, ThrustCommand};
use serde::{Deserialize, Serialize};

/// Histogram bin width, ns.
pub const BIN_NS: u64 = 10_000;
/// Bins (with [`BIN_NS`]: up to 100 ms; beyond, the overflow bin).
pub const BINS: usize = 10_000;
/// Recent commands kept for matching (at 2 kHz: 256 ms).
pub const COMMAND_RING: usize = 512;
/// Recent attitudes sent and BodyStates seen (at 250 Hz: 1 s).
pub const ATTITUDE_RING: usize = 256;
/// Two thrusts are the same value within this, N (the PX4 path carries an f32 actuator value:
/// its rounding is about 1e-6 N).
pub const THRUST_TOL_N: f64 = 1e-4;
/// Two quaternion components are the same within this (the attitude crosses MAVLink as f32).
pub const QUAT_TOL: f64 = 1e-6;
/// The longest a command is brought forward, as path 1 searches it: two cycles of the shipped
/// 500 Hz bus (the CAN driver stops at one).
pub const MAX_AGE_NS: u64 = 4_000_000;
/// A command's extrapolation and a target agree within this, counts (the command's and the
/// target's rounding, and the age's from the fastest joint: 1 count at most).
pub const FIT_COUNTS: f64 = 1.5;
/// The instants the matching commands name agree within this, ns, or within the time the
/// bus's fastest joint takes to move 2 [`FIT_COUNTS`] (the counts' rounding, in time).
pub const INSTANT_TOL_NS: u64 = 50_000;

/// A fixed-bin latency histogram (module docs).
#[derive(Debug, Clone)]
pub struct Histogram {
    bins: Box<[u32]>,
    overflow: u64,
    count: u64,
    max_ns: u64,
}

impl Default for Histogram {
    fn default() -> Self {
        Self {
            bins: vec![0; BINS].into_boxed_slice(),
            overflow: 0,
            count: 0,
            max_ns: 0,
        }
    }
}

impl Histogram {
    /// Adds one latency, ns. Never allocates.
    pub fn record(&mut self, ns: u64) {
        let i = (ns / BIN_NS) as usize;
        match self.bins.get_mut(i) {
            Some(b) => *b = b.saturating_add(1),
            None => self.overflow += 1,
        }
        self.count += 1;
        self.max_ns = self.max_ns.max(ns);
    }

    /// Samples recorded.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The upper edge of the bin holding quantile `q` (at most the maximum), us.
    fn quantile_us(&self, q: f64) -> f64 {
        if self.count == 0 {
            return 0.0;
        }
        let rank = ((q * self.count as f64).ceil() as u64).clamp(1, self.count);
        let mut seen = 0u64;
        for (i, b) in self.bins.iter().enumerate() {
            seen += u64::from(*b);
            if seen >= rank {
                let edge = (i as u64 + 1) * BIN_NS;
                return edge.min(self.max_ns) as f64 * 1e-3;
            }
        }
        self.max_ns as f64 * 1e-3
    }

    /// p50, p99 and the maximum.
    pub fn figures(&self) -> Figures {
        Figures {
            count: self.count,
            p50_us: self.quantile_us(0.50),
            p99_us: self.quantile_us(0.99),
            max_us: self.max_ns as f64 * 1e-3,
        }
    }
}

/// One path's latency: p50 and p99 to the [`BIN_NS`] bin (its upper edge, at most the
/// maximum), the maximum exact.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Figures {
    /// Latencies measured.
    pub count: u64,
    /// Median, us.
    pub p50_us: f64,
    /// 99th percentile, us.
    pub p99_us: f64,
    /// Largest, us.
    pub max_us: f64,
}

/// One path's report: the figures and how the arrivals matched (module docs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PathReport {
    /// The latency of every uniquely matched first arrival.
    pub latency: Figures,
    /// Arrivals that matched several commands (left out).
    pub ambiguous: u64,
    /// Arrivals that matched none.
    pub unmatched: u64,
    /// Arrivals of a command already counted.
    pub repeated: u64,
}

/// What `husky robot-sim --latency-out` writes at exit, and `husky run --hil` prints.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LatencyReport {
    /// Path 1: JointCommand stamp -> the RPDO's target actuated at a simulated drive's SYNC.
    pub joint_command_to_drive: PathReport,
    /// Path 2: ATTITUDE_QUATERNION sent -> BodyState -> the controller tick that used it.
    pub attitude_to_tick: PathReport,
    /// Path 3: ThrustCommand stamp -> the simulated Pixhawk's decoded thrust setpoint.
    pub thrust_command_to_fan: PathReport,
    /// Histogram bin width, us.
    pub bin_us: f64,
}

impl LatencyReport {
    /// The three paths with their names, as printed.
    pub fn paths(&self) -> [(&'static str, &PathReport); 3] {
        [
            (
                "JointCommand -> RPDO -> drive target (SYNC)",
                &self.joint_command_to_drive,
            ),
            (
                "ATTITUDE_QUATERNION -> BodyState -> tick",
                &self.attitude_to_tick,
            ),
            (
                "ThrustCommand -> Pixhawk thrust setpoint",
                &self.thrust_command_to_fan,
            ),
        ]
    }

    /// The table `husky run --hil` prints under its summary.
    pub fn table(&self) -> String {
        let mut s = format!(
            "{:<46} {:>7} {:>9} {:>9} {:>9} {:>9} {:>9}\n",
            "latency (us, p50/p99 to the 10 us bin)",
            "count",
            "p50",
            "p99",
            "max",
            "ambig",
            "unmatch"
        );
        for (name, p) in self.paths() {
            let f = p.latency;
            s += &format!(
                "{:<46} {:>7} {:>9.0} {:>9.0} {:>9.0} {:>9} {:>9}\n",
                name, f.count, f.p50_us, f.p99_us, f.max_us, p.ambiguous, p.unmatched
            );
        }
        s
    }
}

/// The command a value stands for: of the commands in `ring` that `pred` accepts, which must be
/// one run of consecutive commands, the first (when the controller first asked for the value).
/// `Ok(None)`: none; `Err`: two runs, or a run that may have begun before the ring's oldest entry.
fn first_of_run<T: Copy>(
    ring: &Ring<T>,
    mut pred: impl FnMut(&T) -> bool,
) -> Result<Option<T>, ()> {
    let mut first = None;
    let mut ended = false;
    let mut at_oldest = false;
    for (i, x) in ring.newest_first().enumerate() {
        if pred(x) {
            if ended {
                return Err(());
            }
            first = Some(*x);
            at_oldest = i + 1 == ring.buf.len();
        } else if first.is_some() {
            ended = true;
        }
    }
    if at_oldest { Err(()) } else { Ok(first) }
}

/// A fixed-capacity ring, newest first on iteration.
#[derive(Debug, Clone)]
struct Ring<T> {
    buf: Box<[T]>,
    head: usize,
    len: usize,
}

impl<T: Copy> Ring<T> {
    fn new(cap: usize, fill: T) -> Self {
        Self {
            buf: vec![fill; cap].into_boxed_slice(),
            head: 0,
            len: 0,
        }
    }
    fn push(&mut self, v: T) {
        let cap = self.buf.len();
        self.buf[self.head] = v;
        self.head = (self.head + 1) % cap;
        self.len = (self.len + 1).min(cap);
    }
    fn newest_first(&self) -> impl Iterator<Item = &T> {
        let cap = self.buf.len();
        (0..self.len).map(move |i| &self.buf[(self.head + cap - 1 - i) % cap])
    }
}

/// The unique item of `it` that `pred` accepts: `Ok(Some)`, none: `Ok(None)`, several: `Err`.
fn unique<'a, T: 'a>(
    it: impl Iterator<Item = &'a T>,
    mut pred: impl FnMut(&T) -> bool,
) -> Result<Option<&'a T>, ()> {
    let mut found = None;
    for x in it {
        if pred(x) {
            if found.is_some() {
                return Err(());
            }
            found = Some(x);
        }
    }
    Ok(found)
}

#[derive(Debug, Clone, Copy)]
struct JointEntry {
    stamp_ns: u64,
    /// Per joint: the target in counts as the CAN driver converts it (i32::MIN: no drive).
    counts: [i32; JOINTS],
    /// Per joint: the commanded velocity, counts/s (0: no drive).
    rate: [f64; JOINTS],
}

impl JointEntry {
    /// The age that brings this command to `targets` along its velocities, and the fastest
    /// joint's rate (module docs, path 1): `Some(None)` when no joint of the bus moves enough
    /// to tell an age (a match of the positions alone), `None` when no age in range fits every
    /// joint.
    fn age_to(
        &self,
        targets: impl Iterator<Item = (usize, i32)> + Clone,
    ) -> Option<Option<(f64, f64)>> {
        let max_age = MAX_AGE_NS as f64 * 1e-9;
        let fastest = targets
            .clone()
            .map(|(j, _)| j)
            .max_by(|a, b| self.rate[*a].abs().total_cmp(&self.rate[*b].abs()))?;
        let r = self.rate[fastest];
        if r.abs() * max_age < FIT_COUNTS {
            let still = targets.clone().all(|(j, t)| self.counts[j] == t);
            return still.then_some(None);
        }
        let t_fast = targets.clone().find(|(j, _)| *j == fastest)?.1;
        let age = (f64::from(t_fast) - f64::from(self.counts[fastest])) / r;
        let tol = FIT_COUNTS / r.abs();
        if !(-tol..=max_age + tol).contains(&age) {
            return None;
        }
        let age = age.clamp(0.0, max_age);
        let fits = targets.clone().all(|(j, t)| {
            (f64::from(t) - f64::from(self.counts[j]) - self.rate[j] * age).abs() <= FIT_COUNTS
        });
        fits.then_some(Some((age, r.abs())))
    }
}

#[derive(Debug, Clone, Copy)]
struct ThrustEntry {
    seq: u64,
    stamp_ns: u64,
    thrust: [f64; THRUSTERS],
}

#[derive(Debug, Clone, Copy)]
struct SentEntry {
    id: u64,
    sent_ns: u64,
    q: [f64; 4],
}

#[derive(Debug, Clone, Copy)]
struct BodyEntry {
    stamp_ns: u64,
    id: u64,
    sent_ns: u64,
}

#[derive(Debug, Clone, Default)]
struct Path {
    hist: Histogram,
    ambiguous: u64,
    unmatched: u64,
    repeated: u64,
}

impl Path {
    fn report(&self) -> PathReport {
        PathReport {
            latency: self.hist.figures(),
            ambiguous: self.ambiguous,
            unmatched: self.unmatched,
            repeated: self.repeated,
        }
    }
}

/// The three paths' bookkeeping (module docs). Everything preallocated in [`Probe::new`].
#[derive(Debug, Clone)]
pub struct Probe {
    scaling: [Option<JointScaling>; JOINTS],
    joint_ring: Ring<JointEntry>,
    /// Per bus: the instant the newest counted target stood for.
    joint_last_at: Vec<Option<u64>>,
    joint: Path,
    thrust_ring: Ring<ThrustEntry>,
    thrust_last: u64,
    thrust: Path,
    sent_ring: Ring<SentEntry>,
    sent_id: u64,
    body_ring: Ring<BodyEntry>,
    body_last_stamp: u64,
    body_last_id: u64,
    attitude: Path,
}

impl Probe {
    /// For `buses` buses of drives; `scaling[j]`: the scaling of joint j's drive (None: none).
    pub fn new(scaling: [Option<JointScaling>; JOINTS], buses: usize) -> Self {
        Self {
            scaling,
            joint_ring: Ring::new(
                COMMAND_RING,
                JointEntry {
                    stamp_ns: 0,
                    counts: [i32::MIN; JOINTS],
                    rate: [0.0; JOINTS],
                },
            ),
            joint_last_at: vec![None; buses],
            joint: Path::default(),
            thrust_ring: Ring::new(
                COMMAND_RING,
                ThrustEntry {
                    seq: 0,
                    stamp_ns: 0,
                    thrust: [0.0; THRUSTERS],
                },
            ),
            thrust_last: 0,
            thrust: Path::default(),
            sent_ring: Ring::new(
                ATTITUDE_RING,
                SentEntry {
                    id: 0,
                    sent_ns: 0,
                    q: [0.0; 4],
                },
            ),
            sent_id: 0,
            body_ring: Ring::new(
                ATTITUDE_RING,
                BodyEntry {
                    stamp_ns: 0,
                    id: 0,
                    sent_ns: 0,
                },
            ),
            body_last_stamp: 0,
            body_last_id: 0,
            attitude: Path::default(),
        }
    }

    /// A JointCommand published by the controller. Only Track commands carry targets.
    pub fn joint_command(&mut self, c: &JointCommand) {
        if c.validate().is_err() || c.mode() != Some(JointMode::Track) {
            return;
        }
        let mut counts = [i32::MIN; JOINTS];
        let mut rate = [0.0; JOINTS];
        for (j, s) in self.scaling.iter().enumerate() {
            if let Some(s) = s {
                counts[j] = s.rad_to_counts(c.position[j]).unwrap_or(i32::MIN);
                rate[j] = s.rad_per_s_to_counts_per_s(c.velocity[j]);
            }
        }
        self.joint_ring.push(JointEntry {
            stamp_ns: c.header.stamp_ns,
            counts,
            rate,
        });
    }

    /// At `now_ns` a SYNC on bus `bus` actuated the RPDOs of its drives, whose targets are
    /// `targets` (joint, counts).
    pub fn drive_targets(
        &mut self,
        bus: usize,
        targets: impl Iterator<Item = (usize, i32)> + Clone,
        now_ns: u64,
    ) {
        // The newest command that fits names the instant; every other that fits must agree.
        let mut newest: Option<(u64, bool)> = None;
        let (mut lo, mut hi) = (u64::MAX, 0u64);
        let mut tol = INSTANT_TOL_NS;
        let mut at_oldest = false;
        for (i, e) in self.joint_ring.newest_first().enumerate() {
            if e.stamp_ns > now_ns {
                continue;
            }
            let Some(age) = e.age_to(targets.clone()) else {
                continue;
            };
            let Some((age, rate)) = age else {
                // Standing still: the positions alone, from the run's first command.
                newest.get_or_insert((e.stamp_ns, true));
                continue;
            };
            let at = e.stamp_ns + (age * 1e9).round() as u64;
            tol = tol.max((2.0 * FIT_COUNTS / rate * 1e9) as u64);
            newest.get_or_insert((at, false));
            lo = lo.min(at);
            hi = hi.max(at);
            at_oldest |= i + 1 == self.joint_ring.buf.len();
        }
        let m = match newest {
            None => Ok(None),
            Some((_, true)) => first_of_run(&self.joint_ring, |e| {
                e.stamp_ns <= now_ns && targets.clone().all(|(j, t)| e.counts[j] == t)
            })
            .map(|m| m.map(|e| e.stamp_ns)),
            Some((at, false)) if hi - lo <= tol && !at_oldest => Ok(Some(at)),
            Some(_) => Err(()),
        };
        match m {
            Err(()) => self.joint.ambiguous += 1,
            Ok(None) => self.joint.unmatched += 1,
            // The same instant again: the driver resent a target (a joint standing still).
            Ok(Some(at)) if self.joint_last_at[bus] == Some(at) => self.joint.repeated += 1,
            Ok(Some(at)) => {
                self.joint_last_at[bus] = Some(at);
                self.joint.hist.record(now_ns.saturating_sub(at));
            }
        }
    }

    /// A ThrustCommand published by the controller (armed ones: the bridge sends zero else).
    pub fn thrust_command(&mut self, c: &ThrustCommand) {
        if c.validate().is_err() || c.armed != 1 {
            return;
        }
        self.thrust_ring.push(ThrustEntry {
            seq: c.header.seq,
            stamp_ns: c.header.stamp_ns,
            thrust: c.thrust_n,
        });
    }

    /// At `now_ns` the simulated Pixhawk decoded a thrust message to `thrust` (N per fan).
    /// All zero (disarmed, idle) carries no command's value and is not counted.
    pub fn thrust_decoded(&mut self, thrust: [f64; THRUSTERS], now_ns: u64) {
        if thrust.iter().all(|t| *t == 0.0) {
            return;
        }
        let m = first_of_run(&self.thrust_ring, |e| {
            e.stamp_ns <= now_ns
                && e.thrust
                    .iter()
                    .zip(&thrust)
                    .all(|(a, b)| (a - b).abs() <= THRUST_TOL_N)
        });
        match m {
            Err(()) => self.thrust.ambiguous += 1,
            Ok(None) => self.thrust.unmatched += 1,
            Ok(Some(e)) if e.seq <= self.thrust_last => self.thrust.repeated += 1,
            Ok(Some(e)) => {
                self.thrust_last = e.seq;
                self.thrust.hist.record(now_ns - e.stamp_ns);
            }
        }
    }

    /// At `now_ns` the simulated Pixhawk sent an ATTITUDE_QUATERNION of orientation `q`
    /// (ours: `[w, x, y, z]`, body to world).
    pub fn attitude_sent(&mut self, q: [f64; 4], now_ns: u64) {
        self.sent_id += 1;
        self.sent_ring.push(SentEntry {
            id: self.sent_id,
            sent_ns: now_ns,
            q,
        });
    }

    /// A BodyState the bridge published: matched to the attitude it carries.
    pub fn body_state(&mut self, b: &BodyState) {
        let q = b.orientation;
        let close = |e: &SentEntry, sign: f64| {
            e.q.iter()
                .zip(&q)
                .all(|(a, b)| (a - sign * b).abs() <= QUAT_TOL)
        };
        match unique(self.sent_ring.newest_first(), |e| {
            e.sent_ns <= b.header.stamp_ns && (close(e, 1.0) || close(e, -1.0))
        }) {
            Err(()) => self.attitude.ambiguous += 1,
            Ok(None) => self.attitude.unmatched += 1,
            Ok(Some(e)) => {
                let (id, sent_ns) = (e.id, e.sent_ns);
                self.body_ring.push(BodyEntry {
                    stamp_ns: b.header.stamp_ns,
                    id,
                    sent_ns,
                });
            }
        }
    }

    /// A controller tick's telemetry: the first tick on a BodyState carrying a new attitude
    /// ends that attitude's path.
    pub fn telemetry(&mut self, t: &ControllerTelemetry) {
        let s = t.body_stamp_ns;
        if s == 0 || s == self.body_last_stamp {
            return;
        }
        self.body_last_stamp = s;
        // BodyStates without a unique attitude were counted when they arrived.
        let Some(e) = self.body_ring.newest_first().find(|e| e.stamp_ns == s) else {
            return;
        };
        if e.id <= self.body_last_id {
            // Republished with newer IMU data: the attitude was counted with its first tick.
            self.attitude.repeated += 1;
            return;
        }
        self.body_last_id = e.id;
        let end = t.header.stamp_ns + t.compute_ns;
        self.attitude.hist.record(end.saturating_sub(e.sent_ns));
    }

    /// The report (allocation-free; call at exit).
    pub fn report(&self) -> LatencyReport {
        LatencyReport {
            joint_command_to_drive: self.joint.report(),
            attitude_to_tick: self.attitude.report(),
            thrust_command_to_fan: self.thrust.report(),
            bin_us: BIN_NS as f64 * 1e-3,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_quantiles_are_bin_edges_capped_by_the_maximum() {
        let mut h = Histogram::default();
        for us in 1..=100u64 {
            h.record(us * 1000 + 1);
        }
        let f = h.figures();
        assert_eq!(f.count, 100);
        assert_eq!(f.p50_us, 60.0); // 50 001 ns lies in the bin [50, 60) us
        assert_eq!(f.p99_us, 100.0);
        assert_eq!(f.max_us, 100.001);
        h.record(1_000_000_000); // beyond the bins: the overflow bin, and the maximum
        assert_eq!(h.figures().max_us, 1e6);
        assert!(h.figures().p99_us <= h.figures().max_us);
    }

    #[test]
    fn joint_targets_match_uniquely_once() {
        let s = JointScaling::new(4096, 10.0, 1, 0, 1000);
        let mut scaling = [None; JOINTS];
        scaling[0] = Some(s);
        let mut p = Probe::new(scaling, 1);
        let mut c = JointCommand::zeroed();
        c.header = ipc_types::Header::new(ipc_types::Source::Software, 7, 0, 0);
        c.mode = JointMode::Track as u32;
        c.validate().expect("a valid command");
        for k in 1..=3u64 {
            c.header.seq = k;
            c.header.stamp_ns = k * 500_000;
            c.position[0] = 0.1 * k as f64;
            p.joint_command(&c);
        }
        let t2 = s.rad_to_counts(0.2).unwrap();
        p.drive_targets(0, [(0usize, t2)].into_iter(), 2_000_000);
        p.drive_targets(0, [(0usize, t2)].into_iter(), 4_000_000); // resent: not counted again
        p.drive_targets(0, [(0usize, 12345)].into_iter(), 4_000_000);
        // A fourth command with the target of the third: the run of the two counts from the
        // third, when the value was first asked for.
        c.header.seq = 4;
        c.header.stamp_ns = 2_000_000;
        c.position[0] = 0.3;
        p.joint_command(&c);
        p.drive_targets(
            0,
            [(0usize, s.rad_to_counts(0.3).unwrap())].into_iter(),
            6_000_000,
        );
        // A fifth with the target of the first: two runs carry it, it is ambiguous.
        c.header.seq = 5;
        c.header.stamp_ns = 2_500_000;
        c.position[0] = 0.1;
        p.joint_command(&c);
        p.drive_targets(
            0,
            [(0usize, s.rad_to_counts(0.1).unwrap())].into_iter(),
            7_000_000,
        );
        let r = p.report().joint_command_to_drive;
        assert_eq!(r.latency.count, 2);
        assert_eq!(r.latency.max_us, 4500.0);
        assert_eq!(r.latency.p50_us, 1010.0); // 1 ms lies in the bin [1000, 1010) us
        assert_eq!((r.repeated, r.unmatched, r.ambiguous), (1, 1, 1));
    }

    /// Commands on a ramp at 2 kHz, and targets the way the CAN driver makes them: a command
    /// brought forward to the cycle's instant along its velocity. The latency counts from that
    /// instant, whichever of the ramp's commands the driver happened to take; a target off the
    /// ramp matches nothing.
    #[test]
    fn moving_targets_count_from_the_instant_they_stand_for() {
        // The shipped drives' units: 2^17 counts a turn, 9:1.
        let s = JointScaling::new(131_072, 9.0, 1, 0, 0);
        let mut scaling = [None; JOINTS];
        scaling[0] = Some(s);
        scaling[1] = Some(s);
        let mut p = Probe::new(scaling, 1);
        let mut c = JointCommand::zeroed();
        c.header = ipc_types::Header::new(ipc_types::Source::Software, 7, 0, 0);
        c.mode = JointMode::Track as u32;
        let (w0, w1) = (2.0, -0.5);
        c.velocity[0] = w0;
        c.velocity[1] = w1;
        let at = |t: f64| (0.3 + w0 * t, -0.2 + w1 * t);
        for k in 1..=40u64 {
            let t = k as f64 * 0.5e-3;
            c.header.seq = k;
            c.header.stamp_ns = k * 500_000;
            (c.position[0], c.position[1]) = at(t);
            c.validate().expect("a valid command");
            p.joint_command(&c);
        }
        // The driver's cycle at 10.3 ms took command 20 (10.0 ms) and brought it 0.3 ms on;
        // the drives actuate it at 12.3 ms: 2.0 ms after the instant it stands for.
        let target = |k: u64, age_s: f64| {
            let (a, b) = at(k as f64 * 0.5e-3);
            // As the CAN driver: the command's counts, brought forward, rounded.
            let f = |q: f64, w: f64| {
                let c = f64::from(s.rad_to_counts(q).expect("in range"));
                (c + s.rad_per_s_to_counts_per_s(w) * age_s).round() as i32
            };
            [(0usize, f(a, w0)), (1usize, f(b, w1))]
        };
        p.drive_targets(0, target(20, 0.3e-3).into_iter(), 12_300_000);
        // The next cycle, at 12.3 ms, took command 23 (11.5 ms) and brought it 0.8 ms on; the
        // drives actuate it at 14.3 ms.
        p.drive_targets(0, target(23, 0.8e-3).into_iter(), 14_300_000);
        // Resent unchanged: not counted again.
        p.drive_targets(0, target(23, 0.8e-3).into_iter(), 16_300_000);
        // Off the ramp by 50 counts on one joint: no command fits.
        let mut off = target(30, 0.2e-3);
        off[1].1 += 50;
        p.drive_targets(0, off.into_iter(), 17_300_000);
        let r = p.report().joint_command_to_drive;
        assert_eq!((r.repeated, r.unmatched, r.ambiguous), (1, 1, 0));
        assert_eq!(r.latency.count, 2);
        // Both 2.0 ms, to within a count of the fastest joint in time (at 2 rad/s: 3 us).
        assert!(
            (r.latency.max_us - 2000.0).abs() < 5.0,
            "{}",
            r.latency.max_us
        );
        assert!((1990.0..=2010.0).contains(&r.latency.p50_us));
    }

    #[test]
    fn attitude_ends_at_the_first_tick_on_it() {
        let mut p = Probe::new([None; JOINTS], 0);
        let q = [0.9, 0.1, -0.3, 0.2];
        p.attitude_sent([1.0, 0.0, 0.0, 0.0], 1_000_000);
        p.attitude_sent(q, 5_000_000);
        let mut b = BodyState::zeroed();
        b.orientation = q.map(|x| -f64::from(x as f32)); // the same rotation, through f32
        b.header.stamp_ns = 5_200_000;
        p.body_state(&b);
        let mut t = ControllerTelemetry::zeroed();
        t.body_stamp_ns = 5_200_000;
        t.header.stamp_ns = 5_500_000;
        t.compute_ns = 100_000;
        p.telemetry(&t);
        t.header.stamp_ns = 6_000_000; // the next tick on the same sample: not a new arrival
        p.telemetry(&t);
        let r = p.report().attitude_to_tick;
        assert_eq!(r.latency.count, 1);
        assert_eq!(r.latency.max_us, 600.0);
    }
}
