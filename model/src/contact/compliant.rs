//! The exact solve of the kick with the shear springs ([`ContactSolver::direct_compliant`]).
//!
//! With the shear springs every row of the kick is affine in the body's six velocity changes
//! `dnu` once the modes are fixed (contact or not per foot, stick or slide per axis), but for the
//! stick row's damper, whose impulse `beta L_n u_a` is the product of two unknowns:
//!
//! ```text
//! normal:  L_n = a_n - c_n u_n                    a_n = -h k z, c_n = h d
//! stick:   L_a = -kappa delta_a L_n - beta L_n u_a - h mu_v u_a
//! slide:   L_a = -sg s L_n - h mu_v u_a           sg: the slip's sign
//! lifted:  L_a = -h mu_v u_a
//! ```
//!
//! with `u = u_free + J dnu`. The product is linearised about the last iterate `(L_n0, u_a0)`
//! (a Newton step: `L_n u_a ~ L_n0 u_a + u_a0 L_n - L_n0 u_a0`), so `M dnu = sum_r J_r^T L_r`
//! is one 6 x 6 linear system (solved by blocks, `block6.rs`). Its solution is checked against
//! every condition (a normal impulse of at least 0; a stuck axis's spring and damper within
//! `s L_n`; a sliding one's beyond it, pulling its way) and against the linearisation: what it
//! missed, `beta (L_n - L_n0) (u_a - u_a0)`, may be at most 1e-5 of the axis's friction bound
//! `s L_n` (a 30 N foot's friction off by 1e-4 N at most, and a stuck foot's velocity by
//! `1e-5 s / beta`, 1.5e-8 m/s). A violated mode switches, a missed product moves the
//! linearisation point, and it repeats. It follows the first Gauss-Seidel sweep (the modes it
//! shows, the iterate it starts from) and replaces the rest when it settles (one or two solves
//! in a gait); the sweeps go on when it does not.
//!
//! (The first version lagged only the damper's scale, `beta L_n0 u_a`, and repeated until the
//! normal impulse stopped changing by 1e-6 of itself: 2.03 solves a kick in the plant bench's
//! trot, against 1.64 with the Newton step accepted at 1e-7 of the bound, and 1.26 at 1e-5;
//! the paper's scenario moved by 1e-10 relative between the last two.)

use nalgebra::{Matrix3, Vector3};

use super::block6::{self, Blocks};
use super::{ContactSolver, DIRECT_ITERATIONS, KickRows, Mode};
use crate::LEGS;

/// What the stick row's linearised damper may miss, relative to that axis's friction bound
/// `s L_n`, before the solve is repeated about its own solution.
const LINEARISATION_SETTLED: f64 = 1e-5;

impl ContactSolver {
    /// The exact solution of the compliant kick `rows` for the modes the impulses `lam` show
    /// (the module docs), with `(dv0, dw0)` the body's velocity change of `lam`; writes the
    /// impulses to `lam`. `None` if it does not settle in a few iterations.
    pub(super) fn direct_compliant(
        &self,
        rows: &KickRows,
        lam: &mut [[f64; 3]; LEGS],
        (dv0, dw0): (Vector3<f64>, Vector3<f64>),
    ) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let KickRows {
            h,
            iw,
            feet,
            active,
            s,
            a_s,
        } = *rows;
        let (k, d, mu_v) = (self.k, self.d, self.mu_v);
        let mass = 1.0 / self.inv_mass;
        let inertia_w = block6::inverse(iw)?;
        let mut normal = [false; LEGS];
        let mut mode = [[Mode::Stick; 2]; LEGS];
        let mut scale = [0.0; LEGS];
        // The stick rows' product `L_n u_a` is linearised (Newton) about the last iterate:
        // `scale` is its normal impulse, `lin_u` its tangential foot velocity.
        let mut lin_u = [[0.0; 2]; LEGS];
        for i in 0..LEGS {
            if !active[i] {
                continue;
            }
            let du = dv0 + dw0.cross(&Vector3::from(feet[i].rho));
            lin_u[i] = [feet[i].u_free[0] + du.x, feet[i].u_free[1] + du.y];
            normal[i] = lam[i][2] > 0.0;
            scale[i] = lam[i][2].max(0.0);
            for a in 0..2 {
                let beta = s[i][a] * lam[i][2];
                // The warm start's axis at its bound slides, pulling the way its force points.
                mode[i][a] = if lam[i][a].abs() < beta * (1.0 - 1e-9) {
                    Mode::Stick
                } else {
                    Mode::Slide(-(1.0f64.copysign(lam[i][a])))
                };
            }
        }
        for _ in 0..DIRECT_ITERATIONS {
            let mut a = Blocks {
                p: Matrix3::identity() * mass,
                q: Matrix3::zeros(),
                r: Matrix3::zeros(),
                t: inertia_w,
                b1: Vector3::zeros(),
                b2: Vector3::zeros(),
            };
            for i in 0..LEGS {
                if !active[i] {
                    continue;
                }
                let f = feet[i].u_free;
                let (a_n, c_n) = (-h * k * feet[i].z, h * d);
                let n0 = a_n - c_n * f[2];
                // The foot's impulses as `L = alpha + K du`, `du = J dnu` its velocity change:
                // rows x, y, n of `K` per impulse row, columns per velocity component.
                let mut kf = Matrix3::zeros();
                let mut alpha = Vector3::zeros();
                if normal[i] {
                    kf[(2, 2)] = -c_n;
                    alpha.z = n0;
                }
                let c_t = self.d_shear * scale[i] + h * mu_v;
                for ax in 0..2 {
                    let (al, k_aa, k_an) = match (normal[i], mode[i][ax]) {
                        (true, Mode::Stick) => {
                            let a_lin = a_s[i][ax] - self.d_shear * lin_u[i][ax];
                            (
                                a_lin * n0 - c_t * f[ax] + self.d_shear * scale[i] * lin_u[i][ax],
                                -c_t,
                                -a_lin * c_n,
                            )
                        }
                        (true, Mode::Slide(sg)) => (
                            -sg * s[i][ax] * n0 - h * mu_v * f[ax],
                            -h * mu_v,
                            sg * s[i][ax] * c_n,
                        ),
                        (false, _) => (-h * mu_v * f[ax], -h * mu_v, 0.0),
                    };
                    alpha[ax] = al;
                    kf[(ax, ax)] = k_aa;
                    kf[(ax, 2)] = k_an;
                }
                // `J = [I, -X]` with `X = [rho]x`: `M dnu = sum J^T L` leaves the blocks
                // `m I - K`, `K X`, `-X K`, `I_w + X K X` and the right-hand side `(alpha, X alpha)`.
                let rho = Vector3::from(feet[i].rho);
                add_foot_blocks(&mut a, &kf, &rho);
                a.b1 += alpha;
                a.b2 += rho.cross(&alpha);
            }
            let (dv, dw) = block6::solve(&a)?;
            let mut new = [[0.0; 3]; LEGS];
            let mut changed = false;
            for i in 0..LEGS {
                if !active[i] {
                    continue;
                }
                let f = feet[i].u_free;
                let du = dv + dw.cross(&Vector3::from(feet[i].rho));
                let u = [f[0] + du.x, f[1] + du.y, f[2] + du.z];
                let ln = h * (-k * feet[i].z - d * u[2]);
                if normal[i] && ln < 0.0 {
                    normal[i] = false;
                    changed = true;
                } else if !normal[i] && ln > 0.0 {
                    normal[i] = true;
                    mode[i] = [Mode::Stick; 2];
                    changed = true;
                }
                let ln = if normal[i] { ln.max(0.0) } else { 0.0 };
                new[i][2] = ln;
                // The normal impulse this solve linearised about: the impulses reported must be
                // the solve's own (linearised) ones, or the body's velocity change and their sum
                // part; the next solve linearises about `ln`.
                let used = scale[i];
                scale[i] = ln;
                for ax in 0..2 {
                    if mode[i][ax] != Mode::Stick || !normal[i] {
                        lin_u[i][ax] = u[ax];
                    }
                    if !normal[i] {
                        new[i][ax] = -h * mu_v * u[ax];
                        continue;
                    }
                    let beta = s[i][ax] * ln;
                    // What the spring and damper would carry if the axis stuck.
                    let held = a_s[i][ax] * ln - self.d_shear * ln * u[ax];
                    match mode[i][ax] {
                        Mode::Stick => {
                            let u0 = lin_u[i][ax];
                            new[i][ax] = a_s[i][ax] * ln
                                - self.d_shear * (used * u[ax] + u0 * ln - used * u0)
                                - h * mu_v * u[ax];
                            lin_u[i][ax] = u[ax];
                            // What the linearisation missed.
                            let missed = self.d_shear * (ln - used) * (u[ax] - u0);
                            if missed.abs() > LINEARISATION_SETTLED * beta {
                                changed = true;
                            }
                            if held.abs() > beta * (1.0 + 1e-12) {
                                mode[i][ax] = Mode::Slide(-(1.0f64.copysign(held)));
                                changed = true;
                            }
                        }
                        Mode::Slide(sg) => {
                            new[i][ax] = -sg * beta - h * mu_v * u[ax];
                            if held.abs() < beta * (1.0 - 1e-12) || held * sg > 0.0 {
                                mode[i][ax] = Mode::Stick;
                                changed = true;
                            }
                        }
                    }
                }
            }
            if !changed {
                *lam = new;
                return Some((dv, dw));
            }
        }
        None
    }
}

/// One foot's share of the kick's blocks, `P -= K`, `Q += K X`, `R -= X K`, `T += X K X` with
/// `X = [rho]x`, for its impulse rows `K` (rows x, y, n; columns the velocity components), which
/// has only five entries that can be non-zero: the diagonal and the tangential rows' pull on the
/// normal velocity, `K[0][2]` and `K[1][2]`. Written out over those and the skew matrix's six,
/// instead of three general 3 x 3 products (81 multiplications; 36 here).
#[inline(always)]
fn add_foot_blocks(a: &mut Blocks, kf: &Matrix3<f64>, rho: &Vector3<f64>) {
    let (kx, ky, kn) = (kf[(0, 0)], kf[(1, 1)], kf[(2, 2)]);
    let (kxn, kyn) = (kf[(0, 2)], kf[(1, 2)]);
    debug_assert!(
        kf[(1, 0)] == 0.0 && kf[(2, 0)] == 0.0 && kf[(0, 1)] == 0.0 && kf[(2, 1)] == 0.0,
        "a foot's impulse rows couple only to their own axis and the normal: {kf}"
    );
    let (rx, ry, rz) = (rho.x, rho.y, rho.z);
    // X = [[0, -rz, ry], [rz, 0, -rx], [-ry, rx, 0]].
    // K X: row 0 = kx X[0] + kxn X[2], row 1 = ky X[1] + kyn X[2], row 2 = kn X[2].
    let kxm = Matrix3::new(
        -kxn * ry,
        -kx * rz + kxn * rx,
        kx * ry,
        ky * rz - kyn * ry,
        kyn * rx,
        -ky * rx,
        -kn * ry,
        kn * rx,
        0.0,
    );
    // X K: column 0 = kx X[:,0], column 1 = ky X[:,1], column 2 = kxn X[:,0] + kyn X[:,1] + kn X[:,2].
    let xk = Matrix3::new(
        0.0,
        -ky * rz,
        -kyn * rz + kn * ry,
        kx * rz,
        0.0,
        kxn * rz - kn * rx,
        -kx * ry,
        ky * rx,
        -kxn * ry + kyn * rx,
    );
    // (X K) X, with X's zero diagonal.
    let xkx = Matrix3::new(
        xk[(0, 1)] * rz - xk[(0, 2)] * ry,
        -xk[(0, 0)] * rz + xk[(0, 2)] * rx,
        xk[(0, 0)] * ry - xk[(0, 1)] * rx,
        xk[(1, 1)] * rz - xk[(1, 2)] * ry,
        -xk[(1, 0)] * rz + xk[(1, 2)] * rx,
        xk[(1, 0)] * ry - xk[(1, 1)] * rx,
        xk[(2, 1)] * rz - xk[(2, 2)] * ry,
        -xk[(2, 0)] * rz + xk[(2, 2)] * rx,
        xk[(2, 0)] * ry - xk[(2, 1)] * rx,
    );
    a.p -= kf;
    a.q += kxm;
    a.r -= xk;
    a.t += xkx;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dynamics::skew;

    #[test]
    fn foot_blocks_are_the_general_products() {
        for k in 0..50 {
            let t = f64::from(k);
            let rho = Vector3::new(
                (0.7 * t).sin() * 0.4,
                (1.3 * t).cos() * 0.3,
                -0.45 + 0.01 * t,
            );
            let mut kf = Matrix3::zeros();
            kf[(0, 0)] = -0.3 - (0.2 * t).sin().abs();
            kf[(1, 1)] = -0.25 * (1.0 + (0.9 * t).cos().abs());
            kf[(2, 2)] = if k % 3 == 0 { 0.0 } else { -2.0 - t };
            kf[(0, 2)] = (0.5 * t).cos() * 0.2;
            kf[(1, 2)] = -(0.4 * t).sin() * 0.3;
            let start = Blocks {
                p: Matrix3::identity() * 35.0,
                q: Matrix3::from_fn(|r, c| 0.1 * (r as f64) - 0.05 * (c as f64)),
                r: Matrix3::from_fn(|r, c| 0.02 * (r * c) as f64),
                t: Matrix3::identity() * 1.5,
                b1: Vector3::zeros(),
                b2: Vector3::zeros(),
            };
            let mut a = start;
            add_foot_blocks(&mut a, &kf, &rho);
            let x = skew(&rho);
            let want = [
                start.p - kf,
                start.q + kf * x,
                start.r - x * kf,
                start.t + x * kf * x,
            ];
            for (got, want) in [a.p, a.q, a.r, a.t].iter().zip(&want) {
                assert!((got - want).amax() < 1e-13, "{k}: {got} vs {want}");
            }
        }
    }
}
