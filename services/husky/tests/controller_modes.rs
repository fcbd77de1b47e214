//! Controller modes on the library (plant in the loop, lockstep): stopping ends in a four-foot
//! stand, stale or invalid inputs hold, a new plant epoch re-initialises and never resumes walking.

use husky_config::Config;
use husky_controller::{Controller, Inputs, Outputs};
use husky_plant_sim::Plant;
use ipc_types::{
    BodyState, ControllerMode, Header, JointState, Message, OperatorCommand, OperatorMode, Source,
    hold_reason,
};

struct Loop {
    plant: Plant,
    ctrl: Controller,
    js: JointState,
    bs: BodyState,
    op: OperatorCommand,
    k: u64,
}

impl Loop {
    fn new() -> Self {
        let config = Config::defaults();
        let plant = Plant::new(&config).unwrap();
        let (js, bs, _) = plant.sample();
        Self {
            ctrl: Controller::new(&config).unwrap(),
            plant,
            js,
            bs,
            op: OperatorCommand::zeroed(),
            k: 0,
        }
    }
    fn operator(&mut self, mode: OperatorMode, vx: f64) {
        let seq = self.op.header.seq + 1;
        self.op.header = Header::new(Source::Software, 1, seq, 0);
        self.op.mode = mode as u32;
        self.op.velocity = [vx, 0.0];
    }
    /// One lockstep tick; `age_ns` makes the plant data look that old.
    fn tick(&mut self, age_ns: u64, rejected: u32) -> Outputs {
        self.tick_aged(age_ns, age_ns, rejected)
    }
    /// One lockstep tick with the JointState `joint_age_ns` and the BodyState `body_age_ns` old.
    fn tick_aged(&mut self, joint_age_ns: u64, body_age_ns: u64, rejected: u32) -> Outputs {
        let now = self.k * 500_000 + 1_000_000_000;
        self.k += 1;
        self.js.header.stamp_ns = now - joint_age_ns;
        self.bs.header.stamp_ns = now - body_age_ns;
        self.op.header.stamp_ns = now;
        let out = self.ctrl.step(&Inputs {
            now_ns: now,
            joint_state: Some(&self.js),
            body_state: Some(&self.bs),
            operator: Some(&self.op),
            rejected,
        });
        (self.js, self.bs, _) = self.plant.step(&out.joints, &out.thrust);
        out
    }
    fn run(&mut self, seconds: f64) -> Outputs {
        let mut out = self.tick(0, 0);
        for _ in 1..(seconds / 0.0005) as usize {
            out = self.tick(0, 0);
        }
        out
    }
}

#[test]
fn stop_ends_the_gait_in_a_four_foot_stand() {
    let mut l = Loop::new();
    l.run(1.2);
    assert_eq!(l.ctrl.mode(), ControllerMode::Standing);
    l.operator(OperatorMode::Walk, 0.2);
    l.run(3.0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Walking);
    l.operator(OperatorMode::Stop, 0.0);
    let out = l.run(2.0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Standing);
    assert_eq!(out.telemetry.stance_mask, 0b1111);
    assert_eq!(out.telemetry.v_w, [0.0, 0.0]);
    let v = l.bs.velocity;
    assert!(
        v[0].abs() < 0.02 && v[1].abs() < 0.02,
        "body still moving: {v:?}"
    );
}

#[test]
fn stale_inputs_hold_and_a_new_epoch_stands_up_without_walking() {
    let mut l = Loop::new();
    l.run(1.2);
    l.operator(OperatorMode::Walk, 0.2);
    l.run(2.0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Walking);
    // Inputs 6 ms old (stale_after 5 ms): Hold at once, zero thrust, disarmed.
    let out = l.tick(6_000_000, 0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Hold);
    assert_ne!(
        out.telemetry.hold_reason & hold_reason::JOINT_STATE_STALE,
        0
    );
    assert_eq!(out.thrust.thrust_n, [0.0; 4]);
    assert_eq!(out.thrust.armed, 0);
    // A rejected (invalid) sample holds too.
    let out = l.tick(0, 1);
    assert_eq!(l.ctrl.mode(), ControllerMode::Hold);
    assert_ne!(out.telemetry.hold_reason & hold_reason::INVALID_INPUT, 0);
    assert_eq!(out.telemetry.rejected_inputs, 1);
    // A new plant epoch: the controller recovers into Standing and does not walk on its own,
    // although the operator's last command (same sequence number) still says Walk.
    l.js.header.epoch = 99;
    l.bs.header.epoch = 99;
    l.run(3.0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Standing);
    assert_eq!(l.ctrl.v_w(), [0.0, 0.0]);
    // Told again: walks.
    l.operator(OperatorMode::Walk, 0.2);
    l.run(1.0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Walking);
}

#[test]
fn a_body_state_is_stale_after_its_own_longer_limit() {
    // The shipped limits: JointState 5 ms, BodyState 20 ms (hardware attitude at 250 Hz).
    let mut l = Loop::new();
    l.run(1.2);
    assert_eq!(l.ctrl.mode(), ControllerMode::Standing);
    // A BodyState 12 ms old (three late 250 Hz frames) with fresh joints: still standing.
    for _ in 0..10 {
        let out = l.tick_aged(0, 12_000_000, 0);
        assert_eq!(l.ctrl.mode(), ControllerMode::Standing);
        assert_eq!(out.telemetry.hold_reason, 0);
    }
    // 21 ms old: Hold, naming the body state alone.
    let out = l.tick_aged(0, 21_000_000, 0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Hold);
    assert_eq!(out.telemetry.hold_reason, hold_reason::BODY_STATE_STALE);
    // Joints 6 ms old with a fresh body: Hold, naming the joints alone.
    let mut l = Loop::new();
    l.run(1.2);
    let out = l.tick_aged(6_000_000, 0, 0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Hold);
    assert_eq!(out.telemetry.hold_reason, hold_reason::JOINT_STATE_STALE);
}
