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
//! 12x12 decomposition: with `G = J M^-1/2`, `D^+ = G (G^T G)^+2 G^T`, and `G^T G` is 6x6
//! (one symmetric eigen-decomposition per tick, fixed size, no allocation).

use nalgebra::{SMatrix, SVector, SymmetricEigen, UnitQuaternion, Vector3, Vector6};

/// Relative eigenvalue threshold of the pseudo-inverse.
const PINV_RTOL: f64 = 1e-9;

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
        let eig = SymmetricEigen::new(s);
        let lmax = eig.eigenvalues.iter().cloned().fold(0.0_f64, f64::max);
        let mut s_pinv2 = nalgebra::Matrix6::zeros();
        for k in 0..6 {
            let l = eig.eigenvalues[k];
            if l > PINV_RTOL * lmax {
                let vk = eig.eigenvectors.column(k);
                s_pinv2 += vk * vk.transpose() / (l * l);
            }
        }
        let lambda = -(g * (s_pinv2 * (g.transpose() * b)));
        for (i, f) in out.iter_mut().enumerate() {
            if mask & (1 << i) != 0 {
                *f = lambda.fixed_rows::<3>(3 * i).into_owned();
            }
        }
        out
    }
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
}
