//! The driver's safety behaviour on the in-process buses, in simulated time (docs/can-driver.md):
//! the exit sequence, the master heartbeat and the drives' heartbeat consumers, the hold target
//! latched after enable on drives that rest at non-zero positions, the e-stop latch, and fault
//! reset on request only.

mod common;

use common::{Rig, STEP_NS, track};
use husky_can_driver::cia301::NmtState;
use husky_can_driver::cia402::DriveState;
use husky_can_driver::master::ExitPhase;
use husky_can_driver::sim::SimDriveParams;
use husky_can_driver::{CanFrame, DriveProblem, ObjectIndex};
use ipc_types::{Header, JOINTS, JointCommand, JointMode, Message, Source, drive_status};

/// The shipped `can.master_node_id`, `can.master_heartbeat_ms`, `can.heartbeat_consumer_ms`.
const MASTER: u16 = 127;
const MASTER_HEARTBEAT_MS: u64 = 50;
const CONSUMER_MS: u64 = 150;
/// The shipped `can.exit_timeout_ms`.
const EXIT_TIMEOUT_MS: f64 = 300.0;

fn hold() -> JointCommand {
    let mut c = JointCommand::zeroed();
    c.header = Header::new(Source::Software, 1, 0, 0);
    c.mode = JointMode::Hold as u32;
    c
}

fn node(rig: &Rig, joint: usize) -> u16 {
    u16::from(rig.drive(joint).config.node.get())
}

fn cw(f: &CanFrame) -> u16 {
    u16::from_le_bytes([f.data()[0], f.data()[1]])
}

fn target(f: &CanFrame) -> i32 {
    let d = f.data();
    i32::from_le_bytes([d[2], d[3], d[4], d[5]])
}

/// Time of every frame with identifier `id` on the bus of `joint` after `since`.
fn timed(rig: &Rig, joint: usize, id: u16, since: u64) -> Vec<(u64, CanFrame)> {
    let (b, _) = rig.locate(joint);
    rig.log[b]
        .iter()
        .filter(|(t, f)| *t >= since && f.id().raw() == id)
        .copied()
        .collect()
}

#[test]
fn exit_sends_quick_stop_disable_consumer_off_then_nmt_pre_operational_for_every_drive() {
    let mut rig = Rig::new("");
    let x: [f64; JOINTS] = core::array::from_fn(|j| 0.01 * (j as f64 + 1.0));
    rig.streaming = Some(track(x));
    rig.boot();
    rig.run_ms(50.0);
    let t0 = rig.now_ns;
    for m in &mut rig.masters {
        m.begin_exit(t0);
    }
    let done = rig.run_until(EXIT_TIMEOUT_MS, |r| {
        r.masters.iter().all(|m| m.exit_phase() == ExitPhase::Done)
    });
    assert!(done, "exit not done: {:?}", rig.problems());
    let took_ms = (rig.now_ns - t0) as f64 / 1e6;
    println!("exit sequence of 4 buses x 3 drives: {took_ms:.1} ms of bus time (500 Hz SYNC)");
    // Four SYNC cycles at most per waiting phase (send, actuate, report, decide), one SDO round.
    assert!(took_ms < 20.0, "{took_ms} ms");
    rig.run_ms(5.0);
    for j in 0..JOINTS {
        let n = node(&rig, j);
        let rpdo = timed(&rig, j, 0x200 + n, t0);
        let seq: Vec<u16> =
            common::controlword_sequence(&rpdo.iter().map(|(_, f)| *f).collect::<Vec<_>>());
        assert_eq!(
            seq,
            [0x0002, 0x0000],
            "joint {j}: quick stop, then disable voltage"
        );
        // Targets: the actual position, never a step.
        for (_, f) in &rpdo {
            assert!(
                (target(f) - rig.sim(j).position_counts()).abs() <= 1,
                "joint {j}"
            );
        }
        let last_rpdo = rpdo.last().expect("RPDO1").0;
        let first_disable = rpdo.iter().find(|(_, f)| cw(f) == 0).expect("disable").0;
        let sdo = timed(&rig, j, 0x600 + n, t0);
        assert_eq!(sdo.len(), 1, "joint {j}: one SDO");
        assert_eq!(
            sdo[0].1.data(),
            &[0x23, 0x16, 0x10, 0x01, 0, 0, 0, 0],
            "joint {j}: 0x1016:01 = 0 (consumer off)"
        );
        assert!(sdo[0].0 > first_disable, "joint {j}: after the disable");
        let nmt: Vec<_> = timed(&rig, j, 0x000, t0)
            .into_iter()
            .filter(|(_, f)| f.data() == [0x80, n as u8])
            .collect();
        assert_eq!(nmt.len(), 1, "joint {j}: one NMT enter pre-operational");
        assert!(
            nmt[0].0 >= last_rpdo && nmt[0].0 > sdo[0].0,
            "joint {j}: NMT last"
        );
        assert_eq!(
            rig.sim(j).state(),
            DriveState::SwitchOnDisabled,
            "joint {j}"
        );
        assert_eq!(
            rig.sim(j).nmt(),
            Some(NmtState::PreOperational),
            "joint {j}"
        );
    }
    // Nothing more from the masters (no SYNC, no heartbeat); the drives do not fault on the
    // master's orderly absence.
    let t_done = rig.now_ns;
    rig.run_ms(3.0 * CONSUMER_MS as f64);
    for b in 0..4 {
        assert!(
            rig.log[b]
                .iter()
                .filter(|(t, _)| *t > t_done)
                .all(|(_, f)| f.id().raw() >= 0x701 && f.id().raw() <= 0x70C),
            "bus {b}: only the drives' heartbeats after the exit"
        );
    }
    for j in 0..JOINTS {
        assert_eq!(
            rig.sim(j).state(),
            DriveState::SwitchOnDisabled,
            "joint {j}"
        );
        assert_eq!(rig.sim(j).heartbeat_events(), 0, "joint {j}");
    }
}

#[test]
fn master_heartbeat_is_sent_and_every_drive_guards_it_with_0x1016() {
    let mut rig = Rig::new("");
    rig.streaming = Some(track([0.0; JOINTS]));
    rig.boot();
    rig.run_ms(500.0);
    // 0x700 + 127, one byte: Operational, every 50 ms on every bus.
    for b in 0..4 {
        let hb: Vec<u64> = rig.log[b]
            .iter()
            .filter(|(_, f)| f.id().raw() == 0x700 + MASTER)
            .map(|(t, f)| {
                assert_eq!(f.data(), &[0x05]);
                *t
            })
            .collect();
        assert!(hb.len() >= 10, "bus {b}: {} heartbeats", hb.len());
        for w in hb.windows(2) {
            assert_eq!(w[1] - w[0], MASTER_HEARTBEAT_MS * 1_000_000, "bus {b}");
        }
    }
    for j in 0..JOINTS {
        let s = rig.sim(j);
        assert_eq!(
            s.od_value(ObjectIndex::new(0x1016, 1)),
            Some((u32::from(MASTER) << 16) | CONSUMER_MS as u32),
            "joint {j}"
        );
        assert_eq!(
            s.od_value(ObjectIndex::new(0x6007, 0)),
            Some(1),
            "joint {j}"
        );
    }
}

#[test]
fn a_silent_master_leaves_every_drive_in_its_fault_reaction_within_the_consumer_time() {
    let mut rig = Rig::new("");
    let x: [f64; JOINTS] = core::array::from_fn(|j| -0.01 * (j as f64 + 1.0));
    rig.streaming = Some(track(x));
    rig.boot();
    rig.run_ms(100.0);
    let t_kill = rig.now_ns;
    rig.masters_silent = true;
    let faulted = rig.run_until(1000.0, |r| {
        (0..JOINTS).all(|j| r.sims[r.locate(j).0][r.locate(j).1].state() == DriveState::Fault)
    });
    assert!(faulted);
    let mut worst_ms = 0.0f64;
    for j in 0..JOINTS {
        let n = node(&rig, j);
        let (b, _) = rig.locate(j);
        let last_hb = rig.log[b]
            .iter()
            .filter(|(t, f)| *t < t_kill && f.id().raw() == 0x700 + MASTER)
            .map(|(t, _)| *t)
            .max()
            .expect("a master heartbeat");
        let emcy = timed(&rig, j, 0x080 + n, t_kill);
        assert_eq!(emcy.len(), 1, "joint {j}: one EMCY");
        let (t, f) = emcy[0];
        assert_eq!(
            &f.data()[..3],
            &[0x30, 0x81, 0x11],
            "joint {j}: EMCY 0x8130"
        );
        let after_ms = (t - last_hb) as f64 / 1e6;
        worst_ms = worst_ms.max(after_ms);
        // CiA 301: the event comes once the consumer time has passed, not before.
        assert!(after_ms > CONSUMER_MS as f64, "joint {j}: {after_ms} ms");
        assert!(
            after_ms <= CONSUMER_MS as f64 + 1.0,
            "joint {j}: {after_ms} ms"
        );
        assert_eq!(
            rig.sim(j).nmt(),
            Some(NmtState::PreOperational),
            "joint {j}"
        );
        assert_eq!(rig.sim(j).heartbeat_events(), 1);
    }
    println!(
        "master silent: every drive's EMCY 0x8130 and Fault at most {worst_ms:.1} ms after its last heartbeat"
    );
    // The master comes back: the drives stay in Fault until the operator asks.
    rig.masters_silent = false;
    rig.streaming = Some(hold());
    rig.run_ms(1000.0);
    for j in 0..JOINTS {
        assert_eq!(rig.sim(j).state(), DriveState::Fault, "joint {j}");
        assert_ne!(rig.drive(j).flags & drive_status::FAULT, 0, "joint {j}");
    }
    for m in &mut rig.masters {
        m.request_fault_reset();
    }
    rig.boot();
    rig.run_ms(20.0);
    for j in 0..JOINTS {
        // Held where it stopped, not at the old command.
        assert_eq!(
            rig.sim(j).target_counts(),
            rig.sim(j).position_counts(),
            "joint {j}"
        );
    }
}

/// A drive's resting positions: a standing leg (hip frontal 0.05, hip sagittal -0.4, knee 0.63).
fn resting(joint: usize) -> f64 {
    [0.05, -0.4, 0.63][joint % 3]
        * if (joint / 3).is_multiple_of(2) {
            1.0
        } else {
            -1.0
        }
}

#[test]
fn hold_target_is_latched_from_a_tpdo_after_enable_on_drives_resting_away_from_zero() {
    let buses = husky_can_driver::bus_configs(&common::config("")).expect("buses");
    let counts = |b: usize, i: usize| {
        buses[b].drives[i]
            .scaling
            .rad_to_counts(resting(buses[b].drives[i].joint.get()))
            .expect("in range")
    };
    let mut rig = Rig::with_sims(&buses, |b, i| SimDriveParams {
        initial_position_counts: counts(b, i),
        ..SimDriveParams::default()
    });
    // The controller already runs and holds (the hot swap): Hold from before the boot.
    rig.streaming = Some(hold());
    rig.boot();
    rig.run_ms(200.0);
    let mut worst = 0i32;
    for j in 0..JOINTS {
        let n = node(&rig, j);
        let (b, _) = rig.locate(j);
        let mut actual: Option<i32> = None;
        let mut rpdos = 0;
        for (_, f) in &rig.log[b] {
            let id = f.id().raw();
            if id == 0x180 + n {
                let d = f.data();
                actual = Some(i32::from_le_bytes([d[2], d[3], d[4], d[5]]));
            } else if id == 0x200 + n {
                let a = actual.expect("no RPDO1 before the drive's first TPDO1");
                worst = worst.max((target(f) - a).abs());
                rpdos += 1;
            }
        }
        assert!(rpdos > 50, "joint {j}");
        assert_eq!(rig.sim(j).state(), DriveState::OperationEnabled);
    }
    let state = rig.joint_state();
    for j in 0..JOINTS {
        assert!((state.position[j] - resting(j)).abs() < 1e-5, "joint {j}");
    }
    println!("hold at rest: largest |target - actual| sent = {worst} counts");
    // Stated step: 0 counts (the drives rest; the target is the actual position it reported).
    assert_eq!(worst, 0);
}

#[test]
fn estop_quick_stops_then_disables_ignores_commands_and_after_clear_holds_where_it_is() {
    let mut rig = Rig::new("");
    let x: [f64; JOINTS] = core::array::from_fn(|j| 0.02 * (j as f64 + 1.0));
    rig.streaming = Some(track(x));
    rig.boot();
    rig.run_ms(100.0);
    let t0 = rig.now_ns;
    for m in &mut rig.masters {
        m.set_estop(true);
    }
    // A different command keeps coming: ignored while latched.
    let y: [f64; JOINTS] = core::array::from_fn(|j| -0.02 * (j as f64 + 1.0));
    rig.streaming = Some(track(y));
    rig.run_ms(300.0);
    for j in 0..JOINTS {
        let n = node(&rig, j);
        let rpdo = timed(&rig, j, 0x200 + n, t0);
        let first = rpdo.first().expect("RPDO1");
        assert_eq!(
            cw(&first.1),
            0x0002,
            "joint {j}: the first frame is the quick stop"
        );
        assert!(
            first.0 - t0 <= 2_000_000 + STEP_NS,
            "joint {j}: within one cycle"
        );
        let seq = common::controlword_sequence(&rpdo.iter().map(|(_, f)| *f).collect::<Vec<_>>());
        assert_eq!(seq, [0x0002, 0x0000], "joint {j}");
        assert_eq!(
            rig.sim(j).state(),
            DriveState::SwitchOnDisabled,
            "joint {j}"
        );
        assert!(
            (rig.joint_state().position[j] - x[j]).abs() < 1e-3,
            "joint {j}: not moved"
        );
    }
    assert!(
        rig.masters
            .iter()
            .all(|m| m.counters().estop_ignored_commands > 0)
    );
    assert!(!rig.all_enabled());
    // Cleared: the drives re-enable and hold where they are (the controller is passive, Hold).
    let t1 = rig.now_ns;
    for m in &mut rig.masters {
        m.set_estop(false);
    }
    rig.streaming = Some(hold());
    rig.boot();
    rig.run_ms(50.0);
    for j in 0..JOINTS {
        let n = node(&rig, j);
        for (_, f) in timed(&rig, j, 0x200 + n, t1) {
            assert!(
                (target(&f) - rig.sim(j).position_counts()).abs() <= 1,
                "joint {j}"
            );
        }
        assert!(
            (rig.joint_state().position[j] - x[j]).abs() < 1e-3,
            "joint {j}"
        );
    }
}

#[test]
fn faults_are_reset_on_request_only_and_a_persisting_fault_stays_reported() {
    let mut rig = Rig::new("");
    rig.streaming = Some(track([0.0; JOINTS]));
    rig.boot();
    // A request with nothing faulted is not kept for a later fault.
    for m in &mut rig.masters {
        m.request_fault_reset();
    }
    rig.run_ms(10.0);
    rig.sim(2).inject_fault_persistent(0x2310);
    rig.sim(5).inject_fault(0x4310);
    rig.run_ms(1000.0);
    for j in [2, 5] {
        assert_eq!(rig.sim(j).state(), DriveState::Fault, "joint {j}");
    }
    let resets: u64 = rig.masters.iter().map(|m| m.counters().fault_resets).sum();
    assert_eq!(resets, 0, "nothing resets a fault on its own");
    for m in &mut rig.masters {
        m.request_fault_reset();
    }
    rig.run_ms(200.0);
    assert_eq!(rig.sim(5).state(), DriveState::OperationEnabled);
    assert_eq!(rig.drive(5).flags, drive_status::ENABLED);
    assert_eq!(rig.sim(2).state(), DriveState::Fault);
    let p = rig.drive(2).problem.expect("reported");
    assert!(
        matches!(p, DriveProblem::Fault { persists: true, .. }),
        "{p:?}"
    );
    assert!(
        p.to_string().contains("persists after a fault reset"),
        "{p}"
    );
    // Cause gone, asked again: back.
    rig.sim(2).clear_fault_cause();
    for m in &mut rig.masters {
        m.request_fault_reset();
    }
    assert!(rig.run_until(200.0, Rig::all_enabled));
    assert_eq!(rig.drive(2).problem, None);
}
