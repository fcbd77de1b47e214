//! What the machine did to the loops over a run: the controller's and the plant's NodeStatus
//! windows, gathered by `husky run` (`loops` in `--json` and `summary.json`, a warning when the
//! loops did not keep their rate).
//!
//! In real time on a loaded machine the summary's figures are the machine's as much as the
//! controller's (docs/hil.md, "Stalls in the recording"): across recorded hardware-path runs
//! the cone share rose with the controller's missed deadlines and with robot-sim's caught-up
//! ticks. A run now says how its loops fared, so two runs can be told apart without a
//! recording.

use ipc_types::NodeStatus;
use serde::Serialize;

/// A real-time run whose loops overran more than this share of their ticks is flagged.
pub const OVERRUN_WARN: f64 = 0.001;
/// A simulated robot that caught up more than this share of its physics ticks (a wake late
/// by more than half a tick) is flagged.
pub const CAUGHT_UP_WARN: f64 = 0.01;

/// One node's loop over a run (module docs). Percentiles are of NodeStatus's 1 s windows.
#[derive(Debug, Clone, Default, Serialize)]
pub struct LoopStats {
    /// The node (`controller`, `plant-sim`, `robot-sim`).
    pub node: String,
    /// Status windows seen.
    pub windows: u64,
    /// Ticks since the node's start (its newest status).
    pub ticks: u64,
    /// Deadline overruns since the node's start.
    pub overruns: u64,
    /// The worst window's p99 of the tick period, us.
    pub period_p99_us_worst: f64,
    /// The largest tick period, us.
    pub period_max_us: f64,
    /// The median of the windows' p50 of the compute time, us.
    pub compute_p50_us_median: f64,
    /// The worst window's p99 of the compute time, us.
    pub compute_p99_us_worst: f64,
    /// The largest compute time, us.
    pub compute_max_us: f64,
    /// robot-sim only: physics ticks stepped as catch-ups after a late wake.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ticks_caught_up: Option<u64>,
    /// robot-sim only: physics ticks of wall time given up in long stalls.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ticks_slipped: Option<u64>,
    /// robot-sim only: physics ticks stepped.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sim_ticks: Option<u64>,
    #[serde(skip)]
    last_seq: Option<u64>,
    #[serde(skip)]
    compute_p50s: Vec<u64>,
}

impl LoopStats {
    /// Takes `s` if it is a status not taken yet.
    pub fn take(&mut self, s: &NodeStatus) {
        if self.last_seq == Some(s.header.seq) {
            return;
        }
        self.last_seq = Some(s.header.seq);
        if self.node != s.node() {
            self.node = s.node().to_string();
        }
        self.ticks = s.ticks;
        self.overruns = s.overruns;
        let us = |ns: u64| ns as f64 / 1e3;
        // A window with no ticks yet (the node's start) says nothing.
        if s.period_ns[0] > 0 {
            self.windows += 1;
            self.period_p99_us_worst = self.period_p99_us_worst.max(us(s.period_ns[1]));
            self.period_max_us = self.period_max_us.max(us(s.period_ns[3]));
            self.compute_p99_us_worst = self.compute_p99_us_worst.max(us(s.compute_ns[1]));
            self.compute_max_us = self.compute_max_us.max(us(s.compute_ns[3]));
            self.compute_p50s.push(s.compute_ns[0]);
        }
        self.ticks_caught_up = s.counter("ticks_caught_up");
        self.ticks_slipped = s.counter("ticks_slipped");
        self.sim_ticks = s.counter("sim_ticks");
    }

    /// Sets the median of the windows' compute p50 (once, before reporting).
    pub fn finish(&mut self) {
        if self.compute_p50s.is_empty() {
            return;
        }
        let mid = self.compute_p50s.len() / 2;
        let (_, m, _) = self.compute_p50s.select_nth_unstable(mid);
        self.compute_p50_us_median = *m as f64 / 1e3;
    }

    /// Overruns per tick (0 before a tick).
    pub fn overrun_share(&self) -> f64 {
        if self.ticks == 0 {
            0.0
        } else {
            self.overruns as f64 / self.ticks as f64
        }
    }

    /// robot-sim's caught-up physics ticks per physics tick, if it reports them.
    pub fn caught_up_share(&self) -> Option<f64> {
        match (self.ticks_caught_up, self.sim_ticks) {
            (Some(c), Some(t)) if t > 0 => Some(c as f64 / t as f64),
            _ => None,
        }
    }

    /// What about this loop says the machine did not keep its rate, if anything.
    pub fn trouble(&self) -> Option<String> {
        let mut parts = Vec::new();
        if self.overrun_share() > OVERRUN_WARN {
            parts.push(format!(
                "{} of {} ticks overran ({:.2} %)",
                self.overruns,
                self.ticks,
                100.0 * self.overrun_share()
            ));
        }
        if let Some(c) = self.caught_up_share().filter(|c| *c > CAUGHT_UP_WARN) {
            parts.push(format!(
                "{:.1} % of its physics ticks caught up after a late wake",
                100.0 * c
            ));
        }
        (!parts.is_empty()).then(|| format!("{}: {}", self.node, parts.join(", ")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::{Counter, Message};

    fn status(seq: u64, p50_compute_us: u64, ticks: u64, overruns: u64) -> NodeStatus {
        let mut s = NodeStatus::zeroed();
        s.header.seq = seq;
        s.set_node("robot-sim");
        s.period_ns = [500_000, 900_000, 1_500_000, 2_000_000];
        s.compute_ns = [p50_compute_us * 1000, 700_000, 900_000, 3_000_000];
        s.ticks = ticks;
        s.overruns = overruns;
        s.counters[0] = Counter::new("ticks_caught_up", ticks / 5);
        s.counters[1] = Counter::new("sim_ticks", ticks);
        s
    }

    #[test]
    fn windows_are_taken_once_and_the_worst_and_median_kept() {
        let mut l = LoopStats::default();
        l.take(&status(1, 100, 2000, 1));
        l.take(&status(1, 100, 2000, 1));
        l.take(&status(2, 300, 4000, 2));
        l.take(&status(3, 200, 6000, 3));
        l.finish();
        assert_eq!(l.windows, 3);
        assert_eq!(l.compute_p50_us_median, 200.0);
        assert_eq!(l.compute_max_us, 3000.0);
        assert_eq!(l.period_p99_us_worst, 900.0);
        assert_eq!((l.ticks, l.overruns), (6000, 3));
        assert_eq!(l.caught_up_share(), Some(0.2));
        // 3 in 6000 overran (0.05 %, not flagged); 20 % caught up (flagged).
        let t = l.trouble().expect("flagged");
        assert!(t.starts_with("robot-sim: 20.0 % of its physics"), "{t}");
    }

    #[test]
    fn a_loop_that_kept_its_rate_is_not_flagged() {
        let mut s = status(1, 50, 20_000, 0);
        s.counters[0] = Counter::new("ticks_caught_up", 10);
        let mut l = LoopStats::default();
        l.take(&s);
        assert_eq!(l.trouble(), None);
        s.header.seq = 2;
        s.overruns = 100;
        l.take(&s);
        assert!(
            l.trouble()
                .expect("flagged")
                .contains("100 of 20000 ticks overran")
        );
    }
}
