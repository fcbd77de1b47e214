//! `Controller::step` while walking (the paper's scenario), and the ERG alone for a few horizons.
//!
//! `cargo bench -p husky --bench controller_step`. Besides criterion's estimates, prints the
//! per-step distribution (p50, p99, p99.9, max) over 20 000 consecutive walking ticks.

mod common;

use std::hint::black_box;
use std::time::Instant;

use criterion::{BatchSize, Criterion, criterion_group};
use husky_config::Config;
use husky_controller::erg::{Erg, ErgParams, PredFoot, PredState};
use husky_controller::{Controller, Inputs};
use husky_plant_sim::Plant;
use ipc_types::{BodyState, Header, JointState, Message, OperatorCommand, OperatorMode, Source};
use nalgebra::Vector3;

/// Runs the paper's scenario to `t_s`, returning the controller there and the next `n` plant samples.
fn walking_state(
    t_s: f64,
    n: usize,
) -> (
    Controller,
    Vec<(u64, JointState, BodyState)>,
    OperatorCommand,
) {
    let config = Config::defaults();
    let mut plant = Plant::new(&config).unwrap();
    let mut ctrl = Controller::new(&config).unwrap();
    let (mut js, mut bs, _) = plant.sample();
    let mut op = OperatorCommand::zeroed();
    let mut samples = Vec::new();
    let start = (t_s / 0.0005) as u64;
    let mut snapshot = None;
    for k in 0..start + n as u64 {
        let now = k * 500_000;
        js.header.stamp_ns = now;
        bs.header.stamp_ns = now;
        let walk = k >= 3000;
        op.header = Header::new(Source::Software, 1, if walk { 2 } else { 1 }, now);
        op.velocity = if walk { [0.2, 0.0] } else { [0.0; 2] };
        op.mode = if walk {
            OperatorMode::Walk
        } else {
            OperatorMode::Stand
        } as u32;
        if k == start {
            snapshot = Some(ctrl.clone());
        }
        if k >= start {
            samples.push((now, js, bs));
        }
        let out = ctrl.step(&Inputs {
            now_ns: now,
            joint_state: Some(&js),
            body_state: Some(&bs),
            operator: Some(&op),
            rejected: 0,
            estop: false,
        });
        (js, bs, _) = plant.step(&out.joints, &out.thrust);
    }
    (snapshot.unwrap(), samples, op)
}

fn bench(c: &mut Criterion) {
    let (ctrl, samples, op) = walking_state(4.0, 2000);
    let mut g = c.benchmark_group("controller");
    let mut i = 0usize;
    g.bench_function("step_walking", |b| {
        b.iter_batched_ref(
            || {
                // A controller at tick i of the recorded walk, and that tick's inputs.
                i = (i + 1) % 64;
                let mut c = ctrl.clone();
                for (now, js, bs) in &samples[..i] {
                    c.step(&Inputs {
                        now_ns: *now,
                        joint_state: Some(js),
                        body_state: Some(bs),
                        operator: Some(&op),
                        rejected: 0,
                        estop: false,
                    });
                }
                (c, samples[i])
            },
            |(c, (now, js, bs))| {
                black_box(c.step(&Inputs {
                    now_ns: *now,
                    joint_state: Some(js),
                    body_state: Some(bs),
                    operator: Some(&op),
                    rejected: 0,
                    estop: false,
                }))
            },
            BatchSize::SmallInput,
        )
    });
    for horizon in [0.1, 0.3, 0.6] {
        let p = ErgParams {
            kappa: 0.5,
            eta: 0.02,
            zeta: 0.05,
            delta_box: 0.01,
            delta_n: 1.0,
            horizon_s: horizon,
            step_s: 0.01,
            v_max: 0.5,
            mu: 0.25,
            uz_min: 2.0,
            omega: 2.0 * std::f64::consts::PI * 3.0,
            zeta_t: 0.3,
            mass: 8.0,
            gravity: Vector3::new(0.0, 0.0, -9.81),
            ts: 0.0005,
        };
        let mut erg = Erg::new(p, true);
        let foot = |x: f64, y: f64, from: f64, until: f64| PredFoot {
            pos: Vector3::new(x, y, 0.0),
            from_s: from,
            until_s: until,
        };
        let st = PredState {
            p: Vector3::new(0.0, 0.0, 0.48),
            v: [0.1, 0.0],
            e: [0.001, 0.0],
            thrust_force: Vector3::new(0.0, 0.0, 12.0),
            thrust_moment: Vector3::zeros(),
            feet: [
                foot(0.2, -0.12, 0.0, 0.15),
                foot(0.2, 0.12, 0.15, 0.45),
                foot(-0.15, -0.12, 0.15, 0.45),
                foot(-0.15, 0.12, 0.0, 0.15),
            ],
        };
        g.bench_function(format!("erg_update_horizon_{horizon}s"), |b| {
            b.iter(|| black_box(erg.update(black_box(&st), [0.2, 0.0])))
        });
    }
    g.finish();
}

fn distribution() {
    let (mut ctrl, samples, op) = walking_state(4.0, 20_000);
    let mut ns: Vec<u64> = Vec::with_capacity(samples.len());
    for (now, js, bs) in &samples {
        let t0 = Instant::now();
        black_box(ctrl.step(&Inputs {
            now_ns: *now,
            joint_state: Some(js),
            body_state: Some(bs),
            operator: Some(&op),
            rejected: 0,
            estop: false,
        }));
        ns.push(t0.elapsed().as_nanos() as u64);
    }
    common::print_distribution("controller step while walking", &mut ns);
}

criterion_group!(benches, bench);

fn main() {
    distribution();
    benches();
    Criterion::default().configure_from_args().final_summary();
}
