//! Explicit Reference Governor on the applied body velocity reference v_w
//! (paper section III-A; Sihite et al., CDC 2021; Garone & Nicotra, TAC 2016; docs/model.md section 9).
//!
//! The ERG sits on top of the pre-stabilised walking loop and moves the applied reference v_w
//! toward the desired r only as fast as the predicted ground forces stay inside the friction
//! pyramid. Per tick:
//!
//! ```text
//!   v_w(k+1) = v_w(k) + Ts * Delta(x, v_w) * rho(r, v_w)      (never past r)
//!   rho      = (r - v_w) / max(|r - v_w|, eta)
//!              + sum_limits max((zeta - (c^T v_w + d)) / (zeta - delta_box), 0) c
//!   Delta    = kappa * max(0, min_{tau, feet, rows} h - delta_n)
//! ```
//!
//! with the box limits `|v_w,x|, |v_w,y| <= v_max` as the half-planes `c^T v + d >= 0`.
//!
//! # Dynamic safety margin: the trajectory-based prediction
//! v_w is held constant and the closed loop is predicted over `horizon_s` (one stance phase).
//!
//! *Body motion.* The legs are massless and position-driven and track their commands closely (40 Hz
//! drive loops with velocity feed-forward), and the planted feet barely slip (the friction slope
//! near zero slip is steep). docs/model.md section 9 (a) expects the body to follow the sweeping feet
//! "almost at once". It does not: the sweep rocks the body on the compliant ground before it moves
//! it. Sweeping all four legs of the default robot backward as a 0.05 m/s step makes the body pitch
//! nose-down by 2.5 mrad (front feet unloaded by 5 N) and reach the sweep speed only after ~60 ms,
//! overshooting by 40 % at ~100 ms, while the feet slip under 1 mm/s (the pitch-translation mode
//! of the body on the ground springs: ~4 Hz on four feet, ~3 Hz on a diagonal pair, damping ratio
//! ~0.3 from the ground dampers). So the prediction models the body following its reference through
//! that mode, per horizontal axis, with `E = p_ref - p` and `Edot = v_w - v` (the controller passes
//! the part of `p_ref - p` its stance legs have yet to take up; docs/model.md section 9):
//!
//! ```text
//!   Eddot + 2 zeta omega Edot + omega^2 E = 0,     a_body = omega^2 E + 2 zeta omega Edot
//! ```
//!
//! (`tracking_bandwidth_hz` = omega / 2 pi, `tracking_damping` = zeta), solved in closed form
//! ([`mode_response`]), the CoM at `p(tau) = p(0) + v_w tau - E(tau) + E(0)` (height held). A plain
//! rate limiter on v_w would see (a) only, not (b) and (c). The prediction samples
//! `tau = 0, 1, 2, 4, 7 ms` and then every `prediction_step_s`.
//!
//! *Ground forces (the paper's triangular inverted pendulum).* Point mass m at the CoM, the stance
//! feet at their anchors (feet that touch down within the horizon at their current touchdown
//! targets, from their touchdown time on; feet that lift off, until then), the thrust force f_t and
//! moment M_t of the current attitude command held:
//!
//! ```text
//!   m pddot = m g + sum_i u_g,i + f_t,        sum_i rho_i x u_g,i + M_t = 0
//! ```
//!
//! solved in closed form by [`crate::split::split_wrench`]: for two feet the system is 6x6 of rank
//! 5; the minimum-norm solution shares the force along the support line evenly (the paper's "lateral
//! forces distributed evenly") and drops the moment about the support line (the tipping moment left
//! to the thrusters). This captures (b), the vertical split set by where the CoM projects on the
//! support line, including the pitching moment of the acceleration at CoM height, and (c), the
//! thrust that unloads the feet. Over a run of samples with the same feet the split is factored
//! once ([`crate::split::SetSplit`], [`crate::split::PairSplit`]) and each sample's CoM enters
//! through the moment about that run's first CoM.
//!
//! *Constraints* (paper's h_r) per stance foot: `mu u_z - |u_x| >= 0`, `mu u_z - |u_y| >= 0`,
//! `u_z - u_z,min >= 0`, in N, friction pyramid along the world axes (the ground model is per axis).
//!
//! # Gains (config `controller.erg`)
//! `kappa` (m/s^2 per N of margin) sets how fast v_w moves while there is margin: at the equilibrium
//! of the ramp, `a_w = kappa (h_0 - delta_n - m a_w / 2)`, so kappa = 0.5 gives about 1.2 m/s^2 on the
//! default robot (half the friction limit mu g of a level point mass with the bias thrust), reaching
//! 0.2 m/s in about 0.2 s. `eta` smooths the attraction near r, `zeta`/`delta_box` shape the box
//! repulsion, `delta_n` keeps a static margin for what the model does not see (touchdown transients,
//! attitude motion). When no foot is predicted in contact, Delta = 0: the reference does not move in
//! the air.

use nalgebra::Vector3;

use crate::split::{PairSplit, SetSplit};

/// Early prediction samples, s, covering the leg-tracking transient (1/omega ~ 4 ms at 40 Hz).
const EARLY_SAMPLES_S: [f64; 5] = [0.0, 0.001, 0.002, 0.004, 0.007];
/// Capacity of the prediction grid (config validation limits horizon/step to 1000).
const MAX_SAMPLES: usize = 1008;

/// ERG parameters.
#[derive(Debug, Clone, Copy)]
pub struct ErgParams {
    /// Delta gain, m/s^2 per N.
    pub kappa: f64,
    /// Attraction smoothing, m/s.
    pub eta: f64,
    /// Box influence margin, m/s.
    pub zeta: f64,
    /// Box static margin, m/s.
    pub delta_box: f64,
    /// Friction-constraint margin, N.
    pub delta_n: f64,
    /// Horizon, s.
    pub horizon_s: f64,
    /// Uniform prediction step, s.
    pub step_s: f64,
    /// Box limit, m/s.
    pub v_max: f64,
    /// Believed friction coefficient.
    pub mu: f64,
    /// Smallest normal force, N.
    pub uz_min: f64,
    /// Natural frequency omega of the body following its reference, rad/s.
    pub omega: f64,
    /// Damping ratio zeta of the same mode, (0, 1].
    pub zeta_t: f64,
    /// Mass, kg.
    pub mass: f64,
    /// Gravity vector (world), m/s^2.
    pub gravity: Vector3<f64>,
    /// Controller period Ts, s.
    pub ts: f64,
}

impl ErgParams {
    /// From `controller.erg`, the controller's `mu` and rate, and the robot's mass and gravity.
    pub fn from_config(config: &husky_config::Config) -> Self {
        let c = &config.controller;
        let e = &c.erg;
        Self {
            kappa: e.kappa,
            eta: e.eta,
            zeta: e.zeta,
            delta_box: e.delta_box,
            delta_n: e.delta_n,
            horizon_s: e.horizon_s,
            step_s: e.prediction_step_s,
            v_max: e.v_max_m_s,
            mu: c.mu,
            uz_min: e.min_normal_force_n,
            omega: 2.0 * core::f64::consts::PI * e.tracking_bandwidth_hz,
            zeta_t: e.tracking_damping,
            mass: config.robot.mass_kg,
            gravity: Vector3::new(0.0, 0.0, -config.robot.gravity_m_s2),
            ts: 1.0 / c.rate_hz,
        }
    }
}

/// One foot in the prediction: where it stands and when it bears load (relative to now).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PredFoot {
    /// World position of the contact point, m.
    pub pos: Vector3<f64>,
    /// Starts bearing load at this time from now, s.
    pub from_s: f64,
    /// Stops bearing load at this time from now, s (infinite while standing).
    pub until_s: f64,
}

impl PredFoot {
    /// A foot that bears no load within any horizon.
    pub const NONE: PredFoot = PredFoot {
        pos: Vector3::new(0.0, 0.0, 0.0),
        from_s: f64::INFINITY,
        until_s: f64::INFINITY,
    };
}

/// The state the prediction starts from.
#[derive(Debug, Clone, Copy)]
pub struct PredState {
    /// CoM position (world), m.
    pub p: Vector3<f64>,
    /// CoM horizontal velocity (world), m/s.
    pub v: [f64; 2],
    /// Reference tracking error E = p_ref - p (world, horizontal), m: what the stance legs have
    /// yet to carry the body (the controller's `stance_tracking_error`).
    pub e: [f64; 2],
    /// Thrust force (world), N.
    pub thrust_force: Vector3<f64>,
    /// Thrust moment about the CoM (world), N m.
    pub thrust_moment: Vector3<f64>,
    /// The four feet.
    pub feet: [PredFoot; 4],
}

/// What one ERG update did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErgOutput {
    /// Applied reference after the update, m/s.
    pub v_w: [f64; 2],
    /// Smallest predicted margin, N (+inf when no foot was predicted in contact).
    pub margin: f64,
    /// Dynamic safety margin Delta, m/s^2.
    pub delta: f64,
}

/// Free response (E, Edot) at `tau` of `Eddot + 2 zeta omega Edot + omega^2 E = 0` from (e0, edot0).
pub fn mode_response(omega: f64, zeta: f64, e0: f64, edot0: f64, tau: f64) -> (f64, f64) {
    ModeBasis::at(omega, zeta, tau).response(omega, zeta, e0, edot0)
}

/// The parts of the free response at one `tau` that do not depend on the initial state: the
/// decay and, when under-damped, the phase. The governor computes them once per prediction
/// sample (they depend only on the parameters), so a tick's margin costs no `exp` or `sin_cos`.
#[derive(Debug, Clone, Copy, Default)]
struct ModeBasis {
    tau: f64,
    ex: f64,
    sn: f64,
    cs: f64,
}

impl ModeBasis {
    fn at(omega: f64, zeta: f64, tau: f64) -> Self {
        if zeta >= 1.0 - 1e-9 {
            let ex = (-omega * tau).exp();
            Self {
                tau,
                ex,
                sn: 0.0,
                cs: 0.0,
            }
        } else {
            let wd = omega * (1.0 - zeta * zeta).sqrt();
            let sigma = zeta * omega;
            let ex = (-sigma * tau).exp();
            let (sn, cs) = (wd * tau).sin_cos();
            Self { tau, ex, sn, cs }
        }
    }

    /// (E, Edot) at this sample from (e0, edot0).
    fn response(&self, omega: f64, zeta: f64, e0: f64, edot0: f64) -> (f64, f64) {
        ModeStart::new(omega, zeta, e0, edot0).at(self)
    }
}

/// The parts of the free response that depend on the initial state only, computed once per
/// prediction: with [`ModeBasis`] the response at a sample is four products and two sums.
#[derive(Debug, Clone, Copy)]
struct ModeStart {
    critical: bool,
    omega: f64,
    a: f64,
    b: f64,
    /// Edot's coefficients of cos and sin (under-damped).
    ca: f64,
    cb: f64,
}

impl ModeStart {
    fn new(omega: f64, zeta: f64, e0: f64, edot0: f64) -> Self {
        if zeta >= 1.0 - 1e-9 {
            // Critically damped: E = (A + B t) e^(-w t).
            let b = edot0 + omega * e0;
            Self {
                critical: true,
                omega,
                a: e0,
                b,
                ca: 0.0,
                cb: 0.0,
            }
        } else {
            let wd = omega * (1.0 - zeta * zeta).sqrt();
            let sigma = zeta * omega;
            let a = e0;
            let b = (edot0 + sigma * e0) / wd;
            Self {
                critical: false,
                omega,
                a,
                b,
                ca: -sigma * a + wd * b,
                cb: -sigma * b - wd * a,
            }
        }
    }

    /// (E, Edot) at the sample `basis`.
    #[inline]
    fn at(&self, basis: &ModeBasis) -> (f64, f64) {
        let (tau, ex) = (basis.tau, basis.ex);
        let (a, b) = (self.a, self.b);
        if self.critical {
            ((a + b * tau) * ex, (b - self.omega * (a + b * tau)) * ex)
        } else {
            let (sn, cs) = (basis.sn, basis.cs);
            (ex * (a * cs + b * sn), ex * (self.ca * cs + self.cb * sn))
        }
    }
}

/// The governor.
#[derive(Debug, Clone)]
pub struct Erg {
    p: ErgParams,
    samples: [ModeBasis; MAX_SAMPLES],
    n_samples: usize,
    v_w: [f64; 2],
    enabled: bool,
}

impl Erg {
    /// A governor with v_w = 0. `enabled = false` applies r directly (the A/B comparison).
    pub fn new(p: ErgParams, enabled: bool) -> Self {
        let mut samples = [ModeBasis::default(); MAX_SAMPLES];
        let mut n = 0;
        for &t in EARLY_SAMPLES_S.iter().filter(|&&t| t <= p.horizon_s) {
            samples[n] = ModeBasis::at(p.omega, p.zeta_t, t);
            n += 1;
        }
        let mut k = 1;
        while n < MAX_SAMPLES {
            let t = k as f64 * p.step_s;
            if t > p.horizon_s + 1e-12 {
                break;
            }
            if t > EARLY_SAMPLES_S[EARLY_SAMPLES_S.len() - 1] {
                samples[n] = ModeBasis::at(p.omega, p.zeta_t, t);
                n += 1;
            }
            k += 1;
        }
        Self {
            p,
            samples,
            n_samples: n,
            v_w: [0.0; 2],
            enabled,
        }
    }

    /// The applied reference.
    pub fn v_w(&self) -> [f64; 2] {
        self.v_w
    }

    /// Re-initialise to v_w (hot swap, Hold, stand-up).
    pub fn reset(&mut self, v_w: [f64; 2]) {
        self.v_w = v_w;
    }

    /// Whether the governor is active.
    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// The parameters.
    pub fn params(&self) -> &ErgParams {
        &self.p
    }

    /// Smallest predicted constraint margin over the horizon with v_w held at `v_w`, N.
    /// `+inf` when no foot bears load anywhere on the horizon.
    pub fn margin(&self, s: &PredState, v_w: [f64; 2]) -> f64 {
        let p = &self.p;
        let mut min_h = f64::INFINITY;
        let edot0 = [v_w[0] - s.v[0], v_w[1] - s.v[1]];
        let force_static = -p.gravity * p.mass - s.thrust_force;
        let moment = -s.thrust_moment;
        let start = [0, 1].map(|ax| ModeStart::new(p.omega, p.zeta_t, s.e[ax], edot0[ax]));
        let mut pair: Option<(u32, PairSplit)> = None;
        let mut set: Option<(u32, SetSplit, Vector3<f64>)> = None;
        for basis in &self.samples[..self.n_samples] {
            let tau = basis.tau;
            let mut mask = 0u32;
            for (i, f) in s.feet.iter().enumerate() {
                if tau >= f.from_s && tau < f.until_s {
                    mask |= 1 << i;
                }
            }
            if mask == 0 {
                continue;
            }
            let mut acc = [0.0; 2];
            let mut pos = s.p;
            for ax in 0..2 {
                let (e, edot) = start[ax].at(basis);
                acc[ax] = p.omega * p.omega * e + 2.0 * p.zeta_t * p.omega * edot;
                pos[ax] += v_w[ax] * tau - e + s.e[ax];
            }
            let force = force_static + Vector3::new(p.mass * acc[0], p.mass * acc[1], 0.0);
            let margin = |u: &Vector3<f64>| {
                let cap = p.mu * u.z;
                (cap - u.x.abs()).min(cap - u.y.abs()).min(u.z - p.uz_min)
            };
            // Exactly two bits: clearing the lowest leaves one (no `count_ones`, which without
            // the `popcnt` feature is a dozen instructions a sample).
            let rest = mask & (mask - 1);
            if rest != 0 && rest & (rest - 1) == 0 {
                // Two feet (the trot): the pair's support line is the same over the samples.
                let (i, j) = (
                    mask.trailing_zeros() as usize,
                    31 - mask.leading_zeros() as usize,
                );
                let split = match pair {
                    Some((m, split)) if m == mask => split,
                    _ => {
                        let split = PairSplit::new(&(s.feet[j].pos - s.feet[i].pos));
                        pair = Some((mask, split));
                        split
                    }
                };
                let (f1, f2) = split.split(&(s.feet[i].pos - pos), &force, &moment);
                min_h = min_h.min(margin(&f1)).min(margin(&f2));
                continue;
            }
            // Feet outside the mask are ignored by the split. One factorisation per run of
            // samples with the same feet, the moment taken about that run's first CoM.
            if !matches!(&set, Some((m, ..)) if *m == mask) {
                let rho = s.feet.map(|f| f.pos - pos);
                set = Some((mask, SetSplit::new(&rho, mask), pos));
            }
            if let Some((_, split, pos0)) = &set {
                let u = split.split(&force, &(moment + (pos - pos0).cross(&force)));
                for (i, ui) in u.iter().enumerate() {
                    if mask & (1 << i) != 0 {
                        min_h = min_h.min(margin(ui));
                    }
                }
            }
        }
        min_h
    }

    /// The navigation field rho(r, v_w).
    pub fn navigation(&self, r: [f64; 2], v_w: [f64; 2]) -> [f64; 2] {
        let p = &self.p;
        let d = [r[0] - v_w[0], r[1] - v_w[1]];
        let n = (d[0] * d[0] + d[1] * d[1]).sqrt().max(p.eta);
        let mut rho = [d[0] / n, d[1] / n];
        // Box limits c^T v + d >= 0 with c = -+e_x, -+e_y and d = v_max.
        for ax in 0..2 {
            for sign in [-1.0, 1.0] {
                let dist = sign * v_w[ax] + p.v_max;
                let push = ((p.zeta - dist) / (p.zeta - p.delta_box)).max(0.0);
                rho[ax] += push * sign;
            }
        }
        rho
    }

    /// One tick: move v_w toward `r` as far as the predicted margin allows.
    pub fn update(&mut self, s: &PredState, r: [f64; 2]) -> ErgOutput {
        let p = self.p;
        let r = [r[0].clamp(-p.v_max, p.v_max), r[1].clamp(-p.v_max, p.v_max)];
        if !self.enabled {
            self.v_w = r;
            return ErgOutput {
                v_w: r,
                margin: self.margin(s, r),
                delta: 0.0,
            };
        }
        let margin = self.margin(s, self.v_w);
        let delta = if margin.is_finite() {
            p.kappa * (margin - p.delta_n).max(0.0)
        } else {
            0.0
        };
        let rho = self.navigation(r, self.v_w);
        let step = [p.ts * delta * rho[0], p.ts * delta * rho[1]];
        let d = [r[0] - self.v_w[0], r[1] - self.v_w[1]];
        let dn = (d[0] * d[0] + d[1] * d[1]).sqrt();
        let sn = (step[0] * step[0] + step[1] * step[1]).sqrt();
        if sn >= dn && (step[0] * d[0] + step[1] * d[1]) >= 0.0 {
            self.v_w = r; // never past r
        } else {
            self.v_w[0] += step[0];
            self.v_w[1] += step[1];
        }
        ErgOutput {
            v_w: self.v_w,
            margin,
            delta,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn params() -> ErgParams {
        ErgParams {
            kappa: 0.5,
            eta: 0.02,
            zeta: 0.05,
            delta_box: 0.01,
            delta_n: 1.0,
            horizon_s: 0.3,
            step_s: 0.01,
            v_max: 0.5,
            mu: 0.25,
            uz_min: 2.0,
            omega: 2.0 * core::f64::consts::PI * 3.0,
            zeta_t: 0.3,
            mass: 8.0,
            gravity: Vector3::new(0.0, 0.0, -9.81),
            ts: 0.0005,
        }
    }

    fn diagonal_feet(p: &Vector3<f64>, dx: f64) -> [PredFoot; 4] {
        let mk = |x: f64, y: f64| PredFoot {
            pos: Vector3::new(p.x + x + dx, p.y + y, 0.0),
            from_s: 0.0,
            until_s: f64::INFINITY,
        };
        [
            mk(0.175, -0.12),
            PredFoot::NONE,
            PredFoot::NONE,
            mk(-0.175, 0.12),
        ]
    }

    /// The prediction model itself as the plant: closed loop of the ERG on the model it predicts.
    /// The feet keep their offsets from the body's horizontal position (as the gait does on
    /// average, re-placing them every step), so a constant velocity is admissible.
    fn simulate(erg: &mut Erg, mut st: PredState, r: [f64; 2], ticks: usize) -> (f64, [f64; 2]) {
        let p = *erg.params();
        let offsets = st.feet.map(|f| f.pos - st.p);
        let mut worst = f64::INFINITY;
        for _ in 0..ticks {
            let out = erg.update(&st, r);
            worst = worst.min(erg.margin(&st, out.v_w));
            // Exact one-tick step of the tracking mode with v_w constant over the tick.
            for ax in 0..2 {
                let a = st.e[ax];
                let (e_new, edot_new) =
                    mode_response(p.omega, p.zeta_t, a, out.v_w[ax] - st.v[ax], p.ts);
                st.p[ax] += out.v_w[ax] * p.ts - e_new + a;
                st.e[ax] = e_new;
                st.v[ax] = out.v_w[ax] - edot_new;
            }
            for (f, o) in st.feet.iter_mut().zip(offsets.iter()) {
                if f.from_s.is_finite() {
                    f.pos = Vector3::new(st.p.x + o.x, st.p.y + o.y, 0.0);
                }
            }
        }
        (worst, erg.v_w())
    }

    #[test]
    fn v_w_reaches_an_admissible_reference() {
        let mut erg = Erg::new(params(), true);
        let p0 = Vector3::new(0.0, 0.0, 0.48);
        let st = PredState {
            p: p0,
            v: [0.0, 0.0],
            e: [0.0, 0.0],
            thrust_force: Vector3::new(0.0, 0.0, 12.0),
            thrust_moment: Vector3::zeros(),
            feet: diagonal_feet(&p0, 0.0),
        };
        let (worst, v_w) = simulate(&mut erg, st, [0.2, 0.0], 4000);
        assert!(worst >= 0.0, "margin went negative: {worst}");
        assert!((v_w[0] - 0.2).abs() < 1e-12 && v_w[1] == 0.0, "{v_w:?}");
    }

    #[test]
    fn disabled_erg_applies_r_and_the_step_violates_the_cone() {
        let mut erg = Erg::new(params(), false);
        let p0 = Vector3::new(0.0, 0.0, 0.48);
        let st = PredState {
            p: p0,
            v: [0.0, 0.0],
            e: [0.0, 0.0],
            thrust_force: Vector3::zeros(),
            thrust_moment: Vector3::zeros(),
            feet: diagonal_feet(&p0, 0.0),
        };
        let out = erg.update(&st, [0.2, 0.0]);
        assert_eq!(out.v_w, [0.2, 0.0]);
        assert!(
            out.margin < 0.0,
            "a velocity step must be predicted to break the cone"
        );
    }

    #[test]
    fn no_feet_freezes_the_reference() {
        let mut erg = Erg::new(params(), true);
        let st = PredState {
            p: Vector3::new(0.0, 0.0, 0.5),
            v: [0.0; 2],
            e: [0.0; 2],
            thrust_force: Vector3::zeros(),
            thrust_moment: Vector3::zeros(),
            feet: [PredFoot::NONE; 4],
        };
        let out = erg.update(&st, [0.2, 0.0]);
        assert_eq!(out.v_w, [0.0, 0.0]);
        assert!(out.margin.is_infinite());
    }

    /// The margin's two-foot fast path (one support line per pair, kept while the pair lasts)
    /// against a reference that splits every sample by a pseudo-inverse (SVD): of the wrench map
    /// with four feet, of the two-foot rule's constraints (the split module's docs) with two, over
    /// a horizon that goes from one diagonal pair through all four feet to the other pair.
    #[test]
    fn the_margin_splits_as_the_pseudo_inverse_does_over_a_changing_stance() {
        let erg = Erg::new(params(), true);
        let p = *erg.params();
        let p0 = Vector3::new(0.01, -0.005, 0.48);
        let window = |x: f64, y: f64, from_s: f64, until_s: f64| PredFoot {
            pos: Vector3::new(x, y, 0.0),
            from_s,
            until_s,
        };
        let st = PredState {
            p: p0,
            v: [0.15, -0.03],
            e: [0.004, -0.002],
            thrust_force: Vector3::new(0.5, -0.2, 14.0),
            thrust_moment: Vector3::new(0.1, -0.3, 0.05),
            feet: [
                window(0.19, -0.13, 0.0, 0.12),
                window(0.16, 0.11, 0.1, f64::INFINITY),
                window(-0.18, -0.12, 0.1, f64::INFINITY),
                window(-0.17, 0.12, 0.0, 0.12),
            ],
        };
        let v_w = [0.2, 0.01];
        let mut reference = f64::INFINITY;
        let mut masks = Vec::new();
        for basis in &erg.samples[..erg.n_samples] {
            let tau = basis.tau;
            let legs: Vec<usize> = (0..4)
                .filter(|&i| tau >= st.feet[i].from_s && tau < st.feet[i].until_s)
                .collect();
            masks.push(legs.len());
            let mut pos = st.p;
            let mut force = -p.gravity * p.mass - st.thrust_force;
            for ax in 0..2 {
                let (e, edot) = mode_response(p.omega, p.zeta_t, st.e[ax], v_w[ax] - st.v[ax], tau);
                force[ax] += p.mass * (p.omega * p.omega * e + 2.0 * p.zeta_t * p.omega * edot);
                pos[ax] += v_w[ax] * tau - e + st.e[ax];
            }
            let wrench = nalgebra::DVector::from_iterator(
                6,
                force.iter().chain((-st.thrust_moment).iter()).copied(),
            );
            let mut b = nalgebra::DMatrix::zeros(6, 3 * legs.len());
            for (c, &i) in legs.iter().enumerate() {
                let rho = st.feet[i].pos - pos;
                for a in 0..3 {
                    b[(a, 3 * c + a)] = 1.0;
                    let m = rho.cross(&Vector3::ith(a, 1.0));
                    for r in 0..3 {
                        b[(3 + r, 3 * c + a)] = m[r];
                    }
                }
            }
            let u = if legs.len() == 2 {
                // Two feet: the force exactly, the moment about foot 1 less its part along the
                // support line L (the tipping moment, left to the thrusters), minimum norm:
                // [I I; 0 [L]x] [f1; f2] = [F; K - e (e.K)], K = M - rho_1 x F.
                let rho1 = st.feet[legs[0]].pos - pos;
                let l = st.feet[legs[1]].pos - st.feet[legs[0]].pos;
                let e = l.normalize();
                let k = -st.thrust_moment - rho1.cross(&force);
                let k_perp = k - e * e.dot(&k);
                let mut a = nalgebra::DMatrix::zeros(6, 6);
                for r in 0..3 {
                    a[(r, r)] = 1.0;
                    a[(r, 3 + r)] = 1.0;
                    for c in 0..3 {
                        a[(3 + r, 3 + c)] = l.cross(&Vector3::ith(c, 1.0))[r];
                    }
                }
                let c =
                    nalgebra::DVector::from_iterator(6, force.iter().chain(k_perp.iter()).copied());
                a.pseudo_inverse(1e-12).expect("svd") * c
            } else {
                b.pseudo_inverse(1e-12).expect("svd") * wrench
            };
            for c in 0..legs.len() {
                let cap = p.mu * u[3 * c + 2];
                let h = (cap - u[3 * c].abs())
                    .min(cap - u[3 * c + 1].abs())
                    .min(u[3 * c + 2] - p.uz_min);
                reference = reference.min(h);
            }
        }
        assert!(masks.contains(&2) && masks.contains(&4), "{masks:?}");
        let fast = erg.margin(&st, v_w);
        assert!(
            (fast - reference).abs() < 1e-9 * reference.abs().max(1.0),
            "{fast} against {reference}"
        );
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        /// From random admissible states, the margins predicted along the governed trajectory
        /// never go negative, and v_w reaches an admissible r.
        #[test]
        fn governed_margins_stay_nonnegative(
            v0x in -0.1f64..0.1, v0y in -0.05f64..0.05,
            ex in -0.002f64..0.002, ey in -0.002f64..0.002,
            dvx in -0.02f64..0.02, dvy in -0.02f64..0.02,
            rx in -0.3f64..0.3, ry in -0.1f64..0.1,
            dx in -0.04f64..0.04, thrust in 0.0f64..20.0,
        ) {
            let mut erg = Erg::new(params(), true);
            let p0 = Vector3::new(0.0, 0.0, 0.48);
            let st = PredState {
                p: p0,
                v: [v0x, v0y],
                e: [ex, ey],
                thrust_force: Vector3::new(0.0, 0.0, thrust),
                thrust_moment: Vector3::zeros(),
                feet: diagonal_feet(&p0, dx),
            };
            // The applied reference starts near the body velocity (omega^2 E + 2 zeta omega Edot
            // is the body's acceleration, so the admissible set is small in E and Edot).
            let v_w0 = [v0x + dvx, v0y + dvy];
            erg.reset(v_w0);
            // Admissible start: the margin at the initial applied reference is non-negative.
            prop_assume!(erg.margin(&st, v_w0) >= 0.0);
            let (worst, v_w) = simulate(&mut erg, st, [rx, ry], 3000);
            prop_assert!(worst >= 0.0, "margin {} < 0", worst);
            // r is admissible here (constant velocity loads nothing): v_w must get there.
            prop_assert!((v_w[0] - rx).abs() < 1e-3 && (v_w[1] - ry).abs() < 1e-3, "{:?} vs {:?}", v_w, [rx, ry]);
        }
    }
}
