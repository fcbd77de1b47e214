//! The robot's own path in lockstep (`husky sim --hil`, `husky::hil_sim`): the controller drives
//! the joints through the CAN driver's masters and simulated ELMO drives and the fans through
//! the MAVLink bridge and a simulated Pixhawk, on the simulated clock, with the shipped
//! configuration (the robot's own staleness limits, 500 Hz CSP, 100 Hz thrust, 250 Hz attitude).
//! Judged on the rows (truth and telemetry), not on the summary alone. ~2 s.

use husky::hil_sim;
use husky::scenario::{self, Scenario};
use husky_config::Config;
use ipc_types::{ControllerMode, Source};

#[test]
fn the_hardware_path_in_lockstep_stands_and_walks_on_hardware_inputs() {
    let config = Config::defaults();
    let sc = Scenario {
        walk_s: 3.0,
        ..Scenario::default()
    };
    let mut rows = 0u64;
    let mut passive_after_start = 0u64;
    let mut not_hardware = 0u64;
    let mut first_x = None;
    let mut last_x = 0.0;
    let mut max_tilt = 0.0f64;
    let mut est_err_max = 0.0f64;
    let (summary, counts) = hil_sim::run(&config, &sc, None, |row| {
        rows += 1;
        let tel = &row.out.telemetry;
        if tel.mode().is_none_or(ControllerMode::is_passive) {
            passive_after_start += 1;
        }
        if tel.plant_source != Source::Hardware as u32 {
            not_hardware += 1;
        }
        first_x.get_or_insert(row.truth.position[0]);
        last_x = row.truth.position[0];
        let o = row.truth.orientation;
        // Tilt of the body z axis from the vertical: 1 - 2 (x^2 + y^2) is its z component.
        let cz = 1.0 - 2.0 * (o[1] * o[1] + o[2] * o[2]);
        max_tilt = max_tilt.max(cz.clamp(-1.0, 1.0).acos());
        if row.t > 1.0 {
            // The controller runs on its estimator (no position comes over MAVLink): the
            // estimated velocity follows the truth.
            for a in 0..3 {
                let e = (tel.est_velocity[a] - row.truth.velocity[a]).abs();
                est_err_max = est_err_max.max(e);
            }
        }
    })
    .expect("the shipped configuration runs through the hardware path");
    eprintln!("{}\n{counts:?}", summary.table());
    let ticks = (sc.duration_s() * config.controller.rate_hz).round() as u64;
    assert_eq!(rows, ticks, "every tick of the scenario is a row");
    assert_eq!(
        passive_after_start, 0,
        "a Hold (or Idle) after the stand-up"
    );
    assert_eq!(
        not_hardware, 0,
        "the controller saw a plant source other than Hardware"
    );
    let walked = last_x - first_x.unwrap_or(0.0);
    assert!(walked >= 0.4, "walked {walked} m in 3 s at 0.2 m/s");
    assert!(max_tilt < 0.1, "tilted {max_tilt} rad");
    assert!(
        est_err_max < 0.1,
        "estimated velocity off by {est_err_max} m/s"
    );
    // The drives booted and the streams came up within a second of simulated time.
    assert!(
        counts.bring_up_s > 0.0 && counts.bring_up_s < 1.0,
        "{counts:?}"
    );
    // One JointState per bus cycle at 500 Hz; BodyStates from the 250 Hz attitude and IMU
    // streams; thrust setpoints at 100 Hz: over the run plus the bring-up, within 2 %.
    let span_s = sc.duration_s() + counts.bring_up_s;
    let near = |n: u64, hz: f64| (n as f64 - hz * span_s).abs() <= 0.02 * hz * span_s;
    assert!(near(counts.joint_states, 500.0), "{counts:?}");
    assert!(near(counts.thrust_sent, 100.0), "{counts:?}");
    assert!(
        counts.body_states as f64 >= 250.0 * sc.duration_s(),
        "{counts:?}"
    );
    assert_eq!(counts.can_errors, 0, "{counts:?}");
    assert_eq!(counts.mavlink_errors, 0, "{counts:?}");
    // The same scenario on plant-sim's direct path walks as far, within 5 %.
    let direct = scenario::run(&config, &sc, |_| {}).expect("husky sim runs");
    let ratio = summary.distance_m / direct.distance_m;
    assert!(
        (0.95..=1.05).contains(&ratio),
        "{} vs {} m",
        summary.distance_m,
        direct.distance_m
    );
}

/// The Euclidean cone share, %, of the loaded feet (true normal force >= 2 N) from the rows
/// once the gait steps (a foot out of stance after the stand), read from the truth alone.
fn cone_share(config: &Config, sc: &Scenario, jitter: Option<hil_sim::Jitter>) -> f64 {
    let mu = config.controller.mu;
    let (mut loaded, mut outside) = (0u64, 0u64);
    let mut stepping = false;
    hil_sim::run(config, sc, jitter, |row| {
        stepping |= row.t > sc.stand_s && row.out.telemetry.stance_mask != 0b1111;
        if !stepping {
            return;
        }
        for f in &row.truth.foot_force {
            if f[2] >= 2.0 {
                loaded += 1;
                outside += u64::from(f[0].hypot(f[1]) > mu * f[2]);
            }
        }
    })
    .expect("the shipped configuration runs through the hardware path");
    assert!(loaded > 10_000, "{loaded} loaded samples");
    100.0 * outside as f64 / loaded as f64
}

/// The scheduler's part of a real-time run, in lockstep (`husky sim --hil --jitter-us`): the
/// controller and each bus's worker wake 100 us (mean, exponential) after each tick's instant,
/// so a bus cycles on this tick's command or the one before, and its SYNC goes out late by a
/// varying wake-up. The walk on the stick-slip ground does not notice: the loaded feet's cone
/// share moves by under half a point. It was 60 % when the master sent each target for its
/// poll's instant instead of the cycle's place on its grid (the drives' PLLs lock on the grid),
/// and 18 % when the controller stamped its commands with its wake-up instead of its tick's
/// instant (docs/hil.md, "Wake-up jitter"). ~4 s.
#[test]
fn wake_up_jitter_of_the_controller_and_the_buses_costs_the_walk_nothing() {
    let config = Config::defaults();
    let sc = Scenario {
        walk_s: 3.0,
        ..Scenario::default()
    };
    let tick_ns = (1e9 / config.controller.rate_hz).round() as u64;
    let on_time = cone_share(&config, &sc, None);
    let jittered = cone_share(
        &config,
        &sc,
        Some(hil_sim::Jitter::new(100.0, tick_ns, config.sim.seed)),
    );
    eprintln!("cone share: on time {on_time:.3} %, with 100 us jitter {jittered:.3} %");
    // The first steps included (the walk's first 3 s): a few % on time.
    assert!(on_time < 5.0, "on time: {on_time} %");
    assert!(
        jittered <= on_time + 0.5,
        "with wake-up jitter {jittered} % against {on_time} % on time"
    );
}

/// The race between the buses' wake-ups and the simulated robot's (`husky sim --hil
/// --jitter-us J --robot-race`): robot-sim takes a frame sent after its wake-up at its next
/// tick, and the master's answers to their frames wait a tick too, as robot-sim's tick takes
/// them. The path still boots (one exchange a tick), stands and walks, never passive after the
/// stand, with no protocol error on either side, and the cone does not notice the race: its
/// drives see each frame at its arrival (robot-sim's kernel stamp) and take a SYNC's set-points
/// two ticks after it. With one tick the race took the cone from 1.05 to 6.15 % over the 10 s
/// walk at 100 us (docs/hil.md, "The race with the simulated robot"). ~3 s.
#[test]
fn the_race_with_the_simulated_robot_costs_the_walk_nothing() {
    let config = Config::defaults();
    let sc = Scenario {
        walk_s: 3.0,
        ..Scenario::default()
    };
    let tick_ns = (1e9 / config.controller.rate_hz).round() as u64;
    let jitter = hil_sim::Jitter::new(100.0, tick_ns, config.sim.seed).with_robot();
    let mut passive_after_start = 0u64;
    let (mut first_x, mut last_x) = (None, 0.0);
    let (raced, counts) = hil_sim::run(&config, &sc, Some(jitter), |row| {
        if row
            .out
            .telemetry
            .mode()
            .is_none_or(ControllerMode::is_passive)
        {
            passive_after_start += 1;
        }
        first_x.get_or_insert(row.truth.position[0]);
        last_x = row.truth.position[0];
    })
    .expect("the hardware path comes up with the race");
    eprintln!("{}\n{counts:?}", raced.table());
    assert_eq!(passive_after_start, 0, "a Hold after the stand-up");
    assert!(counts.bring_up_s < hil_sim::BRING_UP_MAX_S, "{counts:?}");
    assert_eq!(counts.can_errors, 0, "{counts:?}");
    assert_eq!(counts.mavlink_errors, 0, "{counts:?}");
    let walked = last_x - first_x.expect("rows");
    assert!(walked > 0.4, "walked {walked} m in 3 s at 0.2 m/s");
    // The race is emulated: the same delays without it give another walk, as good.
    let (without, _) = hil_sim::run(
        &config,
        &sc,
        Some(hil_sim::Jitter::new(100.0, tick_ns, config.sim.seed)),
        |_| {},
    )
    .expect("the hardware path comes up");
    assert_ne!(
        raced.distance_m.to_bits(),
        without.distance_m.to_bits(),
        "the race changed nothing"
    );
    let (r, w) = (raced.cone_euclid_pct, without.cone_euclid_pct);
    eprintln!("cone share (every loaded foot, Euclidean): raced {r:.3} %, without {w:.3} %");
    assert!(r <= w + 0.5, "with the race {r} % against {w} % without it");
}
