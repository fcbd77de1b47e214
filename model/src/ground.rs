//! Ground contact: paper eq. (7), a compliant ground with Stribeck friction per axis
//! (docs/model.md section 6), and the RK4 stiffness bound it imposes (docs/model.md section 7).
//!
//! # The force on one foot
//! With the foot at height `z` (penetration when `z <= 0`) and world velocity `(x', y', z')`:
//!
//! ```text
//! z > 0:   f = 0
//! u_z = max(0, -k z - d z')                                   (normal)
//! u_x = -s(x') u_z tanh(x' / eps) - mu_v x'                   (tangential, same for y)
//! s(v) = mu_c - (mu_c - mu_s) exp(-v^2 / v_s^2)               (Stribeck)
//! ```
//!
//! Deviations from the paper, both forced by the physics:
//! - **The normal force is clamped at zero.** The paper's `-k z - d z'` turns negative when a
//!   penetrating foot lifts faster than `k |z| / d`: a ground that pulls the foot down is
//!   unphysical. The tangential law then sees `u_z = 0` (only the viscous term remains).
//! - **`sgn` is smoothed to `tanh(v / eps)`**, so that the force is Lipschitz and a fixed-step
//!   integrator can resolve it. The error against the `sgn` law is, per axis,
//!   `s(v) u_z (1 - tanh(|v| / eps)) <= 2 max(mu_c, mu_s) u_z exp(-2 |v| / eps)`
//!   ([`GroundParams::smoothing_error_bound`]): below `1e-4 mu u_z` above `5 eps`, and
//!   far below rounding at the sliding speeds of a walk (0.1 m/s = 100 eps gives `exp(-200)`).
//!
//! The law has no stiction state: a tangential load is carried by a small steady slip
//! (`v = eps atanh(f_t / (mu_s u_z))` for loads well inside the cone), which is what a steady
//! push on a standing robot must produce ("creep").
//!
//! # Stiffness and the RK4 sub-step
//! Near zero slip the tangential force has slope `mu_s u_z / eps + mu_v` ([`GroundParams::friction_slope`]):
//! 0.3 x 20 N / 1e-3 m/s = 6e3 N s/m for one of four standing feet. That damping acts on the
//! effective mass of the foot's tangential motion, which for a foot 0.5 m below the CoM is small
//! (rolling the body moves the foot sideways): `m_eff = 1 / (1/m + l^2 / I_xx) ~ 0.29 kg`. The
//! largest eigenvalue of the linearised friction loop is `lambda = slope / m_eff`, and classical
//! RK4 is stable on the negative real axis only for `h lambda < 2.785`
//! ([`RK4_REAL_STABILITY_LIMIT`]); beyond it the fast mode is integrated wrongly while the body
//! looks fine. (Seen in the plant's tests: under a steady push the tick-averaged forces still
//! balance, because RK4's amplification factor is positive on the real axis and the error does
//! not alternate tick to tick, but the feet slip several times faster than the creep their forces
//! need.) [`max_stable_substep`] is that single-mode bound.
//!
//! **docs/model.md section 7 counts one foot; the stiffest mode involves all stance feet.** When
//! every stance foot slides sideways together (the body rolls over its feet), the frictional
//! damping of all of them adds up on the same 0.29 kg mode: the total slope is
//! `mu_s m g / eps` (about 2.4e4 N s/m at 8 kg) whatever the number of feet, and
//! `lambda ~ 8e4 1/s`, twice the section's 4e4, so the bound is ~34 us, not 70 us.
//! [`contact_eigenvalue`] computes the exact largest eigenvalue of `M^-1 J^T C J` for a given
//! stance and load, and [`stance_substep_bound`] takes the worst of the standing, trotting
//! (diagonal pair) and single-foot stances at a given leg length (35 us at the 0.48 m stance).
//! The plant checks its sub-step against it at start-up, and every tick evaluates the cheap
//! upper bound [`contact_eigenvalue_bound`] from the feet's actual loads: the bound scales with
//! the total normal load, so touchdown peaks above `m g` tighten it.
//!
//! The `exp` and `tanh` of the law are [`crate::fmath`]'s (branch-free, within 2 ulp of libm),
//! so that [`GroundKernel::force4`] can batch the four feet's exponentials; the scalar
//! [`GroundParams::force`] runs the same operations and gives the same bits.

use husky_config::Config;
use nalgebra::{Matrix3, Matrix6, SMatrix, UnitQuaternion, Vector3};

use crate::dynamics::contact_jacobian;
use crate::{LEGS, Params, fmath};

/// Where the stability region of classical RK4 crosses the negative real axis: `h lambda` must
/// stay below this for a real eigenvalue `-lambda` (the root of `1 - x + x^2/2 - x^3/6 + x^4/24 = 1`).
pub const RK4_REAL_STABILITY_LIMIT: f64 = 2.785_293_563_405_282;

/// Parameters of paper eq. (7).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundParams {
    /// Normal stiffness k_gz, N/m.
    pub k: f64,
    /// Normal damping k_dz, N s/m.
    pub d: f64,
    /// Coulomb coefficient mu_c.
    pub mu_c: f64,
    /// Static coefficient mu_s.
    pub mu_s: f64,
    /// Viscous coefficient mu_v, N s/m.
    pub mu_v: f64,
    /// Stribeck velocity v_s, m/s.
    pub v_s: f64,
    /// Smoothing velocity of sgn, m/s: `sgn(v) ~ tanh(v / eps)`.
    pub eps: f64,
    /// Shear stiffness of a stuck foot per axis and per newton of normal load, 1/m (the
    /// stick-slip step; 0: rigid stick).
    pub k_shear: f64,
    /// Shear damping of a stuck foot per axis and per newton of normal load, s/m (the
    /// stick-slip step).
    pub d_shear: f64,
}

/// Clamp on `v^2 / v_s^2` in the Stribeck term: `exp(-40) < 4.3e-18`, below half an ulp of any
/// `mu_c >= 0.08`, so `s = mu_c` there to the last bit (and within 4.3e-18 for smaller `mu_c`).
const STRIBECK_MAX_ARG: f64 = 40.0;

impl GroundParams {
    /// From the `ground` section of a configuration.
    pub fn from_config(config: &Config) -> GroundParams {
        let g = &config.ground;
        GroundParams {
            k: g.stiffness_n_m,
            d: g.damping_n_s_m,
            mu_c: g.mu_coulomb,
            mu_s: g.mu_static,
            mu_v: g.mu_viscous_n_s_m,
            v_s: g.stribeck_velocity_m_s,
            eps: g.sign_smoothing_m_s,
            k_shear: g.shear_stiffness_1_m,
            d_shear: g.shear_damping_s_m,
        }
    }

    /// The precomputed form used in hot loops (reciprocals of `eps` and `v_s^2`).
    pub fn kernel(&self) -> GroundKernel {
        GroundKernel {
            k: self.k,
            d: self.d,
            mu_c: self.mu_c,
            dmu: self.mu_c - self.mu_s,
            mu_v: self.mu_v,
            inv_eps: 1.0 / self.eps,
            inv_vs2: 1.0 / (self.v_s * self.v_s),
        }
    }

    /// Normal force `max(0, -k z - d z')` for a foot at height `z <= 0`; 0 above the ground.
    pub fn normal_force(&self, z: f64, zdot: f64) -> f64 {
        self.kernel().normal(z, zdot)
    }

    /// The Stribeck coefficient `s(v) = mu_c - (mu_c - mu_s) exp(-v^2 / v_s^2)`.
    pub fn stribeck(&self, v: f64) -> f64 {
        self.kernel().stribeck(v)
    }

    /// Smoothed sign, `tanh(v / eps)`.
    pub fn smooth_sign(&self, v: f64) -> f64 {
        fmath::tanh(v * (1.0 / self.eps))
    }

    /// Tangential force along one axis for slip velocity `v` under normal force `u_z >= 0`:
    /// `-s(v) u_z tanh(v / eps) - mu_v v`.
    pub fn tangential_force(&self, v: f64, u_z: f64) -> f64 {
        self.kernel().tangential(v, u_z)
    }

    /// Ground force (world frame) on a foot at height `p_foot_z` moving with world velocity
    /// `v_foot`. Exactly zero above the ground (`p_foot_z > 0`). The same bits as
    /// [`GroundKernel::force4`], which the plant uses.
    pub fn force(&self, p_foot_z: f64, v_foot: &Vector3<f64>) -> Vector3<f64> {
        let (x, y, z) = self.kernel().force(p_foot_z, v_foot.x, v_foot.y, v_foot.z);
        Vector3::new(x, y, z)
    }

    /// Upper bound of the per-axis difference between the smoothed law and the `sgn` law of the
    /// paper at slip speed `|v|` under normal force `u_z`: `2 max(mu_c, mu_s) u_z exp(-2 |v| / eps)`.
    pub fn smoothing_error_bound(&self, v: f64, u_z: f64) -> f64 {
        2.0 * self.mu_c.max(self.mu_s) * u_z * (-2.0 * v.abs() / self.eps).exp()
    }

    /// The steepest slope of the tangential force against slip speed under normal force `u_z`,
    /// N s/m: `max(mu_s, mu_c) u_z / eps + mu_v`, reached at zero slip. (The Stribeck decay
    /// adds at most `2 |mu_c - mu_s| u_z / (v_s sqrt(2e))`, below 0.1 % of this at the defaults,
    /// and with the opposite sign; it is left out.)
    pub fn friction_slope(&self, u_z: f64) -> f64 {
        self.mu_s.max(self.mu_c) * u_z / self.eps + self.mu_v
    }

    /// Steady creep speed that carries a tangential load `f_t` on a foot under normal load `u_z`
    /// (ignoring the viscous term and the Stribeck decay, both tiny at creep speeds): `eps atanh(f_t / (mu_s u_z))`.
    /// `None` when the load is at or beyond the static limit.
    pub fn creep_speed(&self, f_t: f64, u_z: f64) -> Option<f64> {
        let r = f_t / (self.mu_s * u_z);
        if r.abs() < 1.0 {
            Some(self.eps * r.atanh())
        } else {
            None
        }
    }
}

/// [`GroundParams`] with the reciprocals precomputed: the form the plant evaluates, four feet at
/// a time. `exp` and `tanh` come from [`crate::fmath`] (branch-free, so the four-foot loop
/// vectorises); the scalar [`GroundParams::force`] goes through the same code.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundKernel {
    k: f64,
    d: f64,
    mu_c: f64,
    dmu: f64,
    mu_v: f64,
    inv_eps: f64,
    inv_vs2: f64,
}

impl GroundKernel {
    #[inline(always)]
    fn normal(&self, z: f64, zdot: f64) -> f64 {
        let n = (-self.k * z - self.d * zdot).max(0.0);
        if z > 0.0 { 0.0 } else { n }
    }

    /// The two exponential arguments of the tangential law at slip `v`: `tanh`'s and the
    /// Stribeck term's `-min(v^2 / v_s^2, 40)`.
    #[inline(always)]
    fn exp_args(&self, v: f64) -> (f64, f64) {
        let u = (v * v * self.inv_vs2).min(STRIBECK_MAX_ARG);
        (fmath::tanh_exp_arg(v * self.inv_eps), -u)
    }

    #[inline(always)]
    fn stribeck_from(&self, e: f64) -> f64 {
        self.mu_c - self.dmu * e
    }

    #[inline(always)]
    fn stribeck(&self, v: f64) -> f64 {
        self.stribeck_from(fmath::exp(self.exp_args(v).1))
    }

    /// The tangential law from its two exponentials (see [`GroundKernel::exp_args`]).
    #[inline(always)]
    fn tangential_from(&self, v: f64, u_z: f64, e_tanh: f64, e_stribeck: f64) -> f64 {
        let t = fmath::tanh_from_exp(v * self.inv_eps, e_tanh);
        -self.stribeck_from(e_stribeck) * u_z * t - self.mu_v * v
    }

    #[inline(always)]
    fn tangential(&self, v: f64, u_z: f64) -> f64 {
        let (a, b) = self.exp_args(v);
        self.tangential_from(v, u_z, fmath::exp(a), fmath::exp(b))
    }

    /// Force `(f_x, f_y, f_z)` on a foot at height `z` with world velocity `(vx, vy, vz)`.
    #[inline(always)]
    pub fn force(&self, z: f64, vx: f64, vy: f64, vz: f64) -> (f64, f64, f64) {
        let u_z = self.normal(z, vz);
        let fx = self.tangential(vx, u_z);
        let fy = self.tangential(vy, u_z);
        if z > 0.0 {
            (0.0, 0.0, 0.0)
        } else {
            (fx, fy, u_z)
        }
    }

    /// [`GroundKernel::force`] for four feet (structure of arrays): returns `[f_x, f_y, f_z]`.
    /// The 16 exponentials are computed in one vectorisable batch; every lane does exactly the
    /// operations of the scalar law (same bits, tested).
    #[inline(always)]
    pub fn force4(
        &self,
        z: &[f64; LEGS],
        vx: &[f64; LEGS],
        vy: &[f64; LEGS],
        vz: &[f64; LEGS],
    ) -> [[f64; LEGS]; 3] {
        // e = [tanh x; Stribeck x; tanh y; Stribeck y], four feet each.
        let mut e = [0.0; 4 * LEGS];
        for i in 0..LEGS {
            (e[i], e[LEGS + i]) = self.exp_args(vx[i]);
            (e[2 * LEGS + i], e[3 * LEGS + i]) = self.exp_args(vy[i]);
        }
        fmath::exp_in_place(&mut e);
        let mut f = [[0.0; LEGS]; 3];
        for i in 0..LEGS {
            let u_z = self.normal(z[i], vz[i]);
            let fx = self.tangential_from(vx[i], u_z, e[i], e[LEGS + i]);
            let fy = self.tangential_from(vy[i], u_z, e[2 * LEGS + i], e[3 * LEGS + i]);
            let off = z[i] > 0.0;
            f[0][i] = if off { 0.0 } else { fx };
            f[1][i] = if off { 0.0 } else { fy };
            f[2][i] = if off { 0.0 } else { u_z };
        }
        f
    }
}

/// The largest RK4 sub-step for a single friction mode of effective mass `m_eff` (kg) under
/// normal load `f_z` (N): `2.785 m_eff / (mu_s f_z / eps + mu_v)`, s (docs/model.md section 7).
/// See [`stance_substep_bound`] for the bound over a whole stance.
pub fn max_stable_substep(params: &Params, m_eff: f64, f_z: f64) -> f64 {
    RK4_REAL_STABILITY_LIMIT * m_eff / params.ground.friction_slope(f_z)
}

/// Largest eigenvalue (1/s) of the linearised contact damping `M^-1 sum_i J_i^T C_i J_i` for feet
/// at `feet` (body frame, from the CoM) with normal loads `f_z` (N; 0 = not in contact), the
/// body at orientation `q`. `C_i = diag(c, c, k_dz)` with `c` the [`GroundParams::friction_slope`]
/// of that load. RK4 is stable for sub-steps below `RK4_REAL_STABILITY_LIMIT / lambda`.
pub fn contact_eigenvalue(
    params: &Params,
    q: &UnitQuaternion<f64>,
    feet: &[Vector3<f64>; LEGS],
    f_z: &[f64; LEGS],
) -> f64 {
    let mut b = Matrix6::zeros();
    for (r, &fz) in feet.iter().zip(f_z) {
        if fz <= 0.0 {
            continue;
        }
        let c = params.ground.friction_slope(fz);
        let cm = Matrix3::from_diagonal(&Vector3::new(c, c, params.ground.d));
        let j: SMatrix<f64, 3, 6> = contact_jacobian(q, r);
        b += j.transpose() * cm * j;
    }
    // M^-1 B is similar to L^-1 B L^-T (M = L L^T), which is symmetric.
    let Some(chol) = params.mass_matrix().cholesky() else {
        return f64::NAN;
    };
    let l = chol.l();
    let Some(linv) = l.try_inverse() else {
        return f64::NAN;
    };
    let s = linv * b * linv.transpose();
    let s = (s + s.transpose()) * 0.5;
    s.symmetric_eigenvalues().max()
}

/// Mobility of a foot at `r` (body frame): the largest eigenvalue of `J_i M^-1 J_i^T` (1/kg),
/// i.e. one over the smallest effective mass a force on that foot meets. About 3.6 1/kg
/// (0.28 kg) for a foot 0.48 m below its hip.
pub fn foot_mobility(params: &Params, q: &UnitQuaternion<f64>, r: &Vector3<f64>) -> f64 {
    let j: SMatrix<f64, 3, 6> = contact_jacobian(q, r);
    let Some(minv) = params.mass_matrix().try_inverse() else {
        return f64::NAN;
    };
    let g = j * minv * j.transpose();
    let g = (g + g.transpose()) * 0.5;
    g.symmetric_eigenvalues().max()
}

/// A cheap upper bound of [`contact_eigenvalue`]: `sum_i max(c_i, k_dz) mobility_i` over the
/// loaded feet (Weyl's inequality, `lambda_max(sum A_i) <= sum lambda_max(A_i)`). Within a few
/// percent of the exact value when all feet slide together (the limiting mode); the plant uses
/// it every tick with mobilities precomputed at the standing pose.
pub fn contact_eigenvalue_bound(params: &Params, mobility: &[f64; LEGS], f_z: &[f64; LEGS]) -> f64 {
    let mut lambda = 0.0;
    for (m, &fz) in mobility.iter().zip(f_z) {
        if fz > 0.0 {
            lambda += params.ground.friction_slope(fz).max(params.ground.d) * m;
        }
    }
    lambda
}

/// The stance that limits the sub-step, with its bound.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SubstepBound {
    /// Largest stable RK4 sub-step, s.
    pub h_max: f64,
    /// The eigenvalue that sets it, 1/s.
    pub lambda: f64,
    /// Effective mass the stance's total friction slope acts on, kg: `sum_i c_i / lambda`.
    pub m_eff: f64,
    /// Bit i set for each stance foot of the limiting stance.
    pub stance_mask: u32,
}

/// Stances checked by [`stance_substep_bound`]: four feet, the two trot pairs, each single foot.
const STANCES: [u32; 7] = [0b1111, 0b1001, 0b0110, 0b0001, 0b0010, 0b0100, 0b1000];

/// The RK4 sub-step bound of the robot standing level with all legs straight down at virtual
/// length `leg_length`, over the stances it uses: four feet, a diagonal pair, one foot, each
/// stance foot carrying an equal share of `load_factor * m g` (1.0 = static; use more to leave
/// room for the load peaks of a gait). The smallest bound wins.
pub fn stance_substep_bound(params: &Params, leg_length: f64, load_factor: f64) -> SubstepBound {
    let feet = params.hip.map(|h| h + Vector3::new(0.0, 0.0, -leg_length));
    let q = UnitQuaternion::identity();
    let mut worst = SubstepBound {
        h_max: f64::INFINITY,
        lambda: 0.0,
        m_eff: f64::INFINITY,
        stance_mask: 0,
    };
    for mask in STANCES {
        let n = mask.count_ones() as f64;
        let share = load_factor * params.weight() / n;
        let f_z: [f64; LEGS] =
            core::array::from_fn(|i| if mask & (1 << i) != 0 { share } else { 0.0 });
        let lambda = contact_eigenvalue(params, &q, &feet, &f_z);
        let h_max = RK4_REAL_STABILITY_LIMIT / lambda;
        if h_max < worst.h_max || worst.stance_mask == 0 {
            worst = SubstepBound {
                h_max,
                lambda,
                m_eff: n * params.ground.friction_slope(share) / lambda,
                stance_mask: mask,
            };
        }
    }
    worst
}
