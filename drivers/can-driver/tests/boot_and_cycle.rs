//! Twelve simulated drives on four in-process buses: boot, commands in, JointState out.

mod common;

use core::f64::consts::TAU;

use common::{Rig, track};
use husky_can_driver::DrivePhase;
use husky_can_driver::ObjectIndex;
use husky_can_driver::cia301::NmtState;
use husky_can_driver::cia402::DriveState;
use ipc_types::{JOINTS, Message, drive_status};

/// Joint 4 with unusual units: 4096-count encoder, 5:1 gear, mounted reversed, zero at 1000.
const ODD_JOINT_4: &str = "[[can.drive]]\nnode_id = 1\nbus = 0\njoint = 0\n[[can.drive]]\nnode_id = 2\nbus = 0\njoint = 1\n\
[[can.drive]]\nnode_id = 3\nbus = 0\njoint = 2\n[[can.drive]]\nnode_id = 4\nbus = 1\njoint = 3\n\
[[can.drive]]\nnode_id = 5\nbus = 1\njoint = 4\ncounts_per_rev = 4096\ngear_ratio = 5.0\ndirection = -1\nzero_offset_counts = 1000\nrated_torque_mnm = 2000\n\
[[can.drive]]\nnode_id = 6\nbus = 1\njoint = 5\n[[can.drive]]\nnode_id = 7\nbus = 2\njoint = 6\n\
[[can.drive]]\nnode_id = 8\nbus = 2\njoint = 7\n[[can.drive]]\nnode_id = 9\nbus = 2\njoint = 8\n\
[[can.drive]]\nnode_id = 10\nbus = 3\njoint = 9\n[[can.drive]]\nnode_id = 11\nbus = 3\njoint = 10\n\
[[can.drive]]\nnode_id = 12\nbus = 3\njoint = 11\n";

/// The counts a drive must receive for `rad`, computed here from the definition (not the crate).
fn expected_counts(rad: f64, cpr: f64, gear: f64, dir: f64, zero: f64) -> i32 {
    (zero + dir * rad / TAU * cpr * gear).round() as i32
}

fn units(joint: usize) -> (f64, f64, f64, f64) {
    if joint == 4 {
        (4096.0, 5.0, -1.0, 1000.0)
    } else {
        (131_072.0, 9.0, 1.0, 0.0)
    }
}

fn targets() -> [f64; JOINTS] {
    core::array::from_fn(|j| 0.05 * (j as f64 + 1.0) * if j % 2 == 0 { 1.0 } else { -1.0 })
}

#[test]
fn twelve_drives_on_four_buses_boot_to_operation_enabled_and_are_configured() {
    let mut rig = Rig::new(ODD_JOINT_4);
    rig.boot();
    assert_eq!(rig.masters.len(), 4);
    for j in 0..JOINTS {
        let s = rig.sim(j);
        assert_eq!(s.state(), DriveState::OperationEnabled, "joint {j}");
        assert_eq!(s.nmt(), Some(NmtState::Operational), "joint {j}");
        assert_eq!(s.od_value(ObjectIndex::new(0x6060, 0)), Some(8), "CSP");
        assert_eq!(s.od_value(ObjectIndex::new(0x60C2, 1)), Some(2), "2 ms");
        assert_eq!(
            s.od_value(ObjectIndex::new(0x60C2, 2)),
            Some(0xFD),
            "10^-3 s"
        );
        assert_eq!(s.od_value(ObjectIndex::new(0x1017, 0)), Some(100));
        assert_eq!(s.od_value(ObjectIndex::new(0x1A01, 1)), Some(0x606C_0020));
        assert_eq!(s.od_value(ObjectIndex::new(0x1A01, 2)), Some(0x6077_0010));
        // ELMO's binary-interpreter RPDO2 is remapped to the velocity offset 0x60B1, and valid.
        let node = u32::from(s.node().get());
        assert_eq!(s.od_value(ObjectIndex::new(0x1401, 1)), Some(0x300 + node));
        assert_eq!(s.od_value(ObjectIndex::new(0x1601, 0)), Some(1));
        assert_eq!(s.od_value(ObjectIndex::new(0x1601, 1)), Some(0x60B1_0020));
        let d = rig.drive(j);
        assert_eq!(d.phase, DrivePhase::Running);
        assert_eq!(d.flags, drive_status::ENABLED, "joint {j}");
    }
    assert!(
        rig.masters
            .iter()
            .all(|m| m.load().tpdo2 && m.load().velocity_offset)
    );
    assert!(rig.problems().is_empty(), "{:?}", rig.problems());
}

#[test]
fn joint_command_reaches_each_drive_as_the_right_counts_and_comes_back_as_joint_state() {
    let mut rig = Rig::new(ODD_JOINT_4);
    rig.boot();
    let t = targets();
    rig.streaming = Some(track(t));
    rig.run_ms(150.0);
    let state = rig.joint_state();
    state.validate().expect("valid JointState");
    for (j, &rad) in t.iter().enumerate() {
        let (cpr, gear, dir, zero) = units(j);
        let want = expected_counts(rad, cpr, gear, dir, zero);
        assert_eq!(rig.sim(j).target_counts(), want, "joint {j} target");
        // The drive followed (5 ms lag, 150 ms): its TPDO gives back the commanded angle.
        let count_rad = TAU / (cpr * gear);
        assert!(
            (state.position[j] - rad).abs() <= count_rad,
            "joint {j}: {} vs {rad}",
            state.position[j]
        );
        assert!(
            state.velocity[j].abs() < 1e-3,
            "joint {j} velocity {}",
            state.velocity[j]
        );
        assert_eq!(state.status[j], drive_status::ENABLED);
    }
}

#[test]
fn velocity_and_torque_come_back_in_rad_per_s_and_newton_metres() {
    // A stiff simulated drive so that the ramp's following error shows as torque.
    let mut rig = Rig::new_with(ODD_JOINT_4, |_, _| husky_can_driver::sim::SimDriveParams {
        torque_permille_per_count: 20.0,
        ..Default::default()
    });
    rig.boot();
    // Joint 4 ramps at 0.5 rad/s; the drive's TPDO2 reports counts/s and per-mille torque.
    let start = rig.now_ns;
    let mut t = [0.0; JOINTS];
    for _ in 0..2000 {
        t[4] = 0.5 * (rig.now_ns - start) as f64 * 1e-9;
        rig.masters[1].set_command(&track(t), rig.now_ns).unwrap();
        for m in [0usize, 2, 3] {
            rig.masters[m]
                .set_command(&track([0.0; JOINTS]), rig.now_ns)
                .unwrap();
        }
        rig.step();
    }
    let s = rig.joint_state();
    assert!(
        (s.velocity[4] - 0.5).abs() < 0.01,
        "velocity {}",
        s.velocity[4]
    );
    let d = rig.drive(4);
    // Torque: per mille of 2 N m motor torque through 5:1, mounted reversed.
    assert_ne!(d.torque_permille, 0);
    let nm = -f64::from(d.torque_permille) * 1e-3 * 2.0 * 5.0;
    assert!((s.torque[4] - nm).abs() < 1e-12, "{} vs {nm}", s.torque[4]);
    // Velocity from the drive's counts/s: same conversion, reversed.
    let rad_s = -d.velocity_counts_s * TAU / (4096.0 * 5.0);
    assert!((s.velocity[4] - rad_s).abs() < 1e-12);
}

#[test]
fn enabling_never_moves_a_joint_away_from_where_it_is() {
    let buses = husky_can_driver::bus_configs(&common::config("")).unwrap();
    let mut rig = Rig::with_sims(&buses, |b, i| husky_can_driver::sim::SimDriveParams {
        initial_position_counts: 10_000 * (b as i32 * 3 + i as i32 + 1),
        ..Default::default()
    });
    rig.boot();
    rig.run_ms(50.0);
    for j in 0..JOINTS {
        let want = 10_000 * (j as i32 + 1);
        assert_eq!(rig.sim(j).position_counts(), want, "joint {j}");
        assert_eq!(rig.sim(j).target_counts(), want, "joint {j}");
    }
}

#[test]
fn a_command_during_boot_is_not_applied_before_the_drive_is_enabled() {
    let buses = husky_can_driver::bus_configs(&common::config("")).unwrap();
    let mut rig = Rig::with_sims(&buses, |_, _| husky_can_driver::sim::SimDriveParams {
        initial_position_counts: 5_000,
        ..Default::default()
    });
    rig.streaming = Some(track([0.3; JOINTS]));
    assert!(rig.run_until(5_000.0, Rig::all_enabled));
    for j in 0..JOINTS {
        assert_eq!(
            rig.sim(j).position_counts(),
            5_000,
            "joint {j} moved during the walk"
        );
    }
    // Once running, the command is followed.
    rig.run_ms(100.0);
    let want = expected_counts(0.3, 131_072.0, 9.0, 1.0, 0.0);
    assert_eq!(rig.sim(0).target_counts(), want);
}
