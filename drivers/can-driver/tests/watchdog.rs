//! Command watchdog on a simulated clock: hold the last target after `command_hold_ms` (20 ms)
//! without a JointCommand, quick stop (controlword 0x02) after `quick_stop_ms` (200 ms).

mod common;

use common::{Rig, STEP_NS, track};
use husky_can_driver::Watchdog;
use husky_can_driver::cia402::DriveState;
use ipc_types::{JOINTS, drive_status};

fn last_rpdo(rig: &Rig, joint: usize, since: u64) -> (u16, i32) {
    let id = 0x200 + u16::from(rig.drive(joint).config.node.get());
    let f = *rig.frames(joint, id, since).last().expect("an RPDO1");
    let d = f.data();
    (
        u16::from_le_bytes([d[0], d[1]]),
        i32::from_le_bytes([d[2], d[3], d[4], d[5]]),
    )
}

fn watchdogs(rig: &Rig) -> Vec<Watchdog> {
    rig.masters.iter().map(|m| m.watchdog()).collect()
}

fn run_to(rig: &mut Rig, t_ns: u64) {
    while rig.now_ns < t_ns {
        rig.step();
    }
}

#[test]
fn hold_after_20_ms_and_quick_stop_after_200_ms_without_commands() {
    let mut rig = Rig::new("");
    rig.boot();
    let x: [f64; JOINTS] = core::array::from_fn(|j| 0.01 * (j as f64 + 1.0));
    rig.streaming = Some(track(x));
    rig.run_ms(50.0);
    rig.streaming = None;
    let last = rig.now_ns - STEP_NS;
    let holds: Vec<u64> = rig
        .masters
        .iter()
        .map(|m| m.counters().watchdog_holds)
        .collect();
    let want: Vec<i32> = (0..JOINTS).map(|j| rig.sim(j).target_counts()).collect();
    assert!(want.iter().all(|&c| c != 0));

    run_to(&mut rig, last + 18_000_000);
    assert_eq!(watchdogs(&rig), [Watchdog::Fresh; 4]);

    run_to(&mut rig, last + 22_000_000);
    assert_eq!(watchdogs(&rig), [Watchdog::Hold; 4]);
    let t_hold = rig.now_ns;
    run_to(&mut rig, last + 198_000_000);
    assert_eq!(watchdogs(&rig), [Watchdog::Hold; 4]);
    for (j, &w) in want.iter().enumerate() {
        // Holding: enabled, the last target, nothing else sent since the hold began.
        let id = 0x200 + u16::from(rig.drive(j).config.node.get());
        assert!(
            rig.frames(j, id, t_hold)
                .iter()
                .all(|f| f.data()[..2] == [0x0F, 0x00])
        );
        assert_eq!(last_rpdo(&rig, j, t_hold), (0x000F, w), "joint {j}");
        assert_eq!(rig.sim(j).state(), DriveState::OperationEnabled);
        assert_eq!(rig.sim(j).position_counts(), w);
    }
    let now: Vec<u64> = rig
        .masters
        .iter()
        .map(|m| m.counters().watchdog_holds)
        .collect();
    assert_eq!(now, holds.iter().map(|h| h + 1).collect::<Vec<_>>());

    run_to(&mut rig, last + 202_000_000);
    assert_eq!(watchdogs(&rig), [Watchdog::QuickStop; 4]);
    let t_qs = rig.now_ns - STEP_NS;
    rig.run_ms(10.0);
    let state = rig.joint_state();
    for j in 0..JOINTS {
        assert_eq!(
            last_rpdo(&rig, j, t_qs).0,
            0x0002,
            "joint {j}: CiA 402 quick stop"
        );
        assert_eq!(rig.sim(j).state(), DriveState::QuickStopActive);
        assert_eq!(state.status[j], drive_status::QUICK_STOP, "joint {j}");
    }
    assert!(
        rig.masters
            .iter()
            .all(|m| m.counters().watchdog_quick_stops == 1)
    );

    // Commands come back: Operation Enabled again (CiA 402 transition 16), then tracking.
    let y: [f64; JOINTS] = core::array::from_fn(|j| -0.02 * (j as f64 + 1.0));
    rig.streaming = Some(track(y));
    assert!(rig.run_until(50.0, Rig::all_enabled));
    rig.run_ms(100.0);
    let state = rig.joint_state();
    for (j, &yj) in y.iter().enumerate() {
        assert!(
            (state.position[j] - yj).abs() < 1e-5,
            "joint {j}: {}",
            state.position[j]
        );
        assert_eq!(state.status[j], drive_status::ENABLED);
    }
    assert_eq!(watchdogs(&rig), [Watchdog::Fresh; 4]);
}

#[test]
fn invalid_commands_are_refused_and_counted_and_do_not_feed_the_watchdog() {
    let mut rig = Rig::new("");
    rig.boot();
    let good = track([0.0; JOINTS]);
    let mut bad = good;
    bad.position[3] = f64::NAN;
    // 250 ms of refused commands.
    for _ in 0..2500 {
        let now = rig.now_ns;
        for m in &mut rig.masters {
            assert!(m.set_command(&bad, now).is_err());
        }
        rig.step();
    }
    assert_eq!(watchdogs(&rig), [Watchdog::QuickStop; 4]);
    assert!(
        rig.masters
            .iter()
            .all(|m| m.counters().rejected_commands == 2500)
    );
}
