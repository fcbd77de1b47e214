//! Sines and cosines of the motor angles, advanced by small increments.
//!
//! The body's RK4 needs the leg kinematics at two new times per sub-step (the half and the full
//! step), and the kinematics need `sin`/`cos` of 12 angles: 480 `sin_cos` calls a tick at 20
//! sub-steps would cost more than the whole rest of the step. Within a sub-step a joint moves
//! by at most `max_joint_rate h` (7.5e-4 rad at the defaults), so the plant rotates the previous
//! `(sin, cos)` pair by the increment instead, with `sin`/`cos` of the increment from their
//! Taylor series (truncation below 1e-17 for |delta| <= [`MAX_INCREMENT`]). A larger jump
//! (a `set_joints`, a limit clamp) falls back to `sin_cos`, and every [`REFRESH_TICKS`] ticks
//! the plant restarts from exact values, so the rounding of the recurrence (~1e-16 per rotation,
//! one rotation a sub-step along the chain of sub-step ends) never accumulates beyond that many
//! ticks: at 20 sub-steps 1280 rotations, whose error stays below 1e-13 (tested; measured: a few
//! 1e-15). Refreshing every tick cost the stick-slip plant 12 `sin_cos` calls a tick, about 5 %
//! of its step.

use husky_model::kinematics::LegTrig;
use husky_model::{JOINTS_PER_LEG, LEGS};

/// Ticks between two exact refreshes of the plant's leg trig (a power of two).
pub(crate) const REFRESH_TICKS: u64 = 64;

/// Largest increment rotated by the series; beyond it `sin_cos` is called.
/// At 0.05 rad the first omitted terms are `d^9/9! < 6e-18` and `d^10/10! < 3e-19`.
pub(crate) const MAX_INCREMENT: f64 = 0.05;

/// `(sin, cos)` of `new`, given `(sin, cos)` of `old`.
#[inline(always)]
fn advance(sc: (f64, f64), old: f64, new: f64) -> (f64, f64) {
    let d = new - old;
    if d == 0.0 {
        return sc;
    }
    if d.abs() > MAX_INCREMENT {
        return new.sin_cos();
    }
    // The series' ratios as products by their reciprocals: seven divisions an angle, 96 angles
    // a stick-slip tick, were a twentieth of its time (a division's throughput is a few
    // multiplications'). The reciprocals' rounding (half an ulp of each small term) stays below
    // the last bit of the sums: over 300 000 random increments up to a sub-step's 7.5e-4 rad the
    // results were the quotients' to the bit, up to the 0.05 rad limit 13 sines an ulp apart.
    let d2 = d * d;
    let sd = d * (1.0 - d2 * (1.0 / 6.0) * (1.0 - d2 * (1.0 / 20.0) * (1.0 - d2 * (1.0 / 42.0))));
    let cd = 1.0
        - d2 * 0.5
            * (1.0 - d2 * (1.0 / 12.0) * (1.0 - d2 * (1.0 / 30.0) * (1.0 - d2 * (1.0 / 56.0))));
    let (s, c) = sc;
    (s * cd + c * sd, c * cd - s * sd)
}

/// Exact trig of all four legs for motor angles `q` (12, leg-major).
pub(crate) fn exact(q: &[f64; LEGS * JOINTS_PER_LEG]) -> [LegTrig; LEGS] {
    core::array::from_fn(|i| LegTrig::new([q[3 * i], q[3 * i + 1], q[3 * i + 2]]))
}

/// Trig of `q_new` (into `out`) from the trig `t` of `q_old`.
#[inline(always)]
pub(crate) fn advance_all(
    t: &[LegTrig; LEGS],
    q_old: &[f64; LEGS * JOINTS_PER_LEG],
    q_new: &[f64; LEGS * JOINTS_PER_LEG],
    out: &mut [LegTrig; LEGS],
) {
    for i in 0..LEGS {
        let (o, n) = (&q_old[3 * i..3 * i + 3], &q_new[3 * i..3 * i + 3]);
        out[i] = LegTrig {
            hf: advance(t[i].hf, o[0], n[0]),
            hs: advance(t[i].hs, o[1], n[1]),
            shank: advance(t[i].shank, o[1] + o[2], n[1] + n[2]),
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_increments_match_sin_cos() {
        let mut x = -2.3_f64;
        let mut sc = x.sin_cos();
        // 40 rotations (two ticks' worth of half steps) of up to the series limit.
        for k in 0..40 {
            let d = MAX_INCREMENT * ((k as f64) * 0.77).sin();
            sc = advance(sc, x, x + d);
            x += d;
            let (s, c) = x.sin_cos();
            assert!(
                (sc.0 - s).abs() < 1e-14 && (sc.1 - c).abs() < 1e-14,
                "{k}: {sc:?} vs {s} {c}"
            );
        }
    }

    #[test]
    fn a_refresh_period_of_rotations_stays_within_1e_13() {
        // One rotation per sub-step at 20 sub-steps for REFRESH_TICKS ticks, each up to the
        // defaults' largest joint increment (7.5e-4 rad) and now and then the series limit.
        let mut x = 0.4_f64;
        let mut sc = x.sin_cos();
        let mut worst = 0.0f64;
        for k in 0..20 * REFRESH_TICKS {
            let kf = k as f64;
            let d = if k % 97 == 0 {
                MAX_INCREMENT * (kf * 0.31).cos()
            } else {
                7.5e-4 * (kf * 0.013).sin()
            };
            sc = advance(sc, x, x + d);
            x += d;
            let (s, c) = x.sin_cos();
            worst = worst.max((sc.0 - s).abs()).max((sc.1 - c).abs());
        }
        assert!(
            worst < 1e-13,
            "error {worst:e} after {} rotations",
            20 * REFRESH_TICKS
        );
    }

    #[test]
    fn large_jump_falls_back_to_exact() {
        let sc = advance(1.0_f64.sin_cos(), 1.0, 2.0);
        assert_eq!(sc, 2.0_f64.sin_cos());
    }
}
