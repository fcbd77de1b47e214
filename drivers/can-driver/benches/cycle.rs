//! CPU time of the master core's bus cycle (no I/O): take the newest JointCommand, decode one
//! cycle's TPDO1 + TPDO2 (+ a heartbeat) per drive, produce SYNC + RPDO1s, fill JointState.
//! One bus of 3 drives, and the full robot: 4 buses of 3 drives.
//!
//! `cargo bench -p husky-can-driver --bench cycle`

#[path = "../tests/common/mod.rs"]
mod common;

use std::hint::black_box;

use common::{Rig, track};
use criterion::{Criterion, criterion_group, criterion_main};
use husky_can_driver::{BusMaster, CanFrame, Outbox};
use ipc_types::{JOINTS, JointCommand, JointState, Message};

/// SYNC period of the shipped configuration (500 Hz), ns.
const PERIOD_NS: u64 = 2_000_000;

fn booted() -> (Rig, Vec<Vec<CanFrame>>) {
    let mut rig = Rig::new("");
    rig.boot();
    rig.streaming = Some(track([0.0; JOINTS]));
    rig.run_ms(250.0);
    let frames = (0..rig.masters.len())
        .map(|b| rig.steady_frames(b))
        .collect();
    (rig, frames)
}

fn cycle(
    m: &mut BusMaster,
    frames: &[CanFrame],
    cmd: &JointCommand,
    now: u64,
    out: &mut Outbox,
    js: &mut JointState,
) {
    let _ = m.set_command(cmd, now);
    for f in frames {
        m.handle_frame(f, now, out);
    }
    m.poll(now, out);
    m.write_joint_state(js);
    black_box(out.frames());
    out.clear();
}

fn bench(c: &mut Criterion) {
    let (mut rig, frames) = booted();
    let mut now = rig.now_ns;
    let mut out = Outbox::new();
    let mut js = JointState::zeroed();
    let mut cmd = track([0.1; JOINTS]);
    c.bench_function("bus_cycle_3_drives", |b| {
        b.iter(|| {
            now += PERIOD_NS;
            cmd.position[0] = -cmd.position[0];
            cycle(
                &mut rig.masters[0],
                &frames[0],
                black_box(&cmd),
                now,
                &mut out,
                &mut js,
            );
        })
    });
    c.bench_function("robot_cycle_12_drives_4_buses", |b| {
        b.iter(|| {
            now += PERIOD_NS;
            cmd.position[0] = -cmd.position[0];
            for (m, f) in rig.masters.iter_mut().zip(&frames) {
                cycle(m, f, black_box(&cmd), now, &mut out, &mut js);
            }
        })
    });
    assert!(
        rig.masters.iter().all(BusMaster::all_enabled),
        "the bench left steady state"
    );
}

criterion_group!(benches, bench);
criterion_main!(benches);
