//! Controller modes on the library (plant in the loop, lockstep): stopping ends in a four-foot
//! stand, stale or invalid inputs hold, a new plant epoch re-initialises and never resumes
//! walking; the controller is passive after a start, a Hold, a new epoch, a stall or an e-stop
//! until an operator's Stand; the e-stop from every state reaches the outputs at once.

use husky_config::Config;
use husky_controller::{Controller, Inputs, Outputs};
use husky_plant_sim::Plant;
use ipc_types::{
    BodyState, ControllerMode, Header, JointMode, JointState, Message, OperatorCommand,
    OperatorMode, Source, hold_reason, operator_flags,
};

struct Loop {
    plant: Plant,
    ctrl: Controller,
    js: JointState,
    bs: BodyState,
    op: OperatorCommand,
    k: u64,
    estop: bool,
    /// Added to the controller's clock from now on (a stall of its own loop).
    clock_jump_ns: u64,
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
            estop: false,
            clock_jump_ns: 0,
        }
    }
    /// Started, told to Stand, and stood up (1.2 s).
    fn standing() -> Self {
        let mut l = Self::new();
        l.operator(OperatorMode::Stand, 0.0);
        l.run(1.2);
        assert_eq!(l.ctrl.mode(), ControllerMode::Standing);
        l
    }
    /// Standing, then walking at 0.2 m/s for 2 s.
    fn walking() -> Self {
        let mut l = Self::standing();
        l.operator(OperatorMode::Walk, 0.2);
        l.run(2.0);
        assert_eq!(l.ctrl.mode(), ControllerMode::Walking);
        l
    }
    fn operator(&mut self, mode: OperatorMode, vx: f64) {
        let seq = self.op.header.seq + 1;
        self.op.header = Header::new(Source::Software, 1, seq, 0);
        self.op.mode = mode as u32;
        self.op.velocity = [vx, 0.0];
        self.op.flags = 0;
    }
    fn raw_operator(&mut self, op: OperatorCommand) {
        let seq = self.op.header.seq + 1;
        self.op = op;
        self.op.header = Header::new(Source::Software, 1, seq, 0);
    }
    /// One lockstep tick; `age_ns` makes the plant data look that old.
    fn tick(&mut self, age_ns: u64, rejected: u32) -> Outputs {
        self.tick_aged(age_ns, age_ns, rejected)
    }
    /// One lockstep tick with the JointState `joint_age_ns` and the BodyState `body_age_ns` old.
    fn tick_aged(&mut self, joint_age_ns: u64, body_age_ns: u64, rejected: u32) -> Outputs {
        let now = self.k * 500_000 + 1_000_000_000 + self.clock_jump_ns;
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
            estop: self.estop,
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

/// Passive: joints held where they are (EStop: e-stopped), thrust zero, disarmed.
fn assert_passive(out: &Outputs, what: &str) {
    let joints = if out.telemetry.mode == ControllerMode::EStop as u32 {
        JointMode::EStop
    } else {
        JointMode::Hold
    };
    assert_eq!(out.joints.mode, joints as u32, "{what}: joints");
    assert_eq!(out.joints.velocity, [0.0; 12], "{what}: joint velocities");
    assert_eq!(out.thrust.thrust_n, [0.0; 4], "{what}: thrust");
    assert_eq!(out.thrust.armed, 0, "{what}: armed");
}

#[test]
fn stop_ends_the_gait_in_a_four_foot_stand() {
    let mut l = Loop::standing();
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
fn stale_inputs_hold_and_a_new_epoch_waits_for_a_stand_and_never_walks_on_its_own() {
    let mut l = Loop::walking();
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
    // A new plant epoch: the controller stays passive (it does not stand, let alone walk,
    // although the operator's last command, same sequence number, still says Walk).
    l.js.header.epoch = 99;
    l.bs.header.epoch = 99;
    for _ in 0..6000 {
        let out = l.tick(0, 0);
        assert_eq!(l.ctrl.mode(), ControllerMode::Hold);
        assert_passive(&out, "after a new epoch");
    }
    let out = l.tick(0, 0);
    assert_eq!(out.telemetry.hold_reason, hold_reason::AWAITING_STAND);
    // A Walk is not a Stand.
    l.operator(OperatorMode::Walk, 0.2);
    l.run(0.5);
    assert_eq!(l.ctrl.mode(), ControllerMode::Hold);
    // Stand: stands, and does not walk on its own.
    l.operator(OperatorMode::Stand, 0.0);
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
    let mut l = Loop::standing();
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
    let mut l = Loop::standing();
    let out = l.tick_aged(6_000_000, 0, 0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Hold);
    assert_eq!(out.telemetry.hold_reason, hold_reason::JOINT_STATE_STALE);
}

#[test]
fn after_a_start_the_controller_is_passive_until_an_operators_stand() {
    let mut l = Loop::new();
    // 2 s of fresh inputs (recover_ticks is 20 ticks): no stand-up on its own.
    for k in 0..4000 {
        let out = l.tick(0, 0);
        assert_eq!(l.ctrl.mode(), ControllerMode::Idle, "tick {k}");
        assert_passive(&out, "idle");
    }
    // Walk and Stop are not a Stand.
    for mode in [OperatorMode::Walk, OperatorMode::Stop, OperatorMode::Keep] {
        l.operator(mode, 0.2);
        let out = l.run(0.1);
        assert_eq!(l.ctrl.mode(), ControllerMode::Idle, "{mode:?}");
        assert_passive(&out, "idle after a non-Stand");
    }
    // The Stand, with fresh inputs: Standing at the next tick, the joints tracking.
    l.operator(OperatorMode::Stand, 0.0);
    let out = l.tick(0, 0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Standing);
    assert_eq!(out.joints.mode, JointMode::Track as u32);
    assert_eq!(out.thrust.armed, 1);
}

#[test]
fn a_stand_before_the_inputs_are_fresh_waits_for_them_and_a_new_epoch_cancels_it() {
    // At start: the Stand with the first sample; Standing exactly when the inputs have been
    // fresh for recover_ticks (the tick the controller used to stand up on its own).
    let recover = husky_config::Config::defaults()
        .controller
        .safety
        .recover_ticks as usize;
    let mut l = Loop::new();
    l.operator(OperatorMode::Stand, 0.0);
    for k in 1..recover {
        let out = l.tick(0, 0);
        assert_eq!(l.ctrl.mode(), ControllerMode::Idle, "tick {k}");
        assert_passive(&out, "not yet fresh");
    }
    l.tick(0, 0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Standing);

    // In Hold: a Stand while the data is stale waits until it is fresh again.
    let mut l = Loop::standing();
    l.tick(6_000_000, 0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Hold);
    l.operator(OperatorMode::Stand, 0.0);
    for _ in 0..100 {
        let out = l.tick(6_000_000, 0);
        assert_eq!(l.ctrl.mode(), ControllerMode::Hold);
        assert_passive(&out, "stale");
    }
    assert!(l.ctrl.machine().stand_pending);
    for _ in 0..recover - 1 {
        l.tick(0, 0);
        assert_eq!(l.ctrl.mode(), ControllerMode::Hold);
    }
    l.tick(0, 0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Standing);

    // The same, but a new plant epoch comes before the data is fresh: the Stand is cancelled.
    let mut l = Loop::standing();
    l.tick(6_000_000, 0);
    l.operator(OperatorMode::Stand, 0.0);
    l.tick(6_000_000, 0);
    assert!(l.ctrl.machine().stand_pending);
    l.js.header.epoch = 42;
    l.bs.header.epoch = 42;
    let out = l.run(1.0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Hold);
    assert_eq!(out.telemetry.hold_reason, hold_reason::AWAITING_STAND);
    assert_passive(&out, "new epoch");
    // A Stop cancels a pending Stand too.
    let mut l = Loop::standing();
    l.tick(6_000_000, 0);
    l.operator(OperatorMode::Stand, 0.0);
    l.tick(6_000_000, 0);
    l.operator(OperatorMode::Stop, 0.0);
    l.tick(6_000_000, 0);
    l.run(1.0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Hold);
}

/// A named way to bring the loop into a mode.
type Setup = (&'static str, fn() -> Loop);

#[test]
fn the_estop_from_every_state_reaches_the_outputs_at_once_and_only_a_clear_then_a_stand_ends_it() {
    let states: [Setup; 4] = [
        ("Idle", || {
            let mut l = Loop::new();
            l.run(0.5);
            assert_eq!(l.ctrl.mode(), ControllerMode::Idle);
            l
        }),
        ("Standing", Loop::standing),
        ("Walking", Loop::walking),
        ("Hold", || {
            let mut l = Loop::standing();
            l.tick(6_000_000, 0);
            assert_eq!(l.ctrl.mode(), ControllerMode::Hold);
            l
        }),
    ];
    for (name, make) in states {
        let mut l = make();
        l.estop = true;
        // The very tick the latch is set.
        let out = l.tick(0, 0);
        assert_eq!(l.ctrl.mode(), ControllerMode::EStop, "{name}");
        assert_eq!(out.telemetry.mode, ControllerMode::EStop as u32, "{name}");
        assert_ne!(out.telemetry.hold_reason & hold_reason::ESTOP, 0, "{name}");
        assert_passive(&out, name);
        // Latched: a Stand (or a Walk) does nothing.
        l.operator(OperatorMode::Stand, 0.0);
        for _ in 0..2000 {
            let out = l.tick(0, 0);
            assert_eq!(l.ctrl.mode(), ControllerMode::EStop, "{name}");
            assert_passive(&out, name);
        }
        l.operator(OperatorMode::Walk, 0.2);
        let out = l.run(0.5);
        assert_eq!(l.ctrl.mode(), ControllerMode::EStop, "{name}");
        assert_passive(&out, name);
        // The clear: passive Hold, waiting for a Stand given after it.
        l.estop = false;
        for _ in 0..4000 {
            let out = l.tick(0, 0);
            assert_eq!(
                l.ctrl.mode(),
                ControllerMode::Hold,
                "{name} after the clear"
            );
            assert_passive(&out, name);
        }
        let out = l.tick(0, 0);
        assert_eq!(
            out.telemetry.hold_reason,
            hold_reason::AWAITING_STAND,
            "{name}"
        );
        l.operator(OperatorMode::Stand, 0.0);
        let out = l.tick(0, 0);
        assert_eq!(l.ctrl.mode(), ControllerMode::Standing, "{name}");
        assert_eq!(out.joints.mode, JointMode::Track as u32, "{name}");
    }
}

#[test]
fn a_stall_of_the_controllers_own_clock_holds_then_waits_for_a_stand() {
    let mut l = Loop::walking();
    // The controller's loop stops for 200 ms (SIGSTOP, a stalled core); the plant runs on, so
    // its samples are fresh when the controller wakes: only its own clock shows the stall.
    l.clock_jump_ns = 200_000_000;
    let out = l.tick(0, 0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Hold);
    assert_eq!(out.telemetry.hold_reason, hold_reason::STALLED);
    assert_passive(&out, "stalled");
    // Then the usual recovery, which is passive: it waits for a Stand.
    let out = l.run(1.0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Hold);
    assert_eq!(out.telemetry.hold_reason, hold_reason::AWAITING_STAND);
    l.operator(OperatorMode::Stand, 0.0);
    l.run(1.5);
    assert_eq!(l.ctrl.mode(), ControllerMode::Standing);
    // A gap of 4.5 ms (under the 5 ms staleness limit) is not a stall.
    l.clock_jump_ns += 4_000_000;
    let out = l.tick(0, 0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Standing);
    assert_eq!(out.telemetry.hold_reason, 0);
}

#[test]
fn a_malformed_operator_command_is_ignored_and_the_walk_goes_on() {
    let mut l = Loop::walking();
    let r0 = l.run(0.1).telemetry.r;
    assert_eq!(r0, [0.2, 0.0]);
    for bad in [
        OperatorCommand {
            mode: 99,
            ..OperatorCommand::zeroed()
        },
        OperatorCommand {
            mode: OperatorMode::Stop as u32,
            velocity: [f64::NAN, 0.0],
            ..OperatorCommand::zeroed()
        },
        OperatorCommand {
            mode: OperatorMode::Stop as u32,
            flags: 0x80,
            ..OperatorCommand::zeroed()
        },
    ] {
        l.raw_operator(bad);
        let out = l.run(0.5);
        assert_eq!(l.ctrl.mode(), ControllerMode::Walking, "{bad:?}");
        assert_eq!(out.telemetry.r, r0, "{bad:?}");
        assert_eq!(out.telemetry.hold_reason, 0);
    }
}

#[test]
fn a_mode_only_command_keeps_the_velocity() {
    let mut l = Loop::standing();
    // `husky cmd --vx 0.25`, then `husky cmd --mode walk` (no velocity: KEEP_VELOCITY).
    l.operator(OperatorMode::Keep, 0.25);
    l.run(0.1);
    l.operator(OperatorMode::Walk, 0.0);
    l.op.flags = operator_flags::KEEP_VELOCITY;
    let out = l.run(3.0);
    assert_eq!(l.ctrl.mode(), ControllerMode::Walking);
    assert_eq!(out.telemetry.r, [0.25, 0.0]);
    assert!(
        out.telemetry.v_w[0] > 0.1,
        "walks in place: {:?}",
        out.telemetry.v_w
    );
}
