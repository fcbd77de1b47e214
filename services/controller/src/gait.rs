//! Gait: the two-point diagonal trot, Raibert foot placement and smooth swing paths
//! (docs/model.md section 8.1-8.2; paper section V: "diagonally opposite leg pairs are synchronized
//! while the remaining are operated out of phase").
//!
//! Timing. After a four-foot stand phase of `stand_phase_s`, each leg runs a cycle of
//! `T_c = T_swing / (1 - duty)` with `T_swing = step_time_s`: swing for the first `1 - duty` of its
//! phase, stance for the rest. Pair A (FR + BL) starts its first swing at once; pair B (FL + BR)
//! is half a cycle behind. With the default duty 0.5 exactly one pair is in the air at a time.
//!
//! Foot placement (Raibert heuristic with the paper's lateral term for roll): the touchdown
//! target of a swing foot is the hip's predicted position at touchdown (reference pose advanced
//! at v_w) plus `v T_stance / 2 + k_v (v - v_w)` per horizontal axis, plus `-k_roll * roll` in y
//! (a body rolling to its right, roll > 0 about x forward, gets its feet placed further right to
//! catch it), clamped to `max_step_m`. The target follows the measured velocity until
//! [`TARGET_FREEZE`] of the path's travelling part and is then frozen, so the landing is not
//! disturbed.
//!
//! Lift: the first `lift_time_s` of a swing raise the foot's stance command by `lift_height_m`
//! (the gait stage, `stages/gait.rs`), so a loaded foot unloads before it moves; the path below
//! runs over the rest of the swing, from the measured foot.
//!
//! Swing path (world frame, so the foot lands with no horizontal velocity relative to the ground):
//! the horizontal blend `b(s) = 10 s^3 - 15 s^4 + 6 s^5` (zero velocity and acceleration at both
//! ends), a height bump `64 H s^3 (1 - s)^3`, and a slow vertical landing phase ([`swing_point`]).
//! A path that only reaches zero vertical velocity exactly at its end point does not land softly:
//! with the cubic approach of the bump, a target even 2 mm off the real surface is met at
//! 0.2-0.5 m/s (seen in the closed loop: 80-160 N spikes that launched the body). A foot arriving
//! at 0.5 m/s hits the 250 N s/m ground damper with a ~130 N spike (docs/model.md section 8.2).

use nalgebra::Vector3;

/// Pair A (FR, BL) as a leg mask.
pub const PAIR_A: u32 = 0b1001;
/// Pair B (FL, BR) as a leg mask.
pub const PAIR_B: u32 = 0b0110;
/// Share of the travelling part of the swing (before the landing phase) after which the
/// touchdown target is frozen: the foot must be still over its target when it meets the ground.
pub const TARGET_FREEZE: f64 = 0.8;

/// Timing parameters of the trot.
#[derive(Debug, Clone, Copy)]
pub struct GaitTiming {
    /// Swing duration, s.
    pub swing_s: f64,
    /// Stance share of the cycle.
    pub duty: f64,
    /// Four-foot stand phase before the first step, s.
    pub stand_phase_s: f64,
}

/// Where one leg is in its cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LegPhase {
    /// On the ground; progress in [0, 1) through the stance (0 during the stand phase).
    Stance(f64),
    /// In the air; progress s in [0, 1) through the swing.
    Swing(f64),
}

impl GaitTiming {
    /// Cycle period of one leg, s.
    pub fn cycle_s(&self) -> f64 {
        self.swing_s / (1.0 - self.duty)
    }

    /// Stance duration, s.
    pub fn stance_s(&self) -> f64 {
        self.cycle_s() * self.duty
    }

    /// The phase of `leg` at `t` seconds after walking started.
    pub fn leg_phase(&self, leg: usize, t: f64) -> LegPhase {
        if t < self.stand_phase_s {
            return LegPhase::Stance(0.0);
        }
        let tc = t - self.stand_phase_s;
        let offset = if PAIR_A & (1 << leg) != 0 { 0.0 } else { 0.5 };
        let phi = (tc / self.cycle_s() + offset).fract();
        let swing_share = 1.0 - self.duty;
        if phi < swing_share {
            LegPhase::Swing(phi / swing_share)
        } else {
            LegPhase::Stance((phi - swing_share) / self.duty)
        }
    }

    /// Stance legs at `t` as a mask.
    pub fn stance_mask(&self, t: f64) -> u32 {
        (0..4)
            .filter(|&i| matches!(self.leg_phase(i, t), LegPhase::Stance(_)))
            .fold(0, |m, i| m | (1 << i))
    }

    /// Time from `t` until `leg` next touches down (0 if it is in stance).
    pub fn time_to_touchdown(&self, leg: usize, t: f64) -> f64 {
        match self.leg_phase(leg, t) {
            LegPhase::Stance(_) => 0.0,
            LegPhase::Swing(s) => (1.0 - s) * self.swing_s,
        }
    }

    /// Gait phase in [0, 1) for telemetry (pair A's cycle phase; 0 in the stand phase).
    pub fn phase(&self, t: f64) -> f64 {
        if t < self.stand_phase_s {
            0.0
        } else {
            ((t - self.stand_phase_s) / self.cycle_s()).fract()
        }
    }
}

/// Horizontal blend b(s) and its derivative db/ds.
pub fn blend(s: f64) -> (f64, f64) {
    let s = s.clamp(0.0, 1.0);
    let s2 = s * s;
    let s3 = s2 * s;
    (
        s3 * (10.0 - 15.0 * s + 6.0 * s2),
        30.0 * s2 * (1.0 - s) * (1.0 - s),
    )
}

/// Height bump 64 H s^3 (1-s)^3 and its derivative with respect to s.
pub fn bump(s: f64, height: f64) -> (f64, f64) {
    let s = s.clamp(0.0, 1.0);
    let u = 1.0 - s;
    (
        64.0 * height * s * s * s * u * u * u,
        192.0 * height * s * s * u * u * (1.0 - 2.0 * s),
    )
}

/// The landing phase of a swing: the last `share` of it descends straight down at `speed`.
#[derive(Debug, Clone, Copy)]
pub struct Landing {
    /// Share of the swing spent in the slow vertical descent, in [0, 1).
    pub share: f64,
    /// Descent speed, m/s.
    pub speed: f64,
}

/// The swing foot's world position and velocity at progress `s` from `start` to `target`.
///
/// Horizontally the foot travels with `b` over the first `1 - landing.share` of the swing and then
/// stays over the target. Vertically it rises by `height` and comes down to
/// `target.z + landing.speed * T_land / 2` (T_land = landing.share * swing_s), arriving there at
/// `landing.speed` (the term `c s'^2 (s' - 1)` adds the end velocity without moving the end
/// points), then descends straight down with constant deceleration, coming to rest on the target.
/// The ground is met somewhere in that slow descent whatever the exact surface height, so the foot
/// touches down below `landing.speed` (50 mm/s meets the 250 N s/m damper with 12.5 N instead of
/// the ~130 N of a foot arriving at 0.5 m/s), and it is at rest when it becomes a stance foot (a
/// foot still pushing down at the stance switch lifts the body, which then bounces).
pub fn swing_point(
    start: &Vector3<f64>,
    target: &Vector3<f64>,
    s: f64,
    height: f64,
    swing_s: f64,
    landing: &Landing,
) -> (Vector3<f64>, Vector3<f64>) {
    let s = s.clamp(0.0, 1.0);
    let s_l = (1.0 - landing.share).clamp(1e-3, 1.0);
    let t_l = swing_s * s_l; // duration of the travelling part
    let sp = (s / s_l).min(1.0);
    let (b, db) = blend(sp);
    let d = target - start;
    let mut pos = start + d * b;
    let mut vel = if s < s_l {
        d * (db / t_l)
    } else {
        Vector3::zeros()
    };
    let t_land = (1.0 - s_l) * swing_s;
    let z_land = target.z + 0.5 * landing.speed * t_land;
    if s < s_l {
        let (bz, dbz) = blend(sp);
        let (hump, dhump) = bump(sp, height);
        let c = -landing.speed * t_l;
        let g = sp * sp * (sp - 1.0);
        let dg = 3.0 * sp * sp - 2.0 * sp;
        pos.z = start.z + (z_land - start.z) * bz + hump + c * g;
        vel.z = ((z_land - start.z) * dbz + dhump + c * dg) / t_l;
    } else {
        // Constant deceleration from -landing.speed to rest at the target.
        let u = ((s - s_l) / (1.0 - s_l)).min(1.0);
        pos.z = target.z + 0.5 * landing.speed * t_land * (1.0 - u) * (1.0 - u);
        vel.z = -landing.speed * (1.0 - u);
    }
    (pos, vel)
}

/// Raibert placement parameters.
#[derive(Debug, Clone, Copy)]
pub struct Placement {
    /// k_v, s.
    pub k_v: f64,
    /// Lateral offset per rad of roll, m/rad.
    pub k_roll: f64,
    /// Largest offset from the hip projection, m.
    pub max_step: f64,
    /// Stance duration, s.
    pub stance_s: f64,
}

impl Placement {
    /// Touchdown offset (x, y) from the hip projection.
    pub fn offset(&self, v: [f64; 2], v_w: [f64; 2], roll: f64) -> [f64; 2] {
        let mut dx = v[0] * self.stance_s * 0.5 + self.k_v * (v[0] - v_w[0]);
        let mut dy = v[1] * self.stance_s * 0.5 + self.k_v * (v[1] - v_w[1]) - self.k_roll * roll;
        let n = (dx * dx + dy * dy).sqrt();
        if n > self.max_step && n > 0.0 {
            dx *= self.max_step / n;
            dy *= self.max_step / n;
        }
        [dx, dy]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn timing() -> GaitTiming {
        GaitTiming {
            swing_s: 0.3,
            duty: 0.5,
            stand_phase_s: 0.5,
        }
    }

    #[test]
    fn trot_alternates_diagonal_pairs() {
        let g = timing();
        assert_eq!(g.stance_mask(0.2), 0b1111);
        assert_eq!(g.stance_mask(0.6), PAIR_B);
        assert_eq!(g.stance_mask(0.9), PAIR_A);
        assert_eq!(g.stance_mask(1.2), PAIR_B);
        assert_relative_eq!(g.time_to_touchdown(0, 0.6), 0.2, epsilon = 1e-12);
    }

    const LANDING: Landing = Landing {
        share: 0.4,
        speed: 0.05,
    };

    #[test]
    fn swing_starts_at_rest_and_lands_slowly_on_target() {
        let a = Vector3::new(0.0, 0.0, 0.0);
        let b = Vector3::new(0.1, 0.02, -0.004);
        let (p0, v0) = swing_point(&a, &b, 0.0, 0.05, 0.3, &LANDING);
        let (p1, v1) = swing_point(&a, &b, 1.0, 0.05, 0.3, &LANDING);
        assert_relative_eq!(p0, a, epsilon = 1e-15);
        assert_relative_eq!(p1, b, epsilon = 1e-15);
        assert!(v0.norm() < 1e-15);
        // Arrives at rest.
        assert!(v1.norm() < 1e-12, "{v1:?}");
        // Over the whole landing phase: straight down, never faster than the landing speed.
        for k in 0..=40 {
            let s = 0.6 + 0.4 * k as f64 / 40.0;
            let (p, v) = swing_point(&a, &b, s, 0.05, 0.3, &LANDING);
            assert!(v.z <= 0.0 && v.z >= -0.05 - 1e-12, "{v:?}");
            assert_relative_eq!(p.x, b.x, epsilon = 1e-12);
        }
        let (pm, _) = swing_point(&a, &b, 0.3, 0.05, 0.3, &LANDING);
        assert!(pm.z > 0.045, "apex {pm:?}");
    }

    #[test]
    fn swing_velocity_matches_finite_differences() {
        let a = Vector3::new(0.0, 0.1, 0.0);
        let b = Vector3::new(0.12, 0.08, -0.004);
        let ts = 0.3;
        for k in 1..40 {
            let s = k as f64 / 40.0;
            if (s - 0.6).abs() < 1e-3 {
                continue; // the junction of the two phases (continuous, not differentiable)
            }
            let h = 1e-7;
            let (pp, _) = swing_point(&a, &b, s + h, 0.05, ts, &LANDING);
            let (pm, _) = swing_point(&a, &b, s - h, 0.05, ts, &LANDING);
            let (_, v) = swing_point(&a, &b, s, 0.05, ts, &LANDING);
            assert_relative_eq!(v, (pp - pm) / (2.0 * h) / ts, epsilon = 1e-5);
        }
    }

    #[test]
    fn swing_is_continuous_at_the_landing_junction() {
        let a = Vector3::new(0.0, 0.1, 0.0);
        let b = Vector3::new(0.12, 0.08, -0.004);
        let (p_lo, v_lo) = swing_point(&a, &b, 0.6 - 1e-9, 0.05, 0.3, &LANDING);
        let (p_hi, v_hi) = swing_point(&a, &b, 0.6 + 1e-9, 0.05, 0.3, &LANDING);
        assert_relative_eq!(p_lo, p_hi, epsilon = 1e-9);
        assert_relative_eq!(v_lo, v_hi, epsilon = 1e-6);
    }

    #[test]
    fn placement_is_clamped() {
        let p = Placement {
            k_v: 0.05,
            k_roll: 0.1,
            max_step: 0.15,
            stance_s: 0.3,
        };
        let o = p.offset([0.2, 0.0], [0.2, 0.0], 0.0);
        assert_relative_eq!(o[0], 0.03, epsilon = 1e-12);
        let o = p.offset([5.0, 0.0], [0.0, 0.0], 0.0);
        assert_relative_eq!(o[0], 0.15, epsilon = 1e-12);
        let o = p.offset([0.0, 0.0], [0.0, 0.0], 0.1);
        assert_relative_eq!(o[1], -0.01, epsilon = 1e-12);
    }
}
