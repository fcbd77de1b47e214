//! The kick's 6 x 6 solve ([`solve`]) by blocks: the body's velocity change `(dv, dw)` splits
//! the matrix of the exact solve into 3 x 3 blocks
//!
//! ```text
//! [ P  Q ] [ dv ]   [ b1 ]      P = m I + the feet's terms in dv (the translational block)
//! [ R  T ] [ dw ] = [ b2 ]      S = T - R P^-1 Q (its Schur complement)
//! ```
//!
//! solved as `dw = S^-1 (b2 - R P^-1 b1)`, `dv = P^-1 b1 - P^-1 Q dw` with two closed-form
//! 3 x 3 inverses (`P`'s by back substitution, as it is upper triangular; `S`'s the adjugate
//! times the determinant's reciprocal): about 150 multiply-adds, no pivot search. In a loop of
//! a million solves on the earlier machine (nalgebra's inverses): 80-90 ns, against 180-210 ns for
//! nalgebra's pivoted 6 x 6 LU (and 155-170 ns for the same LU written out on a plain array).
//!
//! Without pivoting the blocks need `P` and `S` well conditioned, and `P` is: the body's mass
//! `m I` minus the feet's translational terms, where a normal row has only its own damper `c_n`
//! and a tangential row its own (`c_t` or `h mu_v`) and its pull on the normal velocity. So `P`
//! is upper triangular with a diagonal of at least `m`. Whatever the matrix, the solution is
//! checked a posteriori: a residual `|A x - b|` above 1e-12 of `|A| |x| + |b|` (or a singular
//! block, or a non-finite result) hands the system to nalgebra's LU with partial pivoting.

use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};

/// Relative residual above which the block solution is replaced by the pivoted LU's.
const RESIDUAL: f64 = 1e-12;

/// The kick's matrix and right-hand side as 3 x 3 blocks (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Blocks {
    pub p: Matrix3<f64>,
    pub q: Matrix3<f64>,
    pub r: Matrix3<f64>,
    pub t: Matrix3<f64>,
    pub b1: Vector3<f64>,
    pub b2: Vector3<f64>,
}

impl Blocks {
    fn matrix(&self) -> Matrix6<f64> {
        let mut m = Matrix6::zeros();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.p);
        m.fixed_view_mut::<3, 3>(0, 3).copy_from(&self.q);
        m.fixed_view_mut::<3, 3>(3, 0).copy_from(&self.r);
        m.fixed_view_mut::<3, 3>(3, 3).copy_from(&self.t);
        m
    }
}

/// The solution `(dv, dw)`, or `None` if the matrix is singular.
#[inline]
pub(super) fn solve(a: &Blocks) -> Option<(Vector3<f64>, Vector3<f64>)> {
    if let Some((dv, dw)) = by_blocks(a) {
        let r1 = a.p * dv + a.q * dw - a.b1;
        let r2 = a.r * dv + a.t * dw - a.b2;
        let norm = amax(&[
            a.p.as_slice(),
            a.q.as_slice(),
            a.r.as_slice(),
            a.t.as_slice(),
        ]);
        let scale = norm * amax(&[dv.as_slice(), dw.as_slice()])
            + amax(&[a.b1.as_slice(), a.b2.as_slice()]);
        if amax(&[r1.as_slice(), r2.as_slice()]) <= RESIDUAL * scale {
            return Some((dv, dw));
        }
    }
    let b = Vector6::new(a.b1.x, a.b1.y, a.b1.z, a.b2.x, a.b2.y, a.b2.z);
    let x = a.matrix().lu().solve(&b)?;
    Some((
        Vector3::new(x[0], x[1], x[2]),
        Vector3::new(x[3], x[4], x[5]),
    ))
}

/// The largest magnitude in `parts` (plain loops: nalgebra's `amax` goes through its generic
/// SIMD comparisons, several times the cost here).
#[inline(always)]
fn amax(parts: &[&[f64]]) -> f64 {
    let mut m = 0.0f64;
    for part in parts {
        for v in *part {
            // A compare-and-select (one `maxpd`): a NaN never wins it, and a NaN anywhere in
            // the system has already made the solution non-finite.
            let a = v.abs();
            m = if a > m { a } else { m };
        }
    }
    m
}

/// The block elimination; `None` if a block is singular or the result is not finite.
#[inline(always)]
fn by_blocks(a: &Blocks) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let pi = if a.p[(1, 0)] == 0.0 && a.p[(2, 0)] == 0.0 && a.p[(2, 1)] == 0.0 {
        upper_inverse(&a.p)?
    } else {
        inverse(&a.p)?
    };
    let piq = pi * a.q;
    let si = inverse(&(a.t - a.r * piq))?;
    let y1 = pi * a.b1;
    let dw = si * (a.b2 - a.r * y1);
    let dv = y1 - piq * dw;
    (dv.iter().chain(dw.iter()).all(|v| v.is_finite())).then_some((dv, dw))
}

/// The inverse of a 3 x 3 matrix, the adjugate over the determinant (nalgebra's
/// `try_inverse`) with one division for the determinant's reciprocal instead of nine (a
/// division's throughput is a few multiplications'); `None` if the determinant is 0.
#[inline(always)]
pub(super) fn inverse(m: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let c00 = m[(1, 1)] * m[(2, 2)] - m[(2, 1)] * m[(1, 2)];
    let c10 = m[(1, 0)] * m[(2, 2)] - m[(2, 0)] * m[(1, 2)];
    let c20 = m[(1, 0)] * m[(2, 1)] - m[(2, 0)] * m[(1, 1)];
    let det = m[(0, 0)] * c00 - m[(0, 1)] * c10 + m[(0, 2)] * c20;
    if det == 0.0 {
        return None;
    }
    let r = 1.0 / det;
    Some(Matrix3::new(
        c00 * r,
        (m[(0, 2)] * m[(2, 1)] - m[(2, 2)] * m[(0, 1)]) * r,
        (m[(0, 1)] * m[(1, 2)] - m[(1, 1)] * m[(0, 2)]) * r,
        -c10 * r,
        (m[(0, 0)] * m[(2, 2)] - m[(2, 0)] * m[(0, 2)]) * r,
        (m[(1, 0)] * m[(0, 2)] - m[(1, 2)] * m[(0, 0)]) * r,
        c20 * r,
        (m[(2, 0)] * m[(0, 1)] - m[(2, 1)] * m[(0, 0)]) * r,
        (m[(0, 0)] * m[(1, 1)] - m[(1, 0)] * m[(0, 1)]) * r,
    ))
}

/// The inverse of an upper triangular 3 x 3 matrix (the kick's `P`: module docs), by back
/// substitution; `None` if a diagonal entry is 0.
#[inline(always)]
fn upper_inverse(m: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let (d0, d1, d2) = (m[(0, 0)], m[(1, 1)], m[(2, 2)]);
    if d0 == 0.0 || d1 == 0.0 || d2 == 0.0 {
        return None;
    }
    let (i0, i1, i2) = (1.0 / d0, 1.0 / d1, 1.0 / d2);
    let i01 = -m[(0, 1)] * i0 * i1;
    let i12 = -m[(1, 2)] * i1 * i2;
    let i02 = -(m[(0, 1)] * i12 + m[(0, 2)] * i2) * i0;
    Some(Matrix3::new(i0, i01, i02, 0.0, i1, i12, 0.0, 0.0, i2))
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    /// A kick's matrix: `diag(m I, I_w)` plus, per foot in contact, the negated `J^T K J` with
    /// the foot's rows `[e_a; rho x e_a]` and `K` its dampers (normal `c_n`, tangential `c_t`) and
    /// a tangential row's coupling to the normal one (`coupling c_n`; up to 20 `c_n` where a
    /// linearised stick damper meets a fast foot).
    fn kick_matrix(feet: &[(Vector3<f64>, f64, f64, [f64; 2])]) -> Matrix6<f64> {
        let mut a = Matrix6::zeros();
        for d in 0..3 {
            a[(d, d)] = 12.0;
        }
        let iw = Matrix3::new(0.12, 0.01, 0.0, 0.01, 0.25, 0.02, 0.0, 0.02, 0.3);
        a.fixed_view_mut::<3, 3>(3, 3).copy_from(&iw);
        for &(rho, c_n, c_t, coupling) in feet {
            let rows: [Vector6<f64>; 3] = core::array::from_fn(|ax| {
                let mut e = Vector3::zeros();
                e[ax] = 1.0;
                let t = rho.cross(&e);
                Vector6::new(e.x, e.y, e.z, t.x, t.y, t.z)
            });
            a += rows[2] * rows[2].transpose() * c_n;
            for ax in 0..2 {
                let g = rows[2] * (coupling[ax] * c_n) - rows[ax] * c_t;
                a -= rows[ax] * g.transpose();
            }
        }
        a
    }

    fn foot() -> impl Strategy<Value = (Vector3<f64>, f64, f64, [f64; 2])> {
        (
            (-0.25f64..0.25, -0.2f64..0.2, -0.55f64..-0.3),
            0.0f64..1.0,
            0.0f64..6.0,
            (-20.0f64..20.0, -20.0f64..20.0),
        )
            .prop_map(|((x, y, z), c_n, c_t, (kx, ky))| (Vector3::new(x, y, z), c_n, c_t, [kx, ky]))
    }

    fn blocks(m: &Matrix6<f64>, b: &Vector6<f64>) -> Blocks {
        Blocks {
            p: m.fixed_view::<3, 3>(0, 0).into_owned(),
            q: m.fixed_view::<3, 3>(0, 3).into_owned(),
            r: m.fixed_view::<3, 3>(3, 0).into_owned(),
            t: m.fixed_view::<3, 3>(3, 3).into_owned(),
            b1: b.fixed_rows::<3>(0).into_owned(),
            b2: b.fixed_rows::<3>(3).into_owned(),
        }
    }

    fn joined((dv, dw): (Vector3<f64>, Vector3<f64>)) -> Vector6<f64> {
        Vector6::new(dv.x, dv.y, dv.z, dw.x, dw.y, dw.z)
    }

    proptest! {
        #[test]
        fn it_solves_kick_matrices_as_the_pivoted_lu_does(
            feet in proptest::collection::vec(foot(), 0..=4),
            b in proptest::array::uniform6(-1.0f64..1.0),
        ) {
            let m = kick_matrix(&feet);
            let b = Vector6::from(b);
            let lu = m.lu().solve(&b).expect("a kick's matrix is regular");
            let a = blocks(&m, &b);
            prop_assert_eq!(a.matrix(), m);
            let x = joined(by_blocks(&a).expect("and its blocks are"));
            let err = (x - lu).amax() / lu.amax();
            prop_assert!(err < 1e-12, "{} against {} ({:e})", x, lu, err);
            let res = (m * x - b).amax() / (m.amax() * x.amax() + b.amax());
            prop_assert!(res < RESIDUAL, "residual {:e}", res);
        }
    }

    proptest! {
        #[test]
        fn the_3_by_3_inverses_are_nalgebras(
            e in proptest::array::uniform9(-3.0f64..3.0),
            d in proptest::array::uniform3(0.2f64..40.0),
        ) {
            let mut m = Matrix3::from_row_slice(&e);
            for i in 0..3 {
                m[(i, i)] += d[i];
            }
            let rel = |a: &Matrix3<f64>, b: &Matrix3<f64>| (a - b).amax() / b.amax();
            if let Some(want) = m.try_inverse() {
                let got = inverse(&m).expect("regular");
                prop_assert!(rel(&got, &want) < 1e-13 * m.amax() * want.amax(), "{} vs {}", got, want);
                prop_assert!((m * got - Matrix3::identity()).amax() < 1e-13 * m.amax() * got.amax());
            }
            let mut u = m;
            u[(1, 0)] = 0.0;
            u[(2, 0)] = 0.0;
            u[(2, 1)] = 0.0;
            let want = u.try_inverse().expect("a non-zero diagonal");
            let got = upper_inverse(&u).expect("a non-zero diagonal");
            prop_assert!(rel(&got, &want) < 1e-12 * u.amax() * want.amax(), "{} vs {}", got, want);
        }
    }

    #[test]
    fn singular_3_by_3_blocks_have_no_inverse() {
        let mut m = Matrix3::new(1.0, 2.0, 3.0, 2.0, 4.0, 6.0, 0.5, 1.0, -1.0);
        assert_eq!(inverse(&m), None);
        m = Matrix3::new(2.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 3.0);
        assert_eq!(upper_inverse(&m), None);
    }

    #[test]
    fn a_matrix_the_blocks_cannot_take_goes_to_the_pivoted_lu() {
        // P singular (a permutation that swaps the halves): the blocks fail, the LU does not.
        let mut m = Matrix6::zeros();
        for i in 0..3 {
            m[(i, i + 3)] = 2.0;
            m[(i + 3, i)] = 1.0 + i as f64;
        }
        m[(0, 1)] = 0.5;
        let b = Vector6::new(1.0, -2.0, 3.0, 0.5, 0.25, -1.0);
        assert_eq!(by_blocks(&blocks(&m, &b)), None);
        let x = joined(solve(&blocks(&m, &b)).expect("regular"));
        assert!((m * x - b).amax() < 1e-14, "{x}");
        // P nearly singular: the blocks' result is inaccurate, the residual check catches it.
        let mut m2 = m;
        for i in 0..3 {
            m2[(i, i)] = 1e-15;
        }
        let rel = |x: &Vector6<f64>| (m2 * x - b).amax() / (m2.amax() * x.amax() + b.amax());
        if let Some(x) = by_blocks(&blocks(&m2, &b)) {
            let x = joined(x);
            assert!(
                rel(&x) > RESIDUAL,
                "the blocks alone: {x}, residual {:e}",
                rel(&x)
            );
        }
        let x = joined(solve(&blocks(&m2, &b)).expect("regular"));
        assert!(rel(&x) < RESIDUAL, "{x}");
        // Singular: no solution.
        assert_eq!(solve(&blocks(&Matrix6::zeros(), &b)), None);
        let mut m3 = Matrix6::identity();
        m3[(4, 4)] = 0.0;
        assert_eq!(solve(&blocks(&m3, &b)), None);
    }
}
