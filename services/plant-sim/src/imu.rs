//! The simulated IMU's errors (`sim.imu`): what the plant adds to the IMU part of BodyState.
//!
//! Per tick (period `Ts`), per axis, with `n ~ N(0, 1)` drawn from a seeded generator:
//!
//! ```text
//!   specific force  f_meas = f + b_a + (N_a / sqrt(Ts)) n,   b_a(k+1) = b_a(k) + N_ba sqrt(Ts) n
//!   body rate       w_meas = w + b_g + (N_g / sqrt(Ts)) n,   b_g constant
//!   orientation     q_meas = dq q,   dq = R_x(e_roll) R_y(e_pitch), constant (world-frame tilt)
//! ```
//!
//! `N_a`, `N_g` are the white-noise densities of the datasheet (a discrete sample at rate
//! `1 / Ts` of continuous white noise of density `N` has standard deviation `N / sqrt(Ts)`);
//! `b_a(0)`, `b_g`, `e_roll`, `e_pitch` are drawn once from `N(0, sigma^2)`. Only BodyState
//! sees these errors: SimTruth stays truth. The generator is xoshiro256++ seeded by SplitMix64 from
//! `sim.seed`, and the normal deviates come from Box-Muller, so a run repeats bit for bit.

use husky_config::SimImu;
use nalgebra::{UnitQuaternion, Vector3};

/// xoshiro256++ (Blackman & Vigna 2019), seeded by SplitMix64.
#[derive(Debug, Clone)]
pub struct Rng {
    s: [u64; 4],
    spare: Option<f64>,
}

impl Rng {
    /// The generator for `seed`: the same seed, the same sequence.
    pub fn new(seed: u64) -> Self {
        let mut x = seed;
        let mut split = || {
            x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = x;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        };
        Self {
            s: [split(), split(), split(), split()],
            spare: None,
        }
    }

    fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let out = (s[0].wrapping_add(s[3])).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        out
    }

    /// Uniform in (0, 1].
    pub fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) + 1) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Standard normal (Box-Muller, both deviates used).
    pub(crate) fn normal(&mut self) -> f64 {
        if let Some(x) = self.spare.take() {
            return x;
        }
        let r = (-2.0 * self.uniform().ln()).sqrt();
        let a = 2.0 * core::f64::consts::PI * self.uniform();
        self.spare = Some(r * a.sin());
        r * a.cos()
    }

    fn normal3(&mut self) -> Vector3<f64> {
        Vector3::new(self.normal(), self.normal(), self.normal())
    }
}

/// The IMU error state (module docs).
#[derive(Debug, Clone)]
pub(crate) struct ImuNoise {
    rng: Rng,
    sigma_a: f64,
    sigma_g: f64,
    walk_a: f64,
    bias_a: Vector3<f64>,
    bias_g: Vector3<f64>,
    tilt: UnitQuaternion<f64>,
    /// This tick's errors.
    pub(crate) accel: Vector3<f64>,
    pub(crate) gyro: Vector3<f64>,
}

impl ImuNoise {
    pub(crate) fn new(c: &SimImu, seed: u64, ts: f64) -> Self {
        // A stream of its own: the IMU never shares draws with anything else the plant may add.
        let mut rng = Rng::new(seed ^ 0x494D_555F_4E4F_4953);
        let bias_a = rng.normal3() * c.accel_bias_m_s2;
        let bias_g = rng.normal3() * c.gyro_bias_rad_s;
        let (er, ep) = (
            rng.normal() * c.attitude_error_rad,
            rng.normal() * c.attitude_error_rad,
        );
        let tilt = UnitQuaternion::from_euler_angles(er, 0.0, 0.0)
            * UnitQuaternion::from_euler_angles(0.0, ep, 0.0);
        let mut n = Self {
            rng,
            sigma_a: c.accel_noise_density_m_s2_sqrt_hz / ts.sqrt(),
            sigma_g: c.gyro_noise_density_rad_s_sqrt_hz / ts.sqrt(),
            walk_a: c.accel_bias_walk_m_s3_sqrt_hz * ts.sqrt(),
            bias_a,
            bias_g,
            tilt,
            accel: Vector3::zeros(),
            gyro: Vector3::zeros(),
        };
        n.draw();
        n
    }

    /// The errors of the next tick.
    pub(crate) fn draw(&mut self) {
        self.accel = self.bias_a + self.rng.normal3() * self.sigma_a;
        self.gyro = self.bias_g + self.rng.normal3() * self.sigma_g;
        self.bias_a += self.rng.normal3() * self.walk_a;
    }

    /// The measured orientation for the true one.
    pub(crate) fn orientation(&self, q: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
        self.tilt * q
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normal_deviates_have_unit_variance_and_repeat() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        let n = 200_000;
        let (mut s, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let x = a.normal();
            assert_eq!(x.to_bits(), b.normal().to_bits());
            s += x;
            s2 += x * x;
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.01, "variance {var}");
    }

    #[test]
    fn white_noise_has_the_datasheet_density() {
        let c = SimImu {
            noise: true,
            accel_noise_density_m_s2_sqrt_hz: 7e-4,
            accel_bias_m_s2: 0.0,
            accel_bias_walk_m_s3_sqrt_hz: 0.0,
            gyro_noise_density_rad_s_sqrt_hz: 5e-5,
            gyro_bias_rad_s: 0.0,
            attitude_error_rad: 0.0,
        };
        let ts = 5e-4;
        let mut imu = ImuNoise::new(&c, 3, ts);
        let n = 100_000;
        let (mut sa, mut sg) = (0.0, 0.0);
        for _ in 0..n {
            imu.draw();
            sa += imu.accel.x * imu.accel.x;
            sg += imu.gyro.y * imu.gyro.y;
        }
        // Density = sigma * sqrt(Ts).
        let da = (sa / n as f64).sqrt() * ts.sqrt();
        let dg = (sg / n as f64).sqrt() * ts.sqrt();
        assert!((da / 7e-4 - 1.0).abs() < 0.02, "{da}");
        assert!((dg / 5e-5 - 1.0).abs() < 0.02, "{dg}");
    }
}
