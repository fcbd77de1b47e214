//! The constrained-model ground-force estimate: the paper's baseline (section IV-B).
//!
//! The stance feet are assumed fixed: `J vdot + Jdot v = 0` with J the stacked stance Jacobians
//! (3n x 6, `J_i = [I3, -R [r_i]x]`, docs/model.md section 4). With `M vdot + h = u_t + J^T lambda`:
//!
//! ```text
//!   lambda = -(J M^-1 J^T)^+ (J M^-1 (u_t - h) + Jdot v)
//! ```
//!
//! Sign convention: lambda is the force the ground exerts on each foot, world frame, so a robot
//! standing still on four feet with no thrust gets `sum lambda_z = m g` (tested). The paper prints
//! the opposite sign in its formula for lambda; with its own `J^T lambda` on the right-hand side of
//! the dynamics that would give a ground that pulls, so the sign is corrected here.
//!
//! With the feet fixed in the world, `r_i = R^T (p_F,i - p_B)` moves as
//! `rdot_i = -omega x r_i - R^T pdot_B`, which gives the compact `Jdot_i v = -(R omega) x pdot_B`
//! (the same for every foot). The real feet move relative to the body (the legs sweep), which this
//! model cannot know: one of the reasons it cannot track the ground forces.
//!
//! The Delassus matrix `D = J M^-1 J^T` has rank at most 6, and 5 with two feet (rotation about the
//! support line is free): that is the paper's point. Its pseudo-inverse is computed without a
//! 12x12 decomposition: with `G = J M^-1/2`, `D^+ = G (G^T G)^+2 G^T`, and `G^T G` is 6x6. Its
//! null space is the body's freedom about the stance feet, known in closed form, so one 6x6
//! Cholesky gives the pseudo-inverse (`ConstrainedModel::pinv_squared_fast`); a symmetric
//! eigen-decomposition with a relative threshold decides the near-degenerate cases and is the
//! reference the closed form is tested against. Fixed size, no allocation.

use nalgebra::{
    Matrix3, Matrix6, SMatrix, SVector, SymmetricEigen, UnitQuaternion, Vector3, Vector6,
};

/// Relative eigenvalue threshold of the pseudo-inverse.
const PINV_RTOL: f64 = 1e-9;
/// Two feet closer than this, m, leave the null space to the eigen path.
const MIN_SPAN_M: f64 = 1e-3;
/// The closed form's smallest Cholesky pivot, relative to the largest diagonal entry, below
/// which the eigen path decides (three feet near a line).
const MIN_PIVOT_RTOL: f64 = 1e-6;

/// The constrained-model estimator (stateless apart from the parameters).
#[derive(Debug, Clone)]
pub struct ConstrainedModel {
    /// M^-1/2 diagonal (principal axes; the config gives principal moments).
    m_inv_sqrt: Vector6<f64>,
}

impl ConstrainedModel {
    /// From the mass and the principal moments of inertia.
    pub fn new(mass: f64, principal_inertia: &Vector3<f64>) -> Self {
        let a = 1.0 / mass.sqrt();
        Self {
            m_inv_sqrt: Vector6::new(
                a,
                a,
                a,
                1.0 / principal_inertia.x.sqrt(),
                1.0 / principal_inertia.y.sqrt(),
                1.0 / principal_inertia.z.sqrt(),
            ),
        }
    }

    /// Per-foot forces (world frame) for the feet in `mask`. `r_body[i]`: CoM-to-foot in the body
    /// frame; `u_t` the thrust wrench, `h` the bias [-m g; w x I w]; `v` = [pdot (world); w (body)].
    pub fn estimate(
        &self,
        q: &UnitQuaternion<f64>,
        r_body: &[Vector3<f64>; 4],
        mask: u32,
        u_t: &Vector6<f64>,
        h: &Vector6<f64>,
        v: &Vector6<f64>,
    ) -> [Vector3<f64>; 4] {
        let mut out = [Vector3::zeros(); 4];
        if mask & 0xF == 0 {
            return out;
        }
        let rot = q.to_rotation_matrix();
        let rmat = rot.matrix();
        let m_inv: Vector6<f64> = self.m_inv_sqrt.component_mul(&self.m_inv_sqrt);
        let rhs = (u_t - h).component_mul(&m_inv); // M^-1 (u_t - h)
        let v_lin = Vector3::new(v[0], v[1], v[2]);
        let w_world = q * Vector3::new(v[3], v[4], v[5]);
        let jdot_v = -w_world.cross(&v_lin);

        let mut g = SMatrix::<f64, 12, 6>::zeros();
        let mut b = SVector::<f64, 12>::zeros();
        for i in 0..4 {
            if mask & (1 << i) == 0 {
                continue;
            }
            // J_i = [I3, -R [r_i]x]
            let r = r_body[i];
            let skew = nalgebra::Matrix3::new(0.0, -r.z, r.y, r.z, 0.0, -r.x, -r.y, r.x, 0.0);
            let jw = -rmat * skew;
            let mut ji = SMatrix::<f64, 3, 6>::zeros();
            ji.fixed_view_mut::<3, 3>(0, 0).fill_with_identity();
            ji.fixed_view_mut::<3, 3>(0, 3).copy_from(&jw);
            let bi = ji * rhs + jdot_v;
            b.fixed_rows_mut::<3>(3 * i).copy_from(&bi);
            // G_i = J_i M^-1/2 (column scaling)
            for c in 0..6 {
                for rr in 0..3 {
                    g[(3 * i + rr, c)] = ji[(rr, c)] * self.m_inv_sqrt[c];
                }
            }
        }
        let s = g.transpose() * g;
        let gtb = g.transpose() * b;
        let y = self
            .pinv_squared_fast(&s, &gtb, rmat, r_body, mask)
            .unwrap_or_else(|| pinv_squared_eigen(&s, &gtb));
        let lambda = -(g * y);
        for (i, f) in out.iter_mut().enumerate() {
            if mask & (1 << i) != 0 {
                *f = lambda.fixed_rows::<3>(3 * i).into_owned();
            }
        }
        out
    }

    /// `(S^+)^2 y` from the null space of the stance feet, known in closed form: with one foot
    /// the body may turn about it (3 directions), with two about their support line (1), with
    /// three or more not at all. With `Z` an orthonormal basis of that null space (in the scaled
    /// coordinates of `G`), `S + Z Z^T` is positive definite and `S^+ = (S + Z Z^T)^-1 - Z Z^T`:
    /// one 6x6 Cholesky instead of the eigen-decomposition. `None` where the geometry is near
    /// degenerate (feet closer than 1 mm, three feet near a line, a small pivot): the eigen
    /// path decides those with its threshold.
    fn pinv_squared_fast(
        &self,
        s: &Matrix6<f64>,
        y: &Vector6<f64>,
        rmat: &Matrix3<f64>,
        r_body: &[Vector3<f64>; 4],
        mask: u32,
    ) -> Option<Vector6<f64>> {
        let mut feet = (0..4).filter(|i| mask & (1 << i) != 0);
        let first = feet.next()?;
        let second = feet.next();
        // A body motion [v; w] (v world, w body) that keeps foot `i` still: v = -R (w x r_i).
        let about = |i: usize, w: Vector3<f64>| {
            let v = -(rmat * w.cross(&r_body[i]));
            Vector6::new(v.x, v.y, v.z, w.x, w.y, w.z).component_div(&self.m_inv_sqrt)
        };
        let mut z = [Vector6::zeros(); 3];
        let n_null = match second {
            None => {
                for (k, zk) in z.iter_mut().enumerate() {
                    *zk = about(first, Vector3::ith(k, 1.0));
                }
                3
            }
            Some(j) if feet.next().is_none() => {
                let l = r_body[j] - r_body[first];
                if l.norm() < MIN_SPAN_M {
                    return None;
                }
                z[0] = about(first, l.normalize());
                1
            }
            Some(_) => 0,
        };
        // Gram-Schmidt (the three of one foot are independent: their w parts are).
        for k in 0..n_null {
            for m in 0..k {
                let d = z[m].dot(&z[k]);
                z[k] -= z[m] * d;
            }
            z[k] = z[k].normalize();
        }
        let mut sz = *s;
        for zk in &z[..n_null] {
            sz += zk * zk.transpose();
        }
        let ch = sz.cholesky()?;
        let max_diag = (0..6).map(|k| sz[(k, k)]).fold(0.0_f64, f64::max);
        let min_pivot = (0..6)
            .map(|k| ch.l_dirty()[(k, k)].powi(2))
            .fold(f64::INFINITY, f64::min);
        if min_pivot < MIN_PIVOT_RTOL * max_diag {
            return None;
        }
        let project = |mut w: Vector6<f64>| {
            for zk in &z[..n_null] {
                w -= zk * zk.dot(&w);
            }
            w
        };
        let y1 = project(ch.solve(y));
        Some(project(ch.solve(&y1)))
    }
}

/// `(S^+)^2 y` by the symmetric eigen-decomposition of `S`, eigenvalues below `PINV_RTOL` of the
/// largest taken as zero: the general path, and the reference the closed form is tested against.
fn pinv_squared_eigen(s: &Matrix6<f64>, y: &Vector6<f64>) -> Vector6<f64> {
    let eig = SymmetricEigen::new(*s);
    let lmax = eig.eigenvalues.iter().cloned().fold(0.0_f64, f64::max);
    let mut s_pinv2 = Matrix6::zeros();
    for k in 0..6 {
        let l = eig.eigenvalues[k];
        if l > PINV_RTOL * lmax {
            let vk = eig.eigenvectors.column(k);
            s_pinv2 += vk * vk.transpose() / (l * l);
        }
    }
    s_pinv2 * y
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn feet() -> [Vector3<f64>; 4] {
        [
            Vector3::new(0.175, -0.12, -0.48),
            Vector3::new(0.175, 0.12, -0.48),
            Vector3::new(-0.175, -0.12, -0.48),
            Vector3::new(-0.175, 0.12, -0.48),
        ]
    }

    fn h_static(m: f64) -> Vector6<f64> {
        Vector6::new(0.0, 0.0, m * 9.81, 0.0, 0.0, 0.0)
    }

    #[test]
    fn standing_still_on_four_feet_carries_the_weight_less_thrust() {
        let m = 8.0;
        let cm = ConstrainedModel::new(m, &Vector3::new(0.075, 0.15, 0.195));
        let q = UnitQuaternion::identity();
        for thrust in [0.0, 12.0, 40.0] {
            let u_t = Vector6::new(0.0, 0.0, thrust, 0.0, 0.0, 0.0);
            let f = cm.estimate(&q, &feet(), 0b1111, &u_t, &h_static(m), &Vector6::zeros());
            let fz: f64 = f.iter().map(|f| f.z).sum();
            assert_relative_eq!(fz, m * 9.81 - thrust, epsilon = 1e-9);
            // Symmetric stance: equal shares, no tangential force.
            for fi in &f {
                assert_relative_eq!(fi.z, (m * 9.81 - thrust) / 4.0, epsilon = 1e-9);
                assert!(fi.x.abs() < 1e-9 && fi.y.abs() < 1e-9);
            }
        }
    }

    #[test]
    fn two_feet_delassus_is_rank_deficient_but_weight_is_carried() {
        let m = 8.0;
        let cm = ConstrainedModel::new(m, &Vector3::new(0.075, 0.15, 0.195));
        let q = UnitQuaternion::identity();
        let f = cm.estimate(
            &q,
            &feet(),
            0b1001,
            &Vector6::zeros(),
            &h_static(m),
            &Vector6::zeros(),
        );
        let fz: f64 = f.iter().map(|f| f.z).sum();
        // CoM over the diagonal support line: the weight is carried by the pair.
        assert_relative_eq!(fz, m * 9.81, epsilon = 1e-6);
        assert_eq!(f[1], Vector3::zeros());
    }

    /// The closed-form null space gives the eigen path's pseudo-inverse on every stance set, in
    /// tilted and turning poses, and on near-degenerate feet hands over to it.
    #[test]
    fn the_closed_form_matches_the_eigen_pseudo_inverse_on_every_stance_set() {
        let m = 8.0;
        let cm = ConstrainedModel::new(m, &Vector3::new(0.075, 0.15, 0.195));
        let mut checked = 0;
        for (pose, q) in [
            UnitQuaternion::identity(),
            UnitQuaternion::from_euler_angles(0.2, -0.15, 0.7),
            UnitQuaternion::from_euler_angles(-0.4, 0.3, -2.0),
        ]
        .iter()
        .enumerate()
        {
            let rmat = *q.to_rotation_matrix().matrix();
            let mut r = feet();
            r[1].x += 0.03 * pose as f64;
            r[2].z -= 0.02 * pose as f64;
            for mask in 1..16u32 {
                // S and G^T b as `estimate` builds them, from a body that moves and turns.
                let g = |i: usize| {
                    let rr = r[i];
                    let skew = Matrix3::new(0.0, -rr.z, rr.y, rr.z, 0.0, -rr.x, -rr.y, rr.x, 0.0);
                    let mut ji = SMatrix::<f64, 3, 6>::zeros();
                    ji.fixed_view_mut::<3, 3>(0, 0).fill_with_identity();
                    ji.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-rmat * skew));
                    for c in 0..6 {
                        for k in 0..3 {
                            ji[(k, c)] *= cm.m_inv_sqrt[c];
                        }
                    }
                    ji
                };
                let mut s = Matrix6::zeros();
                let mut y = Vector6::zeros();
                for i in (0..4).filter(|i| mask & (1 << i) != 0) {
                    let gi = g(i);
                    s += gi.transpose() * gi;
                    y += gi.transpose() * Vector3::new(0.3 * i as f64 - 0.4, 1.1, 9.0 - i as f64);
                }
                let fast = cm
                    .pinv_squared_fast(&s, &y, &rmat, &r, mask)
                    .expect("a well-spread stance takes the closed form");
                let reference = pinv_squared_eigen(&s, &y);
                assert_relative_eq!(fast, reference, epsilon = 1e-9, max_relative = 1e-9);
                checked += 1;
            }
        }
        assert_eq!(checked, 45);
        // Two feet 0.1 mm apart, three in a line: the eigen path decides.
        let mut r = feet();
        r[3] = r[0] + Vector3::new(1e-4, 0.0, 0.0);
        let id = Matrix3::identity();
        let s = Matrix6::identity();
        assert!(
            cm.pinv_squared_fast(&s, &Vector6::zeros(), &id, &r, 0b1001)
                .is_none()
        );
        let line = [
            Vector3::new(0.2, 0.0, -0.48),
            Vector3::new(0.0, 0.0, -0.48),
            Vector3::new(-0.2, 0.0, -0.48),
            Vector3::zeros(),
        ];
        let f = cm.estimate(
            &UnitQuaternion::identity(),
            &line,
            0b0111,
            &Vector6::zeros(),
            &h_static(m),
            &Vector6::zeros(),
        );
        let fz: f64 = f.iter().map(|f| f.z).sum();
        assert_relative_eq!(fz, m * 9.81, epsilon = 1e-6);
    }
}
