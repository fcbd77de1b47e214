//! `Controller::step` allocates nothing: a counting global allocator around a walking run.

use husky_config::Config;
use husky_controller::{Controller, Inputs};
use husky_plant_sim::Plant;
use husky_test_support::{CountingAlloc, allocations_in};
use ipc_types::{ControllerMode, Header, Message, OperatorCommand, OperatorMode, Source};

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

#[test]
fn controller_step_allocates_nothing_while_standing_walking_and_holding() {
    walk_and_count(&Config::defaults());
}

#[test]
fn controller_step_on_the_estimate_with_imu_noise_allocates_nothing() {
    let mut config = Config::defaults();
    config.controller.state_source = husky_config::StateSource::Estimate;
    config.sim.imu.noise = true;
    walk_and_count(&config);
}

fn walk_and_count(config: &Config) {
    let config = config.clone();
    let mut plant = Plant::new(&config).unwrap();
    let mut ctrl = Controller::new(&config).unwrap();
    let (mut js, mut bs, _) = plant.sample();
    let mut op = OperatorCommand::zeroed();
    let mut counted_ticks = 0u64;
    let mut allocations = 0u64;
    let mut seen_walking = false;
    for k in 0..8000u64 {
        let now_ns = k * 500_000;
        js.header.stamp_ns = now_ns;
        bs.header.stamp_ns = now_ns;
        let walk = k >= 3000;
        op.header = Header::new(Source::Software, 1, if walk { 2 } else { 1 }, now_ns);
        op.velocity = if walk { [0.2, 0.0] } else { [0.0, 0.0] };
        op.mode = if walk {
            OperatorMode::Walk
        } else {
            OperatorMode::Stand
        } as u32;
        // The last 200 ticks: stale inputs, so Hold is exercised too.
        let stale = k >= 7800;
        let inputs = Inputs {
            now_ns: if stale { now_ns + 50_000_000 } else { now_ns },
            joint_state: Some(&js),
            body_state: Some(&bs),
            operator: Some(&op),
            rejected: 0,
            estop: false,
        };
        // Only the test's own thread is counted: the test harness allocates on its other threads.
        let (out, n) = allocations_in(|| ctrl.step(&inputs));
        allocations += n;
        counted_ticks += 1;
        seen_walking |= ctrl.mode() == ControllerMode::Walking;
        (js, bs, _) = plant.step(&out.joints, &out.thrust);
    }
    assert!(seen_walking, "the run must reach Walking");
    assert_eq!(ctrl.mode(), ControllerMode::Hold);
    assert_eq!(
        allocations, 0,
        "allocations in {counted_ticks} ticks (this test binary's)"
    );
}
