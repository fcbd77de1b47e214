//! The controller over its operating range (issue 18): `husky sim` runs as the operator runs it,
//! judged from its per-tick CSV by the reader in `csv_reader/` (independent of the summary code):
//! slip and cone shares over every foot that carries load, the options at the edge of the range
//! (`--vx` beyond `v_max`, `--mu`), and the ERG's invariant. Runtimes: docs/operating-range.md.

mod csv_reader;

use std::path::PathBuf;
use std::process::Command;

use csv_reader::Run;

/// A scratch directory of this process, removed on drop.
struct Scratch(PathBuf);

impl Scratch {
    fn new(tag: &str) -> Self {
        let d = std::env::temp_dir().join(format!("husky_test_{}_{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("scratch directory");
        Self(d)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// What one `husky sim` run left: its CSV, its JSON summary and its stderr.
struct Sim {
    run: Run,
    summary: serde_json::Value,
    stderr: String,
}

fn husky_sim(tag: &str, args: &[&str]) -> Sim {
    let d = Scratch::new(tag);
    let csv = d.0.join("run.csv");
    let out = Command::new(env!("CARGO_BIN_EXE_husky"))
        .arg("sim")
        .args(args)
        .arg("--json")
        .arg("--csv")
        .arg(&csv)
        .output()
        .expect("husky sim runs");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "husky sim {args:?}: {stderr}");
    let summary = serde_json::from_slice(&out.stdout).expect("a JSON summary");
    Sim {
        run: Run::read(&csv),
        summary,
        stderr,
    }
}

fn num(v: &serde_json::Value, key: &str) -> f64 {
    v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("summary has no number {key}: {v}"))
}

/// The summary and the independent reader agree on the loaded-feet figures of the same run (the
/// CSV's 4-decimal forces and the 20 ms window counted in rows may move a sample or two).
#[test]
fn csv_reader_agrees_with_the_summary() {
    let s = husky_sim("agree", &["--duration", "3"]);
    let f = s.run.figures(0.25);
    eprintln!("{f:?}\n{:#}", s.summary);
    assert!(f.loaded > 10_000, "{f:?}");
    let n = num(&s.summary, "cone_samples");
    assert!((f.loaded as f64 - n).abs() <= 2.0, "{f:?} vs {n}");
    let tol = 200.0 / n; // two samples, in %
    for (mine, key) in [
        (f.pyramid_pct, "cone_pct"),
        (f.cone_pct, "cone_euclid_pct"),
        (f.slip_pct, "slip_pct"),
    ] {
        let theirs = num(&s.summary, key);
        assert!(
            (mine - theirs).abs() <= tol,
            "{key}: reader {mine} vs summary {theirs}"
        );
    }
    assert!((f.distance_m - num(&s.summary, "distance_m")).abs() < 1e-5);
    // The loaded feet are more than the scheduled ones: the landing foot carries load early.
    assert!(
        f.loaded as f64 > num(&s.summary, "scheduled_cone_samples"),
        "{f:?}"
    );
    // The walk window starts at the first lift-off, not at the gait's four-foot stand phase.
    let k0 = s.run.walk_start().expect("it walked");
    let t0 = s.run.get(k0, "t");
    assert!((t0 - 2.0).abs() < 0.01, "walk starts at {t0} s");
    assert_eq!(s.run.len(), 9000);
}

/// `--vx` beyond `controller.erg.v_max_m_s` runs, clamped, and says so naming v_max.
#[test]
fn a_reference_beyond_v_max_is_named() {
    let s = husky_sim(
        "vmax",
        &["--duration", "0.1", "--stand", "0.1", "--vx", "0.8"],
    );
    assert!(
        s.stderr.contains("v_max_m_s = 0.5") && s.stderr.contains("--vx 0.8"),
        "{}",
        s.stderr
    );
    let s = husky_sim(
        "vmax_ok",
        &["--duration", "0.1", "--stand", "0.1", "--vx", "0.5"],
    );
    assert!(!s.stderr.contains("v_max"), "{}", s.stderr);
}

/// `--mu` moves the ground's static coefficient with its sliding one (their ratio, 0.30 / 0.25),
/// leaves the controller's belief alone, and the summary records the ground that ran.
#[test]
fn mu_sets_the_ground_sliding_and_static_coefficients_together() {
    let s = husky_sim(
        "mu",
        &["--duration", "0.1", "--stand", "0.1", "--mu", "0.15"],
    );
    assert!((num(&s.summary, "ground_mu_coulomb") - 0.15).abs() < 1e-12);
    assert!((num(&s.summary, "ground_mu_static") - 0.18).abs() < 1e-12);
    assert!((num(&s.summary, "controller_mu") - 0.25).abs() < 1e-12);
    let s = husky_sim(
        "mu_s",
        &[
            "--duration",
            "0.1",
            "--stand",
            "0.1",
            "--mu",
            "0.15",
            "--mu-static",
            "0.2",
        ],
    );
    assert!((num(&s.summary, "ground_mu_static") - 0.2).abs() < 1e-12);
}

/// A configuration file laid over the defaults, in the scratch directory `d`.
fn config_file(d: &Scratch, name: &str, toml: &str) -> String {
    let p = d.0.join(name);
    std::fs::write(&p, toml).expect("config file");
    p.to_string_lossy().into_owned()
}

/// Runs `husky sim ARGS` (a walk of `walk_s` seconds after the default stand) and returns the
/// reader's figures at ground friction `mu`, printed for the test log.
fn judged(tag: &str, walk_s: f64, args: &[&str], mu: f64) -> csv_reader::Figures {
    let dur = walk_s.to_string();
    let mut a = vec!["--duration", dur.as_str()];
    a.extend_from_slice(args);
    let s = husky_sim(tag, &a);
    let f = s.run.figures(mu);
    eprintln!("husky sim {a:?}: {f:?}");
    f
}

/// Walk length of the speed rows, s: the ramp and three and a half seconds of steady walking.
const WALK_S: f64 = 4.0;

/// The bar's rows that the controller meets today (docs/operating-range.md): slip and Euclidean
/// cone at most 1 % over every loaded foot, judged from the CSV, observer total z RMSE at most
/// 1 % of m g and the constrained model at least 5x worse. The paper's 10 s walks (the start
/// weighs more over a short one): 8 runs of 11.5 s simulated, ~3 s each in the test profile.
#[test]
fn the_rows_within_the_bar_over_every_loaded_foot() {
    let d = Scratch::new("belief");
    let belief = config_file(&d, "belief.toml", "[controller]\nmu = 0.15\n");
    for (tag, args, mu) in [
        ("vx0.2", vec!["--vx", "0.2"], 0.25),
        ("vx0.3", vec!["--vx", "0.3"], 0.25),
        ("vx0.4", vec!["--vx", "0.4"], 0.25),
        ("vx0.5", vec!["--vx", "0.5"], 0.25),
        // Two and a half periods of the square reference.
        ("square2", vec!["--square", "2"], 0.25),
        ("vy0.2", vec!["--vx", "0", "--vy", "0.2"], 0.25),
        // Ground 0.15 / 0.18, the controller believes 0.15: judged at the ground's 0.15.
        (
            "mu0.15",
            vec!["--mu", "0.15", "--config", belief.as_str()],
            0.15,
        ),
    ] {
        let f = judged(tag, 10.0, &args, mu);
        assert!(f.walk_rows > 18_000 && f.loaded > 40_000, "{tag}: {f:?}");
        assert!(f.slip_pct <= 1.0 && f.cone_pct <= 1.0, "{tag}: {f:?}");
        assert!(
            f.pyramid_pct <= f.cone_pct,
            "{tag}: the pyramid is inside the cone"
        );
        assert!(f.observer_rmse_z <= 0.01 * 8.0 * 9.81, "{tag}: {f:?}");
        assert!(
            f.constrained_rmse_z >= 5.0 * f.observer_rmse_z,
            "{tag}: {f:?}"
        );
    }
}

/// `husky sim`'s arguments for a run on the estimate with IMU noise, `config` laid over.
fn on_the_estimate(config: &str) -> [&str; 5] {
    [
        "--state-source",
        "estimate",
        "--imu-noise",
        "--config",
        config,
    ]
}

/// The estimate's rows (`--state-source estimate --imu-noise`, 0.2 m/s, seeds 1-3): slip at most
/// 1 % and Euclidean cone at most 1.5 % over every loaded foot, the observer's total z RMSE at
/// most 1.5 % of m g and the constrained model at least 5x worse. 3 runs of 11.5 s simulated.
#[test]
fn the_estimate_rows_within_the_bar_over_every_loaded_foot() {
    let d = Scratch::new("seeds");
    for seed in 1..=3 {
        let cfg = config_file(
            &d,
            &format!("seed{seed}.toml"),
            &format!("[sim]\nseed = {seed}\n"),
        );
        let f = judged(&format!("seed{seed}"), 10.0, &on_the_estimate(&cfg), 0.25);
        assert!(
            f.walk_rows > 18_000 && f.loaded > 40_000,
            "seed {seed}: {f:?}"
        );
        assert!(f.slip_pct <= 1.0 && f.cone_pct <= 1.5, "seed {seed}: {f:?}");
        assert!(
            f.observer_rmse_z <= 0.015 * 8.0 * 9.81,
            "seed {seed}: {f:?}"
        );
        assert!(
            f.constrained_rmse_z >= 5.0 * f.observer_rmse_z,
            "seed {seed}: {f:?}"
        );
    }
}

/// The A/B stays visible over every loaded foot: from 0.3 m/s up, the raw reference (`--no-erg`)
/// slips and leaves the cone clearly more than the governed one. 6 runs of 5.5 s simulated.
#[test]
fn without_the_erg_every_speed_from_0_3_m_s_is_clearly_worse() {
    for vx in ["0.3", "0.4", "0.5"] {
        let on = judged(&format!("on{vx}"), WALK_S, &["--vx", vx], 0.25);
        let off = judged(&format!("off{vx}"), WALK_S, &["--vx", vx, "--no-erg"], 0.25);
        assert!(
            off.slip_pct >= on.slip_pct + 1.0,
            "--vx {vx}: slip off {} vs on {}",
            off.slip_pct,
            on.slip_pct
        );
        assert!(
            off.cone_pct >= 3.0 * on.cone_pct && off.pyramid_pct >= 3.0 * on.pyramid_pct,
            "--vx {vx}: cone off {off:?} vs on {on:?}"
        );
    }
}

/// The ERG's invariant over a walking run (0.4 m/s, where its prediction is often negative): in
/// every row in which the applied reference v_w moved, the margin the governor predicted for that
/// move (`erg_margin`, the same row) is non-negative. 5.5 s simulated.
#[test]
fn the_governed_reference_moves_only_on_a_non_negative_predicted_margin() {
    let s = husky_sim("invariant", &["--duration", "4", "--vx", "0.4"]);
    let moves = s.run.v_w_moves();
    assert!(moves.len() > 300, "v_w moved in {} rows", moves.len());
    let bad: Vec<(f64, f64)> = moves
        .iter()
        .map(|&k| (s.run.get(k, "t"), s.run.get(k, "erg_margin")))
        .filter(|&(_, h)| h < 0.0 || h.is_nan())
        .collect();
    assert!(
        bad.is_empty(),
        "v_w moved on a negative prediction (t, margin): {bad:?}"
    );
    // The prediction is not trivially positive here: it is negative in some walking rows.
    let k0 = s.run.walk_start().expect("it walked");
    let negative = (k0..s.run.len())
        .filter(|&k| s.run.get(k, "erg_margin") < 0.0)
        .count();
    eprintln!(
        "{} moves, {negative} walking rows with a negative prediction",
        moves.len()
    );
}

/// The 5th, 50th and 95th percentiles of the ERG's predicted margin less the measured one over
/// the rows of steady walking (t >= 4 s) in which both are finite, N.
fn prediction_error(run: &Run, mu: f64) -> [f64; 3] {
    let mut d: Vec<f64> = (0..run.len())
        .filter(|&k| run.get(k, "t") >= 4.0)
        .map(|k| run.get(k, "erg_margin") - run.measured_margin(k, mu))
        .filter(|x| x.is_finite())
        .collect();
    assert!(d.len() > 1000, "{} rows of steady walking", d.len());
    d.sort_by(f64::total_cmp);
    let q = |p: f64| d[(p * (d.len() - 1) as f64).round() as usize];
    [q(0.05), q(0.5), q(0.95)]
}

/// The ERG's prediction against the measurement, its stated error (docs/operating-range.md):
/// with the ERG on, at 0.2-0.5 m/s, the predicted margin (`erg_margin`, a minimum over the 0.3 s
/// horizon) less the measured one (min over the loaded feet of mu f_z - max(|f_x|, |f_y|), the
/// truth) lies within -3.5 .. +4.5 N in 90 % of the rows of steady walking, and the prediction is
/// pessimistic by median (0 .. 2.5 N below). The band tells: the raw reference at 0.4 m/s
/// (`--no-erg`) leaves it. 5 runs of 11.5 s simulated.
#[test]
fn the_ergs_prediction_agrees_with_the_measured_margin_to_its_stated_error() {
    for vx in ["0.2", "0.3", "0.4", "0.5"] {
        let s = husky_sim(&format!("pred{vx}"), &["--duration", "10", "--vx", vx]);
        let [lo, med, hi] = prediction_error(&s.run, 0.25);
        eprintln!("--vx {vx}: predicted - measured 5 / 50 / 95 %: {lo:.2} / {med:.2} / {hi:.2} N");
        assert!(
            lo >= -3.5 && hi <= 4.5,
            "--vx {vx}: 5..95 % {lo:.2} .. {hi:.2} N"
        );
        assert!((-2.5..=0.0).contains(&med), "--vx {vx}: median {med:.2} N");
    }
    let s = husky_sim("pred_off", &["--duration", "10", "--vx", "0.4", "--no-erg"]);
    let [lo, med, hi] = prediction_error(&s.run, 0.25);
    eprintln!("--vx 0.4 --no-erg: 5 / 50 / 95 %: {lo:.2} / {med:.2} / {hi:.2} N");
    assert!(
        lo < -3.5 || hi > 4.5,
        "without the ERG the band holds too: {lo:.2} .. {hi:.2} N"
    );
}
