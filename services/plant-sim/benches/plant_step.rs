//! `Plant::step` on both integrators: the stick-slip step, the default (`sim.stick_slip_substeps`,
//! 1 per 0.5 ms tick, `sim.stick_slip_touchdown_substeps`, 2, in a touchdown's; goal of issue 19:
//! median under 3 us) and the RK4 reference (`sim.substeps`, 20; goal of issue 2: under 10 us).
//!
//! Two cases: standing still on four feet (every foot in contact, every friction term live) and
//! a trot-like leg motion (feet lifting and touching down), both from the settled start.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use husky_config::{Config, Integrator};
use husky_plant_sim::Plant;
use ipc_types::{JointCommand, JointMode, Message, ThrustCommand};

fn config(integrator: Integrator) -> Config {
    let mut c = Config::defaults();
    c.sim.integrator = integrator;
    c
}

fn standing(c: &mut Criterion) {
    for (name, i) in [("", Integrator::StickSlip), ("_rk4", Integrator::Rk4)] {
        standing_with(c, name, i);
    }
}

fn trotting(c: &mut Criterion) {
    for (name, i) in [("", Integrator::StickSlip), ("_rk4", Integrator::Rk4)] {
        trotting_with(c, name, i);
    }
}

fn standing_with(c: &mut Criterion, suffix: &str, integrator: Integrator) {
    let config = config(integrator);
    let mut plant = Plant::new(&config).expect("default config builds a plant");
    let mut cmd = JointCommand::zeroed();
    cmd.mode = JointMode::Track as u32;
    cmd.position = *plant.joint_positions();
    let mut thrust = ThrustCommand::zeroed();
    thrust.armed = 1;
    thrust.thrust_n = [3.0; 4];
    c.bench_function(&format!("plant_step_standing{suffix}"), |b| {
        b.iter(|| black_box(plant.step(black_box(&cmd), black_box(&thrust))))
    });
}

fn trotting_with(c: &mut Criterion, suffix: &str, integrator: Integrator) {
    let config = config(integrator);
    let mut plant = Plant::new(&config).expect("default config builds a plant");
    let q0 = *plant.joint_positions();
    let thrust = ThrustCommand::zeroed();
    let mut cmd = JointCommand::zeroed();
    cmd.mode = JointMode::Track as u32;
    let mut k = 0u64;
    c.bench_function(&format!("plant_step_trotting{suffix}"), |b| {
        b.iter(|| {
            let t = (k % 2000) as f64 * 5e-4;
            k += 1;
            for leg in 0..4 {
                // Diagonal pairs in antiphase: knee bend lifts, hip sweeps.
                let ph = if leg == 0 || leg == 3 {
                    0.0
                } else {
                    std::f64::consts::PI
                };
                let s = (2.0 * std::f64::consts::PI * 1.5 * t + ph).sin();
                cmd.position[3 * leg] = q0[3 * leg];
                cmd.position[3 * leg + 1] = q0[3 * leg + 1] + 0.15 * s;
                cmd.position[3 * leg + 2] = q0[3 * leg + 2] + 0.25 * s.max(0.0);
            }
            black_box(plant.step(black_box(&cmd), black_box(&thrust)))
        })
    });
}

criterion_group!(benches, standing, trotting);
criterion_main!(benches);
