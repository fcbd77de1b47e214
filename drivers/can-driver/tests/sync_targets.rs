//! A joint moving at a steady rate through the bus, when the clocks around the SYNC do not line
//! up: the master brings each command to the SYNC's instant (master module docs, "Targets at
//! the SYNC"), and the simulated drive takes the set-points at its own cycle, locked to the SYNC
//! (`sim/sync.rs`). Each test fails by the 25 % zigzag it guards against when its half is
//! removed (docs/hil.md, "Targets at the SYNC" and "The drives' SYNC lock").

mod common;

use common::{Rig, track};
use husky_can_driver::cia301::{NmtState, heartbeat_frame, sync_frame};
use husky_can_driver::sim::{Motion, SimDrive, SimDriveParams};
use husky_can_driver::{CanFrame, CobId, NodeId, ObjectIndex, Outbox};
use ipc_types::JOINTS;

/// The controller's tick (2 kHz) and the bus cycle (500 Hz, the shipped config).
const TICK_NS: u64 = 500_000;
const CYCLE_NS: u64 = 2_000_000;
/// The joints' rate, rad/s (a stance joint's is 0.1-0.5).
const RATE: f64 = 0.5;

/// A xorshift64: the same pseudo-random run every time.
fn next(rng: &mut u64) -> u64 {
    *rng ^= *rng << 13;
    *rng ^= *rng >> 7;
    *rng ^= *rng << 17;
    *rng
}

fn target_of(f: &CanFrame) -> i32 {
    let d = f.data();
    i32::from_le_bytes([d[2], d[3], d[4], d[5]])
}

/// A 2 kHz command stream on a ramp whose ticks fall on the bus's SYNC instants: each command
/// reaches the master on time or one step (100 us) late at random, so a SYNC takes the newest
/// command in one cycle and the one before in the next. The targets the master sends are a
/// cycle's worth of the ramp apart to within 0.5 % (plus rounding), every cycle; sampled
/// without the master's step they were 3 or 5 ticks apart as often as 4.
#[test]
fn a_command_stream_sampled_beside_its_ticks_gives_evenly_spaced_targets() {
    let mut rig = Rig::new("");
    rig.boot();
    // Ticks on a grid aligned with the SYNCs (the first cycle was at t = 0).
    let k0 = rig.now_ns.div_ceil(CYCLE_NS) * (CYCLE_NS / TICK_NS);
    while rig.now_ns < k0 * TICK_NS {
        rig.step();
    }
    let q0 = rig.joint_state().position;
    let start = rig.now_ns;
    let mut rng = 0x9e37_79b9_7f4a_7c15u64;
    while rig.now_ns < start + 400_000_000 {
        let now = rig.now_ns;
        let k = (now / TICK_NS) as i64;
        // Tick k's command is made at k's instant and arrives then or a step (100 us) later.
        let late = now.is_multiple_of(TICK_NS) && next(&mut rng).is_multiple_of(2);
        let newest = if late { k - 1 } else { k };
        let t = (newest - k0 as i64) as f64 * TICK_NS as f64 * 1e-9;
        let mut cmd = track(core::array::from_fn(|j| q0[j] + RATE * t));
        cmd.velocity = [RATE; JOINTS];
        cmd.header.stamp_ns = newest as u64 * TICK_NS;
        rig.streaming = Some(cmd);
        rig.step();
    }
    for joint in [0, 4, 11] {
        let node = rig.drive(joint).config.node.get();
        let targets: Vec<i32> = rig
            .frames(joint, 0x200 + u16::from(node), start + 20_000_000)
            .iter()
            .map(target_of)
            .collect();
        assert!(
            targets.len() > 150,
            "joint {joint}: {} RPDO1s",
            targets.len()
        );
        let inc: Vec<f64> = targets.windows(2).map(|w| f64::from(w[1] - w[0])).collect();
        let mean = inc.iter().sum::<f64>() / inc.len() as f64;
        assert!(
            mean.abs() > 100.0,
            "joint {joint}: the ramp did not reach the bus"
        );
        for (n, d) in inc.iter().enumerate() {
            assert!(
                (d - mean).abs() <= 0.005 * mean.abs() + 2.0,
                "joint {joint}, cycle {n}: an increment of {d} counts against {mean:.1}"
            );
        }
    }
}

/// The simulated drive of `husky robot-sim` (sync phase one 0.5 ms tick) on SYNCs whose arrival
/// is rounded to its tick, on time or a tick late at random, each with a target on a ramp: the
/// reference its joint follows moves at the ramp's rate to within 1 % over every tick. Without
/// the lock, a late SYNC held the reference for a tick and the next one caught up.
#[test]
fn a_drive_on_dithered_syncs_follows_a_ramp_at_its_rate() {
    let mut rig = Rig::new_with("", |_, _| SimDriveParams {
        motion: Motion::External,
        sync_phase_ns: TICK_NS,
        ..SimDriveParams::default()
    });
    rig.boot();
    let joint = 2;
    let node = rig.drive(joint).config.node;
    let mut drive: SimDrive = rig.sim(joint).clone();
    let consumer = drive
        .od_value(ObjectIndex::new(0x1016, 1))
        .expect("heartbeat consumer");
    let master = NodeId::new((consumer >> 16) as u8).expect("master node");
    let rpdo1 = CobId::new(0x200 + u16::from(node.get())).expect("cob");
    let mut out = Outbox::new();
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    let t0 = rig.now_ns.div_ceil(CYCLE_NS) * CYCLE_NS;
    let c0 = drive.position_counts();
    // counts/s: 1000 counts per cycle.
    let rate = 1000.0 / (CYCLE_NS as f64 * 1e-9);
    let cycles = 400u64;
    let mut rates = Vec::new();
    for n in 0..cycles {
        let arrive = t0
            + n * CYCLE_NS
            + if n > 0 && next(&mut rng).is_multiple_of(2) {
                TICK_NS
            } else {
                0
            };
        for tick in 0..(CYCLE_NS / TICK_NS) {
            let now = t0 + n * CYCLE_NS + tick * TICK_NS;
            if now == arrive {
                drive.handle_frame(&sync_frame(), now, &mut out);
                // The set-point for the cycle after: RPDOs go out after the SYNC.
                let target = c0 + 1000 * (n as i32 + 1);
                let t = target.to_le_bytes();
                let f = CanFrame::new(rpdo1, &[0x0F, 0x00, t[0], t[1], t[2], t[3]]).expect("frame");
                drive.handle_frame(&f, now, &mut out);
            }
            if now.is_multiple_of(10_000_000) {
                drive.handle_frame(
                    &heartbeat_frame(master, NmtState::Operational),
                    now,
                    &mut out,
                );
            }
            drive.poll(now, &mut out);
            out.clear();
            if n > 8 {
                rates.push(drive.csp_reference(now, TICK_NS).rate_counts_s);
            }
        }
    }
    assert_eq!(
        drive.state(),
        husky_can_driver::cia402::DriveState::OperationEnabled
    );
    // Dither is not a phase jump: the lock never restarted.
    assert_eq!(drive.sync_relocks(), 0);
    assert!(rates.len() > 1000);
    for (i, r) in rates.iter().enumerate() {
        assert!(
            (r - rate).abs() <= 0.01 * rate,
            "tick {i}: the reference moved at {r:.0} counts/s against {rate:.0}"
        );
    }
}
