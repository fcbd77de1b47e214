//! The absolute-deadline cycle (docs/architecture.md, "Time").
//!
//! Deadlines lie on a fixed grid `start + k * period` of `CLOCK_MONOTONIC`, and the thread sleeps
//! with `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)` until the next one, so the time spent
//! computing never shifts the grid (a relative sleep would drift by the compute time every tick).
//! A tick that runs past the next deadline is an overrun: the cycle skips every deadline already
//! in the past and waits for the first one in the future. It never runs ticks back to back to
//! catch up: a burst of late commands is worse than a missed one.

use std::time::Duration;

use crate::RuntimeError;

const NS_PER_S: u64 = 1_000_000_000;

/// `CLOCK_MONOTONIC` now, ns: the clock of every `stamp_ns` in the stack.
pub fn monotonic_ns() -> u64 {
    husky_os::time::monotonic_ns()
}

/// What one wake-up of the cycle was.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// Ticks since the cycle started, from 0.
    pub index: u64,
    /// The deadline this tick was scheduled for, ns of `CLOCK_MONOTONIC`.
    pub deadline_ns: u64,
    /// When the thread actually woke, ns of `CLOCK_MONOTONIC`.
    pub wake_ns: u64,
    /// `wake_ns - deadline_ns` (scheduling latency), ns.
    pub lateness_ns: u64,
    /// Time since the previous wake, ns (0 on the first tick).
    pub period_ns: u64,
    /// Deadlines skipped just before this tick because the previous one overran.
    pub missed: u64,
    /// Overruns since the cycle started (ticks that ran past the next deadline).
    pub overruns: u64,
}

/// The deadline to sleep to, given the next deadline on the grid and the time now:
/// `(deadline, missed)`. When `now` is past `next`, the deadlines already gone are skipped.
///
/// ```
/// use husky_runtime::next_deadline;
/// assert_eq!(next_deadline(1_000, 900, 500), (1_000, 0)); // on time
/// assert_eq!(next_deadline(1_000, 2_100, 500), (2_500, 3)); // 1000, 1500, 2000 are gone
/// ```
pub fn next_deadline(next_ns: u64, now_ns: u64, period_ns: u64) -> (u64, u64) {
    if now_ns <= next_ns {
        (next_ns, 0)
    } else {
        let missed = (now_ns - next_ns) / period_ns + 1;
        (next_ns + missed * period_ns, missed)
    }
}

/// A periodic absolute-deadline timer on `CLOCK_MONOTONIC`.
#[derive(Debug, Clone)]
pub struct Cycle {
    period_ns: u64,
    next_ns: u64,
    last_wake_ns: Option<u64>,
    ticks: u64,
    overruns: u64,
    missed: u64,
}

impl Cycle {
    /// A cycle of `period` whose first deadline is one period from now.
    pub fn new(period: Duration) -> Result<Self, RuntimeError> {
        let now = monotonic_ns();
        let p = Self::check_period(period)?;
        Self::starting_at(period, now + p)
    }

    /// A cycle of `period` whose first deadline is `first_deadline_ns` (`CLOCK_MONOTONIC`):
    /// processes that should tick in phase start from a common deadline.
    pub fn starting_at(period: Duration, first_deadline_ns: u64) -> Result<Self, RuntimeError> {
        Ok(Self {
            period_ns: Self::check_period(period)?,
            next_ns: first_deadline_ns,
            last_wake_ns: None,
            ticks: 0,
            overruns: 0,
            missed: 0,
        })
    }

    fn check_period(period: Duration) -> Result<u64, RuntimeError> {
        let ns = period.as_nanos();
        if ns == 0 || ns > u128::from(3600 * NS_PER_S) {
            return Err(RuntimeError::Period { period_ns: ns });
        }
        Ok(ns as u64)
    }

    /// Sleeps until the next deadline and returns what the wake-up was. Allocation-free; the
    /// only blocking call is the sleep. After an overrun, sleeps to the first future deadline.
    pub fn wait(&mut self) -> Tick {
        let (deadline, missed) = next_deadline(self.next_ns, monotonic_ns(), self.period_ns);
        if missed > 0 {
            self.overruns += 1;
            self.missed += missed;
        }
        sleep_until(deadline);
        let wake = monotonic_ns();
        let tick = Tick {
            index: self.ticks,
            deadline_ns: deadline,
            wake_ns: wake,
            lateness_ns: wake.saturating_sub(deadline),
            period_ns: self.last_wake_ns.map_or(0, |w| wake.saturating_sub(w)),
            missed,
            overruns: self.overruns,
        };
        self.ticks += 1;
        self.last_wake_ns = Some(wake);
        self.next_ns = deadline + self.period_ns;
        tick
    }

    /// The period, ns.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }
    /// The deadline the next [`Cycle::wait`] aims at (before any overrun is detected), ns.
    pub fn next_deadline_ns(&self) -> u64 {
        self.next_ns
    }
    /// Ticks so far.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }
    /// Overruns so far.
    pub fn overruns(&self) -> u64 {
        self.overruns
    }
    /// Deadlines skipped so far because of overruns.
    pub fn missed(&self) -> u64 {
        self.missed
    }
}

/// `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)` to `deadline_ns`, resumed after signals.
fn sleep_until(deadline_ns: u64) {
    husky_os::time::sleep_until_monotonic(deadline_ns);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deadline_on_time_is_kept() {
        assert_eq!(next_deadline(10_000, 9_999, 500), (10_000, 0));
        assert_eq!(next_deadline(10_000, 10_000, 500), (10_000, 0));
    }

    #[test]
    fn overrun_skips_to_first_future_deadline_on_the_grid() {
        // 1 ns late: that deadline is gone, the next one is one period on.
        assert_eq!(next_deadline(10_000, 10_001, 500), (10_500, 1));
        // Exactly on a later grid point: that one is gone too (it is not in the future).
        assert_eq!(next_deadline(10_000, 11_000, 500), (11_500, 3));
        for now in 10_001..12_000 {
            let (d, missed) = next_deadline(10_000, now, 500);
            assert!(d > now, "deadline {d} not in the future of {now}");
            assert_eq!((d - 10_000) % 500, 0, "deadline {d} off the grid");
            assert!(
                d - now <= 500,
                "deadline {d} more than a period after {now}"
            );
            assert_eq!(missed, (d - 10_000) / 500);
        }
    }

    #[test]
    fn zero_period_is_refused() {
        assert!(matches!(
            Cycle::new(Duration::ZERO),
            Err(RuntimeError::Period { period_ns: 0 })
        ));
    }

    #[test]
    fn ticks_wake_at_or_after_their_deadlines_on_the_grid() {
        let period = Duration::from_millis(1);
        let first = monotonic_ns() + 1_000_000;
        let mut c = Cycle::starting_at(period, first).expect("valid period");
        let mut prev_wake = 0;
        for i in 0..20u64 {
            let t = c.wait();
            assert_eq!(t.index, i);
            assert!(
                t.wake_ns >= t.deadline_ns,
                "woke before the deadline: {t:?}"
            );
            assert_eq!(t.lateness_ns, t.wake_ns - t.deadline_ns);
            assert_eq!(
                (t.deadline_ns - first) % 1_000_000,
                0,
                "off the grid: {t:?}"
            );
            if i == 0 {
                assert_eq!(t.period_ns, 0);
            } else {
                assert_eq!(t.period_ns, t.wake_ns - prev_wake);
            }
            prev_wake = t.wake_ns;
        }
        assert_eq!(c.ticks(), 20);
    }

    #[test]
    fn overrun_is_counted_and_resynchronised_without_a_burst() {
        let period = Duration::from_millis(1);
        let mut c = Cycle::new(period).expect("valid period");
        let t0 = c.wait();
        // A tick that takes 3.5 periods.
        std::thread::sleep(Duration::from_micros(3_500));
        let called_at = monotonic_ns();
        let t1 = c.wait();
        assert!(t1.missed >= 3, "expected >= 3 missed deadlines: {t1:?}");
        // (t0 itself may have overrun on a loaded machine: count from it.)
        assert_eq!(t1.overruns, t0.overruns + 1);
        assert_eq!(c.overruns(), t1.overruns);
        // The new deadline was in the future when wait() was called, on the original grid.
        assert!(
            t1.deadline_ns > called_at,
            "{t1:?} vs called at {called_at}"
        );
        assert_eq!((t1.deadline_ns - t0.deadline_ns) % 1_000_000, 0);
        assert_eq!(t1.deadline_ns - t0.deadline_ns, (t1.missed + 1) * 1_000_000);
        // And the tick after that is one period on (or, if this thread was preempted past it,
        // again the first future deadline on the grid), never immediately.
        let t2 = c.wait();
        assert_eq!(t2.deadline_ns, t1.deadline_ns + (t2.missed + 1) * 1_000_000);
        assert!(t2.wake_ns >= t2.deadline_ns);
    }
}
