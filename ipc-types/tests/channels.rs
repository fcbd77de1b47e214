//! Every channel of the contract, opened by two nodes under an isolated iceoryx2 prefix.
//!
//! Each test makes its own prefix (`husky_test_<pid>_<n>_`), so tests running in parallel, and
//! other processes on the machine, never share a service. Nodes are made the way every process
//! makes them (husky-runtime's `create_node`: the prefix, no iceoryx2 signal handling). At the
//! end every node is dropped and the test checks what is left in /dev/shm and /tmp/iceoryx2
//! under its prefix.

use std::sync::atomic::{AtomicU32, Ordering};

use iceoryx2::prelude::*;
use ipc_types::*;

fn unique_prefix() -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "husky_test_{}_{}_",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

fn config(prefix: &str) -> husky_config::Config {
    let mut c = husky_config::Config::defaults();
    c.ipc.prefix = prefix.to_string();
    c
}

fn node(prefix: &str, name: &str) -> Node<Ipc> {
    husky_runtime::create_node(&config(prefix), name).expect("node")
}

/// Checks that nothing of `prefix` is left in /dev/shm or /tmp/iceoryx2 but what iceoryx2 0.10
/// keeps by design (the 16-byte global management segment per prefix, see husky-runtime's
/// `shm` module), then removes that too: no other process uses this test's prefix.
fn assert_only_the_persistent_segment_is_left(prefix: &str) {
    if let Err(left) = husky_runtime::release_prefix(&config(prefix)) {
        panic!("left behind under {prefix}: {left:#?}");
    }
    assert!(husky_runtime::prefix_leftovers(&config(prefix)).is_empty());
}

fn header(seq: u64) -> Header {
    Header::new(Source::Sim, 0xE90C, seq, 1_000_000 + seq)
}

/// Publishes `msg` from node `a` and receives it on node `b`; checks that a second publisher
/// (on `b`, as a second plant would) is refused.
/// `n` more publishers on `ch`, each accepted.
fn more_publishers<T: Message>(ch: &Channel<T>, n: usize, name: &str) -> Vec<Pub<T>> {
    (0..n)
        .map(|i| {
            ipc_types::publisher(ch)
                .unwrap_or_else(|e| panic!("{name}: publisher {} of the allowed: {e}", i + 2))
        })
        .collect()
}

fn round_trip<T: Message + PartialEq>(
    a: &Node<Ipc>,
    b: &Node<Ipc>,
    open: impl Fn(&Node<Ipc>) -> Result<Channel<T>, ChannelError>,
    msg: T,
) {
    round_trip_with(a, b, open, msg, 1)
}

/// [`round_trip`] on a channel that takes `publishers` publishers: that many are accepted, one
/// more is refused.
fn round_trip_with<T: Message + PartialEq>(
    a: &Node<Ipc>,
    b: &Node<Ipc>,
    open: impl Fn(&Node<Ipc>) -> Result<Channel<T>, ChannelError>,
    msg: T,
    publishers: usize,
) {
    msg.validate()
        .unwrap_or_else(|e| panic!("{}: test sample invalid: {e}", T::NAME));
    let ca = open(a).unwrap_or_else(|e| panic!("{}: open on node a: {e}", T::NAME));
    let cb = open(b).unwrap_or_else(|e| panic!("{}: open on node b: {e}", T::NAME));
    let publisher = publisher(&ca).unwrap_or_else(|e| panic!("{}: publisher: {e}", T::NAME));
    let sub = subscriber(&cb, REALTIME_BUFFER).unwrap_or_else(|e| panic!("{}: sub: {e}", T::NAME));
    send(&publisher, &msg).unwrap_or_else(|e| panic!("{}: send: {e}", T::NAME));
    let got = sub
        .receive()
        .unwrap_or_else(|e| panic!("{}: receive: {e:?}", T::NAME))
        .unwrap_or_else(|| panic!("{}: nothing received", T::NAME));
    assert_eq!(
        *got.payload(),
        msg,
        "{}: payload changed in transit",
        T::NAME
    );
    assert!(
        sub.receive().expect("receive").is_none(),
        "{}: duplicate",
        T::NAME
    );

    let _more = more_publishers(&cb, publishers - 1, T::NAME);
    match ipc_types::publisher(&cb) {
        Err(ChannelError::PublisherTaken { service }) => {
            assert_eq!(service, ca.name().to_string());
            let text = ChannelError::PublisherTaken { service }.to_string();
            assert!(text.contains("already has a publisher"), "{text}");
        }
        Err(other) => panic!("{}: second publisher: wrong error {other}", T::NAME),
        Ok(_) => panic!("{}: a second publisher was accepted", T::NAME),
    }
}

fn samples_of_every_message() -> (
    JointState,
    BodyState,
    JointCommand,
    ThrustCommand,
    OperatorCommand,
    GrfEstimate,
    ControllerTelemetry,
    SimTruth,
    NodeStatus,
) {
    let mut js = JointState::zeroed();
    js.header = header(1);
    for i in 0..JOINTS {
        js.position[i] = 0.1 * i as f64 - 0.5;
        js.velocity[i] = -0.2 * i as f64;
        js.torque[i] = 1.5 * i as f64;
        js.status[i] = drive_status::ENABLED;
    }

    let mut bs = BodyState::zeroed();
    bs.header = header(2);
    let h = 0.5f64.sqrt();
    bs.orientation = [h, 0.0, 0.0, h];
    bs.angular_velocity = [0.1, -0.2, 0.3];
    bs.specific_force = [0.0, 0.0, 9.81];
    bs.position = [1.0, 2.0, 0.3];
    bs.velocity = [0.2, 0.0, 0.0];
    bs.valid = body_valid::ALL;

    let mut jc = JointCommand::zeroed();
    jc.header = Header::new(Source::Software, 7, 3, 42);
    jc.position = js.position;
    jc.torque_ff[5] = -3.0;
    jc.mode = JointMode::Track as u32;

    let mut tc = ThrustCommand::zeroed();
    tc.header = header(4);
    tc.thrust_n = [15.0, 15.5, 16.0, 14.5];
    tc.armed = 1;

    let mut oc = OperatorCommand::zeroed();
    oc.header = header(5);
    oc.velocity = [0.2, -0.1];
    oc.mode = OperatorMode::Walk as u32;

    let mut grf = GrfEstimate::zeroed();
    grf.header = header(6);
    grf.observer_wrench = [1.0, 2.0, 78.0, 0.1, 0.2, 0.3];
    grf.observer_force[2] = [0.5, -0.5, 19.6];
    grf.constrained_force[3] = [0.1, 0.2, 19.0];
    grf.contact_mask = 0b1111;

    let mut tel = ControllerTelemetry::zeroed();
    tel.header = header(7);
    tel.tick = 1234;
    tel.compute_ns = 8_000;
    tel.mode = ControllerMode::Walking as u32;
    tel.plant_source = Source::Sim as u32;
    tel.plant_epoch = 99;
    tel.gait_phase = 0.25;
    tel.v_w = [0.18, 0.0];
    tel.r = [0.2, 0.0];
    tel.erg_margin = f64::INFINITY;
    tel.stance_mask = 0b1001;

    let mut truth = SimTruth::zeroed();
    truth.header = header(8);
    truth.position = [0.0, 0.0, 0.3];
    truth.foot_force[1] = [0.0, 0.0, 20.0];
    truth.slip_speed = [0.0, 0.001, 0.0, 0.0];
    truth.energy = 23.5;
    truth.contact_mask = 0b1111;

    let mut st = NodeStatus::zeroed();
    st.header = Header::new(Source::Software, 3, 9, 9);
    st.set_node("plant-sim");
    st.set_detail("standing");
    st.health = Health::Ok as u32;
    st.period_ns = [500_000, 510_000, 530_000, 600_000];
    st.ticks = 2000;
    st.counters[0] = Counter::new("rejected", 3);

    (js, bs, jc, tc, oc, grf, tel, truth, st)
}

#[test]
fn two_nodes_round_trip_every_channel_and_a_second_publisher_is_refused() {
    let prefix = unique_prefix();
    {
        let a = node(&prefix, "test-a");
        let b = node(&prefix, "test-b");
        let (js, bs, jc, tc, oc, grf, tel, truth, st) = samples_of_every_message();
        round_trip(&a, &b, joint_state, js);
        round_trip(&a, &b, body_state, bs);
        round_trip(&a, &b, joint_command, jc);
        round_trip(&a, &b, thrust_command, tc);
        // Operators are not plants: `husky run` and a few `husky cmd` at once.
        round_trip_with(&a, &b, operator_command, oc, MAX_OPERATOR_PUBLISHERS);
        round_trip(&a, &b, grf_estimate, grf);
        round_trip(&a, &b, controller_telemetry, tel);
        round_trip(&a, &b, sim_truth, truth);
        round_trip(&a, &b, |n: &Node<Ipc>| node_status(n, "plant-sim"), st);
        // The status channel of another node is another service: its publisher is free.
        let other = node_status(&b, "controller").expect("open");
        assert_eq!(other.name().to_string(), "husky/status/controller");
        publisher(&other).expect("a different node's status channel has its own publisher");

        for name in [LOCKSTEP_STATE_EVENT, LOCKSTEP_COMMAND_EVENT] {
            let ea = lockstep_event(&a, name).expect("open event");
            let eb = lockstep_event(&b, name).expect("open event");
            let notifier = ea.notifier_builder().create().expect("notifier");
            let listener = eb.listener_builder().create().expect("listener");
            notifier
                .notify_with_custom_event_id(EventId::new(17))
                .expect("notify");
            let mut got = Vec::new();
            listener
                .try_wait(|a| got.push((a.id, a.count)))
                .expect("wait");
            assert_eq!(got, vec![(EventId::new(17), 1)], "{name}");
            got.clear();
            listener
                .try_wait(|a| got.push((a.id, a.count)))
                .expect("wait");
            assert!(got.is_empty(), "{name}: delivered twice");
        }
    }
    // Every node and port is dropped: nothing of this prefix may stay behind.
    assert_only_the_persistent_segment_is_left(&prefix);
}

#[test]
fn drain_newest_keeps_the_newest_valid_sample_and_counts_the_rest() {
    let prefix = unique_prefix();
    {
        let a = node(&prefix, "test-a");
        let ch = joint_state(&a).expect("open");
        let publisher = publisher(&ch).expect("publisher");
        let sub = subscriber(&ch, REALTIME_BUFFER).expect("subscriber");
        let (good, ..) = samples_of_every_message();
        let mut bad = good;
        bad.header.seq = 2;
        bad.velocity[4] = f64::NAN;
        let mut newer = good;
        newer.header.seq = 3;
        for m in [&good, &bad, &newer] {
            send(&publisher, m).expect("send");
        }
        let mut newest = None;
        let (counts, err) = drain_newest(&sub, &mut newest);
        assert_eq!(
            counts,
            Drained {
                received: 3,
                rejected: 1
            }
        );
        assert_eq!(newest.map(|m| m.header.seq), Some(3));
        let err = err.expect("the NaN is reported");
        assert_eq!(err.field(), "joint_state.velocity");
        // Nothing pending: the newest stays, nothing counted.
        let (counts, err) = drain_newest(&sub, &mut newest);
        assert_eq!((counts, err), (Drained::default(), None));
        assert_eq!(newest.map(|m| m.header.seq), Some(3));
    }
    assert_only_the_persistent_segment_is_left(&prefix);
}

#[test]
fn validate_names_the_field_of_a_nan() {
    let (mut js, ..) = samples_of_every_message();
    js.position[3] = f64::NAN;
    let e = js.validate().expect_err("NaN accepted");
    assert!(matches!(
        e,
        ValidationError::NotFinite { field: "joint_state.position", index: Some(3), value } if value.is_nan()
    ));
    assert_eq!(e.to_string(), "joint_state.position[3] = NaN: not finite");

    let (_, mut bs, ..) = samples_of_every_message();
    bs.specific_force[1] = f64::INFINITY;
    assert_eq!(
        bs.validate().expect_err("inf").field(),
        "body_state.specific_force"
    );
    // A NaN is rejected even where the validity flag says the field is unused.
    let (_, mut bs, ..) = samples_of_every_message();
    bs.valid = body_valid::IMU;
    bs.position[0] = f64::NAN;
    assert_eq!(
        bs.validate().expect_err("NaN").field(),
        "body_state.position"
    );
}

#[test]
fn validate_rejects_a_non_unit_quaternion_naming_it() {
    let (_, mut bs, .., mut truth, _) = samples_of_every_message();
    bs.orientation = [1.0, 1.0, 0.0, 0.0];
    let e = bs.validate().expect_err("non-unit quaternion accepted");
    match e {
        ValidationError::NotUnitQuaternion { field, norm } => {
            assert_eq!(field, "body_state.orientation");
            assert!((norm - 2f64.sqrt()).abs() < 1e-12);
        }
        other => panic!("wrong error {other}"),
    }
    assert!(e.to_string().contains("body_state.orientation"));
    // Within the tolerance (1e-6 on the norm) is fine; just outside is not.
    bs.orientation = [1.0 + 0.5e-6, 0.0, 0.0, 0.0];
    bs.validate().expect("within tolerance");
    bs.orientation = [1.0 + 2.0e-6, 0.0, 0.0, 0.0];
    assert_eq!(
        bs.validate().expect_err("outside").field(),
        "body_state.orientation"
    );
    truth.orientation = [0.0; 4];
    assert_eq!(
        truth.validate().expect_err("zero quaternion").field(),
        "sim_truth.orientation"
    );
}

#[test]
fn validate_rejects_unknown_enum_values_naming_the_field() {
    let (_, _, mut jc, mut tc, mut oc, _, mut tel, _, mut st) = samples_of_every_message();
    jc.mode = 7;
    assert!(matches!(
        jc.validate(),
        Err(ValidationError::UnknownEnum {
            field: "joint_command.mode",
            value: 7,
            ..
        })
    ));
    tc.armed = 2;
    assert_eq!(
        tc.validate().expect_err("armed = 2").field(),
        "thrust_command.armed"
    );
    oc.mode = 99;
    assert_eq!(
        oc.validate().expect_err("mode 99").field(),
        "operator_command.mode"
    );
    tel.mode = 6;
    assert_eq!(
        tel.validate().expect_err("mode 6").field(),
        "controller_telemetry.mode"
    );
    st.health = 17;
    assert_eq!(
        st.validate().expect_err("health 17").field(),
        "node_status.health"
    );

    let (mut js, ..) = samples_of_every_message();
    js.header.source = 0;
    let e = js.validate().expect_err("source 0");
    assert_eq!(e.field(), "header.source");
    assert_eq!(e.to_string(), "header.source = 0: unknown value");
    let (mut js, ..) = samples_of_every_message();
    js.status[11] = 1 << 20;
    assert!(matches!(
        js.validate(),
        Err(ValidationError::UnknownEnum {
            field: "joint_state.status",
            index: Some(11),
            ..
        })
    ));
}

#[test]
fn validate_rejects_out_of_range_values_naming_the_field() {
    let (_, _, _, mut tc, mut oc, ..) = samples_of_every_message();
    tc.thrust_n[2] = -1.0;
    let e = tc.validate().expect_err("negative thrust");
    assert!(matches!(
        e,
        ValidationError::OutOfRange { field: "thrust_command.thrust_n", index: Some(2), min, max, .. }
            if min == 0.0 && max == MAX_THRUST_N
    ));
    assert!(
        e.to_string()
            .starts_with("thrust_command.thrust_n[2] = -1: outside [0, "),
        "{e}"
    );
    oc.velocity[0] = 5.0;
    assert_eq!(
        oc.validate().expect_err("5 m/s").field(),
        "operator_command.velocity"
    );

    let (mut js, ..) = samples_of_every_message();
    js.torque[0] = MAX_JOINT_TORQUE * 1.01;
    assert_eq!(
        js.validate().expect_err("torque").field(),
        "joint_state.torque"
    );
    let (.., mut tel, _, _) = samples_of_every_message();
    tel.gait_phase = 1.5;
    assert_eq!(
        tel.validate().expect_err("phase").field(),
        "controller_telemetry.gait_phase"
    );
}
