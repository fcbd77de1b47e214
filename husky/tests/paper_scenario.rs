//! The paper's scenario, in numbers (issue: "the optimisation-free controller and the ground-force
//! estimators"): the controller library and the plant library in lockstep, as `husky sim` runs them.
//!
//! Slip and cone are judged as before issue 18, over the scheduled stance feet (the summary's
//! `scheduled_*` figures); over every loaded foot: `operating_range.rs`, docs/operating-range.md.

use husky::scenario::{Profile, Scenario, run};
use husky::summary::Summary;
use husky_config::Config;

fn sim(config: &Config, scenario: &Scenario) -> Summary {
    run(config, scenario, |_| {}).expect("the default configuration runs")
}

#[test]
fn paper_scenario_walks_without_slip_inside_the_cone_and_the_observer_tracks() {
    let config = Config::defaults();
    let s = sim(&config, &Scenario::default());
    eprintln!("{}", s.table());
    assert!(s.distance_m >= 1.5, "walked {} m", s.distance_m);
    assert!(s.max_roll_deg < 10.0 && s.max_pitch_deg < 10.0, "{s:?}");
    assert!(s.min_height_m >= 0.3, "{s:?}");
    assert!(
        (s.final_v_w_m_s - 0.2).abs() < 1e-9,
        "v_w ended at {}",
        s.final_v_w_m_s
    );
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
    // Observer: total vertical force RMSE at most 5 % of m g; the constrained model at least twice it.
    assert!(
        s.observer_rmse_z_pct_mg <= 5.0,
        "observer {} % of m g",
        s.observer_rmse_z_pct_mg
    );
    assert!(
        s.constrained_rmse_n[2] >= 2.0 * s.observer_rmse_n[2],
        "constrained {} N vs observer {} N",
        s.constrained_rmse_n[2],
        s.observer_rmse_n[2]
    );
}

/// A/B on the same plant: a step to 0.3 m/s. Without the governor the stance sweep jumps to the
/// new speed and the feet slip and leave the cone; with it the run stays within 1 %.
/// Measured (see the closing note): ERG on 0.000 % slip, 0.19 % cone; ERG off 1.7 % slip, 9.1 % cone.
#[test]
fn erg_prevents_the_slip_and_cone_violations_of_an_aggressive_reference() {
    let scenario = Scenario {
        velocity: [0.3, 0.0],
        profile: Profile::Step,
        ..Scenario::default()
    };
    let on = sim(&Config::defaults(), &scenario);
    let mut off_cfg = Config::defaults();
    off_cfg.controller.erg.enabled = false;
    let off = sim(&off_cfg, &scenario);
    eprintln!("ERG on:\n{}\nERG off:\n{}", on.table(), off.table());
    assert!(
        on.scheduled_slip_pct <= 1.0 && on.scheduled_cone_pct <= 1.0,
        "ERG on: {on:?}"
    );
    assert!(
        off.scheduled_slip_pct >= on.scheduled_slip_pct + 1.0,
        "slip off {} vs on {}",
        off.scheduled_slip_pct,
        on.scheduled_slip_pct
    );
    assert!(
        off.scheduled_cone_pct >= 5.0 * on.scheduled_cone_pct.max(0.1),
        "cone off {} vs on {}",
        off.scheduled_cone_pct,
        on.scheduled_cone_pct
    );
}

#[test]
fn lockstep_runs_are_bit_identical() {
    let config = Config::defaults();
    let scenario = Scenario {
        walk_s: 2.0,
        ..Scenario::default()
    };
    let mut a = Vec::new();
    run(&config, &scenario, |r| a.push((r.truth, r.out.telemetry))).unwrap();
    let mut b = Vec::new();
    run(&config, &scenario, |r| b.push((r.truth, r.out.telemetry))).unwrap();
    assert_eq!(a.len(), b.len());
    assert!(a == b, "two runs of the same scenario differ");
}
