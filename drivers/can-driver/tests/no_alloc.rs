//! The cycle path allocates nothing (docs/architecture.md, "no heap allocation inside a tick"):
//! a counting global allocator around the master's per-cycle calls, the UDP codec and the
//! in-process transport, in steady state with 12 drives on 4 buses.

mod common;

use common::{Rig, track};
use husky_can_driver::transport::CanTransport;
use husky_can_driver::transport::inproc::InProcBus;
use husky_can_driver::transport::udp_multicast::{pack, unpack};
use husky_can_driver::{Outbox, Watchdog};
use husky_test_support::{CountingAlloc, allocations_in};
use ipc_types::{JOINTS, JointState, Message};

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

#[test]
fn a_steady_state_cycle_of_twelve_drives_allocates_nothing() {
    let mut rig = Rig::new("");
    rig.boot();
    let mut cmd = track([0.0; JOINTS]);
    rig.streaming = Some(cmd);
    // Long enough for an Operational heartbeat after the boot-up message.
    rig.run_ms(250.0);
    let frames: Vec<_> = (0..4).map(|b| rig.steady_frames(b)).collect();
    let mut out = Outbox::new();
    let mut state = JointState::zeroed();
    let mut now = rig.now_ns;
    let bus = InProcBus::new("t");
    let mut a = bus.endpoint();
    let mut b = bus.endpoint();
    let mut buf = [0u8; 256];

    let (_, n) = allocations_in(|| {
        for k in 0..1000 {
            now += 2_000_000;
            cmd.position[k % JOINTS] = 1e-3 * (k % 7) as f64;
            for (m, fs) in rig.masters.iter_mut().zip(&frames) {
                m.set_command(&cmd, now).unwrap();
                for f in fs {
                    m.handle_frame(f, now, &mut out);
                }
                m.poll(now, &mut out);
                m.write_joint_state(&mut state);
            }
            for f in out.frames() {
                a.send(f).unwrap();
                let got = b.try_recv().unwrap().unwrap();
                let len = pack(&got, 0.0, &mut buf);
                assert_eq!(unpack(&buf[..len]), Ok(got));
            }
            out.clear();
        }
    });
    assert_eq!(n, 0, "allocations in the cycle path");
    for m in &rig.masters {
        assert_eq!(m.watchdog(), Watchdog::Fresh);
        assert!(m.all_enabled(), "{:?} {:?}", m.problem(), m.drive(0));
    }
    assert!(rig.masters.iter().all(|m| m.counters().tpdo_missed == 0));
    assert_eq!(out.dropped(), 0);
}

#[test]
fn the_counter_counts() {
    let (v, n) = allocations_in(|| vec![1u8; 64]);
    assert_eq!(v.len(), 64);
    assert!(n >= 1);
}
