//! The state estimator (issue: "state estimation for the real robot"): the paper's scenario with
//! the controller on its own estimate and a noisy simulated IMU; a hop on the thrusters with all
//! feet in the air; truth refused on hardware.
//!
//! Slip and cone are judged as before issue 18, over the scheduled stance feet (the summary's
//! `scheduled_*` figures); over every loaded foot: `operating_range.rs`, docs/operating-range.md.

use husky::scenario::{Scenario, run, run_with_plant_samples};
use husky::summary::Summary;
use husky_config::{Config, StateSource};
use husky_controller::estimator::{Estimator, EstimatorParams, ImuLegs, normal_forces};
use husky_controller::{Controller, Inputs};
use husky_model::{JOINTS, LEGS};
use husky_plant_sim::Plant;
use ipc_types::{
    BodyState, ControllerMode, Header, JointCommand, JointMode, Message, OperatorCommand,
    OperatorMode, Source, ThrustCommand, body_valid, hold_reason,
};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

fn sim(config: &Config) -> Summary {
    run(config, &Scenario::default(), |_| {}).expect("the configuration runs")
}

/// Measured: estimate + IMU noise (seed 1) walks 1.86 m, 0.000 % slip, 0.81 % cone, forward
/// velocity RMSE 0.0009 m/s, observer z RMSE 2.28 % of m g (truth-fed 0.63 %). The cone share
/// was 1.57 % while a swing started from the stance command instead of the measured foot
/// (`lift_off_starts_the_swing_at_the_measured_foot`), 2.07 % before the gyroscope-bias state.
#[test]
fn paper_scenario_on_the_estimate_with_imu_noise_walks_and_the_observer_tracks() {
    let truth = sim(&Config::defaults());
    let mut config = Config::defaults();
    config.controller.state_source = StateSource::Estimate;
    config.sim.imu.noise = true;
    let s = sim(&config);
    eprintln!(
        "truth-fed:\n{}\nestimate, IMU noise:\n{}",
        truth.table(),
        s.table()
    );
    assert!(s.distance_m >= 1.5, "walked {} m", s.distance_m);
    assert!(s.max_roll_deg < 10.0 && s.max_pitch_deg < 10.0, "{s:?}");
    assert!((s.mean_speed_last_5s_m_s - 0.2).abs() < 0.02, "{s:?}");
    assert!(
        s.scheduled_slip_pct <= 1.0,
        "slip {} %",
        s.scheduled_slip_pct
    );
    assert!(
        s.scheduled_cone_pct <= 1.0,
        "cone {} %",
        s.scheduled_cone_pct
    );
    assert!(
        s.velocity_rmse_m_s[0] <= 0.03,
        "forward velocity RMSE {} m/s",
        s.velocity_rmse_m_s[0]
    );
    assert!(
        s.observer_rmse_z_pct_mg <= 8.0,
        "observer on the estimate: {} % of m g (truth-fed {} %)",
        s.observer_rmse_z_pct_mg,
        truth.observer_rmse_z_pct_mg
    );
    assert!(truth.observer_rmse_z_pct_mg <= 5.0, "{truth:?}");
}

/// The same criteria on other draws of the IMU's noise and biases (`sim.seed`), so the 1 % is not
/// one lucky sequence. Measured: seed 2 0.85 %, seed 3 0.32 % cone, 0.000 % slip.
#[test]
fn the_cone_criterion_holds_on_other_imu_noise_draws() {
    for seed in [2, 3] {
        let mut config = Config::defaults();
        config.controller.state_source = StateSource::Estimate;
        config.sim.imu.noise = true;
        config.sim.seed = seed;
        let s = sim(&config);
        eprintln!("seed {seed}:\n{}", s.table());
        assert!(
            s.distance_m >= 1.5,
            "seed {seed}: walked {} m",
            s.distance_m
        );
        assert!(
            s.scheduled_slip_pct <= 1.0,
            "seed {seed}: slip {} %",
            s.scheduled_slip_pct
        );
        assert!(
            s.scheduled_cone_pct <= 1.0,
            "seed {seed}: cone {} %",
            s.scheduled_cone_pct
        );
        assert!(s.velocity_rmse_m_s[0] <= 0.03, "seed {seed}: {s:?}");
    }
}

/// What each lift-off of a 3 s walk on the estimate (IMU noise) looks like in joint space, per
/// lift-off and leg (rad, max over the leg's three joints): `start` is the first swing command's
/// distance from the measured leg, `lag` the last stance command's, `kink` the second difference
/// of the command through the lift-off tick (`q[n] - 2 q[n-1] + q[n-2]`): a smooth command has
/// `|kink|` of its acceleration times a tick squared, a jump onto the measured leg the drives'
/// tracking error less one tick of the command's motion.
struct LiftOff {
    start: f64,
    lag: f64,
    kink: f64,
}

fn lift_offs(config: &Config) -> Vec<LiftOff> {
    let scenario = Scenario {
        walk_s: 3.0,
        ..Scenario::default()
    };
    let mut prev_mask = 0u32;
    let mut prev_cmd = [[0.0; JOINTS]; 2];
    let mut out = Vec::new();
    run_with_plant_samples(config, &scenario, |row, js, _| {
        let t = &row.out.telemetry;
        let walking = t.mode == ControllerMode::Walking as u32;
        let mask = t.stance_mask;
        let cmd = &row.out.joints.position;
        for i in 0..LEGS {
            if walking && prev_mask & (1 << i) != 0 && mask & (1 << i) == 0 {
                let (c, m) = (leg(cmd, i), leg(&js.position, i));
                let (c1, c2) = (leg(&prev_cmd[0], i), leg(&prev_cmd[1], i));
                let max = |f: &dyn Fn(usize) -> f64| (0..3).map(f).fold(0.0, f64::max);
                out.push(LiftOff {
                    start: max(&|j| (c[j] - m[j]).abs()),
                    lag: max(&|j| (c1[j] - m[j]).abs()),
                    kink: max(&|j| (c[j] - 2.0 * c1[j] + c2[j]).abs()),
                });
            }
        }
        prev_mask = mask;
        prev_cmd = [*cmd, prev_cmd[0]];
    })
    .expect("the configuration runs");
    assert!(out.len() >= 8, "{} lift-offs", out.len());
    out
}

/// Issue 18's contact logic, on the plant: every landing foot that takes load before its stance
/// bit rises is in the observer's split (`GrfEstimate::contact_mask`) within one tick of its true
/// load reaching `controller.observer.load_on_n`, and leaves it within one tick of the load
/// falling to `load_off_n`; those landings come well before the stance bit (so the schedule
/// alone would miss them). On the estimate with IMU noise, a 4 s walk (5.5 s simulated).
#[test]
fn a_landing_foot_is_seen_loaded_within_a_tick_of_its_touchdown() {
    let config = estimate_with_noise();
    let (on, off) = (
        config.controller.observer.load_on_n,
        config.controller.observer.load_off_n,
    );
    let dt = 1.0 / config.controller.rate_hz;
    let scenario = Scenario {
        walk_s: 4.0,
        ..Scenario::default()
    };
    let mut tick = 0i64;
    let mut prev_fz = [0.0f64; LEGS];
    // Per foot: the tick an unscheduled touchdown crossed `on` and is not yet seen; the tick a
    // release crossed `off`.
    let mut pending_on: [Option<i64>; LEGS] = [None; LEGS];
    let mut pending_off: [Option<i64>; LEGS] = [None; LEGS];
    let mut crossed_at: [Option<i64>; LEGS] = [None; LEGS];
    let (mut seen_lag, mut released_lag, mut lead) = (Vec::new(), Vec::new(), Vec::new());
    run(&config, &scenario, |row| {
        let t = &row.out.telemetry;
        let walking = t.mode == ControllerMode::Walking as u32;
        let mask = row.out.grf.contact_mask;
        for i in 0..LEGS {
            let fz = row.truth.foot_force[i][2];
            let bit = 1 << i;
            if walking && prev_fz[i] < on && fz >= on && t.stance_mask & bit == 0 {
                pending_on[i] = Some(tick);
                crossed_at[i] = Some(tick);
            }
            if walking && prev_fz[i] > off && fz <= off {
                pending_off[i] = Some(tick);
            }
            if let Some(k0) = pending_on[i]
                && mask & bit != 0
            {
                seen_lag.push(tick - k0);
                pending_on[i] = None;
            }
            if let Some(k0) = pending_off[i]
                && mask & bit == 0
            {
                released_lag.push(tick - k0);
                pending_off[i] = None;
            }
            if let Some(k0) = crossed_at[i]
                && t.stance_mask & bit != 0
            {
                lead.push((tick - k0) as f64 * dt);
                crossed_at[i] = None;
            }
            prev_fz[i] = fz;
        }
        tick += 1;
    })
    .expect("the configuration runs");
    assert!(seen_lag.len() >= 10, "{} early touchdowns", seen_lag.len());
    assert!(released_lag.len() >= 10, "{} releases", released_lag.len());
    let worst = |v: &[i64]| v.iter().copied().max().unwrap_or(i64::MAX);
    assert!(
        worst(&seen_lag) <= 1,
        "touchdowns seen after {seen_lag:?} ticks"
    );
    assert!(
        worst(&released_lag) <= 1,
        "releases seen after {released_lag:?} ticks"
    );
    let lead_median = median(lead.clone());
    eprintln!(
        "{} early touchdowns, seen within {} tick(s); {} releases within {} tick(s); the stance bit came {lead_median:.3} s later (median)",
        seen_lag.len(),
        worst(&seen_lag),
        released_lag.len(),
        worst(&released_lag)
    );
    assert!(
        lead_median > 0.01,
        "the landings are not early: median {lead_median} s before the stance bit"
    );
}

fn estimate_with_noise() -> Config {
    let mut config = Config::defaults();
    config.controller.state_source = StateSource::Estimate;
    config.sim.imu.noise = true;
    config
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Without the lift (`controller.gait.lift_time_s = 0`) the swing path starts at lift-off, and
/// where the foot is: the first swing command of a leg is its measured joint angles (to the
/// one tick of swing motion), not the last stance command, which leads the measured leg by the
/// drives' tracking error (the plant's joints are 40 Hz position loops, docs/model.md section
/// 5). Starting from the command made the loops close that gap while the foot still carried its
/// load: it was dragged over the ground and pushed the landing pair out of the cone (1.57 %
/// against 0.81 % on the estimate with noise, before the lift).
#[test]
fn lift_off_starts_the_swing_at_the_measured_foot() {
    let mut config = estimate_with_noise();
    config.controller.gait.lift_time_s = 0.0;
    let lifts = lift_offs(&config);
    let worst_start = lifts.iter().map(|l| l.start).fold(0.0, f64::max);
    let median_lag = median(lifts.iter().map(|l| l.lag).collect());
    eprintln!(
        "{} lift-offs: first swing command within {worst_start:e} rad of the measured leg; the \
         stance command was {median_lag:e} rad off it (median)",
        lifts.len()
    );
    assert!(
        worst_start < 1e-5,
        "swing started {worst_start} rad off the measured leg"
    );
    // The tracking error the old start carried over is an order of magnitude larger than the
    // tolerance, so the check above can tell the two starts apart.
    assert!(median_lag > 1e-4, "tracking error {median_lag} rad");
}

/// With the lift (the default) a swing begins on its stance command, raised from rest: the
/// command has no kink at lift-off, where the jump onto the measured leg of the test above has
/// one of the tracking error. A loaded foot's stance command is the one that does not slide it
/// (docs/model.md section 8.2); the path starts at the measured foot once the lift has unloaded
/// it. Measured: kinks of at most 9.4e-7 rad with the lift, a median of 9.3e-6 rad without (a
/// 3 um step of the foot, which the 40 Hz joint loops turn into mm/s of slip under load).
#[test]
fn the_lift_continues_the_stance_command_through_lift_off() {
    let config = estimate_with_noise();
    assert!(config.controller.gait.lift_time_s > 0.0);
    let with = lift_offs(&config);
    let worst = with.iter().map(|l| l.kink).fold(0.0, f64::max);
    let mut without = config;
    without.controller.gait.lift_time_s = 0.0;
    let jump = median(lift_offs(&without).iter().map(|l| l.kink).collect());
    eprintln!(
        "{} lift-offs: kink at most {worst:e} rad with the lift, median {jump:e} without",
        with.len()
    );
    assert!(worst < 3e-6, "the command kinks by {worst} rad at lift-off");
    // The test tells the two apart: without the lift the typical kink is several times larger.
    assert!(
        jump > 4.0 * worst,
        "without the lift the kink is only {jump} rad"
    );
}

fn leg(q: &[f64; JOINTS], i: usize) -> [f64; 3] {
    [q[3 * i], q[3 * i + 1], q[3 * i + 2]]
}

/// A hop on the thrusters: at full thrust (4 x 19.61 N, just under m g) the legs pull up, every
/// foot leaves the ground for 0.6 s while the body floats, then the legs reach down and the
/// thrust stops. The estimator is fed what the plant publishes (noisy IMU, joint state) and, as
/// its contact, the truth's contact mask: contact detection is the controller's, not what this
/// test is about.
#[test]
fn estimator_stays_bounded_through_a_hop_with_all_feet_in_the_air_and_recovers() {
    let mut config = Config::defaults();
    config.sim.imu.noise = true;
    let mut plant = Plant::new(&config).unwrap();
    let params = plant.params().clone();
    let mut est = Estimator::new(EstimatorParams::from_config(&config));
    let stand = params.vertical_leg(config.controller.body_height_m);
    let tucked = params.vertical_leg(0.38);
    let (t_up, t_down, t_end) = (1.0, 1.6, 2.6);
    let dt = plant.period_s();
    let (mut js, mut bs, mut truth) = plant.sample();
    let mut air_s: f64 = 0.0;
    let mut longest_air_s: f64 = 0.0;
    let mut touchdown: Option<f64> = None;
    let (mut max_pp, mut max_pv, mut max_err_air) = (0.0f64, 0.0f64, 0.0f64);
    let mut err_after = Vec::new();
    let mut var_before = 0.0;
    let ticks = (t_end / dt) as usize;
    for k in 0..ticks {
        let t = k as f64 * dt;
        let o = bs.orientation;
        let q = UnitQuaternion::from_quaternion(Quaternion::new(o[0], o[1], o[2], o[3]));
        let r: [Vector3<f64>; LEGS] =
            core::array::from_fn(|i| params.foot_in_body(i, leg(&js.position, i)));
        let rd: [Vector3<f64>; LEGS] = core::array::from_fn(|i| {
            params.foot_velocity_in_body(i, leg(&js.position, i), leg(&js.velocity, i))
        });
        let fz = normal_forces(&params, &q, &js);
        est.update(&ImuLegs {
            q: &q,
            w: &Vector3::from(bs.angular_velocity),
            specific_force: &Vector3::from(bs.specific_force),
            r: &r,
            r_dot: &rd,
            contact: truth.contact_mask,
            normal_force: fz.as_ref(),
        });
        let err = (est.velocity() - Vector3::from(truth.velocity)).norm();
        let d = est.covariance_diag();
        assert!(
            est.position()
                .iter()
                .chain(est.velocity().iter())
                .all(|x| x.is_finite())
                && d.iter().all(|x| x.is_finite() && *x >= 0.0),
            "{t}: {d:?}"
        );
        max_pp = max_pp.max(d[0]).max(d[1]).max(d[2]);
        max_pv = max_pv.max(d[3]).max(d[4]).max(d[5]);
        if truth.contact_mask == 0 {
            air_s += dt;
            longest_air_s = longest_air_s.max(air_s);
            max_err_air = max_err_air.max(err);
        } else {
            if air_s > 0.1 && touchdown.is_none() {
                touchdown = Some(t);
            }
            air_s = 0.0;
        }
        if t < t_up {
            var_before = d[3].max(d[4]).max(d[5]);
        }
        if let Some(td) = touchdown {
            err_after.push((t - td, err, d[3].max(d[4]).max(d[5])));
        }

        let mut jc = JointCommand::zeroed();
        jc.mode = JointMode::Track as u32;
        let q_leg = if (t_up..t_down).contains(&t) {
            tucked
        } else {
            stand
        };
        for i in 0..LEGS {
            jc.position[3 * i..3 * i + 3].copy_from_slice(&q_leg);
        }
        let mut tc = ThrustCommand::zeroed();
        tc.armed = 1;
        if (t_up..t_down).contains(&t) {
            tc.thrust_n = [params.max_thrust; 4];
        }
        (js, bs, truth) = plant.step(&jc, &tc);
    }
    let td = touchdown.expect("the feet came down");
    eprintln!(
        "air {longest_air_s:.3} s, touchdown at {td:.3} s; max var p {max_pp:.2e} m^2, v {max_pv:.2e} (m/s)^2; \
         max |v err| in the air {max_err_air:.4} m/s"
    );
    assert!(
        longest_air_s >= 0.5,
        "all feet in the air for {longest_air_s} s"
    );
    // In the air the IMU alone carries p and v: variance grows as q_a^2 t (0.05^2 x 0.6 s).
    assert!(max_pv < 5e-3, "velocity variance {max_pv}");
    assert!(max_pp < 5e-3, "position variance {max_pp}");
    assert!(
        max_err_air < 0.15,
        "velocity error in the air {max_err_air} m/s"
    );
    // Recovery: from 0.3 s after touchdown the error stays under 1 cm/s and the largest velocity
    // variance (the vertical one, which leans on the accelerometer) is back within 10 % of its
    // value while standing before the hop.
    eprintln!("var v standing before the hop {var_before:.2e}");
    for (since, err, var_v) in err_after.iter().filter(|e| e.0 >= 0.3) {
        assert!(
            *err < 0.01,
            "{since:.3} s after touchdown: |v err| {err} m/s"
        );
        assert!(
            *var_v < 1.1 * var_before,
            "{since:.3} s after touchdown: var v {var_v} vs {var_before} before"
        );
    }
}

#[test]
fn truth_is_refused_on_hardware_and_the_estimate_never_reads_body_position() {
    let config = Config::defaults();
    let plant = Plant::new(&config).unwrap();
    let (js0, bs0, _) = plant.sample();
    let op = OperatorCommand {
        header: Header::new(Source::Software, 1, 1, 0),
        mode: OperatorMode::Stand as u32,
        ..OperatorCommand::zeroed()
    };
    #[derive(Debug, PartialEq)]
    enum Expect {
        Hold,
        OnEstimate,
        OnTruth,
    }
    use Expect::*;
    for (source, plant_source, expect) in [
        (StateSource::Truth, Source::Hardware, Hold),
        (StateSource::Estimate, Source::Hardware, OnEstimate),
        (StateSource::Auto, Source::Hardware, OnEstimate),
        (StateSource::Auto, Source::Sim, OnTruth),
        (StateSource::Estimate, Source::Sim, OnEstimate),
    ] {
        let mut js = js0;
        js.header = Header::new(plant_source, 7, 0, 0);
        let mut bs: BodyState = bs0;
        bs.header = Header::new(plant_source, 7, 0, 0);
        if plant_source == Source::Hardware {
            // What the MAVLink bridge publishes: the IMU only; position and velocity are garbage.
            bs.valid = body_valid::IMU;
            bs.position = [123.0, -45.0, 6.0];
            bs.velocity = [9.0, 9.0, 9.0];
        } else {
            // The simulated plant's truth, moved: a controller on the truth stands there.
            bs.position[0] += 0.3;
            bs.position[1] -= 0.2;
        }
        let mut c = config.clone();
        c.controller.state_source = source;
        let mut ctrl = Controller::new(&c).unwrap();
        let mut last = None;
        for k in 0..100u64 {
            js.header.stamp_ns = k * 500_000;
            bs.header.stamp_ns = k * 500_000;
            last = Some(ctrl.step(&Inputs {
                now_ns: k * 500_000,
                joint_state: Some(&js),
                body_state: Some(&bs),
                operator: Some(&op),
                rejected: 0,
                estop: false,
            }));
        }
        let case = format!("{source:?} on {plant_source:?}");
        let t = last.unwrap().telemetry;
        assert_eq!(ctrl.uses_estimate(&bs), expect == OnEstimate, "{case}");
        match expect {
            Hold => {
                assert_eq!(ctrl.mode(), ControllerMode::Hold, "{case}");
                assert_ne!(t.hold_reason & hold_reason::ESTIMATOR, 0, "{case}: {t:?}");
            }
            OnEstimate => {
                assert_eq!(ctrl.mode(), ControllerMode::Standing, "{case}");
                // Standing where the kinematics puts it, not at BodyState's position.
                assert!(t.est_position[0].abs() < 0.01 && t.est_position[1].abs() < 0.01);
                assert!((t.est_position[2] - 0.48).abs() < 0.01, "{case}: {t:?}");
                assert!(t.body_ref[0].abs() < 0.01, "{case}: {t:?}");
            }
            OnTruth => {
                assert_eq!(ctrl.mode(), ControllerMode::Standing, "{case}");
                assert!(
                    (t.body_ref[0] - bs.position[0]).abs() < 0.01,
                    "{case}: {t:?}"
                );
                assert!(
                    (t.body_ref[1] - bs.position[1]).abs() < 0.01,
                    "{case}: {t:?}"
                );
            }
        }
    }
}
