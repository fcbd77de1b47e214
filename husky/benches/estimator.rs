//! The state estimator's tick (`husky_controller::estimator`): predict with the IMU, correct with
//! the stance feet, on inputs recorded from the paper's scenario (plant with IMU noise).
//!
//! `cargo bench -p husky --bench estimator`. Besides criterion's estimates, prints the per-update
//! distribution (p50, p99, p99.9, max) over 20 000 consecutive walking ticks.

mod common;

use std::hint::black_box;
use std::time::Instant;

use criterion::{Criterion, criterion_group};
use husky::scenario::{Scenario, run};
use husky_config::Config;
use husky_controller::estimator::{Estimator, EstimatorParams, ImuLegs};
use husky_model::{LEGS, Params};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

/// One tick's estimator inputs.
struct Sample {
    q: UnitQuaternion<f64>,
    w: Vector3<f64>,
    f: Vector3<f64>,
    r: [Vector3<f64>; LEGS],
    rd: [Vector3<f64>; LEGS],
    fz: [f64; LEGS],
    contact: u32,
}

/// Walking ticks of the paper's scenario, the estimator's inputs built from the plant's truth
/// (orientation, rates, feet in the body frame, the feet's normal forces; the specific force of
/// standing): the bench measures cost, not accuracy, and the contact is the controller's stance
/// mask.
fn samples(n: usize) -> (Estimator, Vec<Sample>) {
    let mut config = Config::defaults();
    config.sim.imu.noise = true;
    let params = Params::from_config(&config);
    let mut out = Vec::new();
    let scenario = Scenario {
        walk_s: 12.0,
        ..Scenario::default()
    };
    run(&config, &scenario, |row| {
        if row.t < 3.0 || out.len() >= n {
            return;
        }
        let tr = &row.truth;
        let o = tr.orientation;
        let q = UnitQuaternion::from_quaternion(Quaternion::new(o[0], o[1], o[2], o[3]));
        let p = Vector3::from(tr.position);
        let v = Vector3::from(tr.velocity);
        let w = Vector3::from(tr.angular_velocity);
        let r: [Vector3<f64>; LEGS] =
            core::array::from_fn(|i| q.inverse() * (Vector3::from(tr.foot_position[i]) - p));
        let rd: [Vector3<f64>; LEGS] = core::array::from_fn(|i| {
            q.inverse() * (Vector3::from(tr.foot_velocity[i]) - v) - w.cross(&r[i])
        });
        out.push(Sample {
            q,
            w,
            f: q.inverse() * Vector3::new(0.0, 0.0, params.g()),
            r,
            rd,
            fz: tr.foot_force.map(|f| f[2]),
            contact: row.out.telemetry.stance_mask,
        });
    })
    .unwrap();
    (Estimator::new(EstimatorParams::from_config(&config)), out)
}

fn input(s: &Sample) -> ImuLegs<'_> {
    ImuLegs {
        q: &s.q,
        w: &s.w,
        specific_force: &s.f,
        r: &s.r,
        r_dot: &s.rd,
        contact: s.contact,
        normal_force: Some(&s.fz),
    }
}

fn bench(c: &mut Criterion) {
    let (mut est, samples) = samples(2000);
    for s in &samples[..200] {
        est.update(&input(s));
    }
    let mut i = 0usize;
    c.bench_function("estimator_update_walking", |b| {
        b.iter(|| {
            i = (i + 1) % samples.len();
            est.update(black_box(&input(&samples[i])));
            black_box(est.velocity())
        })
    });
}

fn distribution() {
    let (mut est, samples) = samples(20_000);
    let mut ns: Vec<u64> = Vec::with_capacity(samples.len());
    for s in &samples {
        let inp = input(s);
        let t0 = Instant::now();
        est.update(black_box(&inp));
        ns.push(t0.elapsed().as_nanos() as u64);
    }
    common::print_distribution("estimator update while walking", &mut ns);
}

criterion_group!(benches, bench);

fn main() {
    distribution();
    benches();
    Criterion::default().configure_from_args().final_summary();
}
