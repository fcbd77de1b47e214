//! Transports with real sockets and threads: SocketCAN where there is CAN (a clear error where
//! there is none), UDP multicast on loopback, the bus worker and the simulated drives as threads.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::thread;
use std::time::{Duration, Instant};

use husky_can_driver::runner::{
    BusShared, BusWorker, Clock, MonotonicClock, merge_joint_states, open_transport, run_can_sim,
    sim_drives,
};
use husky_can_driver::transport::inproc::InProcBus;
use husky_can_driver::transport::socketcan::SocketCanTransport;
use husky_can_driver::transport::udp_multicast::{
    DEFAULT_GROUP, UdpMulticastConfig, UdpMulticastTransport,
};
use husky_can_driver::transport::{CanTransport, TransportError};
use husky_can_driver::{BusConfig, CanFrame, CobId, TransportSpec, bus_configs};
use husky_config::Config;
use ipc_types::{
    Header, JOINTS, JointCommand, JointMode, JointState, Message, Source, drive_status,
};

/// Liveness bound for the threaded tests (not a performance assertion: CI machines are shared).
const PATIENCE: Duration = Duration::from_secs(60);

fn frame(id: u16, data: &[u8]) -> CanFrame {
    CanFrame::new(CobId::new(id).unwrap(), data).unwrap()
}

#[test]
fn socketcan_open_of_a_missing_interface_is_a_clear_error_naming_it() {
    let e = SocketCanTransport::open("huskynocan0").unwrap_err();
    let s = e.to_string();
    assert!(
        matches!(e, TransportError::NoCan { code: 19 | 97, .. }),
        "{e:?}"
    );
    assert!(s.starts_with("huskynocan0: cannot open SocketCAN: "), "{s}");
    assert!(
        s.contains("(os error 19)") || s.contains("(os error 97)"),
        "{s}"
    );
}

#[test]
fn socketcan_from_the_shipped_config_names_can0_or_skips_where_can0_exists() {
    let buses = bus_configs(&Config::defaults()).unwrap();
    assert_eq!(buses[0].transport, TransportSpec::SocketCan);
    match open_transport(&buses[0]) {
        Err(e) => {
            let s = e.to_string();
            assert!(s.starts_with("can0: cannot open SocketCAN"), "{s}");
        }
        Ok(_) => eprintln!("skipping: this machine has a can0 interface; nothing to check here"),
    }
}

#[test]
fn socketcan_vcan0_round_trip_or_skip_without_can() {
    let (mut a, mut b) = match (
        SocketCanTransport::open("vcan0"),
        SocketCanTransport::open("vcan0"),
    ) {
        (Ok(a), Ok(b)) => (a, b),
        (Err(e), _) | (_, Err(e)) => {
            eprintln!("skipping SocketCAN round trip: {e}");
            return;
        }
    };
    let f = frame(0x605, &[0x40, 0x00, 0x10, 0, 0, 0, 0, 0]);
    a.send(&f).unwrap();
    assert_eq!(b.recv_timeout(Duration::from_secs(5)).unwrap(), Some(f));
    // No echo of our own frame.
    assert_eq!(a.recv_timeout(Duration::from_millis(50)).unwrap(), None);
}

#[test]
fn udp_multicast_delivers_to_peers_and_drops_our_own_datagrams() {
    let cfg = UdpMulticastConfig::loopback(DEFAULT_GROUP, 47311);
    let mut a = UdpMulticastTransport::open("udp-a", cfg).unwrap();
    let mut b = UdpMulticastTransport::open("udp-b", cfg).unwrap();
    let f = frame(0x181, &[0x37, 0x02, 1, 2, 3, 4]);
    a.send(&f).unwrap();
    assert_eq!(b.recv_timeout(Duration::from_secs(10)).unwrap(), Some(f));
    assert_eq!(a.recv_timeout(Duration::from_millis(200)).unwrap(), None);
    // Dropped by the kernel's filter (none reached the socket), or here without it.
    if a.own_filtered() {
        assert_eq!(a.own_dropped(), 0);
    } else {
        assert!(a.own_dropped() >= 1);
    }
    let g = frame(0x000, &[0x01, 0x00]);
    b.send(&g).unwrap();
    assert_eq!(a.recv_timeout(Duration::from_secs(10)).unwrap(), Some(g));
}

#[test]
fn udp_multicast_batches_arrive_whole_in_order_and_our_own_are_dropped() {
    use husky_can_driver::Outbox;
    use husky_can_driver::frame::OUTBOX_CAPACITY;
    let cfg = UdpMulticastConfig::loopback(DEFAULT_GROUP, 47312);
    let mut a = UdpMulticastTransport::open("udp-a", cfg).unwrap();
    let mut b = UdpMulticastTransport::open("udp-b", cfg).unwrap();
    // More than one sendmmsg (16) and more than the inbox holds (64).
    let frames: Vec<CanFrame> = (0..70u16)
        .map(|i| frame(0x181 + (i % 3), &[i as u8, (i >> 8) as u8, 0xAA]))
        .collect();
    a.send_all(&frames).unwrap();
    let mut got = Vec::new();
    let mut inbox = Outbox::new();
    let until = std::time::Instant::now() + Duration::from_secs(10);
    while got.len() < frames.len() && std::time::Instant::now() < until {
        inbox.clear();
        let n = b.recv_waiting(&mut inbox).unwrap();
        assert!(n <= OUTBOX_CAPACITY);
        assert_eq!(n, inbox.frames().len());
        got.extend_from_slice(inbox.frames());
        std::thread::sleep(Duration::from_millis(1));
    }
    assert_eq!(
        got, frames,
        "every frame, in order, none lost to a full inbox"
    );
    assert_eq!(b.dropped(), 0);
    // None of them reached the sender's own socket: the kernel's filter dropped them (Linux
    // here always attaches it), or the check on each datagram did.
    std::thread::sleep(Duration::from_millis(50));
    let mut own = Outbox::new();
    assert_eq!(a.recv_waiting(&mut own).unwrap(), 0);
    assert!(a.own_filtered(), "the socket filter did not attach");
    assert_eq!(a.own_dropped(), 0, "own datagrams got past the filter");
    // The per-frame path still reads what the batch path sent.
    a.send_all(&frames[..2]).unwrap();
    assert_eq!(
        b.recv_timeout(Duration::from_secs(10)).unwrap(),
        Some(frames[0])
    );
    assert_eq!(
        b.recv_timeout(Duration::from_secs(10)).unwrap(),
        Some(frames[1])
    );
}

fn one_bus(transport: &str) -> BusConfig {
    let overlay = format!(
        "[[can.bus]]\ninterface = \"sim0\"\nbitrate = 1000000\ncycle_hz = 500.0\n{transport}\n\
         [[can.drive]]\nnode_id = 1\nbus = 0\njoint = 0\n[[can.drive]]\nnode_id = 2\nbus = 0\njoint = 1\n\
         [[can.drive]]\nnode_id = 3\nbus = 0\njoint = 2\n"
    );
    let c = Config::from_toml_str(&overlay, "test").unwrap();
    bus_configs(&c).unwrap().remove(0)
}

/// Runs a BusWorker and simulated drives as threads on the two transports until the drives are
/// enabled and follow a command; returns the final snapshot's JointState.
fn worker_and_sims<T: CanTransport + 'static>(
    cfg: &BusConfig,
    master_t: T,
    mut sim_t: Box<dyn CanTransport>,
) -> JointState {
    let shared = BusShared::new();
    let stop = Arc::new(AtomicBool::new(false));
    let mut sims = sim_drives(cfg);
    let sim_stop = Arc::clone(&stop);
    let sim = thread::spawn(move || {
        run_can_sim(
            sim_t.as_mut(),
            &mut sims,
            &MonotonicClock,
            &sim_stop,
            Duration::from_millis(1),
        )
    });
    let mut worker = BusWorker::new(cfg, master_t).unwrap();
    let s2 = Arc::clone(&shared);
    let w = thread::spawn(move || worker.run(&MonotonicClock, &s2));

    let mut cmd = JointCommand::zeroed();
    cmd.header = Header::new(Source::Software, 7, 0, 0);
    cmd.mode = JointMode::Track as u32;
    cmd.position[0] = 0.2;
    cmd.position[1] = -0.1;
    cmd.position[2] = 0.3;
    let start = Instant::now();
    let clock = MonotonicClock;
    let mut done = false;
    while start.elapsed() < PATIENCE {
        shared.put_command(&cmd);
        let s = shared.snapshot();
        if s.all_enabled
            && (0..3).all(|j| (s.joint_state.position[j] - cmd.position[j]).abs() < 1e-4)
        {
            done = true;
            break;
        }
        thread::sleep(Duration::from_millis(1));
    }
    let snap = shared.snapshot();
    shared.request_stop();
    stop.store(true, std::sync::atomic::Ordering::Release);
    w.join().unwrap().unwrap();
    sim.join().unwrap().unwrap();
    assert!(
        done,
        "not enabled and following: {:?} {:?}",
        snap.problem, snap.joint_state.position
    );
    assert!(snap.stamp_ns > 0 && snap.stamp_ns <= clock.now_ns());
    let mut js = JointState::zeroed();
    js.header = Header::new(Source::Hardware, 1, 0, snap.stamp_ns);
    merge_joint_states(&[snap], &mut js);
    js.validate().unwrap();
    for j in 0..3 {
        assert_eq!(js.status[j], drive_status::ENABLED);
    }
    for j in 3..JOINTS {
        assert_eq!(js.status[j], 0, "joints of other buses are untouched");
    }
    js
}

/// The simulated robot takes its frames once a tick and hands each to its drives at the
/// instant it arrived: the kernel's receive stamp, on CLOCK_MONOTONIC, not the instant it was
/// read; a transport without stamps (the in-process bus) gives the reader's instant.
#[test]
fn udp_multicast_frames_come_with_the_instant_they_arrived() {
    use husky_can_driver::Outbox;
    use husky_can_driver::frame::OUTBOX_CAPACITY;
    let cfg = UdpMulticastConfig::loopback(DEFAULT_GROUP, 47314);
    let mut a = UdpMulticastTransport::open("udp-a", cfg).unwrap();
    let mut b = UdpMulticastTransport::open("udp-b", cfg).unwrap();
    let mono = husky_os::time::monotonic_ns;
    let mut inbox = Outbox::new();
    let mut at = [0u64; OUTBOX_CAPACITY];
    // The first call asks for the stamps; the kernel turns them on from a work queue
    // (husky_os::net).
    assert_eq!(
        b.recv_waiting_stamped(&mut inbox, &mut at, mono()).unwrap(),
        0
    );
    std::thread::sleep(Duration::from_millis(100));
    let sent = [frame(0x080, &[]), frame(0x201, &[1, 2, 3, 4])];
    let t0 = mono();
    a.send(&sent[0]).unwrap();
    let t1 = mono();
    std::thread::sleep(Duration::from_millis(30));
    let t2 = mono();
    a.send(&sent[1]).unwrap();
    let t3 = mono();
    std::thread::sleep(Duration::from_millis(20));
    let read = mono();
    assert_eq!(
        b.recv_waiting_stamped(&mut inbox, &mut at, read).unwrap(),
        2
    );
    assert_eq!(inbox.frames(), &sent[..]);
    // Loopback delivers within the send call; 1 ms of slack for a clock step or a stall.
    let within = |t: u64, from: u64, to: u64| t + 1_000_000 >= from && t <= to + 1_000_000;
    assert!(within(at[0], t0, t1), "{t0} <= {} <= {t1}", at[0]);
    assert!(within(at[1], t2, t3), "{t2} <= {} <= {t3}", at[1]);
    assert!(at[1] + 15_000_000 < read, "the arrival, not the reading");
    // No stamps: the reader's instant.
    let bus = InProcBus::new("stamps");
    let (mut p, mut q) = (bus.endpoint(), bus.endpoint());
    p.send(&sent[1]).unwrap();
    let mut inbox = Outbox::new();
    assert_eq!(q.recv_waiting_stamped(&mut inbox, &mut at, 42).unwrap(), 1);
    assert_eq!(at[0], 42);
}

#[test]
fn bus_worker_and_simulated_drives_as_threads_on_an_in_process_bus() {
    let cfg = one_bus("");
    let bus = InProcBus::new("sim0");
    let m = bus.endpoint();
    let s = bus.endpoint();
    worker_and_sims(&cfg, m, Box::new(s));
}

#[test]
fn bus_worker_and_simulated_drives_over_udp_multicast() {
    let cfg = one_bus("transport = \"udp_multicast\"\nudp_port = 47312");
    let master_t =
        UdpMulticastTransport::open("sim0", UdpMulticastConfig::loopback(DEFAULT_GROUP, 47312))
            .unwrap();
    let sim_t = open_transport(&cfg).unwrap();
    worker_and_sims(&cfg, master_t, sim_t);
}

#[test]
fn run_bus_and_simulate_bus_from_the_config_and_the_node_status_they_give() {
    use husky_can_driver::runner::{run_bus, simulate_bus, write_node_status};
    use ipc_types::{Health, NodeStatus};
    let cfg = one_bus("transport = \"udp_multicast\"\nudp_port = 47313");
    let stop = Arc::new(AtomicBool::new(false));
    let (c2, s2) = (cfg.clone(), Arc::clone(&stop));
    let sim = thread::spawn(move || simulate_bus(&c2, &MonotonicClock, &s2));
    let shared = BusShared::new();
    let (c3, sh) = (cfg.clone(), Arc::clone(&shared));
    let w = thread::spawn(move || run_bus(&c3, &sh, &MonotonicClock));
    let mut cmd = JointCommand::zeroed();
    cmd.header = Header::new(Source::Software, 7, 0, 0);
    cmd.mode = JointMode::Hold as u32;
    let start = Instant::now();
    while start.elapsed() < PATIENCE && !shared.snapshot().all_enabled {
        shared.put_command(&cmd);
        thread::sleep(Duration::from_millis(1));
    }
    let snap = shared.snapshot();
    let mut st = NodeStatus::zeroed();
    write_node_status(&[snap], &mut st);
    shared.request_stop();
    stop.store(true, std::sync::atomic::Ordering::Release);
    w.join().unwrap().unwrap();
    sim.join().unwrap().unwrap();
    assert!(snap.all_enabled, "{:?}", snap.problem);
    assert_eq!(st.health(), Some(Health::Ok), "{}", st.detail());
    assert_eq!(st.counters[0].name(), "cycles");
    assert!(st.counters[0].value > 0);
    assert_eq!(st.detail(), "");
}

#[test]
fn run_bus_on_a_machine_without_can_returns_the_error_naming_the_interface() {
    use husky_can_driver::runner::run_bus;
    let buses = bus_configs(&Config::defaults()).unwrap();
    let shared = BusShared::new();
    match run_bus(&buses[2], &shared, &MonotonicClock) {
        Err(e) => assert!(
            e.to_string().starts_with("can2: cannot open SocketCAN"),
            "{e}"
        ),
        Ok(()) => eprintln!("skipping: this machine has can2"),
    }
}

#[test]
fn node_status_reports_the_first_problem_as_fault() {
    use husky_can_driver::runner::{BusSnapshot, write_node_status};
    use husky_can_driver::{DriveProblem, NodeId, Watchdog};
    use ipc_types::{Health, NodeStatus};
    let ok = BusSnapshot {
        joint_state: JointState::zeroed(),
        joints: 0b111,
        stamp_ns: 1,
        counters: Default::default(),
        problem: None,
        watchdog: Watchdog::Fresh,
        all_enabled: true,
        transport_errors: 0,
        transport_dropped: 0,
    };
    let bad = BusSnapshot {
        problem: Some(DriveProblem::HeartbeatLost {
            node: NodeId::new(8).unwrap(),
            timeout_ms: 200,
        }),
        ..ok
    };
    let mut st = NodeStatus::zeroed();
    write_node_status(&[ok, bad], &mut st);
    assert_eq!(st.health(), Some(Health::Fault));
    assert_eq!(
        st.detail(),
        "can.bus[1]: node 8: heartbeat lost (none for 200 ms)"
    );
    write_node_status(
        &[
            ok,
            BusSnapshot {
                watchdog: Watchdog::QuickStop,
                ..ok
            },
        ],
        &mut st,
    );
    assert_eq!(st.health(), Some(Health::Warning));
    assert_eq!(st.detail(), "no JointCommand: drives quick-stopped");
}
