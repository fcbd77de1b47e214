//! The safety channel: several publishers, every sample applied in order, and anything that is
//! not a well-formed clear or fault reset read as an e-stop.

use std::sync::atomic::{AtomicU32, Ordering};

use ipc_types::*;

fn unique_prefix() -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "husky_test_safety_{}_{}_",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

fn config(prefix: &str) -> husky_config::Config {
    let mut c = husky_config::Config::defaults();
    c.ipc.prefix = prefix.to_string();
    c
}

fn cmd(action: SafetyAction) -> SafetyCommand {
    let mut c = SafetyCommand::new(action, "test");
    c.header = Header::new(Source::Software, 7, 1, 1);
    c
}

#[test]
fn well_formed_commands_read_as_what_they_name() {
    assert_eq!(cmd(SafetyAction::EStop).action(), SafetyAction::EStop);
    assert_eq!(cmd(SafetyAction::Clear).action(), SafetyAction::Clear);
    assert_eq!(
        cmd(SafetyAction::ResetFaults).action(),
        SafetyAction::ResetFaults
    );
    assert_eq!(cmd(SafetyAction::Clear).origin(), "test");
    cmd(SafetyAction::Clear).validate().expect("valid");
}

#[test]
fn malformed_commands_are_estops_never_ignored() {
    // Unknown action values, including 0 (an all-zero message) and values that would be a
    // clear in a bit pattern with stray bits.
    for raw in [0u32, 4, 0x102, u32::MAX] {
        let mut c = cmd(SafetyAction::Clear);
        c.action = raw;
        assert_eq!(c.action(), SafetyAction::EStop, "action {raw}");
        assert!(c.validate().is_err());
    }
    // A clear with a bad header source.
    let mut c = cmd(SafetyAction::Clear);
    c.header.source = 99;
    assert_eq!(c.action(), SafetyAction::EStop);
    // A reset whose origin is not UTF-8.
    let mut c = cmd(SafetyAction::ResetFaults);
    c.origin = [0xFF; 24];
    assert_eq!(c.action(), SafetyAction::EStop);
    // The zeroed message is an e-stop.
    assert_eq!(SafetyCommand::zeroed().action(), SafetyAction::EStop);
}

#[test]
fn the_latch_holds_until_an_explicit_clear_and_refuses_resets_while_latched() {
    let mut l = EStopLatch::new();
    assert!(!l.latched());
    // A clear with nothing latched does nothing.
    l.apply(&cmd(SafetyAction::Clear));
    assert!(!l.latched() && !l.take_cleared());
    // A reset while released is taken once.
    l.apply(&cmd(SafetyAction::ResetFaults));
    assert!(l.take_reset_request());
    assert!(!l.take_reset_request());
    // E-stop latches; a reset is refused and counted.
    l.apply(&cmd(SafetyAction::EStop));
    assert!(l.latched());
    l.apply(&cmd(SafetyAction::ResetFaults));
    assert!(!l.take_reset_request());
    assert_eq!(l.refused_resets(), 1);
    // Clear releases it once.
    l.apply(&cmd(SafetyAction::Clear));
    assert!(!l.latched());
    assert!(l.take_cleared());
    assert!(!l.take_cleared());
    // A clear followed by an e-stop in the same batch: latched, and the clear is gone.
    l.apply(&cmd(SafetyAction::EStop));
    l.apply(&cmd(SafetyAction::Clear));
    l.apply(&cmd(SafetyAction::EStop));
    assert!(l.latched());
    assert!(!l.take_cleared());
    assert_eq!(l.estops(), 3);
    l.engage();
    assert_eq!(l.estops(), 4);
}

#[test]
fn several_processes_publish_on_the_safety_channel_and_every_sample_is_applied_in_order() {
    let prefix = unique_prefix();
    let cfg = config(&prefix);
    {
        let a = husky_runtime::create_node(&cfg, "safety_a").expect("node a");
        let b = husky_runtime::create_node(&cfg, "safety_b").expect("node b");
        let r = husky_runtime::create_node(&cfg, "safety_r").expect("node r");
        let ca = safety_command(&a).expect("open a");
        let cb = safety_command(&b).expect("open b");
        let cr = safety_command(&r).expect("open r");
        let pa = publisher(&ca).expect("first publisher");
        let pb = publisher(&cb).expect("a second publisher is allowed on the safety channel");
        let sub = subscriber(&cr, SUBSCRIBER_MAX_BUFFER).expect("subscriber");
        let mut latch = EStopLatch::new();

        send(&pa, &cmd(SafetyAction::EStop)).expect("send");
        assert_eq!(drain_safety(&sub, &mut latch), 1);
        assert!(latch.latched());

        // A malformed message from the other publisher after a clear: still an e-stop.
        send(&pb, &cmd(SafetyAction::Clear)).expect("send");
        let mut bad = cmd(SafetyAction::Clear);
        bad.action = 77;
        send(&pb, &bad).expect("send");
        assert_eq!(drain_safety(&sub, &mut latch), 2);
        assert!(
            latch.latched(),
            "the malformed message after the clear latches again"
        );

        send(&pa, &cmd(SafetyAction::Clear)).expect("send");
        assert_eq!(drain_safety(&sub, &mut latch), 1);
        assert!(!latch.latched());
        assert!(latch.take_cleared());
        assert_eq!(latch.estops(), 2);
    }
    husky_runtime::release_prefix(&cfg).expect("release prefix");
}

#[test]
fn a_listener_that_opens_a_channel_first_does_not_lock_its_owners_out() {
    // The recorder starts before the stack: the channels it creates must take the owners' QoS.
    let prefix = unique_prefix();
    let cfg = config(&prefix);
    {
        let rec = husky_runtime::create_node(&cfg, "listener").expect("node");
        let own = husky_runtime::create_node(&cfg, "owner").expect("node");
        let _op = open_channel_as_owned::<OperatorCommand>(&rec, OperatorCommand::SERVICE)
            .expect("listener opens the operator channel");
        let _sf = open_channel_as_owned::<SafetyCommand>(&rec, SafetyCommand::SERVICE)
            .expect("listener opens the safety channel");
        let _js = open_channel_as_owned::<JointState>(&rec, JointState::SERVICE)
            .expect("listener opens the joint state");
        operator_command(&own).expect("the controller still opens the operator channel");
        safety_command(&own).expect("the safety channel still opens");
        joint_state(&own).expect("the plant still opens the joint state");
    }
    husky_runtime::release_prefix(&cfg).expect("release prefix");
}
