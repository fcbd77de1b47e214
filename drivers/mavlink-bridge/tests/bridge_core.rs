//! The sans-I/O bridge on virtual time: schedules, back-ends, commands, failsafes, BodyState.
//! Every time here is exact (no clock, no sockets), so the assertions are exact too.

use husky_config::{Config, MavBackend, Mavlink};
use husky_mavlink_bridge::bridge::Failsafe;
use husky_mavlink_bridge::{Bridge, BridgeConfig, MavHeader, MavMessage};
use ipc_types::{Header, Health, Message, Source, ThrustCommand, body_valid};
use mavlink::dialects::common::*;

const MS: u64 = 1_000_000;
const T0: u64 = 1_000 * MS;

fn section(backend: MavBackend) -> Mavlink {
    let mut m = Config::defaults().mavlink;
    m.backend = backend;
    m.heartbeat_timeout_ms = 1000.0;
    m
}

fn bridge(m: &Mavlink) -> Bridge {
    Bridge::new(BridgeConfig::from_config(m).unwrap(), 7, T0)
}

/// The autopilot's answer to a PARAM_SET: the value it now holds, echoed.
fn echo(set: &PARAM_SET_DATA) -> MavMessage {
    MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
        param_value: set.param_value,
        param_count: 900,
        param_index: 17,
        param_id: set.param_id,
        param_type: set.param_type,
    })
}

fn param_sets(out: &[MavMessage]) -> Vec<PARAM_SET_DATA> {
    out.iter()
        .filter_map(|m| match m {
            MavMessage::PARAM_SET(p) => Some(p.clone()),
            _ => None,
        })
        .collect()
}

/// A bridge whose autopilot confirmed every failsafe parameter just before T0 (its heartbeat at
/// T0 - 10 ms, so nothing of the schedules that start at T0 is consumed).
fn ready(m: &Mavlink) -> Bridge {
    let mut b = bridge(m);
    let t = T0 - 10 * MS;
    b.on_mavlink(&AUTOPILOT, &heartbeat(false), t);
    for _ in 0..husky_config::MAX_AUTOPILOT_PARAMS {
        let out: Vec<MavMessage> = b.poll(t).iter().cloned().collect();
        for p in param_sets(&out) {
            b.on_mavlink(&AUTOPILOT, &echo(&p), t);
        }
    }
    assert!(b.params().confirmed(), "{:?}", b.params().state());
    b
}

fn cmd(thrust: [f64; 4], armed: bool) -> ThrustCommand {
    let mut c = ThrustCommand::zeroed();
    c.header = Header::new(Source::Software, 1, 0, 0);
    c.thrust_n = thrust;
    c.armed = u32::from(armed);
    c
}

const AUTOPILOT: MavHeader = MavHeader {
    system_id: 1,
    component_id: 1,
    sequence: 0,
};

fn heartbeat(armed: bool) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: if armed {
            MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
        } else {
            MavModeFlag::empty()
        },
        system_status: MavState::MAV_STATE_STANDBY,
        mavlink_version: 3,
    })
}

fn ack(command: MavCmd, result: MavResult) -> MavMessage {
    MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
        command,
        result,
        progress: 0,
        result_param2: 0,
        target_system: 1,
        target_component: 191,
    })
}

fn commands(out: &[MavMessage], which: MavCmd) -> Vec<COMMAND_LONG_DATA> {
    out.iter()
        .filter_map(|m| match m {
            MavMessage::COMMAND_LONG(c) if c.command == which => Some(c.clone()),
            _ => None,
        })
        .collect()
}

/// Polls every `step` from `from` to `to` (exclusive), handing every ack-able command to `peer`.
fn run(
    b: &mut Bridge,
    from: u64,
    to: u64,
    step: u64,
    mut each: impl FnMut(&mut Bridge, u64, &[MavMessage]),
) {
    let mut t = from;
    while t < to {
        let out: Vec<MavMessage> = b.poll(t).iter().cloned().collect();
        each(b, t, &out);
        t += step;
    }
}

#[test]
fn heartbeat_once_a_second_as_gcs_and_thrust_at_100_hz() {
    let mut b = bridge(&section(MavBackend::Px4));
    let (mut hb, mut thrust) = (vec![], 0);
    run(&mut b, T0, T0 + 3500 * MS, MS, |_, t, out| {
        for m in out {
            match m {
                MavMessage::HEARTBEAT(h) => hb.push((t, h.clone())),
                MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_DO_SET_ACTUATOR => {
                    thrust += 1
                }
                _ => {}
            }
        }
    });
    assert_eq!(
        hb.iter().map(|h| h.0).collect::<Vec<_>>(),
        [T0, T0 + 1000 * MS, T0 + 2000 * MS, T0 + 3000 * MS]
    );
    for (_, h) in &hb {
        // MAV_TYPE_GCS (mavlink.heartbeat_mav_type = 6): PX4's data-link-loss failsafe counts it.
        assert_eq!(h.mavtype, MavType::MAV_TYPE_GCS);
        assert_eq!(h.autopilot, MavAutopilot::MAV_AUTOPILOT_INVALID);
        assert!(
            h.base_mode.is_empty(),
            "our heartbeat must not claim to be armed"
        );
    }
    assert_eq!(thrust, 350);
}

#[test]
fn message_intervals_are_requested_one_after_the_other() {
    let mut b = bridge(&section(MavBackend::Px4));
    let first = commands(
        &b.poll(T0).iter().cloned().collect::<Vec<_>>(),
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
    );
    assert_eq!(first.len(), 1);
    assert_eq!(
        (first[0].param1, first[0].param2, first[0].param7),
        (31.0, 4000.0, 0.0)
    );
    assert!(
        commands(
            &b.poll(T0 + MS).iter().cloned().collect::<Vec<_>>(),
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL
        )
        .is_empty()
    );
    b.on_mavlink(
        &AUTOPILOT,
        &ack(
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            MavResult::MAV_RESULT_ACCEPTED,
        ),
        T0 + 2 * MS,
    );
    let second = commands(
        &b.poll(T0 + 3 * MS).iter().cloned().collect::<Vec<_>>(),
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
    );
    assert_eq!((second[0].param1, second[0].param2), (105.0, 4000.0));
    b.on_mavlink(
        &AUTOPILOT,
        &ack(
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            MavResult::MAV_RESULT_ACCEPTED,
        ),
        T0 + 4 * MS,
    );
    run(&mut b, T0 + 5 * MS, T0 + 3000 * MS, MS, |_, _, out| {
        assert!(commands(out, MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL).is_empty());
    });
    assert_eq!(b.counters().cmd_refused + b.counters().cmd_timeout, 0);
}

#[test]
fn unacknowledged_command_is_retransmitted_then_reported() {
    let m = section(MavBackend::Px4); // ack_timeout 500 ms, 3 retries
    let mut b = bridge(&m);
    let mut sent = vec![];
    run(&mut b, T0, T0 + 3000 * MS, MS, |b, t, out| {
        if t.is_multiple_of(250 * MS) {
            b.on_mavlink(&AUTOPILOT, &heartbeat(false), t);
        }
        for c in commands(out, MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL) {
            sent.push((t, c.confirmation, c.param1));
        }
        // The parameters are answered (their own retries are another test's).
        for p in param_sets(out) {
            b.on_mavlink(&AUTOPILOT, &echo(&p), t);
        }
    });
    // 4 transmissions of the ATTITUDE request 500 ms apart (confirmation 0..3), given up at 2000 ms,
    // then the HIGHRES_IMU request starts at once.
    let attitude: Vec<_> = sent
        .iter()
        .filter(|s| s.2 == 31.0)
        .map(|s| (s.0 - T0, s.1))
        .collect();
    assert_eq!(
        attitude,
        [(0, 0), (500 * MS, 1), (1000 * MS, 2), (1500 * MS, 3)]
    );
    assert_eq!(
        sent.iter().find(|s| s.2 == 105.0).map(|s| s.0 - T0),
        Some(2000 * MS)
    );
    assert_eq!(b.counters().cmd_timeout, 1);
    // 3 for ATTITUDE_QUATERNION, 1 for HIGHRES_IMU (at 2500 ms, before the run ends at 3000 ms).
    assert_eq!(b.counters().cmd_retransmit, 4);
    let (_, detail) = b.status(T0 + 2000 * MS);
    assert!(
        detail.contains("ATTITUDE_QUATERNION") && detail.contains("4 transmissions"),
        "{detail}"
    );
}

#[test]
fn arm_and_disarm_follow_the_armed_flag_and_a_refusal_is_reported() {
    let mut b = ready(&section(MavBackend::Px4));
    b.on_mavlink(&AUTOPILOT, &heartbeat(false), T0);
    b.on_thrust_command(&cmd([1.0; 4], true), T0).unwrap();
    let arm = commands(
        &b.poll(T0).iter().cloned().collect::<Vec<_>>(),
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
    );
    assert_eq!(
        (arm.len(), arm[0].param1, arm[0].target_component),
        (1, 1.0, 1)
    );
    b.on_mavlink(
        &AUTOPILOT,
        &ack(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            MavResult::MAV_RESULT_ACCEPTED,
        ),
        T0 + MS,
    );
    b.on_mavlink(&AUTOPILOT, &heartbeat(true), T0 + 2 * MS);
    assert_eq!(b.autopilot_armed(), Some(true));
    // Same flag again: nothing new.
    b.on_thrust_command(&cmd([1.0; 4], true), T0 + 5 * MS)
        .unwrap();
    assert!(
        commands(
            &b.poll(T0 + 5 * MS).iter().cloned().collect::<Vec<_>>(),
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM
        )
        .is_empty()
    );
    b.on_thrust_command(&cmd([0.0; 4], false), T0 + 10 * MS)
        .unwrap();
    let disarm = commands(
        &b.poll(T0 + 10 * MS).iter().cloned().collect::<Vec<_>>(),
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
    );
    assert_eq!(disarm[0].param1, 0.0);
    b.on_mavlink(
        &AUTOPILOT,
        &ack(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            MavResult::MAV_RESULT_DENIED,
        ),
        T0 + 11 * MS,
    );
    assert_eq!(b.counters().cmd_refused, 1);
    let (health, detail) = b.status(T0 + 12 * MS);
    assert_eq!(health, Health::Warning);
    assert!(
        detail.contains("ARM_DISARM(disarm) refused") && detail.contains("DENIED"),
        "{detail}"
    );
}

#[test]
fn ack_addressed_to_someone_else_is_ignored() {
    let mut b = ready(&section(MavBackend::Px4));
    b.on_thrust_command(&cmd([1.0; 4], true), T0).unwrap();
    b.poll(T0);
    let mut other = COMMAND_ACK_DATA {
        command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        result: MavResult::MAV_RESULT_DENIED,
        ..Default::default()
    };
    other.target_system = 255; // the ground station's
    b.on_mavlink(&AUTOPILOT, &MavMessage::COMMAND_ACK(other), T0 + MS);
    assert_eq!(b.counters().cmd_refused, 0);
    // The arm is still pending: retransmitted after the ACK timeout.
    let again = commands(
        &b.poll(T0 + 500 * MS).iter().cloned().collect::<Vec<_>>(),
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
    );
    assert_eq!(again.first().map(|c| c.confirmation), Some(1));
}

#[test]
fn px4_thrust_goes_to_the_configured_actuators_as_minus_one_to_one() {
    let mut m = section(MavBackend::Px4);
    m.actuator_index = [3, 4, 1, 2];
    let mut b = ready(&m);
    b.on_thrust_command(&cmd([2.0, 3.5, 12.0, 30.0], true), T0)
        .unwrap();
    let t = commands(
        &b.poll(T0).iter().cloned().collect::<Vec<_>>(),
        MavCmd::MAV_CMD_DO_SET_ACTUATOR,
    );
    let c = t[0].clone();
    // Hand-computed from the shipped table: 2 N -> 0.2, 3.5 N -> 0.275, 12 N -> 0.638, 30 N -> 1.0 (clamped);
    // sent as 2c - 1 to actuator_index[i].
    let close = |a: f32, b: f32| (a - b).abs() < 1e-6;
    assert!(
        close(c.param3, -0.6)
            && close(c.param4, -0.45)
            && close(c.param1, 0.276)
            && close(c.param2, 1.0),
        "{c:?}"
    );
    assert!(c.param5.is_nan() && c.param6.is_nan());
    assert_eq!(c.param7, 0.0, "param7 is the actuator set index, not NaN");
}

#[test]
fn ardupilot_thrust_goes_to_the_configured_rc_channels_as_pwm() {
    let mut m = section(MavBackend::Ardupilot);
    m.rc_channel = [5, 6, 11, 12];
    let mut b = ready(&m);
    b.on_thrust_command(&cmd([0.0, 3.5, 12.0, 7.5], true), T0)
        .unwrap();
    let out: Vec<MavMessage> = b.poll(T0).iter().cloned().collect();
    let rc = out
        .iter()
        .find_map(|m| match m {
            MavMessage::RC_CHANNELS_OVERRIDE(r) => Some(r.clone()),
            _ => None,
        })
        .unwrap();
    // 0 N -> 1000, 3.5 N -> 1275, 12 N -> 1638, 7.5 N -> 1450 us.
    assert_eq!(
        (rc.chan5_raw, rc.chan6_raw, rc.chan11_raw, rc.chan12_raw),
        (1000, 1275, 1638, 1450)
    );
    for other in [
        rc.chan1_raw,
        rc.chan2_raw,
        rc.chan3_raw,
        rc.chan4_raw,
        rc.chan7_raw,
        rc.chan8_raw,
        rc.chan9_raw,
        rc.chan18_raw,
    ] {
        assert_eq!(other, u16::MAX);
    }
    assert_eq!((rc.target_system, rc.target_component), (1, 1));
}

fn thrust_of(out: &[MavMessage]) -> Option<f32> {
    commands(out, MavCmd::MAV_CMD_DO_SET_ACTUATOR)
        .first()
        .map(|c| c.param1)
}

#[test]
fn commands_stop_zero_thrust_after_100_ms_disarm_after_1_s_and_no_rearm_without_release() {
    let mut b = ready(&section(MavBackend::Px4));
    b.on_mavlink(&AUTOPILOT, &heartbeat(false), T0);
    let stop = T0 + 500 * MS;
    let (mut last_nonzero, mut first_zero, mut disarm_at) = (0, None, None);
    run(&mut b, T0, T0 + 2000 * MS, MS, |b, t, out| {
        if t < stop {
            b.on_thrust_command(&cmd([10.0; 4], true), t).unwrap();
        }
        if t.is_multiple_of(500 * MS) {
            b.on_mavlink(&AUTOPILOT, &heartbeat(true), t);
        }
        for c in commands(out, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM) {
            if c.param1 == 0.0 {
                disarm_at.get_or_insert(t);
            }
        }
        match thrust_of(out) {
            Some(v) if v > -1.0 => last_nonzero = t,
            Some(_) if t > stop => {
                first_zero.get_or_insert(t);
            }
            _ => {}
        }
    });
    // The last command came at stop - 1 ms: zero thrust from the first 10 ms slot 100 ms after it.
    let last_cmd = stop - MS;
    assert!(last_nonzero < last_cmd + 100 * MS);
    assert_eq!(first_zero, Some(T0 + 600 * MS));
    assert_eq!(disarm_at, Some(last_cmd + 1000 * MS));
    assert_eq!(b.failsafe(), Failsafe::Disarmed);
    assert_eq!(
        (b.counters().failsafe_zero, b.counters().failsafe_disarm),
        (1, 1)
    );
    // The controller comes back still armed: no re-arm until it has said "disarmed" once.
    let t = T0 + 2000 * MS;
    b.on_thrust_command(&cmd([10.0; 4], true), t).unwrap();
    let out: Vec<MavMessage> = b.poll(t).iter().cloned().collect();
    assert!(commands(&out, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM).is_empty());
    assert_eq!(thrust_of(&out), Some(-1.0));
    b.on_thrust_command(&cmd([0.0; 4], false), t + 10 * MS)
        .unwrap();
    b.on_thrust_command(&cmd([10.0; 4], true), t + 20 * MS)
        .unwrap();
    let out: Vec<MavMessage> = b.poll(t + 20 * MS).iter().cloned().collect();
    assert_eq!(
        commands(&out, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM)[0].param1,
        1.0
    );
}

#[test]
fn nan_and_negative_thrust_are_refused_counted_and_do_not_feed_the_watchdog() {
    let mut b = bridge(&section(MavBackend::Px4));
    b.on_thrust_command(&cmd([5.0; 4], true), T0).unwrap();
    assert!(
        b.on_thrust_command(&cmd([f64::NAN, 1.0, 1.0, 1.0], true), T0 + 50 * MS)
            .is_err()
    );
    assert!(
        b.on_thrust_command(&cmd([1.0, -0.5, 1.0, 1.0], true), T0 + 60 * MS)
            .is_err()
    );
    assert_eq!(b.counters().thrust_invalid, 2);
    // The last valid command was at T0: the failsafe counts from there.
    b.poll(T0 + 100 * MS);
    assert_eq!(b.failsafe(), Failsafe::ZeroThrust);
    assert_eq!(b.thrust_to_send(), [0.0; 4]);
}

fn attitude(q: [f32; 4], rates: [f32; 3]) -> MavMessage {
    MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
        time_boot_ms: 0,
        q1: q[0],
        q2: q[1],
        q3: q[2],
        q4: q[3],
        rollspeed: rates[0],
        pitchspeed: rates[1],
        yawspeed: rates[2],
        repr_offset_q: [0.0; 4],
    })
}

fn imu(acc: [f32; 3], flags: HighresImuUpdatedFlags) -> MavMessage {
    MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
        xacc: acc[0],
        yacc: acc[1],
        zacc: acc[2],
        fields_updated: flags,
        ..Default::default()
    })
}

#[test]
fn attitude_and_imu_become_body_state_in_our_frames() {
    let mut b = bridge(&section(MavBackend::Px4));
    assert!(b.body_state(T0).is_none());
    b.on_mavlink(&AUTOPILOT, &heartbeat(false), T0);
    let h = std::f32::consts::FRAC_1_SQRT_2;
    b.on_mavlink(
        &AUTOPILOT,
        &attitude([h, 0.0, 0.0, h], [0.1, 0.2, 0.3]),
        T0 + MS,
    );
    let s = b.body_state(T0 + MS).unwrap();
    assert_eq!(
        s.valid,
        body_valid::ORIENTATION | body_valid::ANGULAR_VELOCITY
    );
    let hh = std::f64::consts::FRAC_1_SQRT_2;
    for (a, e) in s.orientation.iter().zip([hh, 0.0, 0.0, -hh]) {
        assert!((a - e).abs() < 1e-7, "{:?}", s.orientation);
    }
    for (a, e) in s.angular_velocity.iter().zip([0.1, -0.2, -0.3]) {
        assert!((a - e).abs() < 1e-6);
    }
    assert_eq!(
        (
            s.header.source(),
            s.header.epoch,
            s.header.seq,
            s.header.stamp_ns
        ),
        (Some(Source::Hardware), 7, 0, T0 + MS)
    );
    assert!(s.valid & (body_valid::POSITION | body_valid::VELOCITY) == 0);
    // Nothing new: no second BodyState.
    assert!(b.body_state(T0 + 2 * MS).is_none());
    b.on_mavlink(
        &AUTOPILOT,
        &imu([0.5, 0.25, -9.81], HighresImuUpdatedFlags::all()),
        T0 + 3 * MS,
    );
    let s = b.body_state(T0 + 3 * MS).unwrap();
    assert_eq!(s.valid, body_valid::IMU);
    for (a, e) in s.specific_force.iter().zip([0.5, -0.25, 9.81]) {
        assert!((a - e).abs() < 1e-5);
    }
    assert_eq!((s.header.seq, s.header.stamp_ns), (1, T0 + 3 * MS));
    // An IMU message without fresh accelerometer fields changes nothing.
    b.on_mavlink(
        &AUTOPILOT,
        &imu([9.0; 3], HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_XGYRO),
        T0 + 4 * MS,
    );
    assert!(b.body_state(T0 + 4 * MS).is_none());
}

#[test]
fn stale_or_broken_telemetry_is_not_published() {
    let mut b = bridge(&section(MavBackend::Px4)); // sample_timeout 50 ms
    b.on_mavlink(&AUTOPILOT, &heartbeat(false), T0);
    b.on_mavlink(&AUTOPILOT, &attitude([1.0, 0.0, 0.0, 0.0], [0.0; 3]), T0);
    b.on_mavlink(
        &AUTOPILOT,
        &imu([0.0, 0.0, -9.8], HighresImuUpdatedFlags::all()),
        T0,
    );
    assert!(
        b.body_state(T0 + 51 * MS).is_none(),
        "attitude older than sample_timeout_ms"
    );
    b.on_mavlink(
        &AUTOPILOT,
        &attitude([1.0, 0.0, 0.0, 0.0], [0.0; 3]),
        T0 + 60 * MS,
    );
    let s = b.body_state(T0 + 60 * MS).unwrap();
    assert_eq!(
        s.valid & body_valid::SPECIFIC_FORCE,
        0,
        "IMU is stale: its field is invalid"
    );
    for bad in [
        attitude([f32::NAN, 0.0, 0.0, 0.0], [0.0; 3]),
        attitude([0.5, 0.0, 0.0, 0.0], [0.0; 3]),
        attitude([1.0, 0.0, 0.0, 0.0], [100.0, 0.0, 0.0]),
        imu([f32::INFINITY, 0.0, 0.0], HighresImuUpdatedFlags::all()),
    ] {
        b.on_mavlink(&AUTOPILOT, &bad, T0 + 61 * MS);
    }
    assert_eq!(b.counters().telemetry_invalid, 4);
    assert!(b.body_state(T0 + 61 * MS).is_none());
    // Another component of the same system (a camera, say) is not the autopilot.
    let camera = MavHeader {
        component_id: 100,
        ..AUTOPILOT
    };
    b.on_mavlink(
        &camera,
        &attitude([0.0, 1.0, 0.0, 0.0], [0.0; 3]),
        T0 + 62 * MS,
    );
    assert!(b.body_state(T0 + 62 * MS).is_none());
    assert!(b.counters().ignored >= 1);
}

#[test]
fn lost_heartbeat_faults_stops_body_state_and_requests_streams_again_on_return() {
    let mut b = bridge(&section(MavBackend::Px4)); // heartbeat_timeout 1000 ms
    assert_eq!(b.health(T0), Health::Starting);
    assert_eq!(
        b.health(T0 + 1000 * MS),
        Health::Fault,
        "no heartbeat at all within the timeout"
    );
    b.on_mavlink(&AUTOPILOT, &heartbeat(false), T0 + 1000 * MS);
    b.poll(T0 + 1000 * MS);
    for t in [1001, 1002] {
        b.on_mavlink(
            &AUTOPILOT,
            &ack(
                MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                MavResult::MAV_RESULT_ACCEPTED,
            ),
            T0 + t * MS,
        );
        b.poll(T0 + t * MS);
    }
    assert_eq!(b.health(T0 + 1100 * MS), Health::Ok);
    // Attitude keeps coming, heartbeats do not.
    let mut published_after_loss = 0;
    let mut t = T0 + 1100 * MS;
    while t < T0 + 2500 * MS {
        b.on_mavlink(&AUTOPILOT, &attitude([1.0, 0.0, 0.0, 0.0], [0.0; 3]), t);
        b.poll(t);
        if b.body_state(t).is_some() && t >= T0 + 2000 * MS {
            published_after_loss += 1;
        }
        t += 4 * MS;
    }
    assert_eq!(published_after_loss, 0);
    let (health, detail) = b.status(T0 + 2500 * MS);
    assert_eq!(health, Health::Fault);
    assert!(detail.contains("no autopilot heartbeat"), "{detail}");
    assert_eq!(b.counters().link_lost, 1);
    // It comes back (rebooted, say): the streams are requested again.
    b.on_mavlink(&AUTOPILOT, &heartbeat(false), T0 + 2600 * MS);
    let again = commands(
        &b.poll(T0 + 2600 * MS).iter().cloned().collect::<Vec<_>>(),
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
    );
    assert_eq!(again.first().map(|c| c.param1), Some(31.0));
}

#[test]
fn arming_waits_until_the_autopilot_confirmed_every_failsafe_parameter() {
    let m = section(MavBackend::Px4);
    let mut b = bridge(&m);
    // Before the autopilot's heartbeat nothing is asked (over udpin it could not be sent).
    let out: Vec<MavMessage> = b.poll(T0).iter().cloned().collect();
    assert!(param_sets(&out).is_empty());
    b.on_mavlink(&AUTOPILOT, &heartbeat(false), T0 + MS);
    b.on_thrust_command(&cmd([5.0; 4], true), T0 + MS).unwrap();
    let mut t = T0 + MS;
    let mut asked = vec![];
    loop {
        let out: Vec<MavMessage> = b.poll(t).iter().cloned().collect();
        assert!(
            commands(&out, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM).is_empty()
                || b.params().confirmed(),
            "armed before the parameters were confirmed"
        );
        if !b.params().confirmed() {
            assert_eq!(
                thrust_of(&out).unwrap_or(-1.0),
                -1.0,
                "thrust before arming"
            );
            let (h, detail) = b.status(t);
            assert_eq!(h, Health::Warning);
            assert!(detail.starts_with("arm waits:"), "{detail}");
        }
        let sets = param_sets(&out);
        for p in &sets {
            asked.push((
                p.param_id.to_str().unwrap().to_string(),
                p.param_value.to_bits(),
                p.param_type,
            ));
            b.on_mavlink(&AUTOPILOT, &echo(p), t + MS);
        }
        if !commands(&out, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM).is_empty() {
            break;
        }
        t += 2 * MS;
        assert!(t < T0 + 1000 * MS, "never armed; asked {asked:?}");
    }
    // The shipped PX4 list, in order; integers bytewise (6 -> bits 6), the float as a float.
    let int32 = MavParamType::MAV_PARAM_TYPE_INT32;
    let want: Vec<(String, u32, MavParamType)> = [
        ("NAV_DLL_ACT", 6, int32),
        ("COM_DL_LOSS_T", 5, int32),
        ("COM_DLL_EXCEPT", 0, int32),
        (
            "COM_FAIL_ACT_T",
            0f32.to_bits(),
            MavParamType::MAV_PARAM_TYPE_REAL32,
        ),
        ("COM_PREARM_MODE", 0, int32),
    ]
    .iter()
    .map(|(n, v, ty)| (n.to_string(), *v, *ty))
    .collect();
    assert_eq!(asked, want);
    assert_eq!(
        b.counters().arm_refused,
        1,
        "the first armed command found them unconfirmed"
    );
}

#[test]
fn an_autopilot_that_does_not_confirm_a_parameter_is_never_armed_and_the_detail_says_why() {
    // Silent: 4 requests 500 ms apart, then Fault naming the parameter.
    let mut b = bridge(&section(MavBackend::Ardupilot));
    let mut sent = 0;
    run(&mut b, T0, T0 + 3000 * MS, MS, |b, t, out| {
        if t.is_multiple_of(250 * MS) {
            b.on_mavlink(&AUTOPILOT, &heartbeat(false), t);
            b.on_thrust_command(&cmd([5.0; 4], true), t).unwrap();
        }
        sent += param_sets(out).len();
        assert!(commands(out, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM).is_empty());
    });
    assert_eq!(sent, 4);
    let (h, detail) = b.status(T0 + 3000 * MS);
    assert_eq!(h, Health::Fault);
    assert_eq!(
        detail,
        "arm refused: autopilot did not confirm SYSID_MYGCS=1 (no PARAM_VALUE to 4 requests)"
    );
    // Answers with its own value (a PARAM_SET it refused): Fault, both values named.
    let mut b = bridge(&section(MavBackend::Ardupilot));
    b.on_mavlink(&AUTOPILOT, &heartbeat(false), T0);
    let out: Vec<MavMessage> = b.poll(T0).iter().cloned().collect();
    let mut refused = echo(&param_sets(&out)[0]);
    if let MavMessage::PARAM_VALUE(v) = &mut refused {
        v.param_value = 255.0;
        v.param_type = MavParamType::MAV_PARAM_TYPE_INT16;
    }
    b.on_mavlink(&AUTOPILOT, &refused, T0 + MS);
    b.on_thrust_command(&cmd([5.0; 4], true), T0 + 2 * MS)
        .unwrap();
    let out: Vec<MavMessage> = b.poll(T0 + 2 * MS).iter().cloned().collect();
    assert!(commands(&out, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM).is_empty());
    let (h, detail) = b.status(T0 + 2 * MS);
    assert_eq!(h, Health::Fault);
    assert_eq!(
        detail,
        "arm refused: autopilot has SYSID_MYGCS = 255, needs 1"
    );
}

#[test]
fn estop_zeroes_at_once_disarms_ignores_thrust_and_needs_a_new_armed_command_after_clear() {
    let mut b = ready(&section(MavBackend::Px4));
    b.on_mavlink(&AUTOPILOT, &heartbeat(false), T0);
    b.on_thrust_command(&cmd([10.0; 4], true), T0).unwrap();
    b.poll(T0);
    b.on_mavlink(
        &AUTOPILOT,
        &ack(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            MavResult::MAV_RESULT_ACCEPTED,
        ),
        T0 + MS,
    );
    b.on_mavlink(&AUTOPILOT, &heartbeat(true), T0 + MS);
    // Mid-period (the next thrust slot is at T0 + 10 ms): the zero goes out in the very next poll.
    let t = T0 + 3 * MS;
    b.on_thrust_command(&cmd([10.0; 4], true), t).unwrap();
    b.estop(t);
    let out: Vec<MavMessage> = b.poll(t).iter().cloned().collect();
    assert_eq!(thrust_of(&out), Some(-1.0), "zero thrust at once");
    let disarm = commands(&out, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM);
    assert_eq!(disarm.len(), 1);
    assert_eq!(disarm[0].param1, 0.0);
    assert!(b.estop_latched());
    let (h, detail) = b.status(t);
    assert_eq!(h, Health::Warning);
    assert!(detail.starts_with("e-stop latched"), "{detail}");
    // ThrustCommands while latched are ignored: no arm, zero thrust, counted.
    for k in 1..50 {
        b.on_thrust_command(&cmd([10.0; 4], true), t + k * 10 * MS)
            .unwrap();
        let out: Vec<MavMessage> = b.poll(t + k * 10 * MS).iter().cloned().collect();
        assert!(
            commands(&out, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM)
                .iter()
                .all(|c| c.param1 == 0.0),
            "arm while latched"
        );
        if let Some(v) = thrust_of(&out) {
            assert_eq!(v, -1.0);
        }
    }
    assert_eq!(b.counters().thrust_estopped, 49);
    assert_eq!(
        b.counters().failsafe_zero,
        0,
        "an e-stop is not the controller's silence"
    );
    // A clear waits for the disarm's answer: the unanswered disarm is retransmitted meanwhile.
    b.clear_estop();
    b.poll(t + 500 * MS);
    assert!(b.estop_latched(), "cleared before the disarm was answered");
    b.on_mavlink(
        &AUTOPILOT,
        &ack(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            MavResult::MAV_RESULT_ACCEPTED,
        ),
        t + 501 * MS,
    );
    b.poll(t + 502 * MS);
    assert!(!b.estop_latched());
    // Cleared: nothing arms until the next armed ThrustCommand.
    for k in 0..20 {
        let out: Vec<MavMessage> = b.poll(t + 510 * MS + k * 10 * MS).iter().cloned().collect();
        assert!(commands(&out, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM).is_empty());
        if let Some(v) = thrust_of(&out) {
            assert_eq!(v, -1.0);
        }
    }
    let t2 = t + 800 * MS;
    b.on_thrust_command(&cmd([10.0; 4], true), t2).unwrap();
    let out: Vec<MavMessage> = b.poll(t2).iter().cloned().collect();
    assert_eq!(
        commands(&out, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM)[0].param1,
        1.0
    );
    assert_eq!(b.counters().estops, 1);
}

#[test]
fn estop_disarms_an_autopilot_that_says_armed_even_when_the_bridge_did_not_arm_it() {
    let mut b = ready(&section(MavBackend::Ardupilot));
    b.on_mavlink(&AUTOPILOT, &heartbeat(true), T0);
    b.estop(T0);
    let out: Vec<MavMessage> = b.poll(T0).iter().cloned().collect();
    assert_eq!(
        commands(&out, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM)[0].param1,
        0.0
    );
    let rc = out.iter().find_map(|m| match m {
        MavMessage::RC_CHANNELS_OVERRIDE(r) => Some(r.clone()),
        _ => None,
    });
    assert_eq!(
        rc.map(|r| [r.chan1_raw, r.chan2_raw, r.chan3_raw, r.chan4_raw]),
        Some([1000; 4])
    );
}

fn estop_cmd() -> ThrustCommand {
    let mut c = cmd([0.0; 4], false);
    c.flags = ipc_types::thrust_flags::ESTOP;
    c
}

/// A bridge started under a latched e-stop (a hot swap) never saw it on the safety channel: the
/// controller's EStop flag latches it, and its fall (the controller's clear) releases it. An
/// e-stop from the safety channel is released only by the safety channel's clear.
#[test]
fn the_controllers_estop_flag_latches_a_bridge_that_missed_the_estop() {
    let mut b = ready(&section(MavBackend::Px4));
    b.on_mavlink(&AUTOPILOT, &heartbeat(true), T0);
    b.on_thrust_command(&estop_cmd(), T0).unwrap();
    assert!(b.estop_latched());
    let out: Vec<MavMessage> = b.poll(T0).iter().cloned().collect();
    assert_eq!(thrust_of(&out), Some(-1.0), "zero thrust at once");
    assert_eq!(
        commands(&out, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM)[0].param1,
        0.0,
        "an armed autopilot is disarmed"
    );
    assert_eq!(b.counters().estops, 0, "not an operator's e-stop");
    b.on_mavlink(
        &AUTOPILOT,
        &ack(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            MavResult::MAV_RESULT_ACCEPTED,
        ),
        T0 + MS,
    );
    // The flag falls (the controller is in Hold after the clear): released, still disarmed.
    b.on_thrust_command(&cmd([0.0; 4], false), T0 + 10 * MS)
        .unwrap();
    b.poll(T0 + 10 * MS);
    assert!(!b.estop_latched());
    // An armed command arms again.
    b.on_thrust_command(&cmd([10.0; 4], true), T0 + 20 * MS)
        .unwrap();
    let out: Vec<MavMessage> = b.poll(T0 + 20 * MS).iter().cloned().collect();
    assert_eq!(
        commands(&out, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM)[0].param1,
        1.0
    );

    // From the safety channel: the flag's fall does not release it.
    let mut b = ready(&section(MavBackend::Px4));
    b.estop(T0);
    b.on_thrust_command(&estop_cmd(), T0 + MS).unwrap();
    b.on_thrust_command(&cmd([0.0; 4], false), T0 + 2 * MS)
        .unwrap();
    b.poll(T0 + 3 * MS);
    assert!(
        b.estop_latched(),
        "released by the controller, not the clear"
    );
    b.clear_estop();
    b.poll(T0 + 4 * MS);
    assert!(!b.estop_latched());
}

#[test]
fn an_estop_flag_with_thrust_or_armed_is_invalid() {
    let mut c = estop_cmd();
    assert!(c.validate().is_ok());
    c.armed = 1;
    assert!(c.validate().is_err());
    let mut c = estop_cmd();
    c.thrust_n[2] = 1.0;
    assert!(c.validate().is_err());
    let mut c = estop_cmd();
    c.flags |= 1 << 7;
    assert!(c.validate().is_err(), "an unknown flag");
}
