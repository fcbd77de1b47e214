//! One tick of the plant: the drives, the leg trig and kinematics at every sub-step, and the
//! body integrated by RK4 on the smoothed contact law or by the stick-slip step (crate docs).

use husky_config::Integrator;
use husky_model::LEGS;
use husky_model::contact::{self, ContactSolver, FootContact};
use husky_model::dynamics::{BodyRate, quaternion_rate, thrust_body};
use husky_model::ground::{RK4_REAL_STABILITY_LIMIT, contact_eigenvalue_bound};
use husky_model::integrate::{RK4_NODES, RK4_WEIGHTS, rk4_step};
use ipc_types::ThrustCommand;
use nalgebra::Vector3;

use crate::Plant;
use crate::drive::Reference;
use crate::kin::{Kin, Lanes, LegSample};
use crate::trig;

/// Ticks after a foot's first loaded one that stay refined (`sim.stick_slip_touchdown_substeps`):
/// the ground damper's loading transient, which the momentum observer reads through the tick-end
/// momenta (docs/contact.md, "One sub-step a tick, refined at touchdowns").
const LOADING_TICKS: u32 = 3;

/// What one tick accumulates for the truth channel: impulses (`[axis][leg]`) and slip.
#[derive(Debug, Clone, Copy, Default)]
struct TickSums {
    impulse: [[f64; LEGS]; 3],
    slip: [f64; LEGS],
}

/// What the stick-slip kicks of a tick carry from one to the next: the solver (its warm start
/// and anchors), the feet's tangential velocities at the next sub-step's start, the truth sums
/// and the solver's counts (sweeps, unconverged kicks).
type Kicks<'a> = (
    &'a mut ContactSolver,
    &'a mut [[f64; 2]; LEGS],
    &'a mut TickSums,
    &'a mut (u32, u64),
);

/// Per-tick constants of the rate function.
#[derive(Debug, Clone, Copy)]
struct TickInputs {
    /// Total thrust along body z, N.
    thrust: f64,
    /// Thrust moment, body frame, N m.
    thrust_m: Vector3<f64>,
}

impl Plant {
    pub(crate) fn advance_reference(&mut self, reference: &Reference, thrust: &ThrustCommand) {
        if let Some(imu) = &mut self.imu {
            imu.draw();
        }
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: `avx2` was detected on this CPU when the plant was built.
            unsafe { self.advance_avx2(reference, thrust) };
            return;
        }
        self.advance_portable(reference, thrust);
    }

    /// The same code compiled for AVX2 (four lanes, three-operand instructions). No FMA: every
    /// operation rounds exactly as in the portable build, so the results are the same bits.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn advance_avx2(&mut self, reference: &Reference, thrust: &ThrustCommand) {
        self.advance_portable(reference, thrust);
    }

    #[inline(always)]
    fn advance_portable(&mut self, reference: &Reference, thrust: &ThrustCommand) {
        let reference = *reference;
        let mut t_n = [0.0; LEGS];
        if thrust.armed == 1 {
            for (t, &c) in t_n.iter_mut().zip(&thrust.thrust_n) {
                *t = if c.is_finite() {
                    c.clamp(0.0, self.params.max_thrust)
                } else {
                    0.0
                };
            }
        }
        let (thrust_f, thrust_m) = thrust_body(&self.params, &t_n);
        let inputs = TickInputs {
            thrust: thrust_f.z,
            thrust_m,
        };

        let v_start = self.body.v;
        let mut sums = TickSums::default();
        let (substeps, h, drives) = match &self.touchdown {
            Some(fine) if self.touchdown_ahead() => (fine.substeps, fine.h, &fine.drives),
            _ => (self.substeps, self.h, &self.drives),
        };
        let refined = substeps != self.substeps;
        // Double buffer: `bufs[cur]` is the legs at the sub-step's start, `bufs[1 - cur]` its end.
        let mut bufs = [self.legs, self.legs];
        let mut mid = self.legs;
        let mut cur = 0;
        let mut body = self.body;
        let mut solver = self.solver;
        let mut stats = (0u32, 0u64);
        // The stick-slip kick's feet tangential velocities at its sub-step's start.
        let mut u_prev = [[0.0; 2]; LEGS];
        for k in 0..substeps {
            let t = f64::from(k) * h;
            let (a, b) = bufs.split_at_mut(1);
            let (now, end) = if cur == 0 {
                (&a[0], &mut b[0])
            } else {
                (&b[0], &mut a[0])
            };
            drives.advance(
                &now.joints,
                &reference,
                t,
                h,
                &mut mid.joints,
                &mut end.joints,
            );
            trig::advance_all(&now.trig, &now.joints.q, &end.joints.q, &mut end.trig);
            end.kin.fill(&self.params, &end.trig, &end.joints.qd);
            match self.integrator {
                Integrator::Rk4 => {
                    trig::advance_all(&now.trig, &now.joints.q, &mid.joints.q, &mut mid.trig);
                    mid.kin.fill(&self.params, &mid.trig, &mid.joints.qd);
                    let stages = [&now.kin, &mid.kin, &mid.kin, &end.kin];
                    body = rk4_step(
                        &body,
                        h,
                        #[inline(always)]
                        |stage, s| {
                            self.rate(s, stages[stage], &inputs, RK4_WEIGHTS[stage] * h, &mut sums)
                        },
                    );
                }
                Integrator::StickSlip => {
                    // The kick reads the midpoint's feet only (their heights and places): the
                    // mean of the sub-step's first and last, to second order in h (a foot's
                    // path bends by `|r''| h^2 / 8`, 2e-8 m at joint rates of 2 rad/s), without
                    // the midpoint's trig.
                    mid.kin.mean_feet(&now.kin, &end.kin);
                    let legs = [&now.kin, &mid.kin, &end.kin];
                    let kicks = (&mut solver, &mut u_prev, &mut sums, &mut stats);
                    let at = (k, substeps, h);
                    body = self.stick_slip_substep(at, &body, legs, &inputs, kicks);
                }
            }
            cur = 1 - cur;
        }
        debug_assert_eq!(RK4_NODES, [0.0, 0.5, 0.5, 1.0]);
        self.body = body;
        self.solver = solver;
        self.sweeps = stats.0;
        self.unconverged += stats.1;
        self.refined_ticks += u64::from(refined);
        // Exact trig again every `trig::REFRESH_TICKS` ticks: the increments' rounding
        // never outlives that many; in between the last sub-step's legs carry over as they are.
        self.legs = if (self.tick + 1).is_multiple_of(trig::REFRESH_TICKS) {
            LegSample::exact(&self.params, bufs[cur].joints)
        } else {
            bufs[cur]
        };
        self.tick += 1;
        for i in 0..LEGS {
            let imp = Vector3::new(sums.impulse[0][i], sums.impulse[1][i], sums.impulse[2][i]);
            self.foot_force[i] = imp / self.ts;
            self.slip[i] = sums.slip[i] / self.ts;
            self.loaded_ticks[i] = if imp.z > 0.0 {
                self.loaded_ticks[i].saturating_add(1)
            } else {
                0
            };
        }
        let accel = (self.body.v - v_start) / self.ts;
        self.specific_force = self
            .body
            .q
            .inverse_transform_vector(&(accel - self.gravity));
        if self.integrator == Integrator::Rk4 {
            let f_z = self.foot_force.map(|f| f.z);
            let lambda = contact_eigenvalue_bound(&self.params, &self.mobility, &f_z);
            self.stiffness_ratio = self.h * lambda / RK4_REAL_STABILITY_LIMIT;
            if self.stiffness_ratio > 1.0 {
                self.stiff_ticks += 1;
            }
        }
    }

    /// The body's derivative without contact forces: gravity, thrust, the external force and the
    /// gyroscopic term (the drift of the stick-slip step).
    #[inline(always)]
    fn smooth_rate(&self, s: &husky_model::BodyState, inputs: &TickInputs) -> BodyRate {
        let p = &self.params;
        let q = s.q.quaternion();
        let (qx, qy, qz, qw) = (q.i, q.j, q.k, q.w);
        // R e_z, the thrust direction.
        let ez = Vector3::new(
            2.0 * (qx * qz + qw * qy),
            2.0 * (qy * qz - qw * qx),
            1.0 - 2.0 * (qx * qx + qy * qy),
        );
        let force = self.ext_force + ez * inputs.thrust;
        let tau = inputs.thrust_m - s.w.cross(&(p.inertia * s.w));
        BodyRate {
            p: s.v,
            v: self.gravity + force * self.inv_mass,
            q: quaternion_rate(&s.q, &s.w),
            w: p.inertia_inv * tau,
        }
    }

    /// Stick-slip sub-step `k` of the tick from `body`, with the legs `[start, mid, end]` of
    /// the sub-step. Adjacent sub-steps' half drifts are joined (`contact::step` docs): the
    /// first drifts h/2 from the tick's start, the last ends h/2 after its kick, and between
    /// them one drift of h. So the state at a sub-step's start is known only for the first; the
    /// others take their feet's starting velocity (`u_prev`) from the previous kick's
    /// end-of-sub-step prediction.
    #[inline(always)]
    fn stick_slip_substep(
        &self,
        (k, substeps, h): (u32, u32, f64),
        body: &husky_model::BodyState,
        [now, mid, end]: [&Kin; 3],
        inputs: &TickInputs,
        (solver, u_prev, sums, stats): Kicks<'_>,
    ) -> husky_model::BodyState {
        let mut body = *body;
        if k == 0 {
            *u_prev = self.feet_velocity(&body, now);
            body = contact::drift(&body, 0.5 * h, |s| self.smooth_rate(s, inputs));
        }
        let a = self.smooth_rate(&body, inputs);
        let (dv, dw) = self.kick(h, solver, u_prev, [mid, end], &body, &a, sums, stats);
        body.v += dv;
        body.w += dw;
        let span = if k + 1 == substeps { 0.5 * h } else { h };
        contact::drift(&body, span, |s| self.smooth_rate(s, inputs))
    }

    /// Whether the coming tick is a touchdown's (refined when `sim.stick_slip_touchdown_substeps`
    /// asks): a foot above the ground that reaches it within the tick at its present vertical
    /// velocity, one that reached it after the last tick's last kick (below the ground, not
    /// loaded yet, moving down), or one in its first `LOADING_TICKS` ticks after its first
    /// loaded one.
    fn touchdown_ahead(&self) -> bool {
        let s = &self.body;
        let kin = &self.legs.kin;
        let rs = s.q.to_rotation_matrix().into_inner();
        (0..LEGS).any(|i| {
            if (1..=LOADING_TICKS).contains(&self.loaded_ticks[i]) {
                return true;
            }
            let r = kin.foot(i);
            let z = s.p.z + (rs * r).z;
            let vz = s.v.z + (rs * (s.w.cross(&r) + kin.foot_rate(i))).z;
            if z > 0.0 {
                z + vz * self.ts <= 0.0
            } else {
                vz < 0.0 && self.foot_force[i].z == 0.0
            }
        })
    }

    /// The feet's tangential (world x, y) velocities in state `s` with the legs at `kin`.
    #[inline(always)]
    fn feet_velocity(&self, s: &husky_model::BodyState, kin: &Kin) -> [[f64; 2]; LEGS] {
        let rs = s.q.to_rotation_matrix().into_inner();
        let mut out = [[0.0; 2]; LEGS];
        for (i, o) in out.iter_mut().enumerate() {
            let u = s.v + rs * (s.w.cross(&kin.foot(i)) + kin.foot_rate(i));
            *o = [u.x, u.y];
        }
        out
    }

    /// The stick-slip kick at the midpoint state `m` (smooth rate `a` there) of a sub-step, with
    /// the legs `[mid, end]` of that sub-step and `u_prev` the feet's tangential velocities at
    /// its start: sets up each foot ([`FootContact`]), solves, accumulates impulses and slip,
    /// leaves the feet's predicted end-of-sub-step velocities in `u_prev` (the next sub-step's
    /// start) and returns `(dv world, dw body)`.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn kick(
        &self,
        h: f64,
        solver: &mut ContactSolver,
        u_prev: &mut [[f64; 2]; LEGS],
        legs: [&Kin; 2],
        m: &husky_model::BodyState,
        a: &BodyRate,
        sums: &mut TickSums,
        stats: &mut (u32, u64),
    ) -> (Vector3<f64>, Vector3<f64>) {
        if !self.options.contact {
            return (Vector3::zeros(), Vector3::zeros());
        }
        let [mid, end] = legs;
        let mut feet = [FootContact::default(); LEGS];
        let rm = m.q.to_rotation_matrix().into_inner();
        let v_end = m.v + a.v * (0.5 * h);
        let w_end = rm * (m.w + a.w * (0.5 * h));
        for i in 0..LEGS {
            let rho = rm * end.foot(i);
            let u = v_end + w_end.cross(&rho) + rm * end.foot_rate(i);
            let p_mid = m.p + rm * mid.foot(i);
            feet[i] = FootContact {
                rho: rho.into(),
                z: p_mid.z,
                xy: [p_mid.x, p_mid.y],
                u_free: u.into(),
                u_prev: u_prev[i],
            };
        }
        let iw = rm * self.params.inertia_inv * rm.transpose();
        let k = solver.solve(h, &iw, &feet);
        stats.0 += k.sweeps;
        stats.1 += u64::from(!k.converged);
        for i in 0..LEGS {
            let l = k.impulse[i];
            for ax in 0..3 {
                sums.impulse[ax][i] += l[ax];
            }
            if l[2] > 0.0 {
                let (u0, u1) = (feet[i].u_prev, k.u_end[i]);
                // `sqrt`, not `hypot`: speeds of m/s neither overflow nor underflow here.
                let speed = |u: [f64; 2]| (u[0] * u[0] + u[1] * u[1]).sqrt();
                let slip = 0.5 * (speed(u0) + speed([u1[0], u1[1]]));
                sums.slip[i] += h * slip;
            }
            u_prev[i] = [k.u_end[i][0], k.u_end[i][1]];
        }
        (Vector3::from(k.dv), rm.transpose() * Vector3::from(k.dw))
    }

    /// The body's derivative at stage state `s` with the legs at `kin`; accumulates `weight *`
    /// the foot forces (impulse) and slip speeds into `sums`. Plain scalars and arrays of four,
    /// so that the per-foot work vectorises.
    #[inline(always)]
    fn rate(
        &self,
        s: &husky_model::BodyState,
        kin: &Kin,
        inputs: &TickInputs,
        weight: f64,
        sums: &mut TickSums,
    ) -> BodyRate {
        let p = &self.params;
        let q = s.q.quaternion();
        let (qx, qy, qz, qw) = (q.i, q.j, q.k, q.w);
        let (xx, yy, zz) = (qx * qx, qy * qy, qz * qz);
        let (xy, xz, yz) = (qx * qy, qx * qz, qy * qz);
        let (wx, wy, wz) = (qw * qx, qw * qy, qw * qz);
        let rm = [
            [1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy)],
            [2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx)],
            [2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy)],
        ];
        let w = [s.w.x, s.w.y, s.w.z];
        let v = [s.v.x, s.v.y, s.v.z];
        // Thrust along body z is R's third column times the total.
        let mut force = [
            self.ext_force.x + rm[0][2] * inputs.thrust,
            self.ext_force.y + rm[1][2] * inputs.thrust,
            self.ext_force.z + rm[2][2] * inputs.thrust,
        ];
        let mut moment_w = [0.0; 3];
        if self.options.contact {
            // Whole arrays of four feet at a time: four isomorphic lanes for the vectoriser.
            let [rx, ry, rz] = &kin.r;
            let [dx, dy, dz] = &kin.rd;
            let rot = |a: usize, x: &Lanes, y: &Lanes, z: &Lanes| -> Lanes {
                core::array::from_fn(|i| rm[a][0] * x[i] + rm[a][1] * y[i] + rm[a][2] * z[i])
            };
            // u = w x r + r_dot (body frame); foot velocity v + R u (world); foot offset R r.
            let ux: Lanes = core::array::from_fn(|i| w[1] * rz[i] - w[2] * ry[i] + dx[i]);
            let uy: Lanes = core::array::from_fn(|i| w[2] * rx[i] - w[0] * rz[i] + dy[i]);
            let uz: Lanes = core::array::from_fn(|i| w[0] * ry[i] - w[1] * rx[i] + dz[i]);
            let (rwx, rwy, rwz) = (rot(0, rx, ry, rz), rot(1, rx, ry, rz), rot(2, rx, ry, rz));
            let (wux, wuy, wuz) = (
                rot(0, &ux, &uy, &uz),
                rot(1, &ux, &uy, &uz),
                rot(2, &ux, &uy, &uz),
            );
            let vfx: Lanes = core::array::from_fn(|i| v[0] + wux[i]);
            let vfy: Lanes = core::array::from_fn(|i| v[1] + wuy[i]);
            let vfz: Lanes = core::array::from_fn(|i| v[2] + wuz[i]);
            let z: Lanes = core::array::from_fn(|i| s.p.z + rwz[i]);
            let [fx, fy, fz] = self.kernel.force4(&z, &vfx, &vfy, &vfz);
            let sum = |l: &Lanes| (l[0] + l[1]) + (l[2] + l[3]);
            force[0] += sum(&fx);
            force[1] += sum(&fy);
            force[2] += sum(&fz);
            let mx: Lanes = core::array::from_fn(|i| rwy[i] * fz[i] - rwz[i] * fy[i]);
            let my: Lanes = core::array::from_fn(|i| rwz[i] * fx[i] - rwx[i] * fz[i]);
            let mz: Lanes = core::array::from_fn(|i| rwx[i] * fy[i] - rwy[i] * fx[i]);
            moment_w = [sum(&mx), sum(&my), sum(&mz)];
            for (acc, f) in sums.impulse.iter_mut().zip([&fx, &fy, &fz]) {
                *acc = core::array::from_fn(|i| acc[i] + weight * f[i]);
            }
            sums.slip = core::array::from_fn(|i| {
                let slip = (vfx[i] * vfx[i] + vfy[i] * vfy[i]).sqrt();
                sums.slip[i] + if fz[i] > 0.0 { weight * slip } else { 0.0 }
            });
        }
        // tau = R^T m_w + m_thrust - w x I w (body frame)
        let iw = p.inertia * s.w;
        let mut tau = [0.0; 3];
        for (b, t) in tau.iter_mut().enumerate() {
            *t = rm[0][b] * moment_w[0] + rm[1][b] * moment_w[1] + rm[2][b] * moment_w[2];
        }
        let tau = Vector3::new(tau[0], tau[1], tau[2]) + inputs.thrust_m - s.w.cross(&iw);
        BodyRate {
            p: s.v,
            v: self.gravity + Vector3::new(force[0], force[1], force[2]) * self.inv_mass,
            q: quaternion_rate(&s.q, &s.w),
            w: p.inertia_inv * tau,
        }
    }
}
