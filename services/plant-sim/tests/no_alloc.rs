//! `Plant::step` allocates nothing (docs/architecture.md: no heap allocation inside a tick).

mod common;

use common::*;
use husky_test_support::{CountingAlloc, allocations_in};

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

#[test]
fn step_does_not_allocate() {
    let c = config();
    let trot = Trot::new(&c);
    let commands: Vec<_> = (0..500).map(|k| trot.command(k as f64 * 5e-4)).collect();
    let th = thrust([3.0; 4]);
    let mut plant = plant();
    plant.step(&commands[0], &th);
    let (_, n) = allocations_in(|| {
        for cmd in &commands {
            std::hint::black_box(plant.step(cmd, &th));
            std::hint::black_box(plant.sample());
        }
    });
    assert_eq!(n, 0);
}
