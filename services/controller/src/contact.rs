//! Contact as the ground sees it: which feet carry load, from each foot's normal force through
//! its joint torques ([`crate::estimator::normal_forces`]), with hysteresis.
//!
//! A foot is loaded from the tick its normal force reaches `on_n` until the tick it falls to
//! `off_n` or below (`off_n < on_n`, so a force that hovers between the two does not chatter).
//! The force is the joint torques' (`f = R J^-T tau`), read every tick with no filter, so a
//! foot is seen in the tick its load crosses `on_n`: a landing foot that touches before its
//! stance bit rises is counted from its touchdown, not from the schedule's. Without forces (a
//! driver that reports no torques) the detector falls back to the caller's mask (the gait's
//! stance), and starts again from it when forces come back.
//!
//! The observer's split of its total force over the feet ([`crate::observer`]) runs on these
//! feet; the constrained-model baseline keeps the gait's schedule, as in the paper. Pure logic,
//! no allocation.

use crate::LEGS;

/// Thresholds of the detector, N.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactParams {
    /// A foot becomes loaded when its normal force reaches this.
    pub on_n: f64,
    /// A loaded foot is released when its normal force falls to this or below.
    pub off_n: f64,
}

impl ContactParams {
    /// From the configuration (`controller.observer.load_on_n`, `load_off_n`).
    pub fn from_config(c: &husky_config::Config) -> Self {
        Self {
            on_n: c.controller.observer.load_on_n,
            off_n: c.controller.observer.load_off_n,
        }
    }
}

/// The detector (module docs).
#[derive(Debug, Clone)]
pub struct ContactDetector {
    prm: ContactParams,
    loaded: u32,
    /// The last tick had forces (else `loaded` is the fallback's).
    measured: bool,
}

impl ContactDetector {
    /// A detector that starts from the first tick's fallback.
    pub fn new(prm: ContactParams) -> Self {
        Self {
            prm,
            loaded: 0,
            measured: false,
        }
    }

    /// The loaded feet (bit i = leg i) after this tick's `normal_force` (`None`: not measured,
    /// then `fallback` is the answer; the first measured tick after that, or after a reset,
    /// starts from its own `fallback`). A non-finite force counts as no load.
    pub fn update(&mut self, normal_force: Option<&[f64; LEGS]>, fallback: u32) -> u32 {
        let Some(f) = normal_force else {
            self.loaded = fallback;
            self.measured = false;
            return fallback;
        };
        if !self.measured {
            self.loaded = fallback;
            self.measured = true;
        }
        for (leg, &fz) in f.iter().enumerate() {
            let bit = 1 << leg;
            let fz = if fz.is_finite() { fz } else { 0.0 };
            if self.loaded & bit != 0 {
                if fz <= self.prm.off_n {
                    self.loaded &= !bit;
                }
            } else if fz >= self.prm.on_n {
                self.loaded |= bit;
            }
        }
        self.loaded
    }

    /// The loaded feet of the last update.
    pub fn loaded(&self) -> u32 {
        self.loaded
    }

    /// Start again from the next update's fallback (a new plant, a stand-up).
    pub fn reset(&mut self) {
        self.measured = false;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn detector() -> ContactDetector {
        ContactDetector::new(ContactParams::from_config(&husky_config::Config::defaults()))
    }

    /// A landing foot that is not scheduled (the fallback, the gait's stance, lacks it) whose
    /// load rises at a touchdown's rate is seen in the tick its load reaches `on_n`, not later,
    /// and not before.
    #[test]
    fn a_loaded_unscheduled_foot_is_seen_in_the_tick_its_load_crosses_the_threshold() {
        let mut d = detector();
        let on = d.prm.on_n;
        let stance = 0b1001;
        let mut f = [30.0, 0.0, 0.0, 30.0];
        assert_eq!(d.update(Some(&f), stance), stance);
        // 2 kHz ticks; foot 1 loads at 200 N/s (0.1 N per tick) from its touchdown at tick 0.
        let mut seen = None;
        for tick in 0..200 {
            f[1] = 0.1 * tick as f64;
            let loaded = d.update(Some(&f), stance);
            if loaded & 0b10 != 0 && seen.is_none() {
                seen = Some(tick);
            }
        }
        let first_over = (0..200).find(|&t| 0.1 * t as f64 >= on).unwrap();
        assert_eq!(seen, Some(first_over), "seen at tick {seen:?}");
    }

    /// Between the thresholds the state holds: a force that hovers there neither joins nor
    /// leaves; at `off_n` or below a loaded foot is released.
    #[test]
    fn hysteresis_holds_between_the_thresholds_and_releases_at_the_lower_one() {
        let mut d = detector();
        let (on, off) = (d.prm.on_n, d.prm.off_n);
        assert!(off < on);
        let mid = 0.5 * (on + off);
        let mut f = [0.0; LEGS];
        assert_eq!(d.update(Some(&f), 0), 0);
        for _ in 0..10 {
            f[0] = mid;
            assert_eq!(
                d.update(Some(&f), 0) & 1,
                0,
                "joined between the thresholds"
            );
        }
        f[0] = on;
        assert_eq!(d.update(Some(&f), 0) & 1, 1);
        for k in 0..10 {
            f[0] = if k % 2 == 0 { mid } else { on + 1.0 };
            assert_eq!(d.update(Some(&f), 0) & 1, 1, "left between the thresholds");
        }
        f[0] = off;
        assert_eq!(d.update(Some(&f), 0) & 1, 0);
        f[0] = f64::NAN;
        assert_eq!(d.update(Some(&f), 0) & 1, 0, "a NaN force is no load");
    }

    /// No forces: the fallback is the answer; when forces come back the detector starts from
    /// the fallback, then follows the forces.
    #[test]
    fn without_forces_the_fallback_is_the_answer() {
        let mut d = detector();
        assert_eq!(d.update(None, 0b0110), 0b0110);
        assert_eq!(d.loaded(), 0b0110);
        // Forces again: the detector starts from this tick's fallback (feet 0 and 3): foot 0 at
        // 40 N stays, foot 3 at 0 N leaves, foot 1 between the thresholds does not join.
        let f = [40.0, 0.5 * (d.prm.on_n + d.prm.off_n), 0.0, 0.0];
        assert_eq!(d.update(Some(&f), 0b1001), 0b0001);
        // From then on the forces decide, not the fallback.
        assert_eq!(d.update(Some(&f), 0b0110), 0b0001);
        d.reset();
        assert_eq!(d.update(Some(&[0.0; LEGS]), 0b1111), 0);
    }
}
