//! Heartbeat loss, EMCY, CiA 402 faults and boot failures: detected, reported, recovered when
//! allowed.

mod common;

use common::{Rig, STEP_NS, track};
use husky_can_driver::cia402::DriveState;
use husky_can_driver::{DrivePhase, DriveProblem, ObjectIndex};
use ipc_types::{JOINTS, drive_status};

/// A rig whose controller keeps commanding joint angle 0 (where the simulated drives start),
/// so that the command watchdog stays quiet.
fn commanded(overlay: &str) -> Rig {
    let mut rig = Rig::new(overlay);
    rig.streaming = Some(track([0.0; JOINTS]));
    rig
}

const HEARTBEAT_MS: u64 = 100;

#[test]
fn silent_heartbeat_is_reported_faulted_within_three_periods() {
    let mut rig = commanded("");
    rig.boot();
    rig.run_ms(50.0);
    let t0 = rig.now_ns;
    rig.sim(5).set_heartbeat_enabled(false);
    let found = rig.run_until(1000.0, |r| r.drive(5).flags & drive_status::FAULT != 0);
    assert!(found, "never reported");
    let after_ms = (rig.now_ns - t0) as f64 / 1e6;
    assert!(
        after_ms <= 3.0 * HEARTBEAT_MS as f64,
        "reported after {after_ms} ms"
    );
    // Not before one period could have passed without a heartbeat.
    assert!(
        after_ms > HEARTBEAT_MS as f64 / 2.0,
        "reported after {after_ms} ms"
    );
    let d = rig.drive(5);
    assert_eq!(d.phase, DrivePhase::Lost);
    assert!(
        matches!(d.problem, Some(DriveProblem::HeartbeatLost { .. })),
        "{:?}",
        d.problem
    );
    assert_eq!(
        d.problem.unwrap().to_string(),
        "node 6: heartbeat lost (none for 200 ms)"
    );
    assert_eq!(
        rig.joint_state().status[5],
        drive_status::FAULT | drive_status::STALE
    );
    assert_eq!(rig.masters[1].counters().heartbeat_losses, 1);
    // The other drives carry on.
    assert_eq!(rig.joint_state().status[4], drive_status::ENABLED);
    // A lost drive is quick-stopped.
    rig.run_ms(10.0);
    assert_eq!(rig.sim(5).state(), DriveState::QuickStopActive);
}

#[test]
fn heartbeats_keep_a_drive_alive_for_seconds() {
    let mut rig = commanded("");
    rig.boot();
    rig.run_ms(2000.0);
    assert!(rig.all_enabled());
    assert!(
        rig.masters
            .iter()
            .all(|m| m.counters().heartbeat_losses == 0)
    );
}

#[test]
fn emcy_is_decoded_and_reported() {
    let mut rig = commanded("");
    rig.boot();
    rig.sim(7).inject_emcy(0x4210, 0x08, [0xDE, 0xAD, 0, 0, 1]);
    rig.run_ms(5.0);
    let d = rig.drive(7);
    let e = d.last_emcy.expect("EMCY kept");
    assert_eq!(
        (e.node.get(), e.code, e.register, e.vendor),
        (8, 0x4210, 0x08, [0xDE, 0xAD, 0, 0, 1])
    );
    assert_eq!(e.class(), "device temperature");
    assert_eq!(
        e.to_string(),
        "node 8: EMCY 0x4210 (device temperature), error register 0x08, vendor [DE, AD, 00, 00, 01]"
    );
    assert_eq!(rig.masters[2].counters().emcy, 1);
    // An EMCY alone (no Fault in the statusword) does not disable the drive.
    assert_eq!(d.flags, drive_status::ENABLED);
}

#[test]
fn fault_is_reported_and_not_reset_by_default() {
    let mut rig = commanded("");
    rig.boot();
    rig.sim(2).inject_fault(0x2310);
    rig.run_ms(500.0);
    let d = rig.drive(2);
    assert_eq!(d.state, Some(DriveState::Fault));
    assert_eq!(d.flags & drive_status::FAULT, drive_status::FAULT);
    assert_eq!(d.flags & drive_status::ENABLED, 0);
    let p = d.problem.expect("problem").to_string();
    assert!(
        p.contains("node 3: CiA 402 Fault; last node 3: EMCY 0x2310 (current, device output side)"),
        "{p}"
    );
    let c = rig.masters[0].counters();
    assert_eq!((c.faults, c.fault_resets), (1, 0));
    assert_eq!(rig.sim(2).state(), DriveState::Fault);
    assert!(
        rig.frames(2, 0x203, 0)
            .iter()
            .all(|f| f.data()[0] & 0x80 == 0),
        "no fault reset sent"
    );
    // The operator's reset brings it back.
    rig.masters[0].request_fault_reset();
    assert!(rig.run_until(200.0, |r| r.drive(2).state
        == Some(DriveState::OperationEnabled)));
    assert_eq!(rig.drive(2).flags, drive_status::ENABLED);
    assert_eq!(rig.drive(2).problem, None);
}

#[test]
fn requested_fault_reset_brings_the_drive_back_and_clears_the_error_register() {
    let mut rig = commanded("");
    rig.boot();
    let t0 = rig.now_ns;
    rig.sim(9).inject_fault(0x3210);
    assert!(rig.run_until(10.0, |r| r.drive(9).flags & drive_status::FAULT != 0));
    rig.masters[3].request_fault_reset();
    assert!(rig.run_until(200.0, |r| r.now_ns > t0 + 4 * STEP_NS && r.all_enabled()));
    assert_eq!(rig.sim(9).state(), DriveState::OperationEnabled);
    let c = rig.masters[3].counters();
    assert_eq!((c.faults, c.fault_resets), (1, 1));
    // The error register was cleared by the reset.
    assert_eq!(rig.sim(9).od_value(ObjectIndex::new(0x1001, 0)), Some(0));
}

#[test]
fn a_drive_in_fault_at_boot_stays_in_fault_until_asked() {
    let mut rig = commanded("");
    rig.sim(0).inject_fault(0x5000);
    // Booted (configured, in the cycle) but not reset: no fault reset at boot either.
    assert!(
        rig.run_until(2000.0, |r| r.drive(0).phase == DrivePhase::Running
            && r.drive(1).flags == drive_status::ENABLED)
    );
    rig.run_ms(500.0);
    assert_eq!(rig.masters[0].counters().fault_resets, 0);
    assert_eq!(rig.sim(0).state(), DriveState::Fault);
    assert_eq!(
        rig.drive(0).flags & drive_status::FAULT,
        drive_status::FAULT
    );
    assert!(
        rig.frames(0, 0x201, 0)
            .iter()
            .all(|f| f.data()[0] & 0x80 == 0)
    );
    rig.masters[0].request_fault_reset();
    rig.boot();
    assert_eq!(rig.masters[0].counters().fault_resets, 1);
}

#[test]
fn silent_drive_fails_its_boot_after_the_configured_attempts_naming_the_node() {
    let mut rig = commanded("[can]\nboot_retries = 2\nboot_timeout_ms = 100\n");
    rig.sim(1).set_silent(true);
    rig.run_ms(1000.0);
    let d = rig.drive(1);
    assert_eq!(d.phase, DrivePhase::Failed);
    assert_eq!(
        d.problem.unwrap().to_string(),
        "boot failed after 2 attempts: node 2: no boot-up message within 100 ms of NMT reset communication"
    );
    assert_eq!(d.flags, drive_status::FAULT | drive_status::STALE);
    assert_eq!(rig.masters[0].counters().boot_failures, 2);
    // The others booted.
    assert_eq!(rig.drive(0).flags, drive_status::ENABLED);
    // Back online and asked to recover: it boots.
    rig.sim(1).set_silent(false);
    rig.masters[0].request_fault_reset();
    rig.boot();
}

#[test]
fn sdo_abort_during_boot_names_node_object_and_abort_code() {
    let mut rig = commanded("[can]\nboot_retries = 1\n");
    rig.sim(3).remove_object(ObjectIndex::new(0x60C2, 1));
    rig.run_ms(500.0);
    let d = rig.drive(3);
    assert_eq!(d.phase, DrivePhase::Failed);
    assert_eq!(
        d.problem.unwrap().to_string(),
        "boot failed after 1 attempts: node 4: SDO download of 0x60C2:01 aborted by the drive with \
         abort code 0x06090011 (sub-index does not exist)"
    );
    assert_eq!(rig.masters[1].counters().sdo_aborts, 1);
}
