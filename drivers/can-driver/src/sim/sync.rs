//! The simulated drive's internal cycle, locked to the master's SYNC.
//!
//! A servo drive in a cyclic synchronous mode does not start each interpolation segment at the
//! instant a SYNC frame happens to be seen: it runs its own control cycle and locks that cycle
//! to the SYNC with a phase-locked loop, and it takes new set-points at a fixed phase of its
//! own cycle (drive manuals call it the sync phase, or sync phase position). The lock is what
//! makes the drive indifferent to the SYNC's jitter on the bus and in the master's timer; the
//! phase is what guarantees that the set-points sent with a SYNC are there when the drive takes
//! them.
//!
//! The model, per SYNC seen at `now` (ns) with nominal cycle `T` (the interpolation period
//! 0x60C2, which the master writes equal to its SYNC period):
//!
//! - The predicted instant is the last locked one plus the whole cycles since, `n T` with
//!   `n = max(1, round((now - last) / T))` (a missed SYNC does not pull the lock by a cycle).
//! - The locked instant moves from the prediction by `1/16` of the arrival's error
//!   `e = now - predicted`, and by at most [`MAX_SLEW_NS`] (2 us) a cycle: a first-order loop
//!   whose estimate averages the arrival jitter over many cycles, with its slew limited the way
//!   drives limit their PLL's adjustment (a few microseconds a cycle). The limit is what keeps
//!   the interpolation smooth: each segment lasts `T` to within 0.1 % (2 us of 2 ms); a loop
//!   that moved by `e / 16` unlimited made segments 1.5 % long or short after each late SYNC,
//!   which a stance foot (whose Stribeck contact carries 0.3 `f_n` at 1 mm/s of creep) felt
//!   as a cone violation (docs/hil.md).
//! - An error beyond `T / 4` in [`RELOCK_AFTER`] SYNCs in a row is a real phase jump (the master
//!   re-based its schedule after a stall), not jitter: the lock restarts at the arrival.
//! - The first SYNC locks at its arrival.
//!
//! The simulated robot (`husky robot-sim`) sees every frame at its own tick, so each SYNC's
//! arrival is rounded up to a tick (0.5 ms at 2 kHz) on top of the host's scheduling jitter:
//! without the lock, a SYNC whose true phase falls near a tick boundary started its segment a
//! tick late in some cycles and a tick early in others, and the joints' reference stalled for
//! a quarter of a cycle and then caught up (docs/hil.md, "The drives' SYNC lock").

/// SYNCs in a row with an error beyond a quarter cycle before the lock restarts.
pub(crate) const RELOCK_AFTER: u8 = 4;
/// The loop's gain as a right shift: `1/16` of each arrival's error.
const GAIN_SHIFT: u32 = 4;
/// The most the lock moves in one cycle, ns.
pub(crate) const MAX_SLEW_NS: u64 = 2_000;

/// A drive's cycle locked to the SYNC (module docs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct SyncLock {
    /// The locked instant of the latest SYNC, ns.
    last_ns: Option<u64>,
    /// SYNCs in a row with an error beyond a quarter cycle.
    off: u8,
    /// Restarts of the lock (the first lock not counted).
    relocks: u64,
}

impl SyncLock {
    /// The locked instant of a SYNC seen at `now_ns`, the drive's cycle being `period_ns`.
    pub(crate) fn on_sync(&mut self, now_ns: u64, period_ns: u64) -> u64 {
        let t = match self.last_ns {
            Some(last) if period_ns > 0 => {
                let since = now_ns as i128 - last as i128;
                let p = i128::from(period_ns);
                let n = ((since + p / 2).div_euclid(p)).max(1);
                let predicted = last as i128 + n * p;
                let err = now_ns as i128 - predicted;
                if err.abs() > p / 4 {
                    self.off = self.off.saturating_add(1);
                } else {
                    self.off = 0;
                }
                if self.off >= RELOCK_AFTER {
                    self.off = 0;
                    self.relocks += 1;
                    now_ns
                } else {
                    // err >> GAIN_SHIFT rounds toward minus infinity: within a nanosecond of
                    // err / 16.
                    let slew = i128::from(MAX_SLEW_NS);
                    (predicted + (err >> GAIN_SHIFT).clamp(-slew, slew)).max(0) as u64
                }
            }
            _ => now_ns,
        };
        self.last_ns = Some(t);
        t
    }

    /// Restarts of the lock so far.
    pub(crate) fn relocks(&self) -> u64 {
        self.relocks
    }

    /// Forget the lock (communication reset: the next SYNC locks at its arrival).
    pub(crate) fn reset(&mut self) {
        self.last_ns = None;
        self.off = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: u64 = 2_000_000;

    #[test]
    fn the_first_sync_locks_at_its_arrival_and_a_regular_one_stays_on_it() {
        let mut s = SyncLock::default();
        assert_eq!(s.on_sync(5_000_000, T), 5_000_000);
        for k in 1..100u64 {
            assert_eq!(s.on_sync(5_000_000 + k * T, T), 5_000_000 + k * T);
        }
        assert_eq!(s.relocks(), 0);
    }

    /// Arrivals rounded up to 0.5 ms ticks, the true phase near a tick boundary: each arrival
    /// is on time or a tick late at random. Consecutive locked instants are a cycle apart to
    /// within the slew limit, and the lock stays between the earliest and the latest arrival
    /// phase (so the sync phase of one tick puts every segment's start at or after its
    /// set-points' arrival).
    #[test]
    fn arrivals_dithered_by_a_tick_are_averaged_not_followed() {
        let tick = 500_000u64;
        let t0 = 10_000_000u64;
        // One in eight, half, seven in eight of the arrivals a tick late.
        for eighths_late in [1u64, 4, 7] {
            let mut s = SyncLock::default();
            let mut rng = 0x2545_f491_4f6c_dd1du64;
            let mut prev = None;
            let (mut lo, mut hi) = (i64::MAX, i64::MIN);
            for k in 0..5000u64 {
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                let late = if rng % 8 < eighths_late { tick } else { 0 };
                let t = s.on_sync(t0 + k * T + late, T);
                if let Some(p) = prev {
                    let d = (t as i64 - p as i64 - T as i64).unsigned_abs();
                    assert!(d <= MAX_SLEW_NS, "cycle {k}: a step of {d} ns");
                }
                prev = Some(t);
                let phase = t as i64 - (t0 + k * T) as i64;
                lo = lo.min(phase);
                hi = hi.max(phase);
            }
            assert!(
                lo >= 0 && hi <= tick as i64,
                "{eighths_late}/8 late: the lock ranged over {lo}..{hi} ns"
            );
            assert!(lo < hi, "the lock never moved");
            assert_eq!(s.relocks(), 0);
        }
    }

    #[test]
    fn a_missed_sync_does_not_pull_the_lock() {
        let mut s = SyncLock::default();
        s.on_sync(0, T);
        s.on_sync(T, T);
        // The SYNC at 2T is lost.
        assert_eq!(s.on_sync(3 * T, T), 3 * T);
        assert_eq!(s.on_sync(4 * T, T), 4 * T);
    }

    /// A master that re-based its schedule by 0.9 ms: the lock follows after RELOCK_AFTER
    /// cycles, and a single late SYNC moves it by the slew limit only.
    #[test]
    fn a_phase_jump_relocks_and_a_single_outlier_does_not() {
        let mut s = SyncLock::default();
        for k in 0..10 {
            s.on_sync(k * T, T);
        }
        let outlier = s.on_sync(10 * T + 900_000, T);
        assert_eq!(outlier, 10 * T + MAX_SLEW_NS);
        // A small error moves it by its sixteenth.
        let mut s2 = SyncLock::default();
        s2.on_sync(0, T);
        assert_eq!(s2.on_sync(T + 16_000, T), T + 1_000);
        let mut t = 0;
        for k in 11..11 + u64::from(RELOCK_AFTER) {
            t = s.on_sync(k * T + 900_000, T);
        }
        assert_eq!(s.relocks(), 1);
        assert_eq!(t, (10 + u64::from(RELOCK_AFTER)) * T + 900_000);
        assert_eq!(s.on_sync(15 * T + 900_000, T), 15 * T + 900_000);
    }
}
