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
//! missed, `beta (L_n - L_n0) (u_a - u_a0)`, may be at most 1e-7 of the axis's friction bound
//! `s L_n`. A violated mode switches, a missed product moves the linearisation point, and it
//! repeats. It follows the first Gauss-Seidel sweep (the modes it shows, the iterate it starts
//! from) and replaces the rest when it settles (one or two solves in a gait); the sweeps go on
//! when it does not.
//!
//! (The first version lagged only the damper's scale, `beta L_n0 u_a`, and repeated until the
//! normal impulse stopped changing by 1e-6 of itself: 2.03 solves a kick in the plant bench's
//! trot, against 1.64 with the Newton step.)

use nalgebra::{Matrix3, Vector3};

use super::block6::{self, Blocks};
use super::{ContactSolver, DIRECT_ITERATIONS, KickRows, Mode};
use crate::LEGS;
use crate::dynamics::skew;

/// What the stick row's linearised damper may miss, relative to that axis's friction bound
/// `s L_n`, before the solve is repeated about its own solution.
const LINEARISATION_SETTLED: f64 = 1e-7;

impl ContactSolver {
    /// The exact solution of the compliant kick `rows` for the modes the impulses `lam` show
    /// (the module docs); writes the impulses to `lam`. `None` if it does not settle in a few
    /// iterations.
    pub(super) fn direct_compliant(
        &self,
        rows: &KickRows,
        lam: &mut [[f64; 3]; LEGS],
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
        let inertia_w = iw.try_inverse()?;
        let mut normal = [false; LEGS];
        let mut mode = [[Mode::Stick; 2]; LEGS];
        let mut scale = [0.0; LEGS];
        // The stick rows' product `L_n u_a` is linearised (Newton) about the last iterate:
        // `scale` is its normal impulse, `lin_u` its tangential foot velocity.
        let mut lin_u = [[0.0; 2]; LEGS];
        let (mut dv0, mut dw0) = (Vector3::zeros(), Vector3::zeros());
        for i in 0..LEGS {
            let l = Vector3::from(lam[i]);
            dv0 += l * self.inv_mass;
            dw0 += iw * Vector3::from(feet[i].rho).cross(&l);
        }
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
                let x = skew(&rho);
                let xk = x * kf;
                a.p -= kf;
                a.q += kf * x;
                a.r -= xk;
                a.t += xk * x;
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
