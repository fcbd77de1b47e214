//! Joint units <-> drive units.
//!
//! A drive counts encoder increments of its motor (CiA 402 position unit with the factor group
//! left at 1: counts; velocity counts/s; torque per mille of the rated torque 0x6076). The joint
//! angle is the motor angle divided by the gear ratio, signed by the mounting direction, with the
//! encoder count at joint angle 0 as the zero offset. Values come from `can.drive` and
//! `can.drive_defaults` in the configuration.

use core::f64::consts::TAU;

/// Conversion between one joint (rad, rad/s, N m) and its drive (counts, counts/s, per mille).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointScaling {
    /// Encoder counts per joint radian (counts_per_rev * gear_ratio / 2 pi), signed by direction.
    counts_per_rad: f64,
    zero_offset_counts: i64,
    /// N m at the joint per per-mille of motor rated torque, signed by direction.
    nm_per_permille: f64,
}

impl JointScaling {
    /// From the configuration values: counts per motor revolution, motor revolutions per joint
    /// revolution, direction (+1/-1), encoder count at joint angle 0, motor rated torque (mN m).
    pub fn new(
        counts_per_rev: u32,
        gear_ratio: f64,
        direction: i32,
        zero_offset_counts: i64,
        rated_torque_mnm: u32,
    ) -> Self {
        let dir = if direction < 0 { -1.0 } else { 1.0 };
        Self {
            counts_per_rad: dir * f64::from(counts_per_rev) * gear_ratio / TAU,
            zero_offset_counts,
            nm_per_permille: dir * f64::from(rated_torque_mnm) * 1e-3 * 1e-3 * gear_ratio,
        }
    }
    /// Joint angle to target counts, rounded; `None` when non-finite or outside i32.
    pub fn rad_to_counts(&self, rad: f64) -> Option<i32> {
        let c = (self.zero_offset_counts as f64 + rad * self.counts_per_rad).round();
        if c.is_finite() && c >= f64::from(i32::MIN) && c <= f64::from(i32::MAX) {
            Some(c as i32)
        } else {
            None
        }
    }
    /// Actual counts to joint angle.
    pub fn counts_to_rad(&self, counts: i32) -> f64 {
        (i64::from(counts) - self.zero_offset_counts) as f64 / self.counts_per_rad
    }
    /// Counts (not rounded: a model's continuous position) to joint angle.
    pub fn counts_f64_to_rad(&self, counts: f64) -> f64 {
        (counts - self.zero_offset_counts as f64) / self.counts_per_rad
    }
    /// Joint angle to counts, not rounded (a model's continuous position).
    pub fn rad_to_counts_f64(&self, rad: f64) -> f64 {
        self.zero_offset_counts as f64 + rad * self.counts_per_rad
    }
    /// Counts/s to joint rad/s.
    pub fn counts_per_s_to_rad_per_s(&self, v: f64) -> f64 {
        v / self.counts_per_rad
    }
    /// Joint rad/s to counts/s.
    pub fn rad_per_s_to_counts_per_s(&self, w: f64) -> f64 {
        w * self.counts_per_rad
    }
    /// Per mille of rated motor torque to joint N m (ideal gear).
    pub fn permille_to_nm(&self, t: i16) -> f64 {
        f64::from(t) * self.nm_per_permille
    }
    /// Joint N m to per mille of rated motor torque, rounded and saturated to i16.
    pub fn nm_to_permille(&self, nm: f64) -> i16 {
        let p = (nm / self.nm_per_permille).round();
        if p.is_nan() {
            0
        } else {
            p.clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quarter_turn_of_the_joint_is_a_quarter_of_cpr_times_gear() {
        let s = JointScaling::new(131_072, 9.0, 1, 1000, 1000);
        assert_eq!(s.rad_to_counts(TAU / 4.0), Some(1000 + 131_072 * 9 / 4));
        assert!((s.counts_to_rad(1000 + 131_072 * 9 / 4) - TAU / 4.0).abs() < 1e-12);
    }

    #[test]
    fn direction_flips_every_quantity() {
        let p = JointScaling::new(4096, 10.0, 1, 0, 2000);
        let n = JointScaling::new(4096, 10.0, -1, 0, 2000);
        assert_eq!(p.rad_to_counts(1.0).map(|c| -c), n.rad_to_counts(1.0));
        assert_eq!(
            p.counts_per_s_to_rad_per_s(500.0),
            -n.counts_per_s_to_rad_per_s(500.0)
        );
        // 500 per mille of 2 N m motor torque through a 10:1 gear = 10 N m at the joint.
        assert!((p.permille_to_nm(500) - 10.0).abs() < 1e-12);
        assert!((n.permille_to_nm(500) + 10.0).abs() < 1e-12);
        assert_eq!(p.nm_to_permille(10.0), 500);
    }

    #[test]
    fn out_of_range_and_nan_angles_give_no_counts() {
        let s = JointScaling::new(131_072, 9.0, 1, 0, 1000);
        assert_eq!(s.rad_to_counts(f64::NAN), None);
        assert_eq!(s.rad_to_counts(1e6), None);
    }
}
