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
//!   position   R r_i                      = s_i - p   + n_r,   n_r ~ N(0, sigma_r^2 I3)
//!   velocity  -R (w x r_i + rdot_i)       = v + R (r_i x b) + n_v,   n_v ~ N(0, diag(sv_h^2, sv_h^2, sv_z^2))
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
//! The vertical velocity noise `sv_z` is its own parameter: a stance foot on compliant ground
//! is not still vertically. While the load passes from one diagonal pair to the other, the
//! loading feet sink and the unloading ones rise by `f_z / k_gz` (4 mm at the default ground)
//! within ~0.1 s, a few cm/s that a "foot still" measurement turns into body velocity error at
//! every touchdown, where the swing legs need it least. Vertically the filter leans on the
//! accelerometer, and the kinematic position keeps the height from drifting.
//!
//! (the second says a stance foot does not move: `0 = v + R (w x r_i + rdot_i)`). The noises of
//! different feet and of the two kinds are taken as independent, so the update is done one
//! 3-vector at a time (sequential updates are the batch update for independent noise), each with
//! a 3x3 inverse: `K = P H^T (H P H^T + R_n)^-1`, `x += K (z - H x)`, `P -= K H P`, and `P` is
//! symmetrised once per tick.
//!
//! A foot that is not in contact is not a state: after the updates it is put where the
//! kinematics says (`s_i = p + R r_i`) with the covariance of `p` plus `sigma_r^2 I3` and the
//! cross-covariances of `p`. So a swing foot's covariance never grows on its own, and at
//! touchdown the filter starts from the right prior. With all feet in the air (a hop on the
//! thrusters) `p` and `v` run on the IMU alone, their covariance grows as `q_a^2 t` (`v`) and
//! `q_a^2 t^3 / 3` (`p`), and the first stance feet pull them back.
//!
//! Contact (chosen by the controller): the gait's stance mask, and-ed with the momentum
//! observer's per-foot normal force above `controller.observer.contact_threshold_n` once the
//! observer has settled.
//!
//! Initialisation: the feet are taken to be on flat ground at `z = 0`: `p_z = -mean_i (R r_i)_z`,
//! `v = 0`, `b = 0` (standard deviation `initial_gyro_bias_std_rad_s`), `p_x, p_y` kept from before (zero at start and after a plant swap). The horizontal
//! position is unobservable (only relative to the feet): its variance grows with `q_s` while the
//! robot walks, as it must.
//!
//! Fixed-size `nalgebra` matrices throughout: no allocation.

use nalgebra::{Matrix3, SMatrix, SVector, UnitQuaternion, Vector3};

use crate::LEGS;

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

/// The states the corrections keep: p, v, the bias and the feet in contact, as index ranges.
/// A foot in the air is re-placed under the body at the end of every update (its state and its
/// rows and columns of `P`, from the body's), so updating it in between would be thrown away: the
/// live block's values never read it, and it is left out of the N x N work.
#[derive(Debug, Clone, Copy)]
struct Live {
    ranges: [(usize, usize); 1 + LEGS],
    n_ranges: usize,
    index: [usize; N],
    n: usize,
}

impl Live {
    fn new(contact: u32) -> Self {
        let mut live = Self {
            ranges: [(0, 0); 1 + LEGS],
            n_ranges: 0,
            index: [0; N],
            n: 0,
        };
        let feet = (0..LEGS).filter(|i| contact & (1 << i) != 0);
        for (lo, hi) in core::iter::once((0, foot(0))).chain(feet.map(|i| (foot(i), foot(i) + 3))) {
            live.ranges[live.n_ranges] = (lo, hi);
            live.n_ranges += 1;
            for k in lo..hi {
                live.index[live.n] = k;
                live.n += 1;
            }
        }
        live
    }

    fn ranges(&self) -> &[(usize, usize)] {
        &self.ranges[..self.n_ranges]
    }

    fn indices(&self) -> &[usize] {
        &self.index[..self.n]
    }
}

/// `P -= K B^T` on the live block, for N x 3 `K = B S^-1` and `B = P H^T`, in place, with no
/// temporary: the 2 kHz tick's largest product. `K B^T = B S^-1 B^T` is symmetric (`S` is), so
/// only the upper triangle is computed and each element is mirrored: half the multiply-adds,
/// and the block stays exactly symmetric. Each element sums its three products in the order
/// `K * B^T` does in nalgebra (first, second, third).
fn rank3_downdate(
    p: &mut SMatrix<f64, N, N>,
    k: &SMatrix<f64, N, 3>,
    b: &SMatrix<f64, N, 3>,
    live: &Live,
) {
    let (k0, rest) = k.as_slice().split_at(N);
    let (k1, k2) = rest.split_at(N);
    let pm = p.as_mut_slice();
    for &j in live.indices() {
        let (b0, b1, b2) = (b[(j, 0)], b[(j, 1)], b[(j, 2)]);
        for &(lo, hi) in live.ranges() {
            if lo > j {
                break;
            }
            // Rows lo..=j of column j (the ranges ascend), then the same values into row j.
            for i in lo..hi.min(j + 1) {
                let v = pm[j * N + i] - (k0[i] * b0 + k1[i] * b1 + k2[i] * b2);
                pm[j * N + i] = v;
                pm[i * N + j] = v;
            }
        }
    }
}

/// `P = (P + P^T) / 2` on the live block, in place.
fn symmetrise(p: &mut SMatrix<f64, N, N>, live: &Live) {
    let idx = live.indices();
    for (c, &j) in idx.iter().enumerate() {
        for &i in &idx[c + 1..] {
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
}

/// The filter (module docs).
#[derive(Debug, Clone)]
pub struct Estimator {
    prm: EstimatorParams,
    x: SVector<f64, N>,
    p: SMatrix<f64, N, N>,
    initialised: bool,
}

impl Estimator {
    /// A filter that initialises on its first update.
    pub fn new(prm: EstimatorParams) -> Self {
        Self {
            prm,
            x: SVector::zeros(),
            p: SMatrix::zeros(),
            initialised: false,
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
            self.initialise(rm, s.r);
            return;
        }
        self.predict(&(rm * s.specific_force + self.prm.gravity), s.contact);
        let live = Live::new(s.contact);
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
            let mut pht = SMatrix::<f64, N, 3>::zeros();
            for k in 0..N {
                for a in 0..3 {
                    pht[(k, a)] = self.p[(k, foot(i) + a)] - self.p[(k, P + a)];
                }
            }
            let mut hph = Matrix3::zeros();
            for a in 0..3 {
                for b in 0..3 {
                    hph[(a, b)] = pht[(foot(i) + a, b)] - pht[(P + a, b)];
                }
            }
            let y = rw - (self.foot(i) - self.position());
            self.correct(&pht, &hph, &r_pos, &y, &live);
            // Velocity: z = -R (w x r_i + rdot_i), h(x) = v + M b with M = R skew(r_i) (the
            // gyroscope reads w + b: -R ((w + b) x r) = -R (w x r) + R (r x b)).
            let vz = -(rm * (s.w.cross(&s.r[i]) + s.r_dot[i]));
            let m = rm * skew(&s.r[i]);
            let pht: SMatrix<f64, N, 3> =
                self.p.fixed_columns::<3>(V) + self.p.fixed_columns::<3>(B) * m.transpose();
            let hph: Matrix3<f64> =
                pht.fixed_rows::<3>(V).into_owned() + m * pht.fixed_rows::<3>(B);
            let y = vz - (self.velocity() + m * self.gyro_bias());
            self.correct(&pht, &hph, &r_vel, &y, &live);
        }
        symmetrise(&mut self.p, &live);
        for i in 0..LEGS {
            if s.contact & (1 << i) == 0 {
                self.place_foot(i, &(rm * s.r[i]), r_pos.x);
            }
        }
    }

    fn initialise(&mut self, rm: &Matrix3<f64>, r: &[Vector3<f64>; LEGS]) {
        let rw: [Vector3<f64>; LEGS] = core::array::from_fn(|i| rm * r[i]);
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
        live: &Live,
    ) {
        let s = hph + Matrix3::from_diagonal(var);
        let Some(s_inv) = s.try_inverse() else {
            return;
        };
        let k = pht * s_inv;
        self.x += k * y;
        rank3_downdate(&mut self.p, &k, pht, live);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn prm() -> EstimatorParams {
        EstimatorParams::from_config(&husky_config::Config::defaults())
    }

    fn stance_feet() -> [Vector3<f64>; LEGS] {
        [
            Vector3::new(0.175, -0.12, -0.48),
            Vector3::new(0.175, 0.12, -0.48),
            Vector3::new(-0.175, -0.12, -0.48),
            Vector3::new(-0.175, 0.12, -0.48),
        ]
    }

    fn input<'a>(
        q: &'a UnitQuaternion<f64>,
        w: &'a Vector3<f64>,
        f: &'a Vector3<f64>,
        r: &'a [Vector3<f64>; LEGS],
        rd: &'a [Vector3<f64>; LEGS],
        contact: u32,
    ) -> ImuLegs<'a> {
        ImuLegs {
            q,
            w,
            specific_force: f,
            r,
            r_dot: rd,
            contact,
        }
    }

    #[test]
    fn standing_still_initialises_on_the_ground_and_stays() {
        let mut e = Estimator::new(prm());
        let q = UnitQuaternion::identity();
        let (w, f) = (Vector3::zeros(), Vector3::new(0.0, 0.0, 9.81));
        let r = stance_feet();
        let rd = [Vector3::zeros(); LEGS];
        for _ in 0..4000 {
            e.update(&input(&q, &w, &f, &r, &rd, 0b1111));
        }
        assert_relative_eq!(e.position(), Vector3::new(0.0, 0.0, 0.48), epsilon = 1e-12);
        assert_relative_eq!(e.velocity(), Vector3::zeros(), epsilon = 1e-12);
        let d = e.covariance_diag();
        // The height is observable through the kinematics; the horizontal velocity converges
        // well below its initial 0.05 m/s, the vertical one (which trusts the kinematics less)
        // below 0.02 m/s.
        assert!(d[3].sqrt() < 0.01, "{d:?}");
        assert!(d[5].sqrt() < 0.02, "{d:?}");
        assert!(d[2].sqrt() < 0.02, "{d:?}");
    }

    #[test]
    fn an_accelerometer_bias_while_standing_leaves_a_small_velocity_offset() {
        let mut e = Estimator::new(prm());
        let q = UnitQuaternion::identity();
        let w = Vector3::zeros();
        let f = Vector3::new(0.05, 0.0, 9.81);
        let r = stance_feet();
        let rd = [Vector3::zeros(); LEGS];
        for _ in 0..20_000 {
            e.update(&input(&q, &w, &f, &r, &rd, 0b1111));
        }
        // Steady state: the corrections cancel the bias; the offset is bias / bandwidth.
        assert!(e.velocity().x.abs() < 5e-3, "{}", e.velocity());
        let v0 = e.velocity();
        e.update(&input(&q, &w, &f, &r, &rd, 0b1111));
        assert!((e.velocity() - v0).norm() < 1e-7, "steady");
    }

    #[test]
    fn a_gyroscope_bias_while_standing_is_estimated_and_does_not_drift_the_body() {
        let mut e = Estimator::new(prm());
        let q = UnitQuaternion::identity();
        let b = Vector3::new(1e-3, -1e-3, 1e-3);
        let f = Vector3::new(0.0, 0.0, 9.81);
        let r = stance_feet();
        let rd = [Vector3::zeros(); LEGS];
        for _ in 0..20_000 {
            e.update(&input(&q, &b, &f, &r, &rd, 0b1111));
        }
        // The yaw component shows in the feet's different velocities and converges; the roll
        // and pitch ones share the lever of every foot (r_z) with the body velocity and the
        // feet's random walk, and converge more slowly.
        let eb = e.gyro_bias();
        assert!((eb.z - b.z).abs() < 1e-4, "{eb}");
        assert!(eb.x > 0.3 * b.x && eb.y < 0.3 * b.y, "{eb}");
        // Without the bias state the velocity would settle on |b_xy| r_z = 0.68 mm/s.
        assert!(e.velocity().norm() < 4e-4, "{}", e.velocity());
    }

    #[test]
    fn constant_velocity_walk_over_fixed_feet_is_tracked() {
        // The body moves at v over feet fixed in the world: the feet in the body frame move back
        // at -v, the IMU reads 1 g. Feet fixed at the initial stance; the state follows exactly.
        let mut e = Estimator::new(prm());
        let q = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.3);
        let w = Vector3::zeros();
        let f = Vector3::new(0.0, 0.0, 9.81);
        let v = Vector3::new(0.2, -0.05, 0.0);
        let feet_w: [Vector3<f64>; LEGS] =
            core::array::from_fn(|i| q * stance_feet()[i] + Vector3::new(0.0, 0.0, 0.48));
        let ts = prm().ts;
        let mut p = Vector3::new(0.0, 0.0, 0.48);
        let rd: [Vector3<f64>; LEGS] = core::array::from_fn(|_| q.inverse() * -v);
        for k in 0..2000 {
            let r: [Vector3<f64>; LEGS] = core::array::from_fn(|i| q.inverse() * (feet_w[i] - p));
            e.update(&input(&q, &w, &f, &r, &rd, 0b1111));
            if k > 400 {
                assert!((e.velocity() - v).norm() < 2e-3, "{k}: {}", e.velocity());
            }
            p += v * ts;
        }
        // Position relative to the feet is observable: it follows the true track.
        let p_est = e.position();
        assert!((p_est - (p - v * ts)).norm() < 2e-3, "{p_est} vs {p}");
    }

    #[test]
    fn one_step_matches_the_batch_kalman_update() {
        // The sequential 3-vector updates equal the textbook batch update with H stacked.
        let mut e = Estimator::new(prm());
        let q = UnitQuaternion::from_euler_angles(0.05, -0.03, 0.2);
        let w = Vector3::new(0.1, -0.2, 0.05);
        let f = Vector3::new(0.3, -0.1, 9.7);
        let r = stance_feet();
        let rd: [Vector3<f64>; LEGS] =
            core::array::from_fn(|i| Vector3::new(0.01 * i as f64, -0.02, 0.005));
        for _ in 0..50 {
            e.update(&input(&q, &w, &f, &r, &rd, 0b1111));
        }
        let mask = 0b1001;
        // Batch reference: predict, then one update with the 12 rows of feet 0 and 3.
        let prm = prm();
        let mut x = e.x;
        let mut pm = e.p;
        let rm = *q.to_rotation_matrix().matrix();
        let a = rm * f + prm.gravity;
        let mut fm = SMatrix::<f64, N, N>::identity();
        for c in 0..3 {
            fm[(P + c, V + c)] = prm.ts;
        }
        let v = x.fixed_rows::<3>(V).into_owned();
        let pp = x.fixed_rows::<3>(P).into_owned() + v * prm.ts + a * (0.5 * prm.ts * prm.ts);
        x.fixed_rows_mut::<3>(P).copy_from(&pp);
        x.fixed_rows_mut::<3>(V).copy_from(&(v + a * prm.ts));
        pm = fm * pm * fm.transpose();
        for c in 0..3 {
            pm[(P + c, P + c)] += prm.position_noise.powi(2) * prm.ts;
            pm[(V + c, V + c)] += prm.accel_noise.powi(2) * prm.ts;
            pm[(B + c, B + c)] += prm.gyro_bias_noise.powi(2) * prm.ts;
            for i in [0, 3] {
                pm[(foot(i) + c, foot(i) + c)] += prm.foot_noise.powi(2) * prm.ts;
            }
        }
        let mut h = SMatrix::<f64, 12, N>::zeros();
        let mut z = SVector::<f64, 12>::zeros();
        let mut rn = SMatrix::<f64, 12, 12>::zeros();
        for (row, i) in [0usize, 3].iter().enumerate() {
            let b = 6 * row;
            let m = rm * skew(&r[*i]);
            for c in 0..3 {
                for d in 0..3 {
                    h[(b + 3 + c, B + d)] = m[(c, d)];
                }
            }
            for c in 0..3 {
                h[(b + c, P + c)] = -1.0;
                h[(b + c, foot(*i) + c)] = 1.0;
                h[(b + 3 + c, V + c)] = 1.0;
                rn[(b + c, b + c)] = prm.kin_position_noise.powi(2);
                rn[(b + 3 + c, b + 3 + c)] = if c == 2 {
                    prm.kin_vertical_velocity_noise.powi(2)
                } else {
                    prm.kin_velocity_noise.powi(2)
                };
            }
            z.fixed_rows_mut::<3>(b).copy_from(&(rm * r[*i]));
            z.fixed_rows_mut::<3>(b + 3)
                .copy_from(&-(rm * (w.cross(&r[*i]) + rd[*i])));
        }
        let s = h * pm * h.transpose() + rn;
        let k = pm * h.transpose() * s.try_inverse().unwrap();
        let x_ref = x + k * (z - h * x);
        let p_ref = (SMatrix::<f64, N, N>::identity() - k * h) * pm;
        e.update(&input(&q, &w, &f, &r, &rd, mask));
        // Feet 1 and 2 are re-placed from the kinematics: compare p, v, b and feet 0, 3.
        for idx in (0..12).chain(18..21) {
            assert_relative_eq!(e.x[idx], x_ref[idx], epsilon = 1e-10);
        }
        for a in (0..12).chain(18..21) {
            for b in (0..12).chain(18..21) {
                assert_relative_eq!(e.p[(a, b)], p_ref[(a, b)], epsilon = 1e-10);
            }
        }
        // The feet in the air (left out of the corrections' N x N work) are placed under the
        // corrected body: at p + R r_i, with p's covariance and its correlations, plus sigma_r^2.
        let var = prm.kin_position_noise.powi(2);
        for i in [1usize, 2] {
            let placed = x_ref.fixed_rows::<3>(P) + rm * r[i];
            for a in 0..3 {
                assert_relative_eq!(e.x[foot(i) + a], placed[a], epsilon = 1e-10);
                for k in (0..12).chain(18..21) {
                    assert_relative_eq!(e.p[(k, foot(i) + a)], p_ref[(k, P + a)], epsilon = 1e-10);
                    assert_relative_eq!(e.p[(foot(i) + a, k)], p_ref[(k, P + a)], epsilon = 1e-10);
                }
                for j in [1usize, 2] {
                    for b in 0..3 {
                        let diag = if i == j && a == b { var } else { 0.0 };
                        assert_relative_eq!(
                            e.p[(foot(i) + a, foot(j) + b)],
                            p_ref[(P + a, P + b)] + diag,
                            epsilon = 1e-10
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn with_no_foot_in_contact_the_imu_alone_carries_p_and_v() {
        let mut e = Estimator::new(prm());
        let q = UnitQuaternion::identity();
        let w = Vector3::zeros();
        let r = stance_feet();
        let rd = [Vector3::zeros(); LEGS];
        let g = Vector3::new(0.0, 0.0, 9.81);
        for _ in 0..2000 {
            e.update(&input(&q, &w, &g, &r, &rd, 0b1111));
        }
        let (p0, v0) = (e.position(), e.velocity());
        let pv0 = e.covariance_diag()[3];
        // Free fall for 0.25 s: the specific force is zero.
        let n = 500;
        let zero = Vector3::zeros();
        for _ in 0..n {
            e.update(&input(&q, &w, &zero, &r, &rd, 0));
        }
        let t = n as f64 * prm().ts;
        assert_relative_eq!(e.velocity(), v0 + prm().gravity * t, epsilon = 1e-9);
        assert_relative_eq!(
            e.position(),
            p0 + v0 * t + prm().gravity * (0.5 * t * t),
            epsilon = 1e-9
        );
        // Velocity variance grows by q_a^2 t; the feet follow the body.
        let d = e.covariance_diag();
        assert_relative_eq!(d[3], pv0 + prm().accel_noise.powi(2) * t, epsilon = 1e-9);
        assert_relative_eq!(e.foot(0), e.position() + r[0], epsilon = 1e-12);
    }
}
