//! The exact solve of the kick with the shear springs ([`ContactSolver::direct_compliant`]).
//!
//! With the shear springs every row of the kick is affine in the body's six velocity changes
//! `dnu` once the modes are fixed (contact or not per foot, stick or slide per axis), but for the
//! shear damper's product with the normal impulse, which is taken at the last iterate:
//!
//! ```text
//! normal:  L_n = a_n - c_n u_n                    a_n = -h k z, c_n = h d
//! stick:   L_a = -kappa delta_a L_n - c_t u_a     c_t = beta L_n(last) + h mu_v
//! slide:   L_a = -sg s L_n - h mu_v u_a           sg: the slip's sign
//! lifted:  L_a = -h mu_v u_a
//! ```
//!
//! with `u = u_free + J dnu`, so `M dnu = sum_r J_r^T L_r` is one 6 x 6 linear system. Its
//! solution is checked against every condition (normal impulse >= 0; a stuck axis's spring and
//! damper within `s L_n`; a sliding one's beyond it, pulling its way; the normal impulse the
//! damper was scaled with); a violated mode switches and it repeats. It follows the first
//! Gauss-Seidel sweep (the modes it shows) and replaces the rest when it settles (one or two
//! solves in a gait); the sweeps go on when it does not.

use nalgebra::{Vector3, Vector6};

use super::{ContactSolver, DIRECT_ITERATIONS, KickRows, Mode, jacobian_row};
use crate::LEGS;

/// Relative change of a normal impulse below which the damper's lagged scale counts as settled.
const NORMAL_SETTLED: f64 = 1e-6;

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
        let m0 = self.mass_matrix(iw)?;
        let jrow = |i: usize, a: usize| jacobian_row(&feet[i], a);
        let mut normal = [false; LEGS];
        let mut mode = [[Mode::Stick; 2]; LEGS];
        let mut scale = [0.0; LEGS];
        for i in 0..LEGS {
            if !active[i] {
                continue;
            }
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
            let mut a_mat = m0;
            let mut b = Vector6::zeros();
            for i in 0..LEGS {
                if !active[i] {
                    continue;
                }
                let f = feet[i].u_free;
                let jn = jrow(i, 2);
                let (a_n, c_n) = (-h * k * feet[i].z, h * d);
                let n0 = a_n - c_n * f[2];
                if normal[i] {
                    a_mat += jn * jn.transpose() * c_n;
                    b += jn * n0;
                }
                let c_t = self.d_shear * scale[i] + h * mu_v;
                for ax in 0..2 {
                    let jt = jrow(i, ax);
                    // L_t = alpha + g . dnu
                    let (alpha, g) = match (normal[i], mode[i][ax]) {
                        (true, Mode::Stick) => (
                            a_s[i][ax] * n0 - c_t * f[ax],
                            jn * (-a_s[i][ax] * c_n) - jt * c_t,
                        ),
                        (true, Mode::Slide(sg)) => (
                            -sg * s[i][ax] * n0 - h * mu_v * f[ax],
                            jn * (sg * s[i][ax] * c_n) - jt * (h * mu_v),
                        ),
                        (false, _) => (-h * mu_v * f[ax], -jt * (h * mu_v)),
                    };
                    a_mat -= jt * g.transpose();
                    b += jt * alpha;
                }
            }
            let dnu = a_mat.lu().solve(&b)?;
            let dv = Vector3::new(dnu[0], dnu[1], dnu[2]);
            let dw = Vector3::new(dnu[3], dnu[4], dnu[5]);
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
                if (ln - scale[i]).abs() > NORMAL_SETTLED * ln.max(1e-12) {
                    changed = true;
                }
                // The damper's scale this solve used (the impulses must be the solve's own, or
                // the body's velocity change and their sum part); the next solve takes `ln`.
                let used = scale[i];
                scale[i] = ln;
                for ax in 0..2 {
                    if !normal[i] {
                        new[i][ax] = -h * mu_v * u[ax];
                        continue;
                    }
                    let beta = s[i][ax] * ln;
                    // What the spring and damper would carry if the axis stuck.
                    let held = a_s[i][ax] * ln - self.d_shear * ln * u[ax];
                    match mode[i][ax] {
                        Mode::Stick => {
                            new[i][ax] = a_s[i][ax] * ln - (self.d_shear * used + h * mu_v) * u[ax];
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
