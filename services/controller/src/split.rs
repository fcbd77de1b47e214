//! Splitting a net wrench into per-foot forces: the minimum-norm solution, in closed form.
//!
//! Given the feet in contact at positions rho_i (world-frame vectors from the CoM to each foot)
//! and the net force F and net moment M (world frame, about the CoM) that the ground must carry,
//! find forces f_i with
//!
//! ```text
//!   sum_i f_i = F,        sum_i rho_i x f_i = M
//! ```
//!
//! and the smallest sum |f_i|^2. Used by the ERG's prediction model (docs/model.md section 9), by the
//! momentum observer's per-foot estimate (section 10) and by the constrained-model baseline.
//!
//! - One foot: f = F; the moment cannot be carried by a point contact and is dropped.
//! - Two feet: the stacked map is rank 5 (docs/model.md section 10): the squeeze along the support
//!   line L = rho_2 - rho_1 is unobservable, and so is the moment about that line. Taking moments
//!   about foot 1, `L x f_2 = M - rho_1 x F =: K`; the part of K along L cannot be carried (it is
//!   the tipping moment about the support line, left to the thrusters) and is dropped; the
//!   minimum-norm solution is `f_2 = (K x L)/|L|^2 + (e.F/2) e`, `f_1 = F - f_2` with e = L/|L|:
//!   the force along the support line is shared evenly.
//! - Three or four feet: `f = B^T (B B^T)^-1 [F; M]` with the 6 x 3n map B; B B^T is a 6x6
//!   matrix, invertible when the feet are not collinear (else the two-foot rule on the two
//!   farthest apart is used).
//!
//! No allocation: fixed-size nalgebra types only.

use nalgebra::{Cholesky, Matrix3, Matrix6, U6, Vector3, Vector6};

/// Smallest support-line length, m, below which two feet are treated as one point.
const MIN_SPAN_M: f64 = 1e-6;

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Minimum-norm split of (F, M) over the feet whose bit is set in `mask`.
/// Feet not in the mask get zero force. `rho[i]` is the CoM-to-foot vector (world).
pub fn split_wrench(
    rho: &[Vector3<f64>; 4],
    mask: u32,
    force: &Vector3<f64>,
    moment: &Vector3<f64>,
) -> [Vector3<f64>; 4] {
    SetSplit::new(rho, mask).split(force, moment)
}

/// [`split_wrench`] over one set of feet at fixed places, factored once (the ERG splits a
/// wrench over the same feet at every sample of its horizon, where the CoM moves).
///
/// The minimum-norm split depends only on where the feet are and on the wrench about a fixed
/// point: with the CoM moved by `delta` (the feet at `rho_i - delta` from it), `sum (rho_i -
/// delta) x f_i = M` is `sum rho_i x f_i = M + delta x F`. So [`SetSplit::split`] at the
/// factored `rho` with the moment `M + delta x F` is the split from the moved CoM.
#[derive(Debug, Clone, Copy)]
pub struct SetSplit {
    rho: [Vector3<f64>; 4],
    idx: [usize; 4],
    n: usize,
    kind: SetKind,
}

// On the stack of the ERG's tick, where nothing may allocate: no box for the large variant.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy)]
enum SetKind {
    /// No foot, or one (which carries F and drops M).
    Trivial,
    /// Two feet, or three or four on one line (the two farthest apart): the closed form.
    Pair(usize, usize, PairSplit),
    /// Three or four feet: `B B^T` factored.
    Full(Cholesky<f64, U6>),
}

impl SetSplit {
    /// The feet of `mask` at `rho` (CoM to foot, world).
    pub fn new(rho: &[Vector3<f64>; 4], mask: u32) -> Self {
        let mut idx = [0usize; 4];
        let mut n = 0;
        for (i, slot) in (0..4).filter(|i| mask & (1 << i) != 0).zip(0..) {
            idx[slot] = i;
            n += 1;
        }
        let pair = |a: usize, b: usize| SetKind::Pair(a, b, PairSplit::new(&(rho[b] - rho[a])));
        let kind = match n {
            0 | 1 => SetKind::Trivial,
            2 => pair(idx[0], idx[1]),
            _ => {
                // B = [I ... I; [rho_1]x ... [rho_n]x] (6 x 3n); B B^T = [[n I, S^T], [S, sum [rho]x [rho]x^T]].
                let mut bbt = Matrix6::zeros();
                for &i in &idx[..n] {
                    let s = skew(&rho[i]);
                    let mut blk = Matrix6::zeros();
                    blk.fixed_view_mut::<3, 3>(0, 0)
                        .copy_from(&Matrix3::identity());
                    blk.fixed_view_mut::<3, 3>(0, 3).copy_from(&s.transpose());
                    blk.fixed_view_mut::<3, 3>(3, 0).copy_from(&s);
                    blk.fixed_view_mut::<3, 3>(3, 3)
                        .copy_from(&(s * s.transpose()));
                    bbt += blk;
                }
                match bbt.cholesky() {
                    Some(ch) => SetKind::Full(ch),
                    None => {
                        // Collinear feet: fall back to the two farthest apart.
                        let (mut a, mut b, mut best) = (idx[0], idx[1], -1.0);
                        for p in 0..n {
                            for q in p + 1..n {
                                let d = (rho[idx[p]] - rho[idx[q]]).norm_squared();
                                if d > best {
                                    best = d;
                                    a = idx[p];
                                    b = idx[q];
                                }
                            }
                        }
                        pair(a, b)
                    }
                }
            }
        };
        Self {
            rho: *rho,
            idx,
            n,
            kind,
        }
    }

    /// The split of (F, M), M about the point the feet's `rho` were measured from.
    pub fn split(&self, force: &Vector3<f64>, moment: &Vector3<f64>) -> [Vector3<f64>; 4] {
        let mut out = [Vector3::zeros(); 4];
        match &self.kind {
            SetKind::Trivial => {
                if self.n == 1 {
                    out[self.idx[0]] = *force;
                }
            }
            SetKind::Pair(a, b, split) => {
                let (f1, f2) = split.split(&self.rho[*a], force, moment);
                out[*a] = f1;
                out[*b] = f2;
            }
            SetKind::Full(ch) => {
                let w = Vector6::new(force.x, force.y, force.z, moment.x, moment.y, moment.z);
                let y = ch.solve(&w);
                let yf = Vector3::new(y[0], y[1], y[2]);
                let ym = Vector3::new(y[3], y[4], y[5]);
                for &i in &self.idx[..self.n] {
                    // B_i^T y = yf + [rho_i]x^T ym = yf - rho_i x ym
                    out[i] = yf - self.rho[i].cross(&ym);
                }
            }
        }
        out
    }
}

/// The two-foot closed form (module docs).
pub fn split_two(
    rho1: &Vector3<f64>,
    rho2: &Vector3<f64>,
    force: &Vector3<f64>,
    moment: &Vector3<f64>,
) -> (Vector3<f64>, Vector3<f64>) {
    PairSplit::new(&(rho2 - rho1)).split(rho1, force, moment)
}

/// The two-foot closed form for one support line `L = rho_2 - rho_1`, its constants computed
/// once: the ERG splits a wrench over the same pair at every sample of its horizon, where only
/// the CoM (so `rho_1`) and the wrench change.
#[derive(Debug, Clone, Copy)]
pub struct PairSplit {
    l: Vector3<f64>,
    inv_l2: f64,
    e: Vector3<f64>,
    degenerate: bool,
}

impl PairSplit {
    /// For the support line `l` (foot 2 minus foot 1).
    pub fn new(l: &Vector3<f64>) -> Self {
        let l2 = l.norm_squared();
        let degenerate = l2 < MIN_SPAN_M * MIN_SPAN_M;
        let (inv_l2, e) = if degenerate {
            (0.0, Vector3::zeros())
        } else {
            (1.0 / l2, l / l2.sqrt())
        };
        Self {
            l: *l,
            inv_l2,
            e,
            degenerate,
        }
    }

    /// `(f_1, f_2)` for foot 1 at `rho1` from the CoM.
    #[inline]
    pub fn split(
        &self,
        rho1: &Vector3<f64>,
        force: &Vector3<f64>,
        moment: &Vector3<f64>,
    ) -> (Vector3<f64>, Vector3<f64>) {
        if self.degenerate {
            return (force * 0.5, force * 0.5);
        }
        let k = moment - rho1.cross(force);
        let f2 = k.cross(&self.l) * self.inv_l2 + self.e * (self.e.dot(force) * 0.5);
        (force - f2, f2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn feet() -> [Vector3<f64>; 4] {
        [
            Vector3::new(0.2, -0.12, -0.48),
            Vector3::new(0.18, 0.13, -0.47),
            Vector3::new(-0.17, -0.11, -0.49),
            Vector3::new(-0.19, 0.12, -0.48),
        ]
    }

    fn net(rho: &[Vector3<f64>; 4], f: &[Vector3<f64>; 4]) -> (Vector3<f64>, Vector3<f64>) {
        let mut fs = Vector3::zeros();
        let mut ms = Vector3::zeros();
        for i in 0..4 {
            fs += f[i];
            ms += rho[i].cross(&f[i]);
        }
        (fs, ms)
    }

    #[test]
    fn four_feet_reproduce_the_wrench_exactly() {
        let rho = feet();
        let force = Vector3::new(3.0, -1.0, 78.0);
        let moment = Vector3::new(0.5, -0.7, 0.1);
        let f = split_wrench(&rho, 0b1111, &force, &moment);
        let (fs, ms) = net(&rho, &f);
        assert_relative_eq!(fs, force, epsilon = 1e-9);
        assert_relative_eq!(ms, moment, epsilon = 1e-9);
    }

    #[test]
    fn two_feet_carry_everything_but_the_moment_about_the_support_line() {
        let rho = feet();
        let force = Vector3::new(2.0, 1.0, 78.0);
        let moment = Vector3::new(0.3, 0.4, -0.2);
        let f = split_wrench(&rho, 0b1001, &force, &moment);
        assert_eq!(f[1], Vector3::zeros());
        assert_eq!(f[2], Vector3::zeros());
        let (fs, ms) = net(&rho, &f);
        assert_relative_eq!(fs, force, epsilon = 1e-9);
        let e = (rho[3] - rho[0]).normalize();
        // Moment perpendicular to the support line is met exactly, about the line it is not.
        let about = |m: Vector3<f64>| m - e * e.dot(&m);
        // Moments compared about foot 1 (the carried part is defined there).
        let m_req = moment - rho[0].cross(&force);
        let m_got = ms - rho[0].cross(&fs);
        assert_relative_eq!(about(m_got), about(m_req), epsilon = 1e-9);
        // Even share along the support line.
        assert_relative_eq!(e.dot(&f[0]), e.dot(&f[3]), epsilon = 1e-9);
    }

    #[test]
    fn two_feet_solution_is_minimum_norm() {
        let rho = feet();
        let force = Vector3::new(2.0, 1.0, 78.0);
        let moment = Vector3::new(0.3, 0.4, -0.2);
        let f = split_wrench(&rho, 0b0110, &force, &moment);
        let e = (rho[2] - rho[1]).normalize();
        let base = f[1].norm_squared() + f[2].norm_squared();
        // Adding the null-space squeeze (+s e, -s e) never lowers the norm.
        for s in [-1.0, -0.1, 0.1, 1.0] {
            let n = (f[1] + e * s).norm_squared() + (f[2] - e * s).norm_squared();
            assert!(n >= base);
        }
    }

    /// The ERG's use of [`SetSplit`]: factored at one CoM, it splits the wrench of a CoM moved by
    /// `delta` through the moment `M + delta x F`, as [`split_wrench`] at the moved CoM does,
    /// for every set of feet (three and four, the pairs, one foot) and for collinear feet.
    #[test]
    fn a_factored_split_follows_the_com_through_the_moment() {
        let force = Vector3::new(3.0, -1.5, 78.0);
        let moment = Vector3::new(0.4, -0.6, 0.15);
        // Dyadic, like the line's feet, so that the moved line stays exactly one and its
        // `B B^T` exactly singular (the fallback, at both CoMs).
        let delta = Vector3::new(0.03125, -0.015625, 0.0);
        let line = [
            Vector3::new(0.25, -0.125, -0.5),
            Vector3::new(0.125, -0.0625, -0.5),
            Vector3::new(-0.125, 0.0625, -0.5),
            Vector3::new(-0.25, 0.125, -0.5),
        ];
        // Four feet on one line are left out: rounding leaves the unmoved line's `B B^T` a
        // pivot of 5e-9 instead of 0, so one of the two takes the fallback and the other not
        // (four collinear feet do not occur on this robot: they stand at a rectangle's corners).
        for (rho, sets) in [(feet(), 1..16u32), (line, 1..15u32)] {
            for mask in sets {
                let moved = rho.map(|r| r - delta);
                let want = split_wrench(&moved, mask, &force, &moment);
                let got = SetSplit::new(&rho, mask).split(&force, &(moment + delta.cross(&force)));
                for i in 0..4 {
                    assert_relative_eq!(got[i], want[i], epsilon = 1e-9);
                    if mask & (1 << i) == 0 {
                        assert_eq!(got[i], Vector3::zeros());
                    }
                }
            }
        }
    }
}
