//! Conjugate momentum observer (paper section IV-A; De Luca & Mattone 2005; Haddadin et al. 2017).
//!
//! Generalised momentum in the quasi-velocity form of docs/model.md section 4: `p = M v` with
//! `v = [pdot_B (world); omega_B (body)]` and `M = blockdiag(m I3, I_B)`. M is constant (massless
//! legs), so the paper's numerical `Mdot = (M_k - M_{k-1}) / Ts` is identically zero and
//! `beta = h - Mdot v = h`; it is not computed. Then
//!
//! ```text
//!   pdot = u_t - h + w_g,      w_g = sum_i J_i^T f_i   (the ground wrench to be estimated)
//!   I_k  = I_{k-1} + (u_t - h + r_{k-1}) Ts
//!   r_k  = K_O (p_k - p_0 - I_k)
//! ```
//!
//! For a constant w_g the error obeys `r_k - w = (1 - K_O Ts)(r_{k-1} - w)`: stable while
//! `K_O Ts < 2`, and with the paper's K_O = 1000 at 2 kHz (K_O Ts = 0.5) it halves every tick.
//! Over one tick the integrand uses the thrust commanded for that interval and the mean of h at
//! both ends (trapezoid on the gyroscopic term); `u_t` is the thrust actually commanded (the
//! paper assumes a characterised PWM-to-thrust map).
//!
//! `p_0` is the momentum at (re)initialisation (paper: "momentum initialised as zero at the
//! start"), so the first residual is zero; the observer is re-initialised on a hot swap and
//! after a data gap.
//!
//! Per-foot forces: r's force part is the world-frame sum of the foot forces and its moment part
//! is `sum r_i x R^T f_i` (body frame); rotated to the world frame it is split over the stance
//! feet with [`crate::split::split_wrench`] (minimum norm; for two feet the squeeze along the
//! support line is unobservable).

use nalgebra::{Matrix3, UnitQuaternion, Vector3, Vector6};

use crate::split::split_wrench;

/// The observer state.
#[derive(Debug, Clone)]
pub struct MomentumObserver {
    gain: f64,
    ts: f64,
    mass: f64,
    inertia: Matrix3<f64>,
    gravity: Vector3<f64>,
    p0: Vector6<f64>,
    integral: Vector6<f64>,
    r: Vector6<f64>,
    prev_h: Vector6<f64>,
    initialised: bool,
}

impl MomentumObserver {
    /// A new observer; it initialises on its first update.
    pub fn new(
        gain: f64,
        ts: f64,
        mass: f64,
        inertia: Matrix3<f64>,
        gravity: Vector3<f64>,
    ) -> Self {
        Self {
            gain,
            ts,
            mass,
            inertia,
            gravity,
            p0: Vector6::zeros(),
            integral: Vector6::zeros(),
            r: Vector6::zeros(),
            prev_h: Vector6::zeros(),
            initialised: false,
        }
    }

    /// Forget everything; the next update re-initialises (p_0 = p, I = 0, r = 0).
    pub fn reset(&mut self) {
        self.initialised = false;
        self.integral = Vector6::zeros();
        self.r = Vector6::zeros();
    }

    /// Generalised momentum M v.
    pub fn momentum(&self, v_world: &Vector3<f64>, w_body: &Vector3<f64>) -> Vector6<f64> {
        let lin = v_world * self.mass;
        let ang = self.inertia * w_body;
        Vector6::new(lin.x, lin.y, lin.z, ang.x, ang.y, ang.z)
    }

    /// h = [-m g; omega x I omega].
    pub fn bias(&self, w_body: &Vector3<f64>) -> Vector6<f64> {
        let lin = -self.gravity * self.mass;
        let ang = w_body.cross(&(self.inertia * w_body));
        Vector6::new(lin.x, lin.y, lin.z, ang.x, ang.y, ang.z)
    }

    /// One tick: the measured velocities now, and the thrust wrench u_t applied since the last tick.
    /// Returns the residual r (estimate of the ground wrench).
    pub fn update(
        &mut self,
        v_world: &Vector3<f64>,
        w_body: &Vector3<f64>,
        u_t: &Vector6<f64>,
    ) -> Vector6<f64> {
        let p = self.momentum(v_world, w_body);
        let h = self.bias(w_body);
        if !self.initialised {
            self.p0 = p;
            self.integral = Vector6::zeros();
            self.r = Vector6::zeros();
            self.prev_h = h;
            self.initialised = true;
            return self.r;
        }
        let h_mid = (h + self.prev_h) * 0.5;
        self.integral += (u_t - h_mid + self.r) * self.ts;
        self.r = (p - self.p0 - self.integral) * self.gain;
        self.prev_h = h;
        self.r
    }

    /// The current residual.
    pub fn residual(&self) -> Vector6<f64> {
        self.r
    }

    /// Per-foot world-frame forces from the residual over the feet in `contact_mask`;
    /// `r_body[i]` is the CoM-to-foot vector in the body frame.
    pub fn foot_forces(
        &self,
        q: &UnitQuaternion<f64>,
        r_body: &[Vector3<f64>; 4],
        contact_mask: u32,
    ) -> [Vector3<f64>; 4] {
        let force = Vector3::new(self.r[0], self.r[1], self.r[2]);
        let moment_w = q * Vector3::new(self.r[3], self.r[4], self.r[5]);
        let rho = r_body.map(|r| q * r);
        split_wrench(&rho, contact_mask, &force, &moment_w)
    }
}

/// The thrust wrench u_t = [R e_z sum T; sum p_t,j x e_z T_j] (docs/model.md section 4).
pub fn thrust_wrench(
    q: &UnitQuaternion<f64>,
    thruster: &[Vector3<f64>; 4],
    thrust: &[f64; 4],
) -> Vector6<f64> {
    let total: f64 = thrust.iter().sum();
    let f = q * Vector3::new(0.0, 0.0, total);
    let mut m = Vector3::zeros();
    for j in 0..4 {
        m += thruster[j].cross(&Vector3::new(0.0, 0.0, thrust[j]));
    }
    Vector6::new(f.x, f.y, f.z, m.x, m.y, m.z)
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    /// A free rigid body under a constant unknown wrench (world force, body moment), integrated
    /// finely; the observer must find the wrench within 10 ms (20 ticks at 2 kHz).
    #[test]
    fn converges_to_a_constant_external_wrench_within_10_ms() {
        let m = 8.0;
        let inertia = Matrix3::from_diagonal(&Vector3::new(0.075, 0.15, 0.195));
        let g = Vector3::new(0.0, 0.0, -9.81);
        let ts = 0.0005;
        let mut obs = MomentumObserver::new(1000.0, ts, m, inertia, g);
        let f_ext = Vector3::new(3.0, -2.0, 70.0);
        let tau_ext = Vector3::new(0.2, -0.1, 0.05);
        let mut v = Vector3::new(0.1, 0.0, 0.0);
        let mut w = Vector3::new(0.3, -0.2, 0.1);
        let u_t = Vector6::zeros();
        obs.update(&v, &w, &u_t);
        let sub = 200;
        let dt = ts / sub as f64;
        let mut last = Vector6::zeros();
        for _tick in 0..20 {
            for _ in 0..sub {
                // Semi-implicit fine integration of m vdot = m g + f, I wdot = tau - w x I w.
                v += (g + f_ext / m) * dt;
                let wdot = inertia.try_inverse().unwrap() * (tau_ext - w.cross(&(inertia * w)));
                w += wdot * dt;
            }
            last = obs.update(&v, &w, &u_t);
        }
        let truth = Vector6::new(f_ext.x, f_ext.y, f_ext.z, tau_ext.x, tau_ext.y, tau_ext.z);
        // 0.5^20 ~ 1e-6 of the step, plus the discretisation of the gyroscopic term.
        assert_relative_eq!(last, truth, epsilon = 1e-3 * truth.norm());
    }

    #[test]
    fn unstable_gain_diverges() {
        // K_O Ts = 2.5: the discrete observer must blow up (the config refuses this gain).
        let m = 8.0;
        let inertia = Matrix3::identity();
        let mut obs = MomentumObserver::new(5000.0, 0.0005, m, inertia, Vector3::zeros());
        let mut v = Vector3::zeros();
        obs.update(&v, &Vector3::zeros(), &Vector6::zeros());
        let mut r = Vector6::zeros();
        for _ in 0..50 {
            v += Vector3::new(1.0, 0.0, 0.0) / m * 0.0005;
            r = obs.update(&v, &Vector3::zeros(), &Vector6::zeros());
        }
        assert!(r[0].abs() > 1e3, "{r}");
    }
}
