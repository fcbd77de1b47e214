//! The paper's scenario on the stick-slip contact step (issue 19), the plant's default
//! integrator at its default sub-steps: agreement with the RK4 reference at 160 sub-steps on the
//! default ground, and the walk on stiff ground.
//!
//! Slip and cone are judged over every loaded foot (the summary's `slip_pct`, `cone_pct`,
//! `cone_euclid_pct`) and over the scheduled stance feet (`scheduled_*`). Runtime: about 8 s
//! (the reference at 160 sub-steps is most of it).

use husky::scenario::{Scenario, run};
use husky::summary::Summary;
use husky_config::{Config, Integrator};

fn sim(config: &Config) -> Summary {
    let t = std::time::Instant::now();
    let s = run(config, &Scenario::default(), |_| {}).expect("the configuration runs");
    eprintln!(
        "{} x {} ({:.1} s):\n{}",
        s.integrator,
        s.substeps,
        t.elapsed().as_secs_f64(),
        s.table()
    );
    s
}

fn stick_slip(k: f64) -> Config {
    let mut c = Config::defaults();
    c.sim.integrator = Integrator::StickSlip;
    let k0 = c.ground.stiffness_n_m;
    c.ground.damping_n_s_m *= (k / k0).sqrt();
    c.ground.stiffness_n_m = k;
    c
}

#[test]
fn on_the_default_ground_it_matches_rk4_at_160_substeps_in_distance_slip_and_observer() {
    let mut reference = Config::defaults();
    reference.sim.integrator = Integrator::Rk4;
    reference.sim.substeps = 160;
    let r = sim(&reference);
    // The shipped default is what is judged.
    assert_eq!(Config::defaults().sim.integrator, Integrator::StickSlip);
    let s = sim(&stick_slip(1e4));
    assert_eq!(s.integrator, "stick-slip");
    assert_eq!((s.substeps, s.touchdown_substeps), (1, 2));
    assert_eq!(r.integrator, "rk4");
    let rel = |a: f64, b: f64| (a - b).abs() / b.abs();
    assert!(
        rel(s.distance_m, r.distance_m) <= 0.01,
        "distance {} vs {}",
        s.distance_m,
        r.distance_m
    );
    // Within 0.1 percentage point, every figure (measured on the default, one sub-step a tick
    // and two at touchdowns: slip 0 vs 0 %, cone 0.062 vs 0.066 %, scheduled cone 0 vs 0 %;
    // before the swing's lift, at two sub-steps, 0.196, 0.884 and 0.058 % in both). The
    // observer's z RMSE: 0.640 vs 0.650 % of m g (1.5 %; 1.4 % at two sub-steps everywhere).
    for (what, a, b) in [
        ("slip", s.slip_pct, r.slip_pct),
        ("cone (pyramid)", s.cone_pct, r.cone_pct),
        ("cone (Euclidean)", s.cone_euclid_pct, r.cone_euclid_pct),
        ("scheduled slip", s.scheduled_slip_pct, r.scheduled_slip_pct),
        ("scheduled cone", s.scheduled_cone_pct, r.scheduled_cone_pct),
    ] {
        eprintln!("{what}: {a} % vs the reference's {b} %");
        assert!((a - b).abs() <= 0.1, "{what}: {a} % vs {b} %");
    }
    for ax in 0..3 {
        eprintln!(
            "observer RMSE axis {ax}: {} vs {} ({:.2} %)",
            s.observer_rmse_n[ax],
            r.observer_rmse_n[ax],
            100.0 * rel(s.observer_rmse_n[ax], r.observer_rmse_n[ax])
        );
    }
    assert!(
        rel(s.observer_rmse_n[2], r.observer_rmse_n[2]) <= 0.02,
        "observer RMSE z {} vs {}",
        s.observer_rmse_n[2],
        r.observer_rmse_n[2]
    );
}

#[test]
fn on_stiff_ground_of_1e5_and_1e6_n_m_the_scenario_walks_without_slip() {
    for k in [1e5, 1e6] {
        let s = sim(&stick_slip(k));
        assert!(s.distance_m >= 1.5, "k {k}: walked {} m", s.distance_m);
        assert!(
            (s.mean_speed_last_5s_m_s - 0.2).abs() < 0.02,
            "k {k}: {s:?}"
        );
        // The criteria of `husky sim` over every loaded foot (measured: slip 0 / 0 %, cone
        // 0 / 0.22 % pyramid, 0 / 0.34 % Euclidean at 1e5 / 1e6 N/m; with the ERG's former 1 N
        // margin 0.42 / 0.60 %, and 1.39 % at 1e6 with 2.5 N).
        for (what, v) in [
            ("slip", s.slip_pct),
            ("cone (pyramid)", s.cone_pct),
            ("cone (Euclidean)", s.cone_euclid_pct),
        ] {
            assert!(v <= 1.0, "k {k}: {what} {v} %");
        }
    }
}
