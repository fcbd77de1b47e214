//! The HROM rigid body, paper eqs. (4)-(5), in quasi-velocity form (docs/model.md section 4).
//!
//! Generalised velocity `nu = [p_dot (world); omega (body)]`. With massless legs
//!
//! ```text
//! M nu_dot + h = sum_i J_i^T f_i + u_t + [F_ext; 0]
//! M   = blockdiag(m I3, I_B)                          (constant)
//! h   = [-m g; omega x I_B omega]                     (g = [0, 0, -9.81])
//! J_i = [I3, -R [r_i]x]       so  J_i^T f = [f; r_i x R^T f]
//! u_t = [R e_z sum_j T_j; sum_j p_t,j x e_z T_j]
//! R_dot = R [omega]x,  q_dot = q (x) [0, omega] / 2
//! ```
//!
//! where `f_i` is the world-frame ground force on foot i and `r_i = R^T (p_F,i - p_B) = p_h,i + d_i`
//! the foot in the body frame. **`M` is constant in this form, so the paper's numerical
//! `M_dot = (M_k - M_k-1) / Ts` is identically zero**: nothing here computes it, and the momentum
//! observer's `beta` reduces to `h`.
//!
//! The foot velocity seen by the ground model includes the leg's own motion (massless legs
//! still move; that motion is what walks): `p_F,i_dot = p_B_dot + R (omega x r_i + d_i_dot)`.

use nalgebra::{Matrix3, Matrix6, Quaternion, SMatrix, UnitQuaternion, Vector3, Vector6};

use crate::{LEGS, Params};

/// The skew-symmetric matrix `[v]x` with `[v]x u = v x u`.
#[inline]
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// State of the rigid body.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyState {
    /// CoM position, world, m.
    pub p: Vector3<f64>,
    /// CoM velocity, world, m/s.
    pub v: Vector3<f64>,
    /// Orientation, body to world.
    pub q: UnitQuaternion<f64>,
    /// Angular velocity, body frame, rad/s.
    pub w: Vector3<f64>,
}

impl BodyState {
    /// At rest and level at `p`.
    pub fn at_rest(p: Vector3<f64>) -> BodyState {
        BodyState {
            p,
            v: Vector3::zeros(),
            q: UnitQuaternion::identity(),
            w: Vector3::zeros(),
        }
    }

    /// The generalised velocity `nu = [v; w]`.
    pub fn nu(&self) -> Vector6<f64> {
        Vector6::new(self.v.x, self.v.y, self.v.z, self.w.x, self.w.y, self.w.z)
    }

    /// World position of a point `r` given in the body frame.
    #[inline]
    pub fn point_to_world(&self, r: &Vector3<f64>) -> Vector3<f64> {
        self.p + self.q * r
    }

    /// World velocity of a point at `r` (body frame) that moves in the body at `r_dot` (body
    /// frame): `v + R (omega x r + r_dot)`.
    #[inline]
    pub fn point_velocity(&self, r: &Vector3<f64>, r_dot: &Vector3<f64>) -> Vector3<f64> {
        self.v + self.q * (self.w.cross(r) + r_dot)
    }

    /// Every component finite.
    pub fn is_finite(&self) -> bool {
        self.p
            .iter()
            .chain(self.v.iter())
            .chain(self.w.iter())
            .all(|x| x.is_finite())
            && self.q.coords.iter().all(|x| x.is_finite())
    }
}

/// Time derivative of a [`BodyState`]: `p_dot = v`, `v_dot`, `q_dot = q (x) [0, w] / 2`, `w_dot`.
/// The quaternion rate is a plain (non-unit) quaternion; [`crate::integrate`] keeps the state on
/// the unit sphere.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyRate {
    /// `p_dot`, m/s.
    pub p: Vector3<f64>,
    /// `v_dot`, m/s^2.
    pub v: Vector3<f64>,
    /// `q_dot`, 1/s.
    pub q: Quaternion<f64>,
    /// `w_dot`, rad/s^2.
    pub w: Vector3<f64>,
}

/// Ground force jacobian of a foot at `r` (body frame): `J_i = [I3, -R [r]x]` (3 x 6), the map from
/// `nu` to the foot's world velocity (rigid legs). `J_i^T f = [f; r x R^T f]`.
pub fn contact_jacobian(q: &UnitQuaternion<f64>, r: &Vector3<f64>) -> SMatrix<f64, 3, 6> {
    let rm = q.to_rotation_matrix().into_inner();
    let b = -rm * skew(r);
    let mut j = SMatrix::<f64, 3, 6>::zeros();
    j.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&Matrix3::identity());
    j.fixed_view_mut::<3, 3>(0, 3).copy_from(&b);
    j
}

/// The generalised force `J_i^T f = [f; r x R^T f]` of a world-frame force `f` on a point at `r`
/// (body frame), without forming `J_i`.
#[inline]
pub fn contact_wrench(q: &UnitQuaternion<f64>, r: &Vector3<f64>, f: &Vector3<f64>) -> Vector6<f64> {
    let m = r.cross(&q.inverse_transform_vector(f));
    Vector6::new(f.x, f.y, f.z, m.x, m.y, m.z)
}

/// Thruster wrench `u_t = [R e_z sum_j T_j; sum_j p_t,j x e_z T_j]` (force world, moment body)
/// for thrusts `thrust` (N, leg order), taken as given (no clamping: that is the plant's job).
pub fn thrust_wrench(
    params: &Params,
    q: &UnitQuaternion<f64>,
    thrust: &[f64; LEGS],
) -> Vector6<f64> {
    let (f_body, m_body) = thrust_body(params, thrust);
    let f = q * f_body;
    Vector6::new(f.x, f.y, f.z, m_body.x, m_body.y, m_body.z)
}

/// Thrust force and moment in the body frame: `(e_z sum T_j, sum p_t,j x e_z T_j)`.
pub fn thrust_body(params: &Params, thrust: &[f64; LEGS]) -> (Vector3<f64>, Vector3<f64>) {
    let mut f = 0.0;
    let mut m = Vector3::zeros();
    for (p, &t) in params.thruster.iter().zip(thrust) {
        f += t;
        // p x (0, 0, t) = (p_y t, -p_x t, 0)
        m += Vector3::new(p.y * t, -p.x * t, 0.0);
    }
    (Vector3::new(0.0, 0.0, f), m)
}

impl Params {
    /// `M = blockdiag(m I3, I_B)`, constant (its time derivative is zero).
    pub fn mass_matrix(&self) -> Matrix6<f64> {
        let mut m = Matrix6::zeros();
        m.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(Matrix3::identity() * self.mass));
        m.fixed_view_mut::<3, 3>(3, 3).copy_from(&self.inertia);
        m
    }

    /// `h = [-m g; omega x I_B omega]` (gravity and gyroscopic terms; `g` points down).
    pub fn bias(&self, w: &Vector3<f64>) -> Vector6<f64> {
        let f = -self.gravity * self.mass;
        let g = w.cross(&(self.inertia * w));
        Vector6::new(f.x, f.y, f.z, g.x, g.y, g.z)
    }

    /// `nu_dot = M^-1 (wrench - h)` for the generalised force `wrench` (force world, moment body).
    pub fn generalized_acceleration(
        &self,
        w: &Vector3<f64>,
        wrench: &Vector6<f64>,
    ) -> Vector6<f64> {
        let a = self.gravity + wrench.fixed_rows::<3>(0) / self.mass;
        let tau = wrench.fixed_rows::<3>(3) - w.cross(&(self.inertia * w));
        let wd = self.inertia_inv * tau;
        Vector6::new(a.x, a.y, a.z, wd.x, wd.y, wd.z)
    }

    /// The state's time derivative under the generalised force `wrench` (force world, moment body).
    pub fn body_rate(&self, s: &BodyState, wrench: &Vector6<f64>) -> BodyRate {
        let nd = self.generalized_acceleration(&s.w, wrench);
        BodyRate {
            p: s.v,
            v: Vector3::new(nd[0], nd[1], nd[2]),
            q: quaternion_rate(&s.q, &s.w),
            w: Vector3::new(nd[3], nd[4], nd[5]),
        }
    }

    /// Generalised momentum `M nu`.
    pub fn momentum(&self, s: &BodyState) -> Vector6<f64> {
        self.mass_matrix() * s.nu()
    }

    /// Kinetic energy `m |v|^2 / 2 + w^T I_B w / 2`, J.
    pub fn kinetic_energy(&self, s: &BodyState) -> f64 {
        0.5 * self.mass * s.v.norm_squared() + 0.5 * s.w.dot(&(self.inertia * s.w))
    }

    /// Gravitational potential energy `-m g . p`, J (zero at z = 0).
    pub fn potential_energy(&self, s: &BodyState) -> f64 {
        -self.mass * self.gravity.dot(&s.p)
    }

    /// Angular momentum about the CoM in the world frame, `R I_B w`.
    pub fn angular_momentum_world(&self, s: &BodyState) -> Vector3<f64> {
        s.q * (self.inertia * s.w)
    }
}

/// `q_dot = q (x) [0, w] / 2` for a body-frame angular velocity `w`.
#[inline(always)]
pub fn quaternion_rate(q: &UnitQuaternion<f64>, w: &Vector3<f64>) -> Quaternion<f64> {
    q.quaternion() * Quaternion::from_parts(0.0, *w) * 0.5
}
