//! Leg kinematics: the paper's virtual leg (eq. (3)) and the 2-link motor space behind it
//! (docs/model.md section 3).
//!
//! # Virtual leg, paper eq. (3)
//! The foot of leg i is at `p_F,i = p_B + R (p_h,i + d_i)` with
//!
//! ```text
//! d_i = R_y(phi) R_x(gamma) [0, 0, -l]^T
//!     = [-l cos(gamma) sin(phi),  l sin(gamma),  -l cos(gamma) cos(phi)]^T      (body frame)
//! ```
//!
//! gamma is the hip-frontal angle (gamma > 0 swings the foot to the left, +y), phi the sagittal
//! angle of the virtual leg (phi > 0 swings the foot backward, -x), l the virtual leg length.
//! Inverse: `l = |d|`, `gamma = asin(d_y / l)`, `phi = atan2(-d_x, -d_z)`.
//!
//! # Motor space
//! The drives (and the simulated plant) see three motor angles per leg, `[HF, HS, K]`:
//!
//! ```text
//! HF = gamma
//! l   = sqrt(l1^2 + l2^2 + 2 l1 l2 cos K)            K = 0 straight, K > 0 bent
//! phi = HS + atan2(l2 sin K, l1 + l2 cos K)
//! ```
//!
//! i.e. the thigh (l1) hangs at angle HS from straight down in the sagittal plane, the shank (l2)
//! at HS + K, and the virtual leg is the line from hip to foot. With K > 0 the thigh points
//! ahead of the virtual leg: the knee points forward. Written with the thigh and shank angles,
//! `l sin(phi) = l1 sin(HS) + l2 sin(HS + K)` and `l cos(phi) = l1 cos(HS) + l2 cos(HS + K)`,
//! so the foot offset needs no `atan2`:
//!
//! ```text
//! a = l1 sin(HS) + l2 sin(HS + K),   b = l1 cos(HS) + l2 cos(HS + K),   l = sqrt(a^2 + b^2)
//! d = [-cos(HF) a,  l sin(HF),  -cos(HF) b]
//! ```
//!
//! **This is a motor-space parametrisation of the virtual leg, not a linkage.** The paper's
//! rotation order `R_y(phi) R_x(gamma)` puts the frontal rotation inside the sagittal one; a
//! physical hip whose HF axis carries the HS axis would give `R_x(gamma) R_y(phi)`. The two
//! agree only at gamma = 0 (or phi = 0). This crate keeps the paper's order everywhere: the foot
//! position is always the virtual-leg formula above, and the 2-link relation only maps
//! (HS, K) to (phi, l). The ELMO drives of the real robot must be mapped into this space by the
//! CAN driver, not the other way round.
//!
//! All Jacobians are analytic and checked against finite differences by the tests.

use nalgebra::{Matrix3, Vector3};

use crate::Params;

/// Why [`Params::leg_ik`] found no exact solution.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum KinematicsError {
    /// The foot is nearer or farther than the leg length range allows. `clamped` holds the motor
    /// angles of the nearest reachable foot: same direction from the hip, length clamped.
    #[error(
        "leg {leg}: foot at {length:.4} m from the hip, outside the leg length range [{min}, {max}] m"
    )]
    LegLength {
        /// Leg index.
        leg: usize,
        /// Requested virtual leg length |d|, m.
        length: f64,
        /// Shortest leg length, m.
        min: f64,
        /// Longest leg length, m.
        max: f64,
        /// Motor angles `[HF, HS, K]` with the length clamped into `[min, max]`.
        clamped: [f64; 3],
    },
    /// The target is not finite, or at the hip itself (no direction).
    #[error("leg {leg}: target foot position is not finite or coincides with the hip")]
    Degenerate {
        /// Leg index.
        leg: usize,
    },
}

impl KinematicsError {
    /// The clamped solution, when there is one (`LegLength`).
    pub fn clamped(&self) -> Option<[f64; 3]> {
        match self {
            Self::LegLength { clamped, .. } => Some(*clamped),
            Self::Degenerate { .. } => None,
        }
    }
}

/// Paper eq. (3): the virtual-leg offset `d = R_y(phi) R_x(gamma) [0, 0, -l]` (body frame).
pub fn virtual_to_d(gamma: f64, phi: f64, l: f64) -> Vector3<f64> {
    let (sg, cg) = gamma.sin_cos();
    let (sp, cp) = phi.sin_cos();
    Vector3::new(-l * cg * sp, l * sg, -l * cg * cp)
}

/// Inverse of [`virtual_to_d`]: `(gamma, phi, l)` with `l = |d|`, `gamma = asin(d_y / l)`,
/// `phi = atan2(-d_x, -d_z)`. For `d = 0` it returns zeros.
pub fn d_to_virtual(d: &Vector3<f64>) -> (f64, f64, f64) {
    let l = d.norm();
    if l == 0.0 {
        return (0.0, 0.0, 0.0);
    }
    let gamma = (d.y / l).clamp(-1.0, 1.0).asin();
    let phi = (-d.x).atan2(-d.z);
    (gamma, phi, l)
}

/// Jacobian of [`virtual_to_d`] with respect to `(gamma, phi, l)`.
pub fn virtual_jacobian(gamma: f64, phi: f64, l: f64) -> Matrix3<f64> {
    virtual_jacobian_trig(gamma.sin_cos(), phi.sin_cos(), l)
}

/// [`virtual_jacobian`] from `(sin, cos)` of gamma and of phi.
fn virtual_jacobian_trig((sg, cg): (f64, f64), (sp, cp): (f64, f64), l: f64) -> Matrix3<f64> {
    Matrix3::new(
        l * sg * sp,
        -l * cg * cp,
        -cg * sp,
        l * cg,
        0.0,
        sg,
        l * sg * cp,
        l * cg * sp,
        -cg * cp,
    )
}

/// Motor angles `[HF, HS, K]` to virtual-leg coordinates `[gamma, phi, l]`.
pub fn motor_to_virtual(l1: f64, l2: f64, q: [f64; 3]) -> [f64; 3] {
    let [hf, hs, k] = q;
    let (sk, ck) = k.sin_cos();
    let l = (l1 * l1 + l2 * l2 + 2.0 * l1 * l2 * ck).sqrt();
    [hf, hs + (l2 * sk).atan2(l1 + l2 * ck), l]
}

/// Virtual-leg coordinates `[gamma, phi, l]` to motor angles `[HF, HS, K]`, knee bent forward
/// (K >= 0). `l` outside `[|l1 - l2|, l1 + l2]` is taken at the nearest end of that range.
pub fn virtual_to_motor(l1: f64, l2: f64, v: [f64; 3]) -> [f64; 3] {
    virtual_to_motor_trig(l1, l2, v).0
}

/// [`virtual_to_motor`] with `(sin K, cos K)` of its knee angle, as computed on the way.
fn virtual_to_motor_trig(l1: f64, l2: f64, v: [f64; 3]) -> ([f64; 3], (f64, f64)) {
    let [gamma, phi, l] = v;
    let ck = ((l * l - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)).clamp(-1.0, 1.0);
    let k = ck.acos();
    let sk = k.sin();
    ([gamma, phi - (l2 * sk).atan2(l1 + l2 * ck), k], (sk, ck))
}

/// Jacobian of [`motor_to_virtual`]: `d[gamma, phi, l] / d[HF, HS, K]`.
pub fn motor_to_virtual_jacobian(l1: f64, l2: f64, q: [f64; 3]) -> Matrix3<f64> {
    motor_to_virtual_jacobian_trig(l1, l2, q[2].sin_cos())
}

/// [`motor_to_virtual_jacobian`] from `(sin K, cos K)`.
fn motor_to_virtual_jacobian_trig(l1: f64, l2: f64, (sk, ck): (f64, f64)) -> Matrix3<f64> {
    let l2sq = l1 * l1 + l2 * l2 + 2.0 * l1 * l2 * ck;
    let l = l2sq.sqrt();
    // alpha = atan2(l2 sin K, l1 + l2 cos K): d alpha / dK = l2 (l1 cos K + l2) / l^2.
    let dalpha = l2 * (l1 * ck + l2) / l2sq;
    let dl = -l1 * l2 * sk / l;
    Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, dalpha, 0.0, 0.0, dl)
}

/// Sines and cosines of one leg's motor angles: HF, HS and the shank angle HS + K.
///
/// The foot offset and its Jacobian need nothing else; the plant keeps these up to date
/// incrementally instead of calling `sin_cos` at every RK4 stage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LegTrig {
    /// sin(HF), cos(HF).
    pub hf: (f64, f64),
    /// sin(HS), cos(HS).
    pub hs: (f64, f64),
    /// sin(HS + K), cos(HS + K).
    pub shank: (f64, f64),
}

impl LegTrig {
    /// From the motor angles `[HF, HS, K]`.
    pub fn new(q: [f64; 3]) -> LegTrig {
        LegTrig {
            hf: q[0].sin_cos(),
            hs: q[1].sin_cos(),
            shank: (q[1] + q[2]).sin_cos(),
        }
    }
}

/// Foot offset `d` (body frame, from the hip) and its Jacobian `dd / d[HF, HS, K]`, from the
/// motor angles' sines and cosines (see the module docs for the formulas).
#[inline(always)]
pub fn leg_offset_jacobian(l1: f64, l2: f64, t: &LegTrig) -> (Vector3<f64>, Matrix3<f64>) {
    let (sg, cg) = t.hf;
    let (shk, chk) = t.shank;
    let (a, b, l) = leg_plane(l1, l2, t);
    // dl/dK = l2 (a cos(HS+K) - b sin(HS+K)) / l = -l1 l2 sin K / l; dl/dHS = 0.
    let dl_dk = l2 * (a * chk - b * shk) / l;
    let d = Vector3::new(-cg * a, l * sg, -cg * b);
    // Columns: d/dHF, d/dHS (da/dHS = b, db/dHS = -a), d/dK (da/dK = l2 cos, db/dK = -l2 sin).
    let j = Matrix3::new(
        sg * a,
        -cg * b,
        -cg * l2 * chk,
        l * cg,
        0.0,
        dl_dk * sg,
        sg * b,
        cg * a,
        cg * l2 * shk,
    );
    (d, j)
}

/// The foot in the leg's plane: `a = l1 sin HS + l2 sin(HS + K)`, `b` the same with cosines,
/// and the hip-to-foot length `l = |(a, b)|`.
#[inline(always)]
fn leg_plane(l1: f64, l2: f64, t: &LegTrig) -> (f64, f64, f64) {
    let (shs, chs) = t.hs;
    let (shk, chk) = t.shank;
    let a = l1 * shs + l2 * shk;
    let b = l1 * chs + l2 * chk;
    (a, b, (a * a + b * b).sqrt())
}

/// Foot offset `d(q)` from the hip, body frame: `virtual_to_d(motor_to_virtual(q))`.
pub fn leg_offset(l1: f64, l2: f64, q: [f64; 3]) -> Vector3<f64> {
    leg_offset_jacobian(l1, l2, &LegTrig::new(q)).0
}

impl Params {
    /// Foot of `leg` in the body frame, `r_i = p_h,i + d_i(q)`, for motor angles `[HF, HS, K]`.
    /// Panics if `leg >= LEGS`.
    pub fn foot_in_body(&self, leg: usize, q_motor: [f64; 3]) -> Vector3<f64> {
        self.hip[leg] + leg_offset(self.l1, self.l2, q_motor)
    }

    /// `d r_i / d q_motor` (3 x 3, body frame), analytic. Panics if `leg >= LEGS`.
    pub fn leg_jacobian(&self, leg: usize, q_motor: [f64; 3]) -> Matrix3<f64> {
        let _ = self.hip[leg];
        leg_offset_jacobian(self.l1, self.l2, &LegTrig::new(q_motor)).1
    }

    /// Foot velocity relative to the body, body frame: `d_dot = J_leg(q) q_dot`.
    pub fn foot_velocity_in_body(
        &self,
        leg: usize,
        q_motor: [f64; 3],
        qd_motor: [f64; 3],
    ) -> Vector3<f64> {
        self.leg_jacobian(leg, q_motor) * Vector3::from(qd_motor)
    }

    /// Motor angles `[HF, HS, K]` that put the foot of `leg` at `r_body` (body frame).
    ///
    /// The knee bends forward (K >= 0). A foot nearer than `leg_min` or farther than `leg_max`
    /// from the hip gives [`KinematicsError::LegLength`], which carries the clamped solution (same
    /// direction, length clamped): `leg_ik(..).unwrap_or_else(|e| e.clamped().unwrap_or(q_prev))`
    /// or [`Params::leg_ik_clamped`]. Joint ranges are not checked here: the drives (and the
    /// simulated plant) enforce them. Panics if `leg >= LEGS`.
    pub fn leg_ik(&self, leg: usize, r_body: &Vector3<f64>) -> Result<[f64; 3], KinematicsError> {
        let d = r_body - self.hip[leg];
        let l = d.norm();
        if !(l.is_finite() && l > 0.0) {
            return Err(KinematicsError::Degenerate { leg });
        }
        let (gamma, phi, _) = d_to_virtual(&d);
        let lc = l.clamp(self.leg_min, self.leg_max);
        let q = virtual_to_motor(self.l1, self.l2, [gamma, phi, lc]);
        if lc == l {
            Ok(q)
        } else {
            Err(KinematicsError::LegLength {
                leg,
                length: l,
                min: self.leg_min,
                max: self.leg_max,
                clamped: q,
            })
        }
    }

    /// [`Params::leg_ik`] that always answers: the (possibly length-clamped) solution and whether
    /// it was clamped. A degenerate target (non-finite, or at the hip) gives `None`.
    pub fn leg_ik_clamped(&self, leg: usize, r_body: &Vector3<f64>) -> Option<([f64; 3], bool)> {
        match self.leg_ik(leg, r_body) {
            Ok(q) => Some((q, false)),
            Err(KinematicsError::LegLength { clamped, .. }) => Some((clamped, true)),
            Err(KinematicsError::Degenerate { .. }) => None,
        }
    }

    /// [`Params::leg_ik_clamped`] with the leg Jacobian `d r_i / d q_motor` at its solution: what
    /// [`Params::leg_jacobian`] gives there, to rounding, without its three `sin_cos` calls. The
    /// chain `d d / d[gamma, phi, l] * d[gamma, phi, l] / d q` is taken from the target's
    /// direction (`sin gamma = d_y / |d|`, `cos gamma = r / |d|`, `sin phi = -d_x / r`, `cos phi
    /// = -d_z / r` with `r = |(d_x, d_z)|`) and the knee's `(sin K, cos K)` that the inverse
    /// kinematics computes anyway. The controller's tick takes this for every leg.
    pub fn leg_ik_jacobian(
        &self,
        leg: usize,
        r_body: &Vector3<f64>,
    ) -> Option<([f64; 3], bool, Matrix3<f64>)> {
        let d = r_body - self.hip[leg];
        let l = d.norm();
        if !(l.is_finite() && l > 0.0) {
            return None;
        }
        let (gamma, phi, _) = d_to_virtual(&d);
        let lc = l.clamp(self.leg_min, self.leg_max);
        let (q, knee) = virtual_to_motor_trig(self.l1, self.l2, [gamma, phi, lc]);
        let sg = (d.y / l).clamp(-1.0, 1.0);
        let r = (d.x * d.x + d.z * d.z).sqrt();
        let (cg, sp_cp) = if r > 0.0 {
            (r / l, (-d.x / r, -d.z / r))
        } else {
            (0.0, phi.sin_cos())
        };
        let jv = virtual_jacobian_trig((sg, cg), sp_cp, lc);
        let jm = motor_to_virtual_jacobian_trig(self.l1, self.l2, knee);
        Some((q, lc != l, jv * jm))
    }

    /// Motor angles of a leg hanging straight down from its hip with virtual length `l`.
    pub fn vertical_leg(&self, l: f64) -> [f64; 3] {
        virtual_to_motor(self.l1, self.l2, [0.0, 0.0, l])
    }
}
