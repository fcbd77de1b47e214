//! The plant as a component: start-up, the stiffness check, outputs, drives, determinism.

mod common;

use approx::assert_abs_diff_eq;
use common::*;
use husky_model::{JOINTS, LEGS};
use husky_plant_sim::{PlantError, PlantOptions};
use ipc_types::{Message, Source, body_valid, drive_status};
use nalgebra::Vector3;

#[test]
fn starts_standing_on_four_feet_settled() {
    for integrator in [
        husky_config::Integrator::Rk4,
        husky_config::Integrator::StickSlip,
    ] {
        let mut c = config();
        c.sim.integrator = integrator;
        starts_settled(&c);
    }
}

fn starts_settled(c: &husky_config::Config) {
    let plant = plant_with(c, PlantOptions::default());
    let p = plant.params();
    // The stick-slip step's springs act at the sub-step's midpoint, g h^2 / 8 below the start.
    let h = plant.substep_s();
    let sag = match c.sim.integrator {
        husky_config::Integrator::Rk4 => 0.0,
        husky_config::Integrator::StickSlip => p.g() * h * h / 8.0,
    };
    let depth = p.weight() / (4.0 * p.ground.k) - sag;
    let (joints, body, truth) = plant.sample();
    let fz: f64 = truth.foot_force.iter().map(|f| f[2]).sum();
    assert_abs_diff_eq!(fz, 4.0 * p.ground.k * depth, epsilon = 1e-9);
    assert_eq!(truth.contact_mask, 0b1111);
    for i in 0..LEGS {
        assert_abs_diff_eq!(truth.foot_force[i][2], p.ground.k * depth, epsilon = 1e-9);
        // Each foot m g / (4 k) deep (less the sag), straight below its hip.
        assert_abs_diff_eq!(truth.foot_position[i][2], -depth, epsilon = 1e-12);
        assert_abs_diff_eq!(truth.foot_position[i][0], p.hip[i].x, epsilon = 1e-12);
    }
    assert_abs_diff_eq!(
        body.position[2],
        c.controller.body_height_m - depth,
        epsilon = 1e-12
    );
    assert_abs_diff_eq!(
        Vector3::from(body.specific_force),
        Vector3::new(0.0, 0.0, 4.0 * p.ground.k * depth / p.mass),
        epsilon = 1e-9
    );
    assert_eq!(body.valid, body_valid::ALL);
    joints.validate().unwrap();
    body.validate().unwrap();
    truth.validate().unwrap();
    // Nothing moves over ticks of holding (to the contact solver's tolerance), and no tick is
    // refined: feet that start loaded are not touching down (the finer sub-step's sag is not
    // the equilibrium's).
    let mut plant = plant;
    let tolerance = husky_model::contact::DEFAULT_TOLERANCE_M_S;
    for k in 0..10 {
        plant.step(&hold(), &no_thrust());
        assert!(
            plant.state().v.norm() < tolerance,
            "tick {k}: {}",
            plant.state().v
        );
    }
    assert_eq!(plant.refined_ticks(), 0);
}

#[test]
fn refuses_a_substep_above_the_friction_stiffness_bound() {
    let mut c = config();
    c.sim.integrator = husky_config::Integrator::Rk4;
    c.sim.substeps = 12; // 41.7 us, the bound at the 0.48 m stance is ~35 us
    match husky_plant_sim::Plant::new(&c) {
        Err(PlantError::SubstepTooLong {
            substeps,
            min_substeps,
            bound_us,
            ..
        }) => {
            assert_eq!(substeps, 12);
            assert_eq!(min_substeps, 15);
            assert!(bound_us > 30.0 && bound_us < 40.0);
        }
        other => panic!("expected SubstepTooLong, got {other:?}"),
    }
    let msg = husky_plant_sim::Plant::new(&c).unwrap_err().to_string();
    assert!(
        msg.contains("sim.substeps = 12") && msg.contains("at least 15"),
        "{msg}"
    );
    // Explicitly allowed, or with contact off (no friction), it builds.
    plant_with(
        &c,
        PlantOptions {
            allow_unstable_substep: true,
            ..Default::default()
        },
    );
    plant_with(
        &c,
        PlantOptions {
            contact: false,
            ..Default::default()
        },
    );
    c.sim.substeps = config().sim.substeps;
    let plant = plant_with(&c, PlantOptions::default());
    assert!(plant.substep_margin() > 1.3, "{}", plant.substep_margin());
}

#[test]
fn refuses_an_invalid_configuration() {
    let mut c = config();
    c.robot.mass_kg = -1.0;
    let e = husky_plant_sim::Plant::new(&c).unwrap_err();
    assert!(
        matches!(e, PlantError::InvalidConfig(ref m) if m.contains("robot.mass_kg")),
        "{e}"
    );
}

#[test]
fn headers_count_ticks_in_simulated_time() {
    let mut plant = plant();
    let (j0, _, _) = plant.sample();
    assert_eq!(
        (j0.header.seq, j0.header.stamp_ns, j0.header.epoch),
        (0, 0, 1)
    );
    plant.set_epoch(7);
    for k in 1..=3u64 {
        let (j, b, t) = plant.step(&hold(), &no_thrust());
        for h in [j.header, b.header, t.header] {
            assert_eq!(h.seq, k);
            assert_eq!(h.stamp_ns, k * 500_000);
            assert_eq!(h.epoch, 7);
            assert_eq!(h.source(), Some(Source::Sim));
        }
    }
    assert_abs_diff_eq!(plant.time_s(), 1.5e-3, epsilon = 1e-15);
}

#[test]
fn drives_follow_a_step_as_a_critically_damped_40_hz_loop() {
    let mut plant = free_plant();
    let q0 = *plant.joint_positions();
    let mut target = q0;
    target[1] += 0.1; // FR hip sagittal
    let w = 2.0 * std::f64::consts::PI * config().sim.drive_bandwidth_hz;
    for _ in 0..40 {
        plant.step(&track(&target, &[0.0; JOINTS]), &no_thrust());
        let t = plant.time_s();
        // Step response of w^2 / (s + w)^2.
        let expected = q0[1] + 0.1 * (1.0 - (1.0 + w * t) * (-w * t).exp());
        assert_abs_diff_eq!(plant.joint_positions()[1], expected, epsilon = 1e-12);
        assert_eq!(plant.joint_positions()[0], q0[0]);
    }
}

#[test]
fn drives_track_a_ramp_without_lag() {
    // A consistent (position, velocity) command is interpolated within the tick.
    let mut plant = free_plant();
    let q0 = *plant.joint_positions();
    let rate = 0.5;
    let mut qd = [0.0; JOINTS];
    qd[4] = rate;
    for k in 0..2000 {
        let mut q = q0;
        q[4] += rate * k as f64 * 5e-4;
        plant.step(&track(&q, &qd), &no_thrust());
    }
    // Started at rest: a transient, then no lag.
    assert_abs_diff_eq!(
        plant.joint_positions()[4],
        q0[4] + rate * 1.0,
        epsilon = 1e-9
    );
    assert_abs_diff_eq!(plant.joint_velocities()[4], rate, epsilon = 1e-9);
}

#[test]
fn csp_drives_lag_a_ramp_by_the_following_error_without_feed_forward() {
    // A CSP drive's target moves at s; its position loop q'' = Kp (q_ref - q) + Kd (v_ff - q')
    // settles at q_ref - q = Kd (s - v_ff) / Kp = 2 zeta (s - v_ff) / w: 2 s / w without the
    // velocity offset (critically damped), none with v_ff = s.
    let w = 2.0 * std::f64::consts::PI * config().sim.drive_bandwidth_hz;
    let rate = 2.0;
    for (ff, lag) in [(0.0, 2.0 * rate / w), (rate, 0.0), (0.5 * rate, rate / w)] {
        let mut plant = free_plant();
        let q0 = *plant.joint_positions();
        let mut t = husky_plant_sim::CspTargets {
            position: q0,
            rate: [0.0; JOINTS],
            feed_forward: [0.0; JOINTS],
        };
        t.rate[4] = rate;
        t.feed_forward[4] = ff;
        for k in 0..400 {
            t.position[4] = q0[4] + rate * k as f64 * 5e-4;
            plant.step_csp(&t, &no_thrust());
        }
        let target = q0[4] + rate * 400.0 * 5e-4;
        assert_abs_diff_eq!(plant.joint_positions()[4], target - lag, epsilon = 1e-9);
        assert_abs_diff_eq!(plant.joint_velocities()[4], rate, epsilon = 1e-9);
        assert_eq!(plant.joint_positions()[3], q0[3]);
    }
    // A step of the target with no rate is the critically damped step response, as plant-sim's.
    let mut plant = free_plant();
    let q0 = *plant.joint_positions();
    let mut t = husky_plant_sim::CspTargets {
        position: q0,
        rate: [0.0; JOINTS],
        feed_forward: [0.0; JOINTS],
    };
    t.position[1] += 0.1;
    for _ in 0..40 {
        plant.step_csp(&t, &no_thrust());
        let tt = plant.time_s();
        let expected = q0[1] + 0.1 * (1.0 - (1.0 + w * tt) * (-w * tt).exp());
        assert_abs_diff_eq!(plant.joint_positions()[1], expected, epsilon = 1e-12);
    }
}

#[test]
fn hold_keeps_the_positions_latched_when_it_began() {
    let mut plant = plant();
    let mut target = *plant.joint_positions();
    target[2] += 0.2;
    let mut qd = [0.0; JOINTS];
    qd[2] = 2.0;
    for _ in 0..5 {
        plant.step(&track(&target, &qd), &no_thrust());
    }
    let latched = *plant.joint_positions();
    for _ in 0..400 {
        plant.step(&hold(), &no_thrust());
    }
    // The joint was moving when the hold began: it comes back to where it was then.
    assert_abs_diff_eq!(plant.joint_positions()[2], latched[2], epsilon = 1e-6);
    assert_abs_diff_eq!(plant.joint_velocities()[2], 0.0, epsilon = 1e-5);
    // A non-finite command is a hold too.
    let mut bad = track(&target, &[0.0; JOINTS]);
    bad.position[0] = f64::NAN;
    plant.step(&bad, &no_thrust());
    assert_abs_diff_eq!(plant.joint_positions()[2], latched[2], epsilon = 1e-6);
}

#[test]
fn joints_stop_at_their_limits() {
    let mut plant = free_plant();
    let p = plant.params().clone();
    let mut target = *plant.joint_positions();
    target[3] = 5.0; // FL hip frontal, beyond its 0.6 rad
    for _ in 0..400 {
        let (joints, _, _) = plant.step(&track(&target, &[0.0; JOINTS]), &no_thrust());
        assert!(joints.position[3] <= p.joint_range[0][1]);
        assert!(joints.velocity[3].abs() <= p.max_joint_rate);
    }
    // The reference is clamped into the range: the joint settles on the limit from inside.
    assert_abs_diff_eq!(
        plant.joint_positions()[3],
        p.joint_range[0][1],
        epsilon = 1e-6
    );
    // Driven into the limit at speed, the joint stops on it and loses its outward rate.
    let mut q = *plant.joint_positions();
    let mut qd = [0.0; JOINTS];
    q[3] = 0.59;
    qd[3] = 25.0;
    plant.set_joints(&q, &qd);
    let (joints, _, _) = plant.step(&track(&q, &qd), &no_thrust());
    assert_eq!(joints.position[3], p.joint_range[0][1]);
    assert!(joints.velocity[3] <= 0.0);
    assert_ne!(joints.status[3] & drive_status::AT_LIMIT, 0);
    assert_eq!(joints.status[0], drive_status::ENABLED);
}

#[test]
fn joint_torques_are_the_ground_force_through_the_leg_jacobian() {
    let plant = plant();
    let p = plant.params().clone();
    let (joints, body, truth) = plant.sample();
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        body.orientation[0],
        body.orientation[1],
        body.orientation[2],
        body.orientation[3],
    ));
    for leg in 0..LEGS {
        let ql = [
            joints.position[3 * leg],
            joints.position[3 * leg + 1],
            joints.position[3 * leg + 2],
        ];
        let f = q.inverse_transform_vector(&Vector3::from(truth.foot_force[leg]));
        let tau = p.leg_jacobian(leg, ql).transpose() * f;
        for k in 0..3 {
            assert_abs_diff_eq!(joints.torque[3 * leg + k], tau[k], epsilon = 1e-12);
        }
        // Standing on straight-down legs the hip-frontal joint carries nothing, the knee a lot.
        assert!(joints.torque[3 * leg].abs() < 1e-9);
        assert!(joints.torque[3 * leg + 2].abs() > 1.0);
    }
}

#[test]
fn disarmed_or_invalid_thrust_is_no_thrust() {
    let mut a = plant();
    let mut b = plant();
    let mut disarmed = thrust([15.0; 4]);
    disarmed.armed = 0;
    a.step(&hold(), &disarmed);
    b.step(&hold(), &no_thrust());
    assert_eq!(a.state(), b.state());
    let mut c = plant();
    c.step(&hold(), &thrust([f64::NAN, -3.0, 0.0, 0.0]));
    assert_eq!(c.state(), b.state());
}

#[test]
fn same_inputs_give_the_same_bits_with_and_without_avx2() {
    let c = config();
    let trot = Trot::new(&c);
    let run = |avx2: bool| {
        let mut plant = plant_with(
            &c,
            PlantOptions {
                avx2,
                ..Default::default()
            },
        );
        plant.set_external_force(Vector3::new(1.0, -2.0, 0.0));
        let mut out = Vec::new();
        for k in 0..400 {
            let th = thrust([3.0, 4.0, 2.0, 5.0]);
            out.push(plant.step(&trot.command(k as f64 * 5e-4), &th));
        }
        out
    };
    let (a, b, c2) = (run(true), run(true), run(false));
    assert!(a == b, "two runs differ");
    assert!(a == c2, "the AVX2 and portable builds differ");
    // and bitwise, NaN-safe: PartialEq on f64 would hide -0.0 vs 0.0
    let bits = |v: &Vec<(
        ipc_types::JointState,
        ipc_types::BodyState,
        ipc_types::SimTruth,
    )>| {
        v.iter()
            .flat_map(|(_, b, t)| {
                b.position
                    .iter()
                    .chain(&t.foot_force.concat())
                    .map(|x| x.to_bits())
                    .collect::<Vec<_>>()
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(bits(&a), bits(&c2));
}

#[test]
fn outputs_validate_while_trotting() {
    let c = config();
    let trot = Trot::new(&c);
    let mut plant = plant();
    for k in 0..1000 {
        let (j, b, t) = plant.step(&trot.command(k as f64 * 5e-4), &thrust([3.0; 4]));
        j.validate().unwrap();
        b.validate().unwrap();
        t.validate().unwrap();
    }
}
