//! The plant on the stick-slip contact step (`sim.integrator = "stick-slip"`, issue 19): stick
//! under a push, slide beyond the static limit, energy on frictionless undamped ground and with
//! damping and friction, rest on stiff grounds, convergence, and its agreement with RK4.

mod common;

use common::*;
use husky_config::{Config, Integrator};
use husky_model::{BodyState, LEGS};
use husky_plant_sim::{Plant, PlantError, PlantOptions};
use nalgebra::Vector3;

fn stick_slip_config() -> Config {
    let mut c = config();
    c.sim.integrator = Integrator::StickSlip;
    c
}

fn stick_slip_plant(c: &Config) -> Plant {
    plant_with(c, PlantOptions::default())
}

/// Ground of stiffness `k` with the damping scaled to keep the default damping ratio.
fn stiff(mut c: Config, k: f64) -> Config {
    let k0 = c.ground.stiffness_n_m;
    c.ground.damping_n_s_m *= (k / k0).sqrt();
    c.ground.stiffness_n_m = k;
    c
}

/// Largest horizontal speed of a foot over `ticks` ticks under a lateral push `push` (N) at
/// the CoM, after 4 s of settling (on the stick-slip step the push first shifts the load to one
/// side, and the unloading feet slip at their limit until the roll settles: 5 mm in the first
/// 2 s, still by 4 s).
fn feet_speed_under_push(c: &Config, push: f64, ticks: usize) -> (f64, Plant) {
    let mut plant = plant_with(c, PlantOptions::default());
    plant.set_external_force(Vector3::new(0.0, push, 0.0));
    for _ in 0..8000 {
        plant.step(&hold(), &no_thrust());
    }
    let f0 = plant.foot_positions();
    for _ in 0..ticks {
        plant.step(&hold(), &no_thrust());
    }
    let f1 = plant.foot_positions();
    let t = ticks as f64 * plant.period_s();
    let speed = (0..LEGS)
        .map(|i| (f1[i] - f0[i]).xy().norm())
        .fold(0.0, f64::max)
        / t;
    (speed, plant)
}

// The stick test of issue 19 on one loaded foot (0.9 and 1.1 mu_s f_n) is in
// `model/tests/contact.rs`: on four feet a lateral push at the CoM tips this robot over before
// it slides (its feet are 0.24 m apart under a CoM 0.48 m high: the light side unloads at
// ~0.65 mu_s m g). Here the whole robot under half the static limit.
#[test]
fn a_push_of_half_mu_s_m_g_is_held_by_static_friction_without_creep() {
    let c = stick_slip_config();
    let p = husky_model::Params::from_config(&c);
    let push = 0.5 * p.ground.mu_s * p.weight();
    let (speed, plant) = feet_speed_under_push(&c, push, 4000);
    eprintln!("stick-slip: feet creep at {speed:e} m/s");
    assert!(speed < 1e-6, "feet creep at {speed:e} m/s");
    // The feet carry the push (the tick-averaged forces balance it).
    let (_, _, truth) = plant.sample();
    let fy: f64 = truth.foot_force.iter().map(|f| f[1]).sum();
    assert!(
        (fy + push).abs() < 1e-3 * push,
        "sum f_y {fy} vs push {push}"
    );
    assert!(plant.state().v.norm() < 1e-6, "{}", plant.state().v);
    // The RK4 reference's smoothed law carries the same push by creeping.
    let mut rk4 = config();
    rk4.sim.integrator = Integrator::Rk4;
    let (creep, _) = feet_speed_under_push(&rk4, push, 1000);
    eprintln!("rk4: feet creep at {creep:e} m/s");
    assert!(creep > 1e-4, "RK4 reference creeps at {creep:e} m/s");
}

fn frictionless_undamped(mut c: Config) -> Config {
    c.ground.damping_n_s_m = 0.0;
    c.ground.mu_coulomb = 0.0;
    c.ground.mu_static = 0.0;
    c.ground.mu_viscous_n_s_m = 0.0;
    c
}

/// Dropped 3 cm with a roll and pitch rate and a sideways speed, legs held.
fn drop(plant: &mut Plant) {
    let mut s = *plant.state();
    s.p.z += 0.03;
    s.v = Vector3::new(0.05, -0.03, 0.0);
    s.w = Vector3::new(0.6, -0.4, 0.2);
    plant.set_state(s);
}

/// Largest |E - E0| over 10 s of a dropped body on frictionless undamped ground of stiffness
/// `k`, relative to the bouncing energy (E0 minus the energy at rest), at `substeps`.
fn bounce_energy_error(k: f64, substeps: u32) -> f64 {
    let mut c = frictionless_undamped(stiff(stick_slip_config(), k));
    c.sim.stick_slip_substeps = substeps;
    let mut plant = stick_slip_plant(&c);
    let rest = plant.energy();
    drop(&mut plant);
    let e0 = plant.energy();
    let mut worst: f64 = 0.0;
    let mut contacts = 0;
    for _ in 0..20_000 {
        let (_, _, t) = plant.step(&hold(), &no_thrust());
        worst = worst.max((t.energy - e0).abs());
        contacts += (t.contact_mask != 0) as u32;
    }
    assert!(
        contacts > 500,
        "k {k}: it bounced ({contacts} ticks in contact)"
    );
    worst / (e0 - rest)
}

#[test]
fn frictionless_undamped_bouncing_keeps_its_energy_within_2_percent_over_10_s() {
    // On the default ground: within 2 % of the bouncing energy at two sub-steps a tick (the
    // default before 2026-12-25), and the error shrinks faster than the step (measured 1.2 %,
    // 0.45 %, 0.12 %; before the plant joined its sub-steps' half drifts 1.5 %, 0.42 %, 0.12 %).
    let errors: Vec<f64> = [2, 4, 8]
        .iter()
        .map(|&n| bounce_energy_error(1e4, n))
        .collect();
    eprintln!("k 1e4: relative energy error at 2, 4, 8 sub-steps {errors:?}");
    assert!(errors[0] < 0.02, "{errors:?}");
    assert!(
        errors[1] < 0.5 * errors[0] && errors[2] < 0.5 * errors[1],
        "{errors:?}"
    );
    // At the default, one sub-step a tick and two in a touchdown's and the three ticks after,
    // the sub-step changes while the springs are compressed, which a leapfrog's energy does not
    // come through exactly: within 25 % (measured 16.8 %; one sub-step everywhere 4.5 %, two
    // sub-steps with four at touchdowns 2.1 %). On damped ground the default loses energy every
    // tick (`with_damping_the_energy_never_rises`); docs/contact.md, "Known limits".
    let default = bounce_energy_error(1e4, 1);
    eprintln!("k 1e4: relative energy error at the default sub-steps {default}");
    assert!(default < 0.25, "{default}");
    // On undamped ground of 1e6 N/m the explicit contact set (a touchdown is found at the next
    // midpoint, up to v h deep) does not keep the energy at few sub-steps: measured 176 %, 5.6 %
    // and 0.29 % at 2, 8 and 32 (87 %, 11 % and 0.8 % before the joined half drifts). Not a bound, and not smooth in the step either: after 10 s of
    // bounces the error depends on where each touchdown falls between two midpoints, so one
    // rounding's difference moves it (the kick before its Newton step and block solve measured
    // 71 %, 27 %, 7.5 %, 4.0 % and 0.24 % at 2, 4, 8, 16, 32: no halving from 8 to 16). What
    // holds is the method's order: each quadrupling of the sub-steps cuts the error by four.
    let errors: Vec<f64> = [2, 8, 32]
        .iter()
        .map(|&n| bounce_energy_error(1e6, n))
        .collect();
    eprintln!("k 1e6: relative energy error at 2, 8, 32 sub-steps {errors:?}");
    assert!(
        errors[1] < 0.25 * errors[0] && errors[2] < 0.25 * errors[1],
        "{errors:?}"
    );
}

#[test]
fn with_damping_the_energy_never_rises() {
    let base = stick_slip_config();
    let mut damped_only = frictionless_undamped(base.clone());
    damped_only.ground.damping_n_s_m = base.ground.damping_n_s_m;
    for (name, c) in [
        ("damping, no friction", damped_only),
        ("damping and friction", base.clone()),
    ] {
        let mut plant = stick_slip_plant(&c);
        drop(&mut plant);
        let mut e_prev = plant.energy();
        let e0 = e_prev;
        for k in 0..6000 {
            let (_, _, t) = plant.step(&hold(), &no_thrust());
            assert!(
                t.energy <= e_prev + 1e-12 * e0.abs(),
                "{name}: tick {k}: energy rose {e_prev} -> {}",
                t.energy
            );
            e_prev = t.energy;
        }
    }
    // On stiffer ground a touchdown between two midpoints is found one sub-step late (the contact
    // set is explicit), which can show as a rise of O(k (v h)^2) in that tick (measured 7e-7 J
    // at 1e5, 7e-5 J at 1e6 N/m at two sub-steps; 5.4e-7 and 2.4e-5 J at the default); never
    // more than 1e-4 of what the run loses.
    for k in [1e5, 1e6] {
        let mut plant = stick_slip_plant(&stiff(base.clone(), k));
        drop(&mut plant);
        let e0 = plant.energy();
        let (mut max_rise, mut e_prev, mut e_max): (f64, f64, f64) = (0.0, e0, f64::MIN);
        for _ in 0..6000 {
            let e = plant.step(&hold(), &no_thrust()).2.energy;
            max_rise = max_rise.max(e - e_prev);
            e_max = e_max.max(e);
            e_prev = e;
        }
        eprintln!(
            "k {k}: largest rise in a tick {max_rise:e} J, lost {} J",
            e0 - e_prev
        );
        assert!(e_max <= e0 + 1e-4, "k {k}: {e_max} above the start {e0}");
        assert!(max_rise < 1e-4 * (e0 - e_prev), "k {k}: rise {max_rise:e}");
    }
}

#[test]
fn settling_on_four_feet_its_energy_rises_only_by_what_the_shear_springs_allow() {
    // Physics.rs's drop on the RK4 reference (5 mm high, rolling), here at the default sub-steps.
    // A shear spring per newton of load stores `f_n kappa d^2 / 2` at deflection `d <= mu_s /
    // kappa`, so a load change of `df` under a deflected foot can add up to `df mu_s^2 / (2
    // kappa)` (docs/contact.md, "Known limits"): every tick's rise must stay within that, summed
    // over the feet (measured: at most 0.24 of it, the largest rise 1.1e-8 J).
    let c = stick_slip_config();
    let mut plant = stick_slip_plant(&c);
    let mu_s = plant.params().ground.mu_s;
    let per_newton = mu_s * mu_s / (2.0 * c.ground.shear_stiffness_1_m);
    let mg = plant.params().weight();
    let mut s = *plant.state();
    s.p.z += 0.005;
    s.w = Vector3::new(0.2, -0.1, 0.0);
    plant.set_state(s);
    let e0 = plant.energy();
    let mut e_prev = e0;
    let mut f_prev = plant.sample().2.foot_force.map(|f| f[2]);
    let (mut rises, mut worst) = (0u32, 0.0f64);
    for k in 0..6000 {
        let (_, _, t) = plant.step(&hold(), &no_thrust());
        let f = t.foot_force.map(|f| f[2]);
        let df: f64 = (0..LEGS).map(|i| (f[i] - f_prev[i]).abs()).sum();
        let rise = t.energy - e_prev;
        if rise > 1e-12 * e0.abs() {
            rises += 1;
            worst = worst.max(rise / (df * per_newton));
            assert!(
                rise <= df * per_newton,
                "tick {k}: energy rose {rise:e} J, the shear springs allow {:e} J",
                df * per_newton
            );
        }
        e_prev = t.energy;
        f_prev = f;
    }
    eprintln!("{rises} ticks rose, the largest by {worst} of what the shear springs allow");
    assert!(e_prev < e0, "{e0} -> {e_prev}");
    let fz: f64 = f_prev.iter().sum();
    assert!((fz - mg).abs() < 0.005 * mg, "settled: sum f_z {fz}");
    assert!(plant.state().v.norm() < 1e-3 && plant.state().w.norm() < 1e-3);
}

#[test]
fn with_friction_on_an_undamped_ground_the_energy_ends_below_its_start() {
    // Without the damper the normal springs ring and Verlet's bounded energy error shows tick by
    // tick (the frictionless test's bound); friction only takes energy away over the run.
    let mut c = stick_slip_config();
    c.ground.damping_n_s_m = 0.0;
    let mut plant = stick_slip_plant(&c);
    drop(&mut plant);
    let e0 = plant.energy();
    let mut e = e0;
    for _ in 0..6000 {
        e = plant.step(&hold(), &no_thrust()).2.energy;
    }
    assert!(e < e0, "{e0} -> {e}");
}

#[test]
fn at_rest_on_1e4_to_1e6_n_m_the_plant_is_stable_without_energy_growth_over_60_s() {
    for k in [1e4, 1e5, 1e6] {
        let c = stiff(stick_slip_config(), k);
        let mut plant = stick_slip_plant(&c);
        // Not quite at rest: 1 mm high and rolling, so there is something to settle.
        let mut s = *plant.state();
        s.p.z += 1e-3;
        s.w = Vector3::new(0.05, 0.0, 0.0);
        plant.set_state(s);
        let e0 = plant.energy();
        let mut e1 = e0;
        let mut max_late = f64::NEG_INFINITY;
        let mut max_rise: f64 = 0.0;
        let mut e_prev = e0;
        for t in 0..120_000 {
            let (_, _, tr) = plant.step(&hold(), &no_thrust());
            max_rise = max_rise.max(tr.energy - e_prev);
            e_prev = tr.energy;
            if t == 2000 {
                e1 = tr.energy;
            }
            if t > 2000 {
                max_late = max_late.max(tr.energy);
            }
        }
        eprintln!("k {k}: largest rise in one tick {max_rise:e} J");
        assert!(e1 < e0, "k {k}: {e0} -> {e1}");
        assert!(
            max_late <= e1 + 1e-12 * e1.abs(),
            "k {k}: grew to {max_late} from {e1}"
        );
        assert!(plant.state().v.norm() < 1e-9 && plant.state().w.norm() < 1e-9);
        let (_, _, t) = plant.sample();
        let fz: f64 = t.foot_force.iter().map(|f| f[2]).sum();
        let mg = plant.params().weight();
        assert!((fz - mg).abs() < 1e-9 * mg, "k {k}: {fz} vs {mg}");
    }
}

#[test]
fn a_trotting_second_converges_at_first_order_in_the_substep() {
    let c = stick_slip_config();
    // A trot whose feet stay inside their static limit: at 3 cm of sweep and 1.5 cm of lift a
    // foot reaches its limit near 0.6 s and slides 20 um or not depending on the sub-step (the
    // same way only from 96 sub-steps on), a threshold that hides the order of the smooth parts.
    let mut trot = Trot::new(&c);
    trot.sweep_m = 0.02;
    trot.lift_m = 0.01;
    let run = |substeps: u32| {
        let mut cc = c.clone();
        cc.sim.stick_slip_substeps = substeps;
        let mut plant = stick_slip_plant(&cc);
        for k in 0..2000 {
            plant.step(&trot.command(k as f64 * 5e-4), &no_thrust());
        }
        assert!(
            plant.unconverged_kicks() < 100,
            "{}",
            plant.unconverged_kicks()
        );
        let s: BodyState = *plant.state();
        s.p
    };
    let reference = run(512);
    let err: Vec<f64> = [2, 4, 8, 16, 32, 64]
        .iter()
        .map(|&n| (run(n) - reference).norm())
        .collect();
    eprintln!("trot errors {err:?}");
    // Every halving helps, and over the range (2 -> 64 sub-steps) the observed order is at least
    // about the claimed first (measured 0.91: 4.6e-5 to 2.0e-6 m; 1.26 over 2 -> 16; touchdowns
    // found at midpoints make single halvings irregular, and from 32 sub-steps on the errors sit
    // at 2-3e-6 m). Before the plant joined its sub-steps' half drifts: 1.27, 1.6e-4 to 2.0e-6 m
    // (the coarse steps got closer to the reference, the floor stayed).
    for w in err.windows(2) {
        assert!(w[1] < w[0], "{err:?}");
    }
    let order = (err[0] / err[5]).log2() / 5.0;
    assert!(order > 0.9, "observed order {order} (errors {err:?})");
    assert!(err[0] < 1e-3, "{err:?}");
}

#[test]
fn refuses_a_substep_too_long_for_the_ground_spring() {
    let mut c = stiff(stick_slip_config(), 1e8);
    c.sim.stick_slip_substeps = 1;
    match Plant::new(&c) {
        Err(PlantError::ContactSubstepTooLong {
            substeps,
            min_substeps,
            ..
        }) => {
            assert_eq!(substeps, 1);
            assert!(min_substeps > 1);
        }
        other => panic!("expected ContactSubstepTooLong, got {other:?}"),
    }
    // k = 1e6 N/m at one sub-step per tick is fine, and so is the RK4 key's 12 here.
    let mut c = stiff(stick_slip_config(), 1e6);
    c.sim.stick_slip_substeps = 1;
    c.sim.substeps = 12;
    assert!(Plant::new(&c).is_ok());
}

#[test]
fn the_ticks_in_which_a_foot_touches_down_are_refined_and_few_others() {
    // The default: one sub-step a tick, two in the ticks a foot touches down in and the three
    // after its first loaded one (`sim.stick_slip_touchdown_substeps`, docs/contact.md).
    let c = stick_slip_config();
    assert_eq!(c.sim.stick_slip_substeps, 1);
    assert_eq!(c.sim.stick_slip_touchdown_substeps, 2);
    let trot = Trot::new(&c);
    let mut plant = stick_slip_plant(&c);
    assert_eq!(plant.touchdown_substeps(), Some(2));
    let ticks = 8000;
    let mut loaded = [true; LEGS];
    let (mut touchdowns, mut missed, mut after, mut reloads) = (0u64, 0u64, 0u64, 0u64);
    let mut since: [Option<u64>; LEGS] = [None; LEGS];
    // Above the ground at the start of the last tick (a touchdown after that tick's kick is
    // only loaded in this one).
    let mut above_before = [false; LEGS];
    for k in 0..ticks {
        let before = plant.refined_ticks();
        let z0 = plant.foot_positions().map(|p| p.z);
        let (_, _, t) = plant.step(&trot.command(k as f64 * 5e-4), &no_thrust());
        let refined = plant.refined_ticks() > before;
        for i in 0..LEGS {
            let now = t.foot_force[i][2] > 0.0;
            let from_above = z0[i] > 0.0 || above_before[i];
            above_before[i] = z0[i] > 0.0;
            if now && !loaded[i] && !from_above {
                // A lifting foot still in the ground whose damper let go of it for a tick and
                // takes a fraction of a newton again: not a touchdown, not refined.
                reloads += 1;
            } else if now && !loaded[i] {
                touchdowns += 1;
                missed += u64::from(!refined);
                since[i] = Some(0);
            } else if let Some(n) = since[i] {
                // The three ticks after the first loaded one, while the foot stays loaded.
                if now && n < 3 {
                    after += u64::from(!refined);
                    since[i] = Some(n + 1);
                } else {
                    since[i] = None;
                }
            }
            loaded[i] = now;
        }
    }
    let refined = plant.refined_ticks();
    eprintln!(
        "{touchdowns} touchdowns in {ticks} ticks, {refined} ticks refined; \
         touchdown ticks not refined {missed}, of the three after {after}; {reloads} reloads"
    );
    assert!(touchdowns >= 20, "{touchdowns} touchdowns");
    assert_eq!(missed, 0, "touchdown ticks advanced in one sub-step");
    assert_eq!(after, 0, "loading ticks advanced in one sub-step");
    // Each touchdown refines its tick and the three after, and one predicted to land a tick
    // before it does (it touched after the refined tick's last kick) one more; a reload's
    // first loaded ticks count as a touchdown's three (measured: 144 ticks for 28 touchdowns
    // and 10 reloads).
    assert!(
        refined <= 5 * touchdowns + 3 * reloads,
        "{refined} refined ticks for {touchdowns} touchdowns and {reloads} reloads"
    );
    // Without the key nothing is refined.
    let mut plain = c.clone();
    plain.sim.stick_slip_touchdown_substeps = 0;
    let mut plant = stick_slip_plant(&plain);
    assert_eq!(plant.touchdown_substeps(), None);
    for k in 0..2000 {
        plant.step(&trot.command(k as f64 * 5e-4), &no_thrust());
    }
    assert_eq!(plant.refined_ticks(), 0);
}
