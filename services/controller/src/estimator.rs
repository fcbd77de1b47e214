//! Body position and velocity from the IMU and the leg kinematics: a linear Kalman filter of the
//! kind legged robots use (Bloesch et al., RSS 2012, in the linear form of the MIT Cheetah 3
//! estimator, Bledt et al. IROS 2018).
//!
//! # Model
//! State (21): body position `p` and velocity `v` (world frame), the gyroscope bias `b` (body
//! frame), the four foot positions `s_i` (world frame).
//! Input: the IMU, orientation `R` (body to world), body rate `w` and specific force `f_b`
//! (body frame). Per tick of `Ts`:
//!
//! ```text
//!   a    = R f_b + g                                  (world acceleration of the body)
//!   p+   = p + v Ts + a Ts^2 / 2
//!   v+   = v + a Ts
//!   b+   = b                                          (a random walk)
//!   s_i+ = s_i                                        (a stance foot stays where it is)
//!   P+   = F P F^T + Q,   F = I + Ts E_pv (p += Ts v)
//!   Q    = diag(q_p^2 Ts I3, q_a^2 Ts I3, q_b^2 Ts I3, q_s^2 Ts I3 x 4)
//! ```
//!
//! `q_a` (`accel_noise_m_s2_sqrt_hz`) covers the accelerometer's noise and what the filter does
//! not model: the accelerometer bias and the attitude error, which tilts gravity into `a`
//! (0.2 deg is 0.034 m/s^2). Neither is a state: the stance feet pin the velocity, so a bias
//! only leaves a small velocity offset (bias over the correction bandwidth).
//!
//! Measurements, for every foot `i` in contact, from the joint angles and rates through the
//! leg kinematics (`husky_model`: `r_i = p_h,i + d_i(q)` and `rdot_i = J_i(q) qdot` in the body frame):
//!
//! ```text
//!   position   R r_i                      = s_i - sigma_i e_z - p   + n_r,   n_r ~ N(0, sigma_r^2 I3)
//!   velocity  -R (w x r_i + rdot_i)       = v + sigma_i' e_z + R (r_i x b) + n_v,   n_v ~ N(0, diag(sv_h^2, sv_h^2, sv_z^2))
//! ```
//!
//! The gyroscope reads `w + b`, and through the lever arm (`|r_i|` ~ 0.5 m) a bias of 1e-3 rad/s
//! is 0.5 mm/s in every stance foot's velocity measurement. Without `b` as a state the body
//! velocity settles on that error and the position follows it (the feet random-walk with it):
//! 8 mm of drift over the paper's walk with the simulated IMU's bias, which moves every swing
//! foot's landing point by as much (the swing is flown relative to the estimated body, aimed
//! relative to the body reference). The feet's disagreement (different `r_i`) and the position
//! measurements make `b` observable; it is linear in the measurement (`R skew(r_i)`).
//!
//! The ground's sink. On compliant ground a loaded foot is not where it touched: it stands its
//! sink `sigma_i` below that point, and while the load passes from one diagonal pair to the other
//! the loading feet sink and the unloading ones rise (4 mm at the default ground, within ~0.1 s).
//! A filter that took the feet as still would read the body high by the sink and turn its rate
//! into velocity error at every load transfer. So each foot's state `s_i` is the point where it
//! touched (the unloaded ground), and the sink follows the ground's spring and damper (the
//! plant's ground, `docs/model.md` section 6; the filter's belief of `k_gz` and `d_gz` is
//! `controller.estimator.ground_stiffness_n_m` and `ground_damping_n_s_m`) under the foot's
//! normal force `f_z,i` from its joint torques ([`normal_forces`]):
//!
//! ```text
//!   d_gz sigma_i' + k_gz sigma_i = f_z,i        (per tick, exact for f_z,i held over it)
//! ```
//!
//! for every foot, in contact or not (a foot in the air carries nothing, so its sink relaxes).
//! The measurements below then read `s_i - sigma_i e_z - p` and `v + sigma_i' e_z` in place of
//! `s_i - p` and `v`. With no stiffness the sinks are zero; a driver that reports no torques
//! leaves them where they were (zero from the start) with no rate.
//! The vertical velocity noise `sv_z` is its own parameter (by default equal to the horizontal
//! one: with the sink modelled the foot is as still vertically as it is horizontally).
//!
//! (The velocity measurement says a stance foot moves only by its sink:
//! `-sigma_i' e_z = v + R (w x r_i + rdot_i)`.) The noises of
//! different feet and of the two kinds are taken as independent, so the update is done one
//! 3-vector at a time (sequential updates are the batch update for independent noise), each with
//! a 3x3 inverse: `K = P H^T (H P H^T + R_n)^-1`, `x += K (z - H x)`, `P -= K H P`. `P` is
//! symmetrised once per tick, after the prediction (its position block is the only part that
//! rounding leaves asymmetric there); the corrections then keep only its upper triangle
//! (symmetric, so that is all of it) and the lower one is mirrored from it at the end.
//!
//! A foot that is not in contact is not a state: after the updates it is put where the
//! kinematics says (`s_i = p + R r_i + sigma_i e_z`) with the covariance of `p` plus `sigma_r^2 I3` and the
//! cross-covariances of `p`. So a swing foot's covariance never grows on its own, and at
//! touchdown the filter starts from the right prior. With all feet in the air (a hop on the
//! thrusters) `p` and `v` run on the IMU alone, their covariance grows as `q_a^2 t` (`v`) and
//! `q_a^2 t^3 / 3` (`p`), and the first stance feet pull them back.
//!
//! Contact (chosen by the controller): the gait's stance mask, and-ed with the momentum
//! observer's per-foot normal force above `controller.observer.contact_threshold_n` once the
//! observer has settled.
//!
//! Initialisation: the feet are taken to have touched flat ground at `z = 0` and to stand at rest
//! under their loads (`sigma_i = f_z,i / k_gz`): `p_z = -mean_i ((R r_i)_z + sigma_i)`,
//! `v = 0`, `b = 0` (standard deviation `initial_gyro_bias_std_rad_s`), `p_x, p_y` kept from before (zero at start and after a plant swap). The horizontal
//! position is unobservable (only relative to the feet): its variance grows with `q_s` while the
//! robot walks, as it must.
//!
//! Fixed-size `nalgebra` matrices throughout: no allocation.

use husky_model::Params;
use ipc_types::JointState;
use nalgebra::{Matrix3, SMatrix, SVector, UnitQuaternion, Vector3};

use crate::LEGS;

/// Each foot's ground normal force (world z), N, from its leg's joint torques: `f = R J^-T tau`
/// (JointState's torque is what the ground force exerts about the joints; the model's legs are
/// massless). 0 for a leg whose Jacobian is singular; `None` when every torque is zero (a driver
/// that reports none).
pub fn normal_forces(
    params: &Params,
    q: &UnitQuaternion<f64>,
    js: &JointState,
) -> Option<[f64; LEGS]> {
    if js.torque.iter().all(|t| *t == 0.0) {
        return None;
    }
    let jacobians = core::array::from_fn(|leg| {
        let j = 3 * leg;
        params.leg_jacobian(
            leg,
            [js.position[j], js.position[j + 1], js.position[j + 2]],
        )
    });
    normal_forces_with(q, js, &jacobians)
}

/// [`normal_forces`] with each leg's Jacobian `d r_i / d q` at `js.position` already at hand.
pub(crate) fn normal_forces_with(
    q: &UnitQuaternion<f64>,
    js: &JointState,
    jacobians: &[Matrix3<f64>; LEGS],
) -> Option<[f64; LEGS]> {
    if js.torque.iter().all(|t| *t == 0.0) {
        return None;
    }
    Some(core::array::from_fn(|leg| {
        let j = 3 * leg;
        let tau = Vector3::new(js.torque[j], js.torque[j + 1], js.torque[j + 2]);
        jacobians[leg]
            .transpose()
            .try_inverse()
            .map_or(0.0, |jt_inv| (q * (jt_inv * tau)).z)
    }))
}

/// State dimension: p, v, gyroscope bias, four feet.
pub const N: usize = 9 + 3 * LEGS;

const P: usize = 0;
const V: usize = 3;
const B: usize = 6;
const fn foot(i: usize) -> usize {
    9 + 3 * i
}

/// The cross-product matrix: `skew(a) b = a x b`.
fn skew(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a.z, a.y, a.z, 0.0, -a.x, -a.y, a.x, 0.0)
}

/// `P -= K B^T` on the upper triangle of `P`, for N x 3 `K = B S^-1` and `B = P H^T`, in place,
/// with no temporary: the 2 kHz tick's largest product. `K B^T = B S^-1 B^T` is symmetric (`S`
/// is), so the upper triangle is all of it: about half the multiply-adds. The lower triangle is
/// not read until the update mirrors the upper one into it at its end ([`mirror_upper`]; the
/// corrections read `P` through its upper triangle, [`upper_columns`]), so what lands there is
/// thrown away: each column's rows `0..=j` are downdated by whole blocks of four (up to three
/// rows below the diagonal with them), one vector operation a block with AVX2 and no remainder
/// loop, which cost more than those extra rows (a column's 1-3 scalar rows and loop set-up were
/// 46 % of this function's instructions). Each element sums its three products in the order
/// `K * B^T` does in nalgebra (first, second, third), so the upper triangle has the same bits.
///
/// The whole triangle, not only the block of the states in use (p, v, the bias, the feet in
/// contact): a foot in the air is re-placed at the end of the
/// update (its rows and columns of `P` overwritten from the body's), and no other element reads
/// it, so what it gets here is thrown away; in exchange every column's upper part is one
/// contiguous run and the loops have no ranges to walk (the per-range version spent more on
/// its loops than on its products). With `avx2`
/// (detected on this CPU by the caller) the same code is compiled for AVX2, without FMA, so it
/// rounds exactly as the portable build.
fn rank3_downdate(
    p: &mut SMatrix<f64, N, N>,
    k: &SMatrix<f64, N, 3>,
    b: &SMatrix<f64, N, 3>,
    avx2: bool,
) {
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: the caller detected AVX2 on this CPU.
        unsafe { rank3_downdate_avx2(p, k, b) };
        return;
    }
    let _ = avx2;
    rank3_downdate_portable(p, k, b);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn rank3_downdate_avx2(p: &mut SMatrix<f64, N, N>, k: &SMatrix<f64, N, 3>, b: &SMatrix<f64, N, 3>) {
    rank3_downdate_portable(p, k, b);
}

#[inline(always)]
fn rank3_downdate_portable(
    p: &mut SMatrix<f64, N, N>,
    k: &SMatrix<f64, N, 3>,
    b: &SMatrix<f64, N, 3>,
) {
    let [k0, k1, k2] = &k.data.0;
    let [b0, b1, b2] = &b.data.0;
    // Rows 0..=j of column j, by whole blocks of four rows (one AVX2 operation each, no
    // remainder loop): up to three rows below the diagonal are downdated as well, which the
    // mirror at the end of the update overwrites. The rows from `BLOCKED` on (row 20) one by one.
    const BLOCK: usize = 4;
    const BLOCKED: usize = N / BLOCK * BLOCK;
    fn kb(a: &[f64; N]) -> core::slice::ChunksExact<'_, f64> {
        a[..BLOCKED].chunks_exact(BLOCK)
    }
    for (j, c) in p.data.0.iter_mut().enumerate() {
        let (x0, x1, x2) = (b0[j], b1[j], b2[j]);
        let blocks = (j / BLOCK + 1).min(BLOCKED / BLOCK);
        let rows = c[..BLOCKED]
            .chunks_exact_mut(BLOCK)
            .zip(kb(k0).zip(kb(k1).zip(kb(k2))));
        for (c, (a0, (a1, a2))) in rows.take(blocks) {
            for t in 0..BLOCK {
                c[t] -= a0[t] * x0 + a1[t] * x1 + a2[t] * x2;
            }
        }
        if j >= BLOCKED {
            for t in BLOCKED..=j {
                c[t] -= k0[t] * x0 + k1[t] * x1 + k2[t] * x2;
            }
        }
    }
}

/// Column `c` of the symmetric `P` from its upper triangle: rows `0..=c` from the column, the
/// rest from row `c`.
fn upper_column(p: &SMatrix<f64, N, N>, c: usize) -> SVector<f64, N> {
    let pm = p.as_slice();
    SVector::from_fn(|k, _| if k <= c { pm[c * N + k] } else { pm[k * N + c] })
}

/// Three consecutive columns `c..c + 3` of the symmetric `P` from its upper triangle.
fn upper_columns(p: &SMatrix<f64, N, N>, c: usize) -> SMatrix<f64, N, 3> {
    SMatrix::from_columns(&[
        upper_column(p, c),
        upper_column(p, c + 1),
        upper_column(p, c + 2),
    ])
}

/// `a b` (`N x 3` by `3 x 3`) over the columns' arrays, which the compiler unrolls and
/// vectorises; nalgebra's product walks each column by strides, element by element (about 400
/// instructions a product, 160 000 products in the paper's scenario). The same bits: both sum `a_0 b_0j + a_1 b_1j + a_2 b_2j` in that order.
#[inline(always)]
fn mul_n3(a: &SMatrix<f64, N, 3>, b: &Matrix3<f64>) -> SMatrix<f64, N, 3> {
    let [a0, a1, a2] = &a.data.0;
    let mut out = [[0.0; N]; 3];
    for (j, o) in out.iter_mut().enumerate() {
        let (b0, b1, b2) = (b[(0, j)], b[(1, j)], b[(2, j)]);
        for i in 0..N {
            o[i] = a0[i] * b0 + a1[i] * b1 + a2[i] * b2;
        }
    }
    SMatrix::from_data(nalgebra::ArrayStorage(out))
}

/// `x += k y` over the columns' arrays, the sums in nalgebra's order (the same bits as
/// `x += k * y`).
#[inline(always)]
fn add_n3_times(x: &mut SVector<f64, N>, k: &SMatrix<f64, N, 3>, y: &Vector3<f64>) {
    let [k0, k1, k2] = &k.data.0;
    let [x] = &mut x.data.0;
    for i in 0..N {
        x[i] += k0[i] * y.x + k1[i] * y.y + k2[i] * y.z;
    }
}

/// The lower triangle from the upper one: `P` exactly symmetric again.
fn mirror_upper(p: &mut SMatrix<f64, N, N>) {
    let pm = p.as_mut_slice();
    for j in 1..N {
        let (before, after) = pm.split_at_mut(j * N);
        for (column, &v) in before.chunks_exact_mut(N).zip(&after[..j]) {
            column[j] = v;
        }
    }
}

/// `P = (P + P^T) / 2` after the prediction, which is needed on the position block alone.
///
/// `P` comes into the prediction exactly symmetric (the update mirrors it, [`mirror_upper`], and
/// re-placing a foot writes its row and column alike), and the prediction `F P F^T` keeps every
/// pair `(i, j)`, `(j, i)` equal but those of the position block: there rows p gain `Ts` rows v
/// and then columns p gain `Ts` columns v, so `P_pa,pb` sums `Ts P_va,pb` first and `P_pb,pa`
/// sums `Ts P_pa,vb` first (equal terms, added in another order). Averaging any other pair gives
/// it back to the bit; the debug build checks that it has nothing to average.
fn symmetrise(p: &mut SMatrix<f64, N, N>) {
    debug_assert!(
        (0..N).all(|j| (0..N).all(|i| (i < 3 && j < 3) || p[(i, j)] == p[(j, i)])),
        "P is symmetric outside its position block after the prediction"
    );
    for j in P..P + 3 {
        for i in j + 1..P + 3 {
            let m = (p[(i, j)] + p[(j, i)]) * 0.5;
            p[(i, j)] = m;
            p[(j, i)] = m;
        }
    }
}

/// Noise parameters (standard deviations; `controller.estimator`) and the tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimatorParams {
    /// Tick, s.
    pub ts: f64,
    /// Gravity (world), m/s^2.
    pub gravity: Vector3<f64>,
    /// Velocity process noise q_a, m/s^2/sqrt(Hz).
    pub accel_noise: f64,
    /// Position process noise q_p, m/s/sqrt(Hz).
    pub position_noise: f64,
    /// Stance foot random walk q_s, m/s/sqrt(Hz).
    pub foot_noise: f64,
    /// Kinematic foot position noise sigma_r, m.
    pub kin_position_noise: f64,
    /// Kinematic stance-foot velocity noise sigma_v, horizontal, m/s.
    pub kin_velocity_noise: f64,
    /// Kinematic stance-foot velocity noise sigma_v, vertical (ground compliance), m/s.
    pub kin_vertical_velocity_noise: f64,
    /// Initial position standard deviation, m.
    pub initial_position_std: f64,
    /// Initial velocity standard deviation, m/s.
    pub initial_velocity_std: f64,
    /// Gyroscope bias random walk q_b, rad/s/sqrt(Hz).
    pub gyro_bias_noise: f64,
    /// Initial gyroscope bias standard deviation, rad/s.
    pub initial_gyro_bias_std: f64,
    /// The ground's normal stiffness under a foot, N/m (0: rigid, no sink).
    pub ground_stiffness: f64,
    /// The ground's normal damping, N s/m.
    pub ground_damping: f64,
}

impl EstimatorParams {
    /// From the configuration.
    pub fn from_config(c: &husky_config::Config) -> Self {
        let e = &c.controller.estimator;
        Self {
            ts: 1.0 / c.controller.rate_hz,
            gravity: Vector3::new(0.0, 0.0, -c.robot.gravity_m_s2),
            accel_noise: e.accel_noise_m_s2_sqrt_hz,
            position_noise: e.position_noise_m_s_sqrt_hz,
            foot_noise: e.foot_noise_m_s_sqrt_hz,
            kin_position_noise: e.kinematic_position_noise_m,
            kin_velocity_noise: e.kinematic_velocity_noise_m_s,
            kin_vertical_velocity_noise: e.kinematic_vertical_velocity_noise_m_s,
            initial_position_std: e.initial_position_std_m,
            initial_velocity_std: e.initial_velocity_std_m_s,
            gyro_bias_noise: e.gyro_bias_noise_rad_s_sqrt_hz,
            initial_gyro_bias_std: e.initial_gyro_bias_std_rad_s,
            ground_stiffness: e.ground_stiffness_n_m,
            ground_damping: e.ground_damping_n_s_m,
        }
    }
}

/// One tick's sensor data for the estimator.
#[derive(Debug, Clone, Copy)]
pub struct ImuLegs<'a> {
    /// Orientation, body to world.
    pub q: &'a UnitQuaternion<f64>,
    /// Body rate (body frame), rad/s.
    pub w: &'a Vector3<f64>,
    /// Specific force (body frame), m/s^2.
    pub specific_force: &'a Vector3<f64>,
    /// Feet in the body frame (`r_i`), m.
    pub r: &'a [Vector3<f64>; LEGS],
    /// Foot velocities relative to the body, body frame (`J_i qdot_i`), m/s.
    pub r_dot: &'a [Vector3<f64>; LEGS],
    /// Feet in contact, bit i = leg i.
    pub contact: u32,
    /// Each foot's normal force, N, from its leg's joint torques; `None` when not measured
    /// (then no foot sinks).
    pub normal_force: Option<&'a [f64; LEGS]>,
}

/// The filter (module docs).
#[derive(Debug, Clone)]
pub struct Estimator {
    prm: EstimatorParams,
    x: SVector<f64, N>,
    p: SMatrix<f64, N, N>,
    initialised: bool,
    /// Each foot's sink below the point where it touched, m, and its rate, m/s (module docs).
    sink: [f64; LEGS],
    sink_rate: [f64; LEGS],
    /// The share of the way to `f_z / k` a sink goes in one tick, `1 - exp(-Ts k / d)` (1 with
    /// no damping): fixed by the parameters, computed once.
    sink_step: f64,
    /// AVX2 on this CPU (the covariance downdate's four-lane build, [`rank3_downdate`]).
    avx2: bool,
}

impl Estimator {
    /// A filter that initialises on its first update.
    pub fn new(prm: EstimatorParams) -> Self {
        let (k, d) = (prm.ground_stiffness, prm.ground_damping);
        let sink_step = if k > 0.0 && d > 0.0 {
            -(-prm.ts * k / d).exp_m1()
        } else {
            1.0
        };
        Self {
            sink_step,
            avx2: husky_model::fmath::avx2_available(),
            prm,
            x: SVector::zeros(),
            p: SMatrix::zeros(),
            initialised: false,
            sink: [0.0; LEGS],
            sink_rate: [0.0; LEGS],
        }
    }

    /// The next update re-initialises (keeps the horizontal position).
    pub fn reset(&mut self) {
        self.initialised = false;
    }

    /// The next update re-initialises at the world origin (a new plant).
    pub fn forget(&mut self) {
        self.initialised = false;
        self.x = SVector::zeros();
    }

    /// Whether the filter has been initialised since the last reset.
    pub fn is_initialised(&self) -> bool {
        self.initialised
    }

    /// Body position (world), m.
    pub fn position(&self) -> Vector3<f64> {
        self.x.fixed_rows::<3>(P).into_owned()
    }

    /// Body velocity (world), m/s.
    pub fn velocity(&self) -> Vector3<f64> {
        self.x.fixed_rows::<3>(V).into_owned()
    }

    /// Gyroscope bias (body frame), rad/s.
    pub fn gyro_bias(&self) -> Vector3<f64> {
        self.x.fixed_rows::<3>(B).into_owned()
    }

    /// Foot `i`'s position (world), m.
    pub fn foot(&self, i: usize) -> Vector3<f64> {
        self.x.fixed_rows::<3>(foot(i)).into_owned()
    }

    /// The full covariance.
    pub fn covariance(&self) -> &SMatrix<f64, N, N> {
        &self.p
    }

    /// Diagonal of the covariance of position and velocity.
    pub fn covariance_diag(&self) -> [f64; 6] {
        core::array::from_fn(|k| self.p[(k, k)])
    }

    /// One tick: predict with the IMU, correct with the stance feet (module docs).
    pub fn update(&mut self, s: &ImuLegs) {
        let rot = s.q.to_rotation_matrix();
        let rm = rot.matrix();
        if !self.initialised {
            self.settle_sinks(s.normal_force);
            self.initialise(rm, s.r);
            return;
        }
        self.advance_sinks(s.normal_force);
        self.predict(&(rm * s.specific_force + self.prm.gravity), s.contact);
        // The prediction leaves `P`'s position block symmetric only to rounding: averaged
        // here, the corrections keep its upper triangle alone (they read columns through it,
        // `upper_columns`), and the lower one is mirrored from it once they are done.
        symmetrise(&mut self.p);
        let r_pos = Vector3::repeat(self.prm.kin_position_noise.powi(2));
        let (h, z) = (
            self.prm.kin_velocity_noise.powi(2),
            self.prm.kin_vertical_velocity_noise.powi(2),
        );
        let r_vel = Vector3::new(h, h, z);
        for i in 0..LEGS {
            if s.contact & (1 << i) == 0 {
                continue;
            }
            let rw = rm * s.r[i];
            // Position: z = R r_i, h(x) = s_i - p.
            let pht = upper_columns(&self.p, foot(i)) - upper_columns(&self.p, P);
            let mut hph = Matrix3::zeros();
            for a in 0..3 {
                for b in 0..3 {
                    hph[(a, b)] = pht[(foot(i) + a, b)] - pht[(P + a, b)];
                }
            }
            // The foot stands its sink below its state (where it touched).
            let y = rw + Vector3::new(0.0, 0.0, self.sink[i]) - (self.foot(i) - self.position());
            self.correct(&pht, &hph, &r_pos, &y);
            // Velocity: z = -R (w x r_i + rdot_i), h(x) = v + M b with M = R skew(r_i) (the
            // gyroscope reads w + b: -R ((w + b) x r) = -R (w x r) + R (r x b)).
            // The foot moves down at its sink's rate: v = -R (w x r_i + rdot_i) - sink' e_z.
            let vz = -(rm * (s.w.cross(&s.r[i]) + s.r_dot[i]))
                - Vector3::new(0.0, 0.0, self.sink_rate[i]);
            let m = rm * skew(&s.r[i]);
            let pht: SMatrix<f64, N, 3> =
                upper_columns(&self.p, V) + mul_n3(&upper_columns(&self.p, B), &m.transpose());
            let hph: Matrix3<f64> =
                pht.fixed_rows::<3>(V).into_owned() + m * pht.fixed_rows::<3>(B);
            let y = vz - (self.velocity() + m * self.gyro_bias());
            self.correct(&pht, &hph, &r_vel, &y);
        }
        mirror_upper(&mut self.p);
        for i in 0..LEGS {
            if s.contact & (1 << i) == 0 {
                let d = rm * s.r[i] + Vector3::new(0.0, 0.0, self.sink[i]);
                self.place_foot(i, &d, r_pos.x);
            }
        }
    }

    /// Each foot's sink at rest under its load, `f_z / k` (rate 0); none without forces.
    fn settle_sinks(&mut self, normal_force: Option<&[f64; LEGS]>) {
        let k = self.prm.ground_stiffness;
        for i in 0..LEGS {
            self.sink[i] = match normal_force {
                Some(f) if k > 0.0 && f[i].is_finite() => f[i].max(0.0) / k,
                _ => 0.0,
            };
            self.sink_rate[i] = 0.0;
        }
    }

    /// One tick of each foot's sink `d sink' + k sink = f_z` (exact for `f_z` held over the
    /// tick), its rate `(f_z - k sink) / d`; with no damping the sink is `f_z / k` and its
    /// rate the difference over the tick. Without forces the sinks stay and their rates are 0.
    fn advance_sinks(&mut self, normal_force: Option<&[f64; LEGS]>) {
        let (k, d, ts) = (
            self.prm.ground_stiffness,
            self.prm.ground_damping,
            self.prm.ts,
        );
        let Some(f) = normal_force.filter(|_| k > 0.0) else {
            self.sink_rate = [0.0; LEGS];
            return;
        };
        let alpha = self.sink_step;
        for i in 0..LEGS {
            let fi = if f[i].is_finite() { f[i].max(0.0) } else { 0.0 };
            let before = self.sink[i];
            self.sink[i] += alpha * (fi / k - before);
            self.sink_rate[i] = if d > 0.0 {
                (fi - k * self.sink[i]) / d
            } else {
                (self.sink[i] - before) / ts
            };
        }
    }

    fn initialise(&mut self, rm: &Matrix3<f64>, r: &[Vector3<f64>; LEGS]) {
        // Where each foot touched: its sink above the foot.
        let rw: [Vector3<f64>; LEGS] =
            core::array::from_fn(|i| rm * r[i] + Vector3::new(0.0, 0.0, self.sink[i]));
        let z = -rw.iter().map(|d| d.z).sum::<f64>() / LEGS as f64;
        let p = Vector3::new(self.x[P], self.x[P + 1], z);
        self.x = SVector::zeros();
        self.x.fixed_rows_mut::<3>(P).copy_from(&p);
        self.p = SMatrix::zeros();
        let sp = self.prm.initial_position_std.powi(2);
        let sv = self.prm.initial_velocity_std.powi(2);
        let sb = self.prm.initial_gyro_bias_std.powi(2);
        for a in 0..3 {
            self.p[(P + a, P + a)] = sp;
            self.p[(V + a, V + a)] = sv;
            self.p[(B + a, B + a)] = sb;
        }
        let r_pos = self.prm.kin_position_noise.powi(2);
        for (i, d) in rw.iter().enumerate() {
            self.place_foot(i, d, r_pos);
        }
        self.initialised = true;
    }

    /// Foot i at `p + d` with the covariance of p plus `var I3`, correlated with everything as p is.
    fn place_foot(&mut self, i: usize, d: &Vector3<f64>, var: f64) {
        let f = foot(i);
        let s = self.position() + d;
        self.x.fixed_rows_mut::<3>(f).copy_from(&s);
        for k in 0..N {
            for a in 0..3 {
                let c = self.p[(k, P + a)];
                self.p[(k, f + a)] = c;
                self.p[(f + a, k)] = c;
            }
        }
        for a in 0..3 {
            for b in 0..3 {
                self.p[(f + a, f + b)] = self.p[(P + a, P + b)];
            }
            self.p[(f + a, f + a)] += var;
        }
    }

    fn predict(&mut self, a: &Vector3<f64>, contact: u32) {
        let ts = self.prm.ts;
        let v = self.velocity();
        let p = self.position() + v * ts + a * (0.5 * ts * ts);
        self.x.fixed_rows_mut::<3>(P).copy_from(&p);
        self.x.fixed_rows_mut::<3>(V).copy_from(&(v + a * ts));
        // P = F P F^T with F = I + Ts E_pv: rows p += Ts rows v, then columns p += Ts columns v.
        for k in 0..N {
            for c in 0..3 {
                self.p[(P + c, k)] += ts * self.p[(V + c, k)];
            }
        }
        for k in 0..N {
            for c in 0..3 {
                self.p[(k, P + c)] += ts * self.p[(k, V + c)];
            }
        }
        let qp = self.prm.position_noise.powi(2) * ts;
        let qv = self.prm.accel_noise.powi(2) * ts;
        let qs = self.prm.foot_noise.powi(2) * ts;
        let qb = self.prm.gyro_bias_noise.powi(2) * ts;
        for c in 0..3 {
            self.p[(P + c, P + c)] += qp;
            self.p[(V + c, V + c)] += qv;
            self.p[(B + c, B + c)] += qb;
            for i in 0..LEGS {
                if contact & (1 << i) != 0 {
                    self.p[(foot(i) + c, foot(i) + c)] += qs;
                }
            }
        }
    }

    /// `K = P H^T S^-1` with `S = H P H^T + diag(var)`; `x += K y`; `P -= K (P H^T)^T`.
    fn correct(
        &mut self,
        pht: &SMatrix<f64, N, 3>,
        hph: &Matrix3<f64>,
        var: &Vector3<f64>,
        y: &Vector3<f64>,
    ) {
        let s = hph + Matrix3::from_diagonal(var);
        let Some(s_inv) = s.try_inverse() else {
            return;
        };
        let k = mul_n3(pht, &s_inv);
        add_n3_times(&mut self.x, &k, y);
        rank3_downdate(&mut self.p, &k, pht, self.avx2);
    }
}

#[cfg(test)]
mod tests;
