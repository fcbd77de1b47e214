//! A panic anywhere in the driver process still stops the drives: the panic hook of
//! `husky can-driver` (`exit::install_panic_exit`) asks every registered bus to stop and waits
//! for its exit sequence (quick stop, disable, NMT pre-operational). Real threads, a real clock,
//! an in-process bus; its own test binary, since the hook is process-wide.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread;
use std::time::{Duration, Instant};

use husky_can_driver::cia301::NmtState;
use husky_can_driver::cia402::DriveState;
use husky_can_driver::exit::{install_panic_exit, register_panic_exit};
use husky_can_driver::runner::{BusShared, BusWorker, MonotonicClock, run_can_sim, sim_drives};
use husky_can_driver::transport::inproc::InProcBus;
use husky_can_driver::{BusConfig, bus_configs};
use husky_config::Config;
use ipc_types::{Header, JointCommand, JointMode, Message, Source};

fn bus() -> BusConfig {
    let overlay = "[[can.bus]]\ninterface = \"sim0\"\nbitrate = 1000000\ncycle_hz = 500.0\n\
         [[can.drive]]\nnode_id = 1\nbus = 0\njoint = 0\n[[can.drive]]\nnode_id = 2\nbus = 0\njoint = 1\n\
         [[can.drive]]\nnode_id = 3\nbus = 0\njoint = 2\n";
    let c = Config::from_toml_str(overlay, "test").unwrap();
    bus_configs(&c).unwrap().remove(0)
}

#[test]
fn a_panic_on_another_thread_runs_every_bus_exit_sequence_before_the_process_goes() {
    let cfg = bus();
    let wire = InProcBus::new("sim0");
    let mut sim_t = wire.endpoint();
    let master_t = wire.endpoint();
    // A third station stays on the bus, so the simulated drives outlive the master.
    let _spare = wire.endpoint();
    let stop = Arc::new(AtomicBool::new(false));
    let sim_stop = Arc::clone(&stop);
    let mut sims = sim_drives(&cfg);
    let sim = thread::spawn(move || {
        let r = run_can_sim(
            &mut sim_t,
            &mut sims,
            &MonotonicClock,
            &sim_stop,
            Duration::from_millis(1),
        );
        (r, sims)
    });
    let shared = BusShared::new();
    let mut worker = BusWorker::new(&cfg, master_t).unwrap();
    let s2 = Arc::clone(&shared);
    let w = thread::Builder::new()
        .name("can-bus0".into())
        .spawn(move || worker.run(&MonotonicClock, &s2))
        .unwrap();
    install_panic_exit();
    register_panic_exit(&shared, &cfg);

    let mut cmd = JointCommand::zeroed();
    cmd.header = Header::new(Source::Software, 7, 0, 0);
    cmd.mode = JointMode::Hold as u32;
    let t0 = Instant::now();
    while !shared.snapshot().all_enabled {
        assert!(t0.elapsed() < Duration::from_secs(30), "not enabled");
        shared.put_command(&cmd);
        thread::sleep(Duration::from_millis(2));
    }
    assert!(!shared.exit_done());

    // The main loop (any thread but the bus's) panics.
    let t_panic = Instant::now();
    let r = thread::spawn(|| panic!("a bug in the main loop")).join();
    assert!(r.is_err());
    let took = t_panic.elapsed();
    // The hook returned only after the bus's exit sequence.
    assert!(
        shared.exit_done(),
        "the hook did not wait for the exit sequence"
    );
    println!(
        "panic -> exit sequence done: {:.1} ms",
        took.as_secs_f64() * 1e3
    );
    assert!(w.join().unwrap().is_ok());
    thread::sleep(Duration::from_millis(20));
    stop.store(true, Ordering::Release);
    let (r, sims) = sim.join().unwrap();
    assert!(r.is_ok());
    for s in &sims {
        assert_eq!(s.state(), DriveState::SwitchOnDisabled, "{:?}", s.node());
        assert_eq!(s.nmt(), Some(NmtState::PreOperational), "{:?}", s.node());
        // The quick stop came before the disable (the last controlword is disable voltage).
        assert_eq!(s.controlword(), 0x0000);
        assert_eq!(s.heartbeat_events(), 0);
    }
}
