//! The stick-slip contact step: true (set-valued) Coulomb friction with the Stribeck static peak,
//! the compliant ground of paper eq. (7), and a semi-implicit time step whose cost does not
//! depend on the friction's stiffness (`sim.integrator = "stick-slip"`; `docs/contact.md`).
//!
//! # The law
//! Per foot, with the foot at height `z` and world velocity `u = (u_x, u_y, u_n)`:
//!
//! ```text
//! f_n = max(0, -k z - d u_n)          z <= 0   (0 above the ground)
//! f_a in -s(u_a) f_n Sgn(u_a) - mu_v u_a       a = x, y (a friction pyramid, as in eq. (7))
//! s(v) = mu_c - (mu_c - mu_s) exp(-v^2 / v_s^2)
//! Sgn(v) = {sgn v} for v != 0,  [-1, 1] at v = 0
//! ```
//!
//! This is paper eq. (7) with the set-valued sign instead of `tanh(v / eps)`: the limit
//! `eps -> 0` of the RK4 reference's law ([`crate::ground`]). A foot whose tangential load stays
//! within `mu_s f_n` per axis does not move at all; beyond it, it slides with the Stribeck force.
//! The smoothed law has no such state: it carries every load by a creep `eps atanh(f / mu_s f_n)`.
//!
//! # The stuck foot's shear spring
//! With a rigid stick (`ground.shear_stiffness_1_m = 0`) every stuck foot's velocity is exactly
//! zero. Several stuck feet on one rigid body then must keep their distances to the micrometre,
//! and in this plant they do not: the legs follow position loops, and the feet sink into the
//! compliant ground by different depths, so a roll moves them by different amounts. The rigid law
//! can absorb such a mismatch only by a slide at the full `s f_n`, and the internal force between
//! stuck feet is indeterminate: measured on the paper's scenario, the stance feet's tangential
//! forces jumped between `+0.3 f_n` and `-0.3 f_n` (cone share 80.8 % against the reference's
//! 0.88 %). So a stuck foot is held to the point `a` where it stuck by a shear spring and damper
//! per axis, both proportional to its normal load (a bristle, as in the Dahl and LuGre models,
//! whose stiffness is a stiffness per newton of load):
//!
//! ```text
//! f_a = -f_n (kappa (x_a - a_a) + beta u_a) - mu_v u_a      while |kappa (x_a - a_a) + beta u_a| <= s
//! f_a = -s f_n sgn - mu_v u_a, and a_a follows the foot      beyond it (sliding)
//! ```
//!
//! The foot sticks until it is `mu_s / kappa` from its anchor (75 um at the defaults, kappa =
//! 4000 1/m, beta = 200 s/m); under a constant load it then does not move. Proportional to the
//! load, a foot's tangential force falls with its normal force as the reference's does (with a
//! constant shear spring, 1e5 N/m and 3000 N s/m, the default ground agreed too, but the stiff
//! grounds' cone shares were 1.2 and 1.5 %: unloading feet kept their shear load). The values
//! are chosen by agreement with the reference (`docs/contact.md`); beta is of the order of the
//! reference's own slope at rest, `mu_s / eps` = 300 s/m.
//!
//! # The step (derivation)
//! Split the body's forces into the *smooth* part (gravity, thrust, a constant external force,
//! the gyroscopic term) and the *contact* part. One sub-step `h` from `t` is a Strang splitting,
//! drift - kick - drift ([`step`]):
//!
//! 1. Drift: the smooth flow over `h/2` (classical RK4, [`crate::integrate::rk4_step`]): the
//!    free body is integrated to fourth order, so free fall and torque-free tumbling are as exact as
//!    with RK4.
//! 2. Kick at the midpoint state `(p_m, q_m, nu_m)`: one impulse `L_i = h f_i` per foot,
//!    `nu_m+ = nu_m + M^-1 sum_i J_i^T L_i`.
//! 3. Drift: the smooth flow over `h/2` from `nu_m+`.
//!
//! Consecutive sub-steps join step 3 of one and step 1 of the next into one drift of `h`
//! ([`step`], [`drift`]).
//!
//! The kick is where the contact is discretised. The laws are imposed on the foot's velocity at
//! the *end* of the sub-step, predicted to first order from the midpoint:
//!
//! ```text
//! u_i = J_i (nu_m + h/2 nu_dot_smooth(mid)) + R_m d_dot_i(t+h)  +  sum_j W_ij L_j  = u_i,free + sum_j W_ij L_j
//! W_ij = J_i M^-1 J_j^T = I/m - [rho_i]x I_w^-1 [rho_j]x       (3 x 3, symmetric positive semi-definite)
//! ```
//!
//! with `rho_i = R_m r_i(t+h)` the foot's world offset from the CoM and `I_w = R_m I_B R_m^T`.
//! The discrete laws are then
//!
//! ```text
//! L_n = h max(0, -k z_i(mid) - d u_n)             if z_i(mid) <= 0, else L = 0
//! L_a in -s(u_a^0) L_n Sgn(u_a) - h mu_v u_a      a = x, y
//! ```
//!
//! - **The spring is explicit at the midpoint** (`z_i(mid)`, before the kick): for the spring
//!   alone the step is Stormer-Verlet, symplectic, so on a frictionless undamped ground the energy
//!   error stays bounded (`O((omega h)^2)`) and does not drift. Its only stability condition is
//!   `h omega_n < 2`, `omega_n^2 = k lambda_max(W_nn)` ([`normal_frequency`]): about 1.1e3 1/s at
//!   k = 1e6 N/m, so even one 0.5 ms sub-step per tick is stable there.
//! - **Damper, friction and viscous term are implicit** in the end velocity (backward-Euler
//!   like, L-stable): nothing of the friction's infinite stiffness at `u = 0` limits `h`, and
//!   a sliding foot that comes to rest sticks in that sub-step without ringing. Each of these
//!   impulses opposes the velocity it is evaluated on, so they only remove energy.
//! - **The shear spring too is explicit at the midpoint** (its deflection there) and its damper
//!   implicit, both scaled by the foot's normal impulse of the same kick: the stick row is
//!   `L_a = L_n (-kappa delta_a - beta u_a) - h mu_v u_a`, a compliant row like the normal one,
//!   and outside `|L_a + h mu_v u_a| <= s L_n` the slide row below. After the kick a sliding
//!   foot's anchor moves so that the spring carries the friction force.
//! - **The Stribeck coefficient is lagged**: `s(u_a^0)` at the foot's slip at the start of the
//!   sub-step. This keeps every row of the problem monotone (the Stribeck branch has a negative
//!   slope) at an `O(h)` error in the coefficient; a stuck foot (`u^0 = 0`) gets the static
//!   peak `mu_s` exactly.
//! - **No creep from the splitting.** Under a constant smooth acceleration `a` of a stuck foot,
//!   the first drift takes its velocity from 0 to `a h/2`, the kick (which makes the *end*
//!   velocity zero) to `-a h/2`, the second drift back to 0: the velocity is antisymmetric about
//!   the kick and the foot's displacement over the sub-step is exactly zero. (Imposing the law on
//!   the post-kick midpoint velocity instead would creep at `a h / 2`; on the mean velocity, ring.)
//!
//! Each foot's conditions form a small mixed complementarity problem: `0 <= L_n` complementary to
//! `L_n / h + k z + d u_n >= 0`, and per tangential axis the box `|L_a + h mu_v u_a| <=
//! s L_n` with `u_a = 0` inside it and `u_a` of the sign that pushes it to the bound outside. The
//! feet are coupled through `W` (one rigid body). [`ContactSolver`] solves the coupled problem by
//! projected Gauss-Seidel over the 12 rows (normal first, then x, y, foot after foot), each row
//! solved exactly given the others:
//!
//! ```text
//! normal:  L_n = max(0, h (-k z - d u_n^0) / (1 + h d W_nn))                u^0: u without this row's impulse
//! stick:   L_a = (-kappa delta_a L_n - c u_a^0) / (1 + c W_aa),  c = beta L_n + h mu_v
//!                                                  if |L_a + h mu_v u_a| <= s L_n
//! slide:   L_a = (sgn(L_a,stick) s L_n - h mu_v u_a^0) / (1 + h mu_v W_aa)   otherwise
//! rigid:   L_a = -u_a^0 / W_aa (then u_a = 0), slide with sgn(-u_a^0)      (shear_stiffness_1_m = 0)
//! ```
//!
//! warm-started from the previous sub-step's impulses and swept until no row changes a foot
//! velocity by more than [`ContactSolver::tolerance_m_s`] (1e-8 m/s: a stuck foot's residual
//! velocity is below that, a hundredth of the 1e-6 m/s a stuck foot may creep). The body's
//! velocity change is kept as a 6-vector and updated per foot, so a sweep costs about 200
//! flops. With the shear spring every row is compliant and the solution unique: after one sweep
//! (for feet standing still, the solution) the solver solves the modes that sweep shows exactly
//! (one 6 x 6 system per mode change, `contact/compliant.rs`), sweeping on only when that does
//! not settle (a cold start). With a rigid
//! stick, four stance feet on one rigid body are statically indeterminate in their tangential
//! forces (12 rows, 6 degrees of freedom), and an active-set polish (`direct`) fixes the split.
//!
//! **Order.** First order overall (the implicit damper and friction, the lagged coefficient, the
//! contact set decided at midpoints). For the smooth flight it is RK4's, and for the undamped
//! spring Verlet's second order.
//!
//! # Why this route
//! - *Linearly implicit (Rosenbrock) on the smoothed law*: stabilises the stiff `tanh(v / eps)`
//!   mode, but keeps the smoothed law and its creep (no true stick), needs a Jacobian and a
//!   13 x 13 factorisation per stage, and is accurate only where the linearisation holds
//!   (`|v| < eps`, i.e. 1 mm/s): every stick-slip transition crosses that region in one step and
//!   the method loses its order there unless the step is adapted, which a fixed 2 kHz budget
//!   cannot do. The set-valued law itself has no Jacobian at `v = 0`.
//! - *Event-driven hybrid* (integrate each mode smoothly, locate every touchdown, lift-off,
//!   stick and slip event by root finding, switch): exact events, but four feet with three rows
//!   each give a transition every few milliseconds in a gait, the stick mode of several feet is
//!   statically indeterminate (choosing the mode's forces *is* the complementarity problem
//!   above), stick-slip can chatter into accumulating events, and the cost per tick becomes
//!   variable: a poor fit for a plant that must finish every 0.5 ms tick.
//! - *A bristle model alone* (LuGre's internal state integrated with the body, no set-valued
//!   law): its stick is the bristle's spring, which is stiff where it must hold (kappa f_n), so
//!   an explicit integration of it is bound by that stiffness much as RK4 is by `eps`; here the
//!   same spring sits inside the implicit kick, and the set-valued law decides stick or slide.
//! - *Time stepping with the complementarity problem* (this module): fixed cost per sub-step,
//!   no event detection, exact stick, stability independent of the friction and of the damper,
//!   symplectic for the spring, four sub-steps or fewer per tick from 1e4 to 1e6 N/m.

use nalgebra::{Matrix3, Matrix4, Matrix6, SMatrix, SVector, UnitQuaternion, Vector3, Vector6};

use crate::dynamics::{BodyRate, BodyState, skew};
use crate::ground::GroundParams;
use crate::integrate::rk4_step;
use crate::{LEGS, Params};

mod block6;
mod compliant;

/// Default convergence tolerance of [`ContactSolver`]: the largest change of a foot velocity
/// that one row update may still make, m/s.
pub const DEFAULT_TOLERANCE_M_S: f64 = 1e-8;
/// Default cap on Gauss-Seidel sweeps per kick.
pub const DEFAULT_MAX_SWEEPS: u32 = 100;
/// `h omega_n` at which Stormer-Verlet on the ground spring becomes unstable.
pub const VERLET_STABILITY_LIMIT: f64 = 2.0;

/// Gauss-Seidel sweeps before the solver tries the exact active-set solve of the modes they
/// found ([`ContactSolver`]).
pub const PGS_SWEEPS_BEFORE_DIRECT: u32 = 6;
/// Mode changes the active-set solve may make before it gives the problem back to Gauss-Seidel.
const DIRECT_ITERATIONS: usize = 6;
/// Relative compliance of the stick rows in the active-set solve (see [`ContactSolver`]).
const STICK_REGULARISATION: f64 = 1e-9;

/// What the exact solves of a kick's modes (`direct`, `direct_compliant`) take: the sub-step,
/// the world-frame inverse inertia, the feet, which are in contact, their lagged Stribeck
/// coefficients and (with the shear springs) each stick row's spring impulse per unit normal
/// impulse, `-kappa delta`.
struct KickRows<'a> {
    h: f64,
    iw: &'a Matrix3<f64>,
    feet: &'a [FootContact; LEGS],
    active: &'a [bool; LEGS],
    s: &'a [[f64; 2]; LEGS],
    a_s: &'a [[f64; 2]; LEGS],
}

/// A foot's tangential mode in the active-set solve.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Mode {
    Stick,
    /// Sliding with the sign of the slip velocity.
    Slide(f64),
}

/// What the kick needs to know about one foot.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FootContact {
    /// The foot's offset from the CoM, world frame, m (`R_m r_i`).
    pub rho: [f64; 3],
    /// The foot's height at the kick (the midpoint), m: in contact when `<= 0`.
    pub z: f64,
    /// The foot's horizontal position (world x, y) at the kick, m: the shear spring's end.
    pub xy: [f64; 2],
    /// The foot's end-of-sub-step velocity without contact impulses, world, m/s.
    pub u_free: [f64; 3],
    /// The foot's tangential (x, y) velocity at the start of the sub-step, m/s (the lagged
    /// Stribeck coefficient).
    pub u_prev: [f64; 2],
}

/// The outcome of one kick.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Kick {
    /// Impulse of the ground on each foot (world x, y, z), N s.
    pub impulse: [[f64; 3]; LEGS],
    /// Velocity change of the CoM, world, m/s.
    pub dv: [f64; 3],
    /// Angular velocity change, world frame, rad/s.
    pub dw: [f64; 3],
    /// Each foot's predicted end-of-sub-step velocity with the impulses, world, m/s.
    pub u_end: [[f64; 3]; LEGS],
    /// Gauss-Seidel sweeps used.
    pub sweeps: u32,
    /// The tolerance was reached (else the sweep cap stopped it).
    pub converged: bool,
}

/// The per-foot complementarity problems of the kick, coupled through the body, solved by
/// projected Gauss-Seidel with a warm start (see the module docs). Fixed size, no allocation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactSolver {
    k: f64,
    d: f64,
    mu_v: f64,
    /// Shear spring and damper of a stuck foot per newton of its normal load, 1/m and s/m
    /// (`k_shear = 0`: rigid stick).
    k_shear: f64,
    d_shear: f64,
    ground: GroundParams,
    inv_mass: f64,
    /// Impulses of the last kick (the warm start), `[leg][x, y, n]`.
    warm: [[f64; 3]; LEGS],
    /// Where each foot's shear spring is anchored (world x, y), and whether it is: set at
    /// touchdown, moved with a sliding foot, dropped at lift-off.
    anchor: [[f64; 2]; LEGS],
    anchored: [bool; LEGS],
    /// [`Self::shear_energy`].
    shear_energy: f64,
    tolerance: f64,
    max_sweeps: u32,
}

impl ContactSolver {
    /// A solver for ground `ground` under a body of mass `mass` (kg).
    pub fn new(ground: &GroundParams, mass: f64) -> ContactSolver {
        ContactSolver {
            k: ground.k,
            d: ground.d,
            mu_v: ground.mu_v,
            k_shear: ground.k_shear,
            d_shear: ground.d_shear,
            ground: *ground,
            inv_mass: 1.0 / mass,
            warm: [[0.0; 3]; LEGS],
            anchor: [[0.0; 2]; LEGS],
            anchored: [false; LEGS],
            shear_energy: 0.0,
            tolerance: DEFAULT_TOLERANCE_M_S,
            max_sweeps: DEFAULT_MAX_SWEEPS,
        }
    }

    /// The convergence tolerance, m/s.
    pub fn tolerance_m_s(&self) -> f64 {
        self.tolerance
    }

    /// Sets the convergence tolerance (m/s) and the sweep cap.
    pub fn set_limits(&mut self, tolerance_m_s: f64, max_sweeps: u32) {
        self.tolerance = tolerance_m_s;
        self.max_sweeps = max_sweeps.max(1);
    }

    /// The energy in the shear springs at the last kick, J: per foot in contact `f_n kappa
    /// |delta|^2 / 2` with its deflection after the kick (a sliding foot's anchor moved), so
    /// never more than `f_n s^2 / (2 kappa)` per axis.
    pub fn shear_energy(&self) -> f64 {
        self.shear_energy
    }

    /// Forgets the warm start (after a jump of the state).
    pub fn reset(&mut self) {
        self.warm = [[0.0; 3]; LEGS];
        self.anchored = [false; LEGS];
        self.shear_energy = 0.0;
    }

    /// Solves one kick of a sub-step of length `h` (s) for the feet `feet`, with `inv_inertia_w`
    /// the inverse inertia in the world frame, `R I_B^-1 R^T`.
    pub fn solve(
        &mut self,
        h: f64,
        inv_inertia_w: &Matrix3<f64>,
        feet: &[FootContact; LEGS],
    ) -> Kick {
        let im = self.inv_mass;
        let (k, d, mu_v) = (self.k, self.d, self.mu_v);
        let iw = inv_inertia_w;
        let mut active = [false; LEGS];
        // Per foot: W_ii (row-major, rows x, y, n), lagged Stribeck coefficients.
        let mut w = [[[0.0; 3]; 3]; LEGS];
        let mut s = [[0.0; 2]; LEGS];
        let mut lam = [[0.0; 3]; LEGS];
        let mut dv = Vector3::zeros();
        let mut dw = Vector3::zeros();
        // Compliant stick: per foot and axis the spring's impulse per unit normal impulse,
        // `-kappa delta` at the midpoint (explicit); the damper is implicit, in the sweep.
        let shear = self.k_shear > 0.0;
        let mut a_s = [[0.0; 2]; LEGS];
        for i in 0..LEGS {
            let f = &feet[i];
            if f.z.is_nan() || f.z > 0.0 {
                self.anchored[i] = false;
                continue;
            }
            active[i] = true;
            if !self.anchored[i] {
                self.anchor[i] = f.xy;
                self.anchored[i] = true;
            }
            for a in 0..2 {
                a_s[i][a] = -self.k_shear * (f.xy[a] - self.anchor[i][a]);
            }
            let rho = Vector3::from(f.rho);
            let sr = skew(&rho);
            let wii = Matrix3::identity() * im - sr * iw * sr;
            for r in 0..3 {
                for c in 0..3 {
                    w[i][r][c] = wii[(r, c)];
                }
            }
            s[i] = [
                self.ground.stribeck(f.u_prev[0]),
                self.ground.stribeck(f.u_prev[1]),
            ];
            // Warm start, projected onto this sub-step's bounds.
            let mut l = self.warm[i];
            l[2] = l[2].max(0.0);
            for a in 0..2 {
                let b = s[i][a] * l[2];
                l[a] = l[a].clamp(-b, b);
            }
            lam[i] = l;
            let lv = Vector3::from(l);
            dv += lv * im;
            dw += iw * rho.cross(&lv);
        }
        let mut sweeps = 0;
        let mut converged = false;
        let mut polished = false;
        // Two or more feet in contact: their tangential split is indeterminate, and Gauss-Seidel
        // from a warm start keeps (and ratchets up) internal forces in that null space. The
        // active-set solve fixes the split by the loads, without memory: always finish with it.
        let several = !shear && active.iter().filter(|&&a| a).count() >= 2;
        let rows = KickRows {
            h,
            iw,
            feet,
            active: &active,
            s: &s,
            a_s: &a_s,
        };
        while sweeps < self.max_sweeps || (several && !polished) {
            // With the shear springs: after one sweep that did not converge (a foot standing
            // still needs no more), the exact solve of the modes it shows; the sweeps go on only
            // where that does not settle.
            // Rigid stick: after a few sweeps, or once several feet have converged.
            let due = if shear {
                sweeps == 1
            } else {
                sweeps >= PGS_SWEEPS_BEFORE_DIRECT || (several && converged)
            };
            if due && !polished {
                polished = true;
                let exact = if shear {
                    self.direct_compliant(&rows, &mut lam, (dv, dw))
                } else {
                    self.direct(&rows, &mut lam)
                };
                if let Some((v, om)) = exact {
                    dv = v;
                    dw = om;
                    converged = true;
                    break;
                }
            }
            sweeps += 1;
            let mut change: f64 = 0.0;
            for i in 0..LEGS {
                if !active[i] {
                    continue;
                }
                let f = &feet[i];
                let rho = Vector3::from(f.rho);
                let wi = &w[i];
                let du = dv + dw.cross(&rho);
                let mut u = [f.u_free[0] + du.x, f.u_free[1] + du.y, f.u_free[2] + du.z];
                let old = lam[i];
                let mut l = old;
                // Normal row.
                let u0 = u[2] - wi[2][2] * l[2];
                let ln = (h * (-k * f.z - d * u0) / (1.0 + h * d * wi[2][2])).max(0.0);
                let dl = ln - l[2];
                for r in 0..3 {
                    u[r] += wi[r][2] * dl;
                }
                l[2] = ln;
                // Tangential rows.
                for a in 0..2 {
                    let beta = s[i][a] * l[2];
                    let waa = wi[a][a];
                    let u0 = u[a] - waa * l[a];
                    let la = if shear {
                        // Spring and damper, implicit in the end velocity; the Coulomb part
                        // (all but the viscous term) inside the bound, else at it.
                        let c_s = self.d_shear * l[2] + h * mu_v;
                        let stick = (a_s[i][a] * l[2] - c_s * u0) / (1.0 + c_s * waa);
                        let coulomb = stick + h * mu_v * (u0 + waa * stick);
                        if coulomb.abs() <= beta {
                            stick
                        } else {
                            (beta.copysign(coulomb) - h * mu_v * u0) / (1.0 + h * mu_v * waa)
                        }
                    } else {
                        let stick = -u0 / waa;
                        if stick.abs() <= beta {
                            stick
                        } else {
                            -(beta.copysign(u0) + h * mu_v * u0) / (1.0 + h * mu_v * waa)
                        }
                    };
                    let dl = la - l[a];
                    for r in 0..3 {
                        u[r] += wi[r][a] * dl;
                    }
                    l[a] = la;
                }
                let delta = Vector3::new(l[0] - old[0], l[1] - old[1], l[2] - old[2]);
                for r in 0..3 {
                    change = change.max((wi[r][r] * (l[r] - old[r])).abs());
                }
                dv += delta * im;
                dw += iw * rho.cross(&delta);
                lam[i] = l;
            }
            if change <= self.tolerance {
                converged = true;
                if several && !polished {
                    continue;
                }
                break;
            }
        }
        let mut shear_energy = 0.0;
        let mut kick = Kick {
            dv: dv.into(),
            dw: dw.into(),
            sweeps,
            converged,
            ..Kick::default()
        };
        for i in 0..LEGS {
            let f = &feet[i];
            let du = dv + dw.cross(&Vector3::from(f.rho));
            kick.u_end[i] = [f.u_free[0] + du.x, f.u_free[1] + du.y, f.u_free[2] + du.z];
            let l = lam[i];
            kick.impulse[i] = [l[0], l[1], l[2]];
            if shear && active[i] {
                // A foot at its friction bound slides: the spring's anchor follows it, so the
                // spring holds what friction holds (no load, no bound: the spring relaxes).
                let mut d2 = 0.0;
                for a in 0..2 {
                    let coulomb = l[a] + h * mu_v * kick.u_end[i][a];
                    let beta = s[i][a] * l[2].max(0.0);
                    if coulomb.abs() >= beta * (1.0 - 1e-9) {
                        self.anchor[i][a] = if l[2] > 0.0 {
                            f.xy[a] + coulomb / (self.k_shear * l[2])
                        } else {
                            f.xy[a]
                        };
                    }
                    let da = f.xy[a] - self.anchor[i][a];
                    d2 += da * da;
                }
                shear_energy += 0.5 * self.k_shear * (l[2] / h) * d2;
            }
        }
        self.shear_energy = shear_energy;
        self.warm = lam;
        kick
    }
}

impl ContactSolver {
    /// The exact solution for the contact modes that the Gauss-Seidel iterate `lam` shows, by an
    /// active-set iteration in the body's six velocities: every non-stick row's impulse is affine
    /// in the foot velocity (normal: `L_n = a_n - c_n u_n`; slide: `L_a = -sgn s L_n - h mu_v
    /// u_a`), which leaves `A dnu = b + J_S^T L_S` with `A = M + sum J_r^T C_r J_r` (6 x 6) and
    /// the stick rows `J_S dnu = -u_S,free`; their Schur complement `J_S A^-1 J_S^T + E` is solved
    /// for `L_S`. `E` is a compliance of `1e-9` of the Delassus scale on each stick row, inversely
    /// proportional to that foot's normal load: four stuck feet are statically indeterminate, and
    /// this splits the tangential load in proportion to the normal loads (as the smoothed law
    /// does) at a residual stick velocity below 1e-12 m/s. The solution is checked against every
    /// condition (normal impulse >= 0, stick inside the bound, slide with the sign of its slip);
    /// violated modes switch and it repeats. `None` if it does not settle in a few iterations.
    fn direct(
        &self,
        rows: &KickRows,
        lam: &mut [[f64; 3]; LEGS],
    ) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let KickRows {
            h,
            iw,
            feet,
            active,
            s,
            ..
        } = *rows;
        let (k, d, mu_v) = (self.k, self.d, self.mu_v);
        let m0 = self.mass_matrix(iw)?;
        let jrow = |i: usize, a: usize| jacobian_row(&feet[i], a);
        // Modes from the iterate.
        let mut normal = [false; LEGS];
        let mut mode = [[Mode::Stick; 2]; LEGS];
        {
            let du_of = |i: usize| -> [f64; 3] {
                let mut dv = Vector3::zeros();
                let mut dw = Vector3::zeros();
                for j in 0..LEGS {
                    let l = Vector3::from(lam[j]);
                    dv += l * self.inv_mass;
                    dw += iw * Vector3::from(feet[j].rho).cross(&l);
                }
                let du = dv + dw.cross(&Vector3::from(feet[i].rho));
                let f = feet[i].u_free;
                [f[0] + du.x, f[1] + du.y, f[2] + du.z]
            };
            for i in 0..LEGS {
                if !active[i] {
                    continue;
                }
                normal[i] = lam[i][2] > 0.0;
                let u = du_of(i);
                for a in 0..2 {
                    let beta = s[i][a] * lam[i][2];
                    mode[i][a] = if lam[i][a].abs() < beta * (1.0 - 1e-9) {
                        Mode::Stick
                    } else if u[a] != 0.0 {
                        Mode::Slide(1.0f64.copysign(u[a]))
                    } else {
                        Mode::Slide(-(1.0f64.copysign(lam[i][a])))
                    };
                }
            }
        }
        for _ in 0..DIRECT_ITERATIONS {
            let mut a_mat = m0;
            let mut b = Vector6::zeros();
            let mut js = SMatrix::<f64, STICK_ROWS, 6>::zeros();
            let mut f_s = SVector::<f64, STICK_ROWS>::zeros();
            let mut comp = [0.0; STICK_ROWS];
            let mut slot = [(0usize, 0usize); STICK_ROWS];
            let mut n_s = 0;
            let total_n: f64 = (0..LEGS).map(|i| lam[i][2].max(0.0)).sum::<f64>();
            for i in 0..LEGS {
                if !active[i] {
                    continue;
                }
                let f = feet[i].u_free;
                let jn = jrow(i, 2);
                let (a_n, c_n) = (-h * k * feet[i].z, h * d);
                if normal[i] {
                    a_mat += jn * jn.transpose() * c_n;
                    b += jn * (a_n - c_n * f[2]);
                }
                for ax in 0..2 {
                    let jt = jrow(i, ax);
                    match (normal[i], mode[i][ax]) {
                        (true, Mode::Stick) => {
                            js.set_row(n_s, &jt.transpose());
                            f_s[n_s] = f[ax];
                            // Compliance inversely proportional to the foot's share of the load.
                            let share = if total_n > 0.0 {
                                (lam[i][2].max(0.0) / total_n).max(1e-3)
                            } else {
                                1.0
                            };
                            comp[n_s] = STICK_REGULARISATION / share;
                            slot[n_s] = (i, ax);
                            n_s += 1;
                        }
                        (true, Mode::Slide(sg)) => {
                            // L_t = alpha + g . dnu
                            let alpha = -sg * s[i][ax] * (a_n - c_n * f[2]) - h * mu_v * f[ax];
                            let g = jn * (sg * s[i][ax] * c_n) - jt * (h * mu_v);
                            a_mat -= jt * g.transpose();
                            b += jt * alpha;
                        }
                        (false, _) => {
                            a_mat += jt * jt.transpose() * (h * mu_v);
                            b += jt * (-h * mu_v * f[ax]);
                        }
                    }
                }
            }
            let lu = a_mat.lu();
            let y = lu.solve(&b)?;
            let mut l_s = SVector::<f64, STICK_ROWS>::zeros();
            let dnu = if n_s == 0 {
                y
            } else {
                let x = lu.solve(&js.transpose())?;
                let mut sm = js * x;
                let scale = (0..n_s).map(|r| sm[(r, r)]).fold(0.0, f64::max);
                for r in 0..STICK_ROWS {
                    if r < n_s {
                        sm[(r, r)] += comp[r] * scale;
                    } else {
                        sm[(r, r)] = 1.0;
                    }
                }
                let rhs = -f_s - js * y;
                l_s = sm.lu().solve(&rhs)?;
                y + x * l_s
            };
            let dv = Vector3::new(dnu[0], dnu[1], dnu[2]);
            let dw = Vector3::new(dnu[3], dnu[4], dnu[5]);
            // The impulses of these modes, then every condition.
            let mut new = [[0.0; 3]; LEGS];
            for r in 0..n_s {
                let (i, ax) = slot[r];
                new[i][ax] = l_s[r];
            }
            let mut changed = false;
            for i in 0..LEGS {
                if !active[i] {
                    continue;
                }
                let f = feet[i].u_free;
                let du = dv + dw.cross(&Vector3::from(feet[i].rho));
                let u = [f[0] + du.x, f[1] + du.y, f[2] + du.z];
                let ln = h * (-k * feet[i].z - d * u[2]);
                if normal[i] {
                    new[i][2] = ln;
                    if ln < 0.0 {
                        normal[i] = false;
                        changed = true;
                    }
                } else if ln > 0.0 {
                    normal[i] = true;
                    mode[i] = [Mode::Stick; 2];
                    changed = true;
                    continue;
                }
                for ax in 0..2 {
                    if !normal[i] {
                        new[i][ax] = -h * mu_v * u[ax];
                        continue;
                    }
                    let beta = s[i][ax] * new[i][2].max(0.0);
                    match mode[i][ax] {
                        Mode::Stick => {
                            if new[i][ax].abs() > beta * (1.0 + 1e-12) {
                                mode[i][ax] = Mode::Slide(-(1.0f64.copysign(new[i][ax])));
                                changed = true;
                            }
                        }
                        Mode::Slide(sg) => {
                            new[i][ax] = -sg * beta - h * mu_v * u[ax];
                            if sg * u[ax] < 0.0 {
                                mode[i][ax] = Mode::Stick;
                                changed = true;
                            }
                        }
                    }
                }
            }
            if !changed {
                *lam = new;
                return Some((dv, dw));
            }
        }
        None
    }
}

/// Row `a` (x, y, n) of `foot`'s contact Jacobian in (dv world, dw world): `u_a = e_a . dv +
/// (rho x e_a) . dw`.
fn jacobian_row(foot: &FootContact, a: usize) -> Vector6<f64> {
    let mut e = Vector3::zeros();
    e[a] = 1.0;
    let r = Vector3::from(foot.rho).cross(&e);
    Vector6::new(e.x, e.y, e.z, r.x, r.y, r.z)
}

impl ContactSolver {
    /// The body's mass matrix in (dv world, dw world), `diag(m I, I_w)`, from the world-frame
    /// inverse inertia `iw`; `None` if that is not invertible.
    fn mass_matrix(&self, iw: &Matrix3<f64>) -> Option<Matrix6<f64>> {
        let mut m = Matrix6::zeros();
        for r in 0..3 {
            m[(r, r)] = 1.0 / self.inv_mass;
        }
        m.fixed_view_mut::<3, 3>(3, 3).copy_from(&iw.try_inverse()?);
        Some(m)
    }
}

/// Stick rows the active-set solve handles (two per foot).
const STICK_ROWS: usize = 2 * LEGS;

/// One sub-step of length `h`: drift `h/2` under `smooth` (RK4), `kick` at the midpoint, drift
/// `h/2` (module docs). `smooth(s)` is the state's derivative without contact forces;
/// `kick(mid, smooth(mid))` returns the velocity change of the kick, `(dv world, dw body)`.
///
/// Several sub-steps in a row join their half drifts: the second half drift of one and the
/// first of the next are one [`drift`] of `h` (for the exact smooth flow `D(h/2) D(h/2) =
/// D(h)`; with RK4 the two differ by its `O(h^5)` error), so `n` sub-steps take `n + 1` drifts
/// instead of `2 n`. The state between two sub-steps is then never formed: what a kick reads of
/// its sub-step's start (the feet's slip for the lagged Stribeck coefficient) comes from the
/// previous kick's prediction of its end (the plant's tick, `services/plant-sim/src/tick.rs`).
#[inline(always)]
pub fn step<F, K>(s: &BodyState, h: f64, mut smooth: F, mut kick: K) -> BodyState
where
    F: FnMut(&BodyState) -> BodyRate,
    K: FnMut(&BodyState, &BodyRate) -> (Vector3<f64>, Vector3<f64>),
{
    let mut mid = drift(s, 0.5 * h, &mut smooth);
    let a = smooth(&mid);
    let (dv, dw) = kick(&mid, &a);
    mid.v += dv;
    mid.w += dw;
    drift(&mid, 0.5 * h, smooth)
}

/// The smooth flow over `h` under `smooth` (one RK4 step): a drift of [`step`].
#[inline(always)]
pub fn drift<F>(s: &BodyState, h: f64, mut smooth: F) -> BodyState
where
    F: FnMut(&BodyState) -> BodyRate,
{
    rk4_step(s, h, |_, x| smooth(x))
}

/// The highest natural frequency (rad/s) of the ground springs under feet at `feet` (body frame,
/// from the CoM), all in contact, the body at orientation `q`: `sqrt(k lambda_max(W_nn))` with
/// `W_nn` the 4 x 4 normal block of `J M^-1 J^T`. [`step`] is stable for `h omega_n <`
/// [`VERLET_STABILITY_LIMIT`].
pub fn normal_frequency(
    params: &Params,
    q: &UnitQuaternion<f64>,
    feet: &[Vector3<f64>; LEGS],
) -> f64 {
    let rm = q.to_rotation_matrix().into_inner();
    let iw = rm * params.inertia_inv * rm.transpose();
    let rho: [Vector3<f64>; LEGS] = core::array::from_fn(|i| rm * feet[i]);
    let ez = Vector3::z();
    let mut wnn = Matrix4::zeros();
    for i in 0..LEGS {
        for j in 0..LEGS {
            let wij = Matrix3::identity() / params.mass - skew(&rho[i]) * iw * skew(&rho[j]);
            wnn[(i, j)] = ez.dot(&(wij * ez));
        }
    }
    let wnn = (wnn + wnn.transpose()) * 0.5;
    (params.ground.k * wnn.symmetric_eigenvalues().max()).sqrt()
}
