//! Attitude PD on roll and pitch, and the closed-form allocation to the four EDFs.
//!
//! PD (docs/model.md section 8.5; paper section III-B): `[M_x, M_y] = Kp (Phi_ref - Phi) - Kd omega`.
//! The paper prints `+ Kd Phidot`; that is anti-damping, so damping (`-Kd`) is used, on the body
//! rates. Yaw cannot be made: every EDF thrusts along body +z, so no combination of thrusts gives
//! a moment about body z (the allocation matrix has no yaw row).
//!
//! Allocation (section 8.6): the EDF at body position (x_j, y_j, 0) thrusting T_j along +z gives
//! the wrench `[F_z, M_x, M_y] = sum_j [1, y_j, -x_j] T_j` (p x e_z T = [y T, -x T, 0]). With the
//! 3x4 matrix A, the request w = [4 T_bias, M_x, M_y] is met by the minimum-norm `T = A^+ w`
//! (A^+ computed once). When that leaves [0, T_max], attitude has priority: the collective F_z is
//! moved first (each T_j is affine in F_z for fixed moments), and only when no collective fits the
//! moments are scaled down by the largest factor s in [0, 1] that fits. Both steps are closed form
//! (the feasible s is the minimum over thruster pairs of a linear bound). No optimiser.

use nalgebra::{Matrix3x4, Matrix4x3, Vector3, Vector4};

/// The allocation, built once from the thruster geometry.
#[derive(Debug, Clone)]
pub struct Allocator {
    a: Matrix3x4<f64>,
    pinv: Matrix4x3<f64>,
    max_thrust: f64,
    bias: f64,
}

/// What the allocator produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Allocation {
    /// Thrust per EDF, N, each in [0, T_max].
    pub thrust: [f64; 4],
    /// The wrench [F_z, M_x, M_y] those thrusts make.
    pub achieved: Vector3<f64>,
    /// Scale applied to the requested moments (1 = met).
    pub moment_scale: f64,
    /// True when the request could not be met exactly.
    pub saturated: bool,
}

impl Allocator {
    /// From thruster positions (body frame), T_max and the bias thrust per EDF.
    /// Returns `None` when the geometry cannot make both moments (rank < 3) or the EDFs do not
    /// surround the CoM.
    pub fn new(thruster: &[Vector3<f64>; 4], max_thrust: f64, bias: f64) -> Option<Self> {
        let mut a = Matrix3x4::zeros();
        for (j, p) in thruster.iter().enumerate() {
            a[(0, j)] = 1.0;
            a[(1, j)] = p.y;
            a[(2, j)] = -p.x;
        }
        let aat = a * a.transpose();
        let inv = aat.try_inverse()?;
        let pinv = a.transpose() * inv;
        // The closed-form saturation needs every EDF to add to the collective (true for any
        // layout that surrounds the CoM).
        if pinv.column(0).iter().any(|x| *x <= 0.0) {
            return None;
        }
        Some(Self {
            a,
            pinv,
            max_thrust,
            bias,
        })
    }

    /// The collective thrust requested when nothing else is asked for: 4 x bias.
    pub fn bias_collective(&self) -> f64 {
        4.0 * self.bias
    }

    /// The wrench [F_z, M_x, M_y] made by `thrust`.
    pub fn wrench(&self, thrust: &[f64; 4]) -> Vector3<f64> {
        self.a * Vector4::from_column_slice(thrust)
    }

    /// Allocates [F_z, M_x, M_y] with attitude priority.
    pub fn allocate(&self, request: &Vector3<f64>) -> Allocation {
        let fz = request.x;
        let m = Vector3::new(0.0, request.y, request.z);
        // T(F_z, s) = a F_z + s b, a = pinv column 0, b = pinv [0, Mx, My].
        let a: Vector4<f64> = self.pinv.column(0).into();
        let b: Vector4<f64> = self.pinv * m;
        let t_max = self.max_thrust;
        // Largest s in [0, 1] for which some F_z keeps every T_j in [0, T_max]:
        // for every pair (j, k): lower bound of F_z from j <= upper bound from k, i.e.
        // -s b_j / a_j <= (T_max - s b_k) / a_k  <=>  s (b_k / a_k - b_j / a_j) <= T_max / a_k.
        let mut s = 1.0_f64;
        for j in 0..4 {
            for k in 0..4 {
                let coef = b[k] / a[k] - b[j] / a[j];
                if coef > 0.0 {
                    s = s.min(t_max / (a[k] * coef));
                }
            }
        }
        let s = s.clamp(0.0, 1.0);
        let mut lo = f64::NEG_INFINITY;
        let mut hi = f64::INFINITY;
        for j in 0..4 {
            lo = lo.max(-s * b[j] / a[j]);
            hi = hi.min((t_max - s * b[j]) / a[j]);
        }
        let fz_used = if lo <= hi {
            fz.clamp(lo, hi)
        } else {
            0.5 * (lo + hi)
        };
        let mut thrust = [0.0; 4];
        for j in 0..4 {
            // Clamp only guards rounding at the bounds.
            thrust[j] = (a[j] * fz_used + s * b[j]).clamp(0.0, t_max);
        }
        let achieved = self.wrench(&thrust);
        let saturated = s < 1.0 || (fz_used - fz).abs() > 1e-12;
        Allocation {
            thrust,
            achieved,
            moment_scale: s,
            saturated,
        }
    }
}

/// The roll/pitch PD.
#[derive(Debug, Clone, Copy)]
pub struct AttitudePd {
    /// Proportional gains (roll, pitch), N m/rad.
    pub kp: [f64; 2],
    /// Damping gains (roll, pitch), N m s/rad.
    pub kd: [f64; 2],
}

impl AttitudePd {
    /// Moments [M_x, M_y] (body frame) from the roll/pitch error and the body rates.
    pub fn moments(&self, err_roll_pitch: [f64; 2], omega_body: &Vector3<f64>) -> [f64; 2] {
        [
            self.kp[0] * err_roll_pitch[0] - self.kd[0] * omega_body.x,
            self.kp[1] * err_roll_pitch[1] - self.kd[1] * omega_body.y,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn geometry() -> [Vector3<f64>; 4] {
        [
            Vector3::new(0.15, -0.22, 0.0),
            Vector3::new(0.15, 0.22, 0.0),
            Vector3::new(-0.15, -0.22, 0.0),
            Vector3::new(-0.15, 0.22, 0.0),
        ]
    }

    #[test]
    fn unsaturated_requests_are_met_exactly() {
        let al = Allocator::new(&geometry(), 19.61, 3.0).unwrap();
        for req in [
            Vector3::new(12.0, 0.0, 0.0),
            Vector3::new(12.0, 1.0, -0.5),
            Vector3::new(20.0, -2.0, 1.5),
            Vector3::new(60.0, 0.3, 0.3),
        ] {
            let r = al.allocate(&req);
            assert!(!r.saturated, "{req:?} -> {r:?}");
            assert_relative_eq!(r.achieved, req, epsilon = 1e-9);
            assert!(r.thrust.iter().all(|t| (0.0..=19.61).contains(t)));
        }
    }

    #[test]
    fn saturated_requests_keep_attitude_priority_and_bounds() {
        let al = Allocator::new(&geometry(), 19.61, 3.0).unwrap();
        // Large roll moment with a small collective: the collective is raised, moments met.
        let r = al.allocate(&Vector3::new(4.0, 3.0, 0.0));
        assert_relative_eq!(r.achieved.y, 3.0, epsilon = 1e-9);
        assert!(r.achieved.x > 4.0);
        // Impossible moment: scaled down, direction kept, thrusts within bounds.
        let r = al.allocate(&Vector3::new(12.0, 50.0, -50.0));
        assert!(r.moment_scale < 1.0);
        assert_relative_eq!(r.achieved.y / r.achieved.z, -1.0, epsilon = 1e-9);
        assert!(r.thrust.iter().all(|t| (0.0..=19.61).contains(t)));
        // Negative collective: clamped at zero thrust.
        let r = al.allocate(&Vector3::new(-5.0, 0.0, 0.0));
        assert!(r.thrust.iter().all(|t| *t == 0.0));
    }

    #[test]
    fn pd_damps_rates() {
        let pd = AttitudePd {
            kp: [30.0, 30.0],
            kd: [3.0, 3.0],
        };
        let m = pd.moments([0.0, 0.0], &Vector3::new(1.0, -2.0, 0.0));
        assert_eq!(m, [-3.0, 6.0]);
    }
}
