//! The plant against physics: free fall, torque-free rotation, standing, thrust, friction creep,
//! convergence in the sub-step (issue 2).

mod common;

use approx::assert_abs_diff_eq;
use common::*;
use husky_model::{BodyState, LEGS};
use husky_plant_sim::PlantOptions;
use nalgebra::{UnitQuaternion, Vector3};

#[test]
fn free_fall_matches_half_g_t_squared_to_1e9_over_one_second() {
    let mut plant = plant_with(
        &config(),
        PlantOptions {
            contact: false,
            ..Default::default()
        },
    );
    let p0 = plant.state().p;
    let g = plant.params().g();
    for _ in 0..2000 {
        plant.step(&hold(), &no_thrust());
    }
    let t = plant.time_s();
    assert_abs_diff_eq!(t, 1.0, epsilon = 1e-12);
    let expected = p0 - Vector3::new(0.0, 0.0, 0.5 * g * t * t);
    assert_abs_diff_eq!(plant.state().p, expected, epsilon = 1e-9);
    assert_abs_diff_eq!(plant.state().v.z, -g * t, epsilon = 1e-9);
    // An accelerometer in free fall reads nothing.
    let (_, body, _) = plant.sample();
    assert_abs_diff_eq!(
        Vector3::from(body.specific_force),
        Vector3::zeros(),
        epsilon = 1e-9
    );
}

#[test]
fn torque_free_tumbling_body_conserves_energy_and_world_angular_momentum_over_10s() {
    let options = PlantOptions {
        gravity: false,
        contact: false,
        ..Default::default()
    };
    let mut plant = plant_with(&config(), options);
    let mut s = *plant.state();
    s.w = Vector3::new(0.4, 3.0, -0.7); // near the unstable intermediate axis: a real tumble
    s.q = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
    s.v = Vector3::new(0.1, 0.0, -0.05);
    plant.set_state(s);
    let params = plant.params().clone();
    let (e0, l0) = (plant.energy(), params.angular_momentum_world(plant.state()));
    let mut w_min = f64::INFINITY;
    for _ in 0..20_000 {
        plant.step(&hold(), &no_thrust());
        w_min = w_min.min(plant.state().w.y);
    }
    let (e1, l1) = (plant.energy(), params.angular_momentum_world(plant.state()));
    assert!(((e1 - e0) / e0).abs() < 1e-6, "energy {e0} -> {e1}");
    assert!((l1 - l0).norm() / l0.norm() < 1e-6, "L {l0} -> {l1}");
    assert!(
        w_min < 0.0,
        "the body flipped over its intermediate axis (w_y min {w_min})"
    );
}

#[test]
fn standing_10s_on_four_feet_carries_the_weight_without_drift_or_energy_growth() {
    let mut plant = plant();
    let mg = plant.params().weight();
    let p0 = plant.state().p;
    let mut e_prev = plant.energy();
    for _ in 0..20_000 {
        let (_, _, truth) = plant.step(&hold(), &no_thrust());
        let fz: f64 = truth.foot_force.iter().map(|f| f[2]).sum();
        assert!(
            (fz - mg).abs() < 0.005 * mg,
            "t {}: sum f_z {fz} vs m g {mg}",
            plant.time_s()
        );
        assert_eq!(truth.contact_mask, 0b1111);
        assert!(
            truth.energy <= e_prev + 1e-9,
            "energy grew {e_prev} -> {}",
            truth.energy
        );
        e_prev = truth.energy;
    }
    assert!(
        (plant.state().p - p0).norm() < 1e-3,
        "drift {}",
        plant.state().p - p0
    );
}

#[test]
fn dropped_on_four_feet_settles_losing_energy_every_tick() {
    // The non-trivial version of standing: start 5 mm high with a small roll rate. On the RK4
    // reference, whose ground is a spring, a damper and friction; the stick-slip step's shear
    // springs store energy that depends on the load, so its version of this test bounds each
    // tick's rise by them (`tests/stick_slip.rs`).
    let mut c = config();
    c.sim.integrator = husky_config::Integrator::Rk4;
    let mut plant = plant_with(&c, PlantOptions::default());
    let mg = plant.params().weight();
    let mut s = *plant.state();
    s.p.z += 0.005;
    s.w = Vector3::new(0.2, -0.1, 0.0);
    plant.set_state(s);
    let mut e_prev = plant.energy();
    let mut touched = false;
    for _ in 0..6000 {
        let (_, _, truth) = plant.step(&hold(), &no_thrust());
        // Only the ground damper and friction act on a body whose legs are held: passive.
        assert!(
            truth.energy <= e_prev + 1e-9,
            "t {}: energy grew {e_prev} -> {}",
            plant.time_s(),
            truth.energy
        );
        e_prev = truth.energy;
        touched |= truth.contact_mask != 0;
    }
    assert!(touched);
    let (_, _, truth) = plant.sample();
    let fz: f64 = truth.foot_force.iter().map(|f| f[2]).sum();
    assert!((fz - mg).abs() < 0.005 * mg, "settled: sum f_z {fz}");
    assert!(plant.state().v.norm() < 1e-3 && plant.state().w.norm() < 1e-3);
}

fn lifted_plant() -> husky_plant_sim::Plant {
    let mut plant = plant();
    plant.set_state(BodyState::at_rest(Vector3::new(0.0, 0.0, 2.0)));
    plant
}

#[test]
fn thrust_with_legs_clear_accelerates_at_4t_over_m_minus_g() {
    let mut plant = lifted_plant();
    let (m, g) = (plant.params().mass, plant.params().g());
    let t = 15.0;
    let a = 4.0 * t / m - g; // 7.5 - 9.81: 4 x 2 kgf cannot quite lift 8 kg
    for _ in 0..1000 {
        let (_, body, truth) = plant.step(&hold(), &thrust([t; 4]));
        assert_eq!(truth.contact_mask, 0);
        assert_abs_diff_eq!(
            Vector3::from(body.specific_force),
            Vector3::new(0.0, 0.0, 4.0 * t / m),
            epsilon = 1e-9
        );
    }
    let time = plant.time_s();
    assert_abs_diff_eq!(
        plant.state().v,
        Vector3::new(0.0, 0.0, a * time),
        epsilon = 1e-9
    );
    assert_abs_diff_eq!(
        plant.state().p,
        Vector3::new(0.0, 0.0, 2.0 + 0.5 * a * time * time),
        epsilon = 1e-9
    );
    assert_abs_diff_eq!(plant.state().w, Vector3::zeros(), epsilon = 1e-15);
}

#[test]
fn thrust_difference_gives_the_moment_of_the_thruster_positions() {
    for t in [
        [15.0, 15.0, 10.0, 10.0],
        [15.0, 10.0, 15.0, 10.0],
        [12.0, 3.0, 0.0, 7.0],
    ] {
        let mut plant = lifted_plant();
        let p = plant.params().clone();
        let mut moment = Vector3::zeros();
        for (pt, tj) in p.thruster.iter().zip(t) {
            moment += pt.cross(&Vector3::new(0.0, 0.0, tj));
        }
        plant.step(&hold(), &thrust(t));
        // From rest w x I w starts at zero; over one tick the rate is I^-1 M Ts to second order.
        let w = plant.state().w;
        let measured = p.inertia * w / plant.period_s();
        assert!(
            (measured - moment).norm() < 1e-3 * moment.norm(),
            "{t:?}: {measured} vs {moment}"
        );
    }
    // Single-axis moments keep w on that axis, where the Euler equations are linear: exact.
    let mut plant = lifted_plant();
    let p = plant.params().clone();
    let t = [15.0, 15.0, 10.0, 10.0];
    for _ in 0..100 {
        plant.step(&hold(), &thrust(t));
    }
    let my: f64 = p.thruster.iter().zip(t).map(|(pt, tj)| -pt.x * tj).sum();
    let wy = my / p.inertia[(1, 1)] * plant.time_s();
    assert_abs_diff_eq!(plant.state().w, Vector3::new(0.0, wy, 0.0), epsilon = 1e-12);
}

/// What a standing robot under a steady lateral push does, tick by tick, after it has settled.
#[derive(Debug)]
struct Creep {
    /// Sign flips of a foot's tangential force from one tick to the next.
    force_sign_flips: usize,
    /// Largest tick-to-tick change of a foot's tangential force, relative to it.
    force_jump: f64,
    /// Largest |sum f_t + push| / push.
    sum_error: f64,
    /// Largest ratio of a foot's mean slip speed to the creep speed its force needs.
    slip_excess: f64,
}

impl Creep {
    fn steady(&self) -> bool {
        self.force_sign_flips == 0
            && self.force_jump < 1e-3
            && self.sum_error < 0.01
            && self.slip_excess < 1.1
    }
}

fn creep_under_push(substeps: u32, push: f64) -> Creep {
    let mut c = config();
    c.sim.integrator = husky_config::Integrator::Rk4;
    c.sim.substeps = substeps;
    let mut plant = plant_with(
        &c,
        PlantOptions {
            allow_unstable_substep: true,
            ..Default::default()
        },
    );
    let ground = plant.params().ground;
    plant.set_external_force(Vector3::new(0.0, push, 0.0));
    let mut out = Creep {
        force_sign_flips: 0,
        force_jump: 0.0,
        sum_error: 0.0,
        slip_excess: 0.0,
    };
    let mut prev = [0.0f64; LEGS];
    for k in 0..4000 {
        let (_, _, t) = plant.step(&hold(), &no_thrust());
        if k >= 3000 {
            let mut sum = 0.0;
            for ((&[fx, fy, fz], &slip), &before) in
                t.foot_force.iter().zip(&t.slip_speed).zip(&prev)
            {
                if fy * before <= 0.0 {
                    out.force_sign_flips += 1;
                }
                out.force_jump = out.force_jump.max((fy - before).abs() / fy.abs());
                sum += fy;
                let creep = ground
                    .creep_speed(fx.hypot(fy), fz)
                    .unwrap_or(f64::INFINITY);
                out.slip_excess = out.slip_excess.max(slip / creep);
            }
            out.sum_error = out.sum_error.max((sum + push).abs() / push);
        }
        prev = t.foot_force.map(|f| f[1]);
    }
    out
}

#[test]
fn lateral_push_settles_into_a_steady_creep_without_chatter() {
    // 6 N is 30 % of the Coulomb limit mu_c m g: the feet creep at ~0.26 mm/s.
    let creep = creep_under_push(config().sim.substeps, 6.0);
    assert!(creep.steady(), "{creep:?}");
}

#[test]
fn the_same_creep_check_detects_chatter_above_the_stiffness_bound() {
    // 8 sub-steps (62.5 us) is past the ~35 us bound: the tick-averaged forces still balance the
    // push, but the feet slip several times faster than the creep those forces need.
    let creep = creep_under_push(8, 6.0);
    assert!(!creep.steady(), "{creep:?}");
    assert!(creep.slip_excess > 2.0, "{creep:?}");
}

#[test]
fn halving_the_substep_changes_a_trotting_second_by_less_than_1e5_m() {
    // The RK4 reference (the stick-slip step's convergence: tests/stick_slip.rs).
    let mut c = config();
    c.sim.integrator = husky_config::Integrator::Rk4;
    let mut trot = Trot::new(&c);
    trot.sweep_m = 0.03;
    trot.lift_m = 0.015;
    let run = |substeps: u32| {
        let mut cc = c.clone();
        cc.sim.substeps = substeps;
        let mut plant = plant_with(&cc, PlantOptions::default());
        let mut lifted = 0;
        for k in 0..2000 {
            let (_, _, t) = plant.step(&trot.command(k as f64 * 5e-4), &no_thrust());
            lifted += (t.contact_mask != 0b1111) as u32;
        }
        assert!(lifted > 500, "feet lifted in only {lifted} ticks");
        (plant.state().p, plant.stiff_ticks())
    };
    let ((coarse, _), (fine, fine_stiff)) = (run(c.sim.substeps), run(2 * c.sim.substeps));
    // The reference run stays inside RK4's stability region. (The coarse one touches its edge
    // for a few tens of ticks at the load peaks of this open-loop gait, ratio <= 1.25.)
    assert_eq!(fine_stiff, 0);
    assert!(
        (coarse - fine).norm() < 1e-5,
        "{coarse} vs {fine}: {}",
        (coarse - fine).norm()
    );
    assert!(
        (coarse - c.controller.body_height_m * Vector3::z()).norm() > 1e-3,
        "the body moved"
    );
}
