//! The stick-slip contact step against closed forms: one foot under the CoM of the robot's mass
//! (a block on the compliant ground), held by static friction or sliding by the Stribeck law,
//! and the step's order of convergence.

use husky_config::Config;
use husky_model::contact::{self, ContactSolver, FootContact};
use husky_model::dynamics::{BodyRate, quaternion_rate};
use husky_model::{BodyState, LEGS, Params};
use nalgebra::{Matrix3, Vector3};

/// A block of the robot's mass whose one foot is its CoM, under gravity and a constant
/// horizontal force `push` (N), on the configured ground.
struct Block {
    params: Params,
    solver: ContactSolver,
    push: Vector3<f64>,
    s: BodyState,
}

impl Block {
    fn new(config: &Config, push_x: f64) -> Block {
        let params = Params::from_config(config);
        let solver = ContactSolver::new(&params.ground, params.mass);
        // Settled: the spring carries m g.
        let z = -params.weight() / params.ground.k;
        Block {
            solver,
            push: Vector3::new(push_x, 0.0, 0.0),
            s: BodyState::at_rest(Vector3::new(0.0, 0.0, z)),
            params,
        }
    }

    fn smooth(&self, s: &BodyState) -> BodyRate {
        BodyRate {
            p: s.v,
            v: self.params.gravity + self.push / self.params.mass,
            q: quaternion_rate(&s.q, &s.w),
            w: Vector3::zeros(),
        }
    }

    /// One sub-step of `h`; returns the impulse.
    fn step(&mut self, h: f64) -> [f64; 3] {
        let start = self.s;
        let mut solver = self.solver;
        let mut impulse = [0.0; 3];
        let iw = Matrix3::identity() * 1e-9; // a point: no rotation (no lever arm anyway)
        self.s = contact::step(
            &start,
            h,
            |x| self.smooth(x),
            |m, a| {
                let mut feet = [FootContact {
                    z: 1.0,
                    ..FootContact::default()
                }; LEGS];
                let u = m.v + a.v * (0.5 * h);
                feet[0] = FootContact {
                    rho: [0.0; 3],
                    z: m.p.z,
                    xy: [m.p.x, m.p.y],
                    u_free: u.into(),
                    u_prev: [start.v.x, start.v.y],
                };
                let k = solver.solve(h, &iw, &feet);
                impulse = k.impulse[0];
                (Vector3::from(k.dv), Vector3::zeros())
            },
        );
        self.solver = solver;
        impulse
    }
}

const H: f64 = 0.5e-3 / 2.0;

#[test]
fn a_foot_under_0_9_mu_s_f_n_sticks_and_carries_the_load() {
    let c = Config::defaults();
    let p = Params::from_config(&c);
    let push = 0.9 * p.ground.mu_s * p.weight();
    let mut b = Block::new(&c, push);
    let x0 = b.s.p.x;
    // The push loads the foot's shear spring (overdamped: its slow pole at about k_s / d_s);
    // after 0.5 s it holds still.
    let settle = 2000;
    let n = 8000; // 2 s
    let mut max_v: f64 = 0.0;
    let mut x_settled = x0;
    for k in 0..n {
        let l = b.step(H);
        if k == settle {
            x_settled = b.s.p.x;
        }
        if k < settle {
            continue;
        }
        max_v = max_v.max(b.s.v.x.abs());
        // The ground carries the push and the weight, every sub-step.
        assert!((l[0] / H + push).abs() < 1e-6 * push, "f_x {}", l[0] / H);
        // (The discrete equilibrium is g h^2 / 8 lower than the continuous one: the half-step
        // drift before the kick; the 8e-4 N of difference rings down.)
        assert!(
            (l[2] / H - p.weight()).abs() < 2e-5 * p.weight(),
            "{}",
            l[2] / H
        );
    }
    let creep = (b.s.p.x - x_settled).abs() / ((n - settle) as f64 * H);
    assert!(creep < 1e-6, "mean creep {creep:e} m/s");
    assert!(max_v < 1e-6, "max |v_x| {max_v:e} m/s");
    // Held where the spring carries the push: the static deflection push / (k_s f_n), k_s per
    // newton of the normal load.
    let deflection = b.s.p.x - x0;
    let closed = push / (p.ground.k_shear * p.weight());
    assert!(
        (deflection - closed).abs() < 1e-4 * closed,
        "deflection {deflection:e} vs {closed:e}"
    );
    // The smoothed law of the RK4 reference carries the same load by creeping at eps atanh(0.9).
    let smoothed = p.ground.creep_speed(push, p.weight()).unwrap();
    assert!(smoothed > 1e-3, "{smoothed}");
}

/// `m dv/dt = F - s(v) m g - mu_v v` from `v0` for `duration` s, by RK4 at 1 us: the law's
/// sliding rate.
fn law_velocity(p: &Params, push: f64, v0: f64, duration: f64) -> f64 {
    let (m, n) = (p.mass, p.weight());
    let g = &p.ground;
    let a = |v: f64| (push - g.stribeck(v) * n - g.mu_v * v) / m;
    let dt = 1e-6;
    let mut v = v0;
    for _ in 0..(duration / dt).round() as usize {
        let k1 = a(v);
        let k2 = a(v + 0.5 * dt * k1);
        let k3 = a(v + 0.5 * dt * k2);
        let k4 = a(v + dt * k3);
        v += dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
    }
    v
}

#[test]
fn a_foot_under_1_1_mu_s_f_n_slides_at_the_rate_of_the_stribeck_law() {
    let c = Config::defaults();
    let p = Params::from_config(&c);
    let push = 1.1 * p.ground.mu_s * p.weight();
    let checkpoints = [0.05, 0.1, 0.2, 0.4];
    // Relative velocity errors at the checkpoints (s after the slide began) for sub-step h,
    // against the law from the state where it began: the shear spring first loads until its
    // force reaches the static limit (a few ms), then the foot slides by the law.
    let errors = |h: f64| -> Vec<f64> {
        let mut b = Block::new(&c, push);
        let mut t = 0.0;
        let v_start = loop {
            let v_prev = b.s.v.x;
            let l = b.step(h);
            t += h;
            let coulomb = l[0] + h * p.ground.mu_v * b.s.v.x;
            if coulomb.abs() >= p.ground.stribeck(v_prev) * l[2] * (1.0 - 1e-9) {
                break b.s.v.x;
            }
            assert!(t < 0.05, "no slide within 50 ms");
        };
        let t_start = t;
        let mut out = Vec::new();
        for &checkpoint in &checkpoints {
            while t - t_start < checkpoint - 1e-12 {
                b.step(h);
                t += h;
            }
            let law = law_velocity(&p, push, v_start, t - t_start);
            out.push((b.s.v.x - law).abs() / law);
        }
        // Far past the Stribeck drop (v_s = 0.02 m/s): the friction is Coulomb's, it slides on.
        assert!(b.s.v.x > 10.0 * p.ground.v_s, "{}", b.s.v.x);
        out
    };
    let (coarse, fine) = (errors(H), errors(H / 4.0));
    eprintln!("h {H}: {coarse:?}\nh {}: {fine:?}", H / 4.0);
    for (c, f) in coarse.iter().zip(&fine) {
        // First order in h (the lagged Stribeck coefficient): under 0.5 % at 250 us, a quarter
        // of it at a quarter of the step.
        assert!(*c < 5e-3, "{coarse:?}");
        assert!(*f < 0.35 * c, "{coarse:?} vs {fine:?}");
    }
}

/// A block launched at 0.3 m/s under a push of half the Coulomb force: it slides, decelerates
/// through the Stribeck peak and sticks. Position after 0.5 s for sub-step `h`.
fn launch(h: f64) -> f64 {
    let c = Config::defaults();
    let p = Params::from_config(&c);
    let mut b = Block::new(&c, 0.5 * p.ground.mu_c * p.weight());
    b.s.v.x = -0.3;
    let n = (0.5 / h).round() as usize;
    for _ in 0..n {
        b.step(h);
    }
    // Stuck: what still moves is the shear spring's ring-down (overdamped, its slow pole near
    // k_s / d_s = 20 /s), under the creep bound.
    assert!(b.s.v.x.abs() < 1e-6, "stuck at the end: {}", b.s.v.x);
    b.s.p.x
}

#[test]
fn stick_after_slide_converges_at_first_order() {
    let reference = launch(0.5e-3 / 256.0);
    // From the default sub-step (250 us, two per tick) down: at one sub-step per tick (500 us)
    // the shear spring's stick is not yet resolved (the first halving from there: order 0.4).
    let hs = [0.25e-3, 0.125e-3, 0.0625e-3, 0.03125e-3];
    let err: Vec<f64> = hs.iter().map(|&h| (launch(h) - reference).abs()).collect();
    eprintln!("errors {err:?}");
    for w in err.windows(2) {
        let order = (w[0] / w[1]).log2();
        assert!(
            (0.8..1.3).contains(&order),
            "observed order {order} (errors {err:?})"
        );
    }
    assert!(err[0] < 1e-4, "{err:?}");
}

/// Kicks of four feet in contact under the robot's mass and inertia, one of them dragged fast
/// enough to slide: the impulses satisfy every condition of the law, checked here from the kick's
/// own end velocities. The first kick, cold, to the sweeps' tolerance; the second, warm-started
/// with the same feet, by the exact solve of the modes (after one sweep), to the settling of the
/// normal impulse that scales the shear damper (1e-6 of it). And the same with the rigid stick
/// (`shear_stiffness_1_m = 0`), whose stuck feet do not move at all.
#[test]
fn kicks_of_four_feet_meet_the_stick_and_slide_conditions() {
    for rigid in [false, true] {
        let mut c = Config::defaults();
        if rigid {
            c.ground.shear_stiffness_1_m = 0.0;
        }
        four_feet_kicks(&c, rigid);
    }
}

fn four_feet_kicks(c: &Config, rigid: bool) {
    let p = Params::from_config(c);
    let g = p.ground;
    let mut solver = ContactSolver::new(&g, p.mass);
    let h = H;
    let iw = p.inertia_inv;
    let z = -p.weight() / (4.0 * g.k);
    let rho = [
        [0.175, 0.12, -0.47],
        [0.175, -0.12, -0.47],
        [-0.175, 0.12, -0.47],
        [-0.175, -0.12, -0.47],
    ];
    // Feet 0-2 nearly at rest, foot 3 dragged at 0.2 m/s.
    let u_free = [
        [1e-4, -2e-4, -1e-3],
        [-1e-4, 0.0, -1e-3],
        [2e-4, 1e-4, -1e-3],
        [0.2, -0.05, -1e-3],
    ];
    let feet: [FootContact; LEGS] = core::array::from_fn(|i| FootContact {
        rho: rho[i],
        z,
        xy: [rho[i][0], rho[i][1]],
        u_free: u_free[i],
        u_prev: [u_free[i][0], u_free[i][1]],
    });
    for (kick, tolerance) in [(0, 1e-4), (1, 1e-6)] {
        let k = solver.solve(h, &iw, &feet);
        assert!(k.converged);
        if kick == 1 && !rigid {
            assert!(
                k.sweeps <= 1,
                "the warm kick: one sweep, then the exact solve"
            );
        }
        let mut total = [0.0; 3];
        let (mut stuck, mut sliding) = (0, 0);
        for i in 0..LEGS {
            let (l, u) = (k.impulse[i], k.u_end[i]);
            let ln = h * (-g.k * z - g.d * u[2]);
            assert!(
                (l[2] - ln.max(0.0)).abs() < tolerance * ln.abs(),
                "kick {kick} foot {i}: {l:?} {ln}"
            );
            for a in 0..2 {
                let beta = g.stribeck(feet[i].u_prev[a]) * l[2];
                let coulomb = l[a] + h * g.mu_v * u[a];
                if rigid && coulomb.abs() < beta * (1.0 - tolerance) {
                    // Rigidly stuck: it does not move (to the sweeps' tolerance).
                    assert!(
                        u[a].abs() < 1e-8,
                        "rigid kick {kick} foot {i} axis {a}: {}",
                        u[a]
                    );
                    stuck += 1;
                } else if coulomb.abs() < beta * (1.0 - tolerance) {
                    // Stuck (where it stuck: no deflection): the shear damper carries it.
                    // To the exact solve's acceptance of its linearised damper (1e-5 of the
                    // bound, `contact/compliant.rs`) at least.
                    let held = l[2] * (-g.d_shear * u[a]) - h * g.mu_v * u[a];
                    assert!(
                        (l[a] - held).abs() < tolerance.max(1.5e-5) * beta,
                        "kick {kick} foot {i} axis {a}: {} vs {held}",
                        l[a]
                    );
                    stuck += 1;
                } else {
                    // Sliding: at the bound, against the slip.
                    assert!(
                        (coulomb.abs() - beta).abs() < tolerance * beta,
                        "kick {kick} foot {i} axis {a}"
                    );
                    assert!(coulomb * u[a] < 0.0, "kick {kick} foot {i} axis {a}");
                    sliding += 1;
                }
            }
            for ax in 0..3 {
                total[ax] += l[ax];
            }
        }
        // With the shear springs the three nearly still feet stick and the dragged one slides.
        // Rigidly, three stuck feet cannot meet free velocities that differ by 1e-4 m/s on one
        // rigid body: measured, 2 axes stick and 6 slide at the bound (the fight that the
        // shear spring removes, docs/contact.md).
        let (min_stuck, min_sliding) = if rigid { (1, 2) } else { (6, 1) };
        assert!(
            stuck >= min_stuck && sliding >= min_sliding,
            "rigid {rigid}: stuck {stuck}, sliding {sliding}"
        );
        // The body takes the impulses' sum.
        for ax in 0..3 {
            assert!(
                (k.dv[ax] - total[ax] / p.mass).abs() < 1e-9 * total[ax].abs() / p.mass + 1e-15,
                "kick {kick} axis {ax}: {} vs {}",
                k.dv[ax],
                total[ax] / p.mass
            );
        }
    }
}
