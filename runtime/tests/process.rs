//! Processes as processes: dead-node clean-up after SIGKILL, SIGTERM/SIGINT to a clean stop with
//! iceoryx2 ports open, sd_notify from the environment, memory locking, and the status publisher.
//! Every test has an iceoryx2 prefix of its own.

mod common;

use std::io::BufReader;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::time::Duration;

use common::*;
use husky_runtime::*;
use ipc_types::{Counter, Health, JointState, Message, REALTIME_BUFFER, Source};

const ENTRY: &str = "child_entry_point";

/// Not a test of its own: the body of the child processes the tests below start (the test
/// binary re-run with a role). In a normal run, with no role set, it returns at once.
#[test]
fn child_entry_point() {
    let Ok(role) = std::env::var(CHILD_ROLE) else {
        return;
    };
    let prefix = std::env::var(CHILD_PREFIX).unwrap_or_default();
    let code = match role.as_str() {
        "hold-a-publisher" => hold_a_publisher(&prefix),
        "stop-on-signal" => stop_on_signal(&prefix),
        "iceoryx2-default-signals" => iceoryx2_default_signal_handling(),
        "notify" => notify_from_env(),
        "lock-memory" => lock_memory(&prefix),
        "tracing-auto" => tracing_child(husky_config::LogFormat::Auto, &prefix),
        "tracing-terminal" => tracing_child(husky_config::LogFormat::Terminal, &prefix),
        other => {
            eprintln!("unknown child role {other}");
            2
        }
    };
    std::process::exit(code);
}

/// One line to the parent, on a line of its own (libtest's "test ... " has no newline yet).
fn say(line: &str) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "\n{line}");
    let _ = out.flush();
}

/// Publishes on joint_state and then waits to be killed.
fn hold_a_publisher(prefix: &str) -> i32 {
    let node = create_node(&config(prefix), "victim").expect("node");
    let ch = ipc_types::joint_state(&node).expect("channel");
    let publisher = ipc_types::publisher(&ch).expect("publisher");
    ipc_types::send(&publisher, &JointState::zeroed()).expect("send");
    say("READY");
    std::thread::sleep(Duration::from_secs(120));
    1
}

/// Installs the shutdown handler, then creates everything iceoryx2 creates in a process
/// (node, publish-subscribe ports, an event pair, shared-memory segments), then waits for the
/// stop request. Exit 0 only if the request arrived through our handler.
fn valid_joint_state() -> JointState {
    let mut m = JointState::zeroed();
    m.header = ipc_types::Header::new(Source::Sim, 1, 1, 1);
    m
}

fn stop_on_signal(prefix: &str) -> i32 {
    let shutdown = install_shutdown_handler().expect("handler");
    let node = create_node(&config(prefix), "stopper").expect("node");
    let ch = ipc_types::joint_state(&node).expect("channel");
    let publisher = ipc_types::publisher(&ch).expect("publisher");
    let sub = ipc_types::subscriber(&ch, REALTIME_BUFFER).expect("subscriber");
    ipc_types::send(&publisher, &valid_joint_state()).expect("send");
    let mut newest = None;
    ipc_types::drain_newest(&sub, &mut newest);
    assert!(newest.is_some());
    let ev = ipc_types::lockstep_event(&node, ipc_types::LOCKSTEP_STATE_EVENT).expect("event");
    let notifier = ev.notifier_builder().create().expect("notifier");
    let listener = ev.listener_builder().create().expect("listener");
    notifier.notify().expect("notify");
    // A WaitSet wait, as the lockstep loops do: with our WaitSet it leaves the signals alone.
    let waitset = create_waitset().expect("waitset");
    let guard = waitset.attach_notification(&listener).expect("attach");
    waitset
        .wait_and_process_once_with_timeout(
            |_| iceoryx2::prelude::CallbackProgression::Continue,
            Duration::from_millis(1),
        )
        .expect("wait");
    drop(guard);
    say("READY");
    for _ in 0..120_000 {
        if shutdown.requested() {
            drop((notifier, listener, ev, sub, publisher, ch, node));
            say("STOPPED");
            return 0;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    3
}

/// The same with a WaitSet in iceoryx2's default signal mode: its first wait replaces our
/// handler. Exit 3 when SIGTERM did not reach us within 3 s (and the process was not killed).
fn iceoryx2_default_signal_handling() -> i32 {
    let shutdown = install_shutdown_handler().expect("handler");
    let waitset = iceoryx2::prelude::WaitSetBuilder::new()
        .create::<ipc_types::Ipc>()
        .expect("waitset");
    let _ = waitset.wait_and_process_once_with_timeout(
        |_| iceoryx2::prelude::CallbackProgression::Continue,
        Duration::from_millis(1),
    );
    say("READY");
    for _ in 0..3000 {
        if shutdown.requested() {
            return 0;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    3
}

/// READY, watchdog pings while a fake loop ticks, STOPPING: all from the environment.
fn notify_from_env() -> i32 {
    let notify = SdNotify::from_env();
    if !notify.is_enabled() {
        return 4;
    }
    let Some(every) = watchdog_interval() else {
        return 5;
    };
    say(&format!("INTERVAL {}", every.as_millis()));
    notify.ready().expect("ready");
    let ticks = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let t = std::sync::Arc::clone(&ticks);
    let wd = spawn_watchdog(notify.clone(), every, move || {
        t.load(std::sync::atomic::Ordering::Relaxed)
    })
    .expect("watchdog");
    for _ in 0..60 {
        ticks.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        std::thread::sleep(every / 10);
    }
    drop(wd);
    notify.stopping().expect("stopping");
    0
}

/// Initialises tracing with `logging.level = "warn"` and `format`, then logs at each level and
/// makes iceoryx2 log a failure (opening a channel with the wrong message type).
fn tracing_child(format: husky_config::LogFormat, prefix: &str) -> i32 {
    let mut cfg = config(prefix);
    cfg.logging.level = "warn".into();
    cfg.logging.format = format;
    let output = init_tracing(&cfg.logging).expect("init");
    say(&format!("OUTPUT {output:?}"));
    tracing::debug!("debug-line");
    tracing::info!("info-line");
    tracing::warn!("warn-line");
    let node = create_node(&cfg, "logger").expect("node");
    let _ch = ipc_types::joint_state(&node).expect("channel");
    let wrong = ipc_types::open_channel_named::<ipc_types::JointCommand>(
        &node,
        <JointState as Message>::SERVICE,
    );
    assert!(wrong.is_err(), "a second type on one service was accepted");
    drop((_ch, node));
    if husky_runtime::release_prefix(&cfg).is_err() {
        return 8;
    }
    0
}

fn vm_locked_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmLck:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        })
        .unwrap_or(0)
}

/// mlockall, then prove that iceoryx2 can still map what it needs.
fn lock_memory(prefix: &str) -> i32 {
    let report = apply_realtime(
        true,
        &husky_config::RtProcess {
            priority: 0,
            cpus: vec![],
        },
    );
    match &report.memory_lock {
        RtOutcome::Applied => {
            let node = create_node(&config(prefix), "locked").expect("node after mlockall");
            let ch = ipc_types::joint_state(&node).expect("channel after mlockall");
            let publisher = ipc_types::publisher(&ch).expect("publisher after mlockall");
            ipc_types::send(&publisher, &JointState::zeroed()).expect("send after mlockall");
            let locked = vm_locked_kib();
            say(&format!("LOCKED {locked}"));
            if locked == 0 { 6 } else { 0 }
        }
        RtOutcome::Failed { reason } => {
            say(&format!("NOT-LOCKED {reason}"));
            0
        }
        RtOutcome::NotRequested => 7,
    }
}

#[test]
fn a_dead_nodes_resources_are_removed_at_start_and_its_publisher_slot_is_free_again() {
    let prefix = unique_prefix();
    let mut child = spawn_child(ENTRY, "hold-a-publisher", &prefix, &[]);
    let mut out = BufReader::new(child.stdout.take().expect("stdout"));
    assert!(wait_for_line(&mut out, "READY"), "child did not start");
    signal(&child, libc::SIGKILL);
    child.wait().expect("wait");
    assert!(
        !all_leftovers(&prefix).is_empty(),
        "a SIGKILLed node should have left resources behind"
    );

    let cfg = config(&prefix);
    {
        let (node, report) = create_node_reporting(&cfg, "survivor").expect("node");
        assert_eq!(
            report,
            CleanupReport {
                removed: 1,
                ..CleanupReport::default()
            }
        );
        // The dead publisher no longer holds the channel's only publisher slot.
        let ch = ipc_types::joint_state(&node).expect("channel");
        ipc_types::publisher(&ch).expect("publisher after the clean-up");
        // A second scan finds only ourselves.
        let again = cleanup_dead_nodes(&iceoryx_config(&cfg).expect("config"));
        assert_eq!(
            again,
            CleanupReport {
                alive: 1,
                ..CleanupReport::default()
            }
        );
    }
    assert_only_the_persistent_segment_is_left(&prefix);
}

#[test]
fn nodes_under_other_prefixes_are_neither_seen_nor_touched() {
    let (p1, p2) = (unique_prefix(), unique_prefix());
    {
        let _a = create_node(&config(&p1), "a").expect("node");
        let (_b, report) = create_node_reporting(&config(&p2), "b").expect("node");
        assert_eq!(report, CleanupReport::default());
        let (_c, report) = create_node_reporting(&config(&p1), "c").expect("node");
        assert_eq!(report.alive, 1);
    }
    assert_only_the_persistent_segment_is_left(&p1);
    assert_only_the_persistent_segment_is_left(&p2);
}

#[test]
fn a_prefix_iceoryx2_cannot_use_is_an_error_naming_it() {
    let e = create_node(&config("bad/prefix"), "x").expect_err("accepted");
    assert!(matches!(e, RuntimeError::Prefix { .. }), "{e}");
    assert!(e.to_string().contains("ipc.prefix = \"bad/prefix\""), "{e}");
}

#[test]
fn sigterm_and_sigint_stop_the_process_cleanly_with_iceoryx2_ports_open() {
    for (sig, name) in [(libc::SIGTERM, "SIGTERM"), (libc::SIGINT, "SIGINT")] {
        let prefix = unique_prefix();
        let mut child = spawn_child(ENTRY, "stop-on-signal", &prefix, &[]);
        let mut out = BufReader::new(child.stdout.take().expect("stdout"));
        assert!(
            wait_for_line(&mut out, "READY"),
            "{name}: child did not start"
        );
        signal(&child, sig);
        let status = child.wait().expect("wait");
        // Killed by the signal (iceoryx2 replaced our handler, or none ran) gives no exit code.
        assert_eq!(status.code(), Some(0), "{name}: {status}");
        assert!(wait_for_line(&mut out, "STOPPED"), "{name}");
        assert_only_the_persistent_segment_is_left(&prefix);
    }
}

#[test]
fn iceoryx2s_default_signal_handling_would_swallow_sigterm() {
    // Why every node and WaitSet is created with SignalHandlingMode::Disabled.
    let mut child = spawn_child(ENTRY, "iceoryx2-default-signals", "", &[]);
    let mut out = BufReader::new(child.stdout.take().expect("stdout"));
    assert!(wait_for_line(&mut out, "READY"), "child did not start");
    signal(&child, libc::SIGTERM);
    let status = child.wait().expect("wait");
    assert_eq!(
        status.code(),
        Some(3),
        "SIGTERM reached our handler (or killed the child) despite iceoryx2's: {status}"
    );
}

#[test]
fn sd_notify_from_the_environment_sends_ready_watchdog_and_stopping() {
    use std::os::linux::net::SocketAddrExt;
    let name = format!("husky-test-notify-{}", std::process::id());
    let addr = SocketAddr::from_abstract_name(name.as_bytes()).expect("addr");
    let server = UnixDatagram::bind_addr(&addr).expect("bind");
    // A bound on a hang, not on speed.
    server
        .set_read_timeout(Some(Duration::from_secs(60)))
        .expect("timeout");
    let socket = format!("@{name}");
    let mut child = spawn_child(
        ENTRY,
        "notify",
        "",
        &[("NOTIFY_SOCKET", &socket), ("WATCHDOG_USEC", "100000")],
    );
    let mut out = BufReader::new(child.stdout.take().expect("stdout"));
    assert!(wait_for_line(&mut out, "INTERVAL 50"), "half of 100 ms");
    let mut got = Vec::new();
    let mut buf = [0u8; 256];
    while got.last().map(String::as_str) != Some("STOPPING=1") {
        let n = server.recv(&mut buf).expect("datagram");
        got.push(String::from_utf8_lossy(&buf[..n]).into_owned());
    }
    assert_eq!(child.wait().expect("wait").code(), Some(0));
    assert_eq!(got.first().map(String::as_str), Some("READY=1"), "{got:?}");
    let pings = got.iter().filter(|m| *m == "WATCHDOG=1").count();
    assert!(pings >= 1, "no watchdog ping: {got:?}");
    assert_eq!(pings + 2, got.len(), "unexpected messages: {got:?}");
}

#[test]
fn memory_locking_is_applied_or_explained_and_iceoryx2_still_maps_afterwards() {
    let prefix = unique_prefix();
    let mut child = spawn_child(ENTRY, "lock-memory", &prefix, &[]);
    let mut out = String::new();
    use std::io::Read;
    child
        .stdout
        .take()
        .expect("stdout")
        .read_to_string(&mut out)
        .expect("read");
    let status = child.wait().expect("wait");
    assert_eq!(status.code(), Some(0), "{status}: {out}");
    let line = out
        .lines()
        .find(|l| l.starts_with("LOCKED ") || l.starts_with("NOT-LOCKED "))
        .unwrap_or_else(|| panic!("no outcome in {out:?}"));
    if let Some(reason) = line.strip_prefix("NOT-LOCKED ") {
        assert!(
            reason.contains("RLIMIT_MEMLOCK") || reason.contains(": "),
            "{reason}"
        );
    }
    println!("memory locking in a child: {line}");
    assert_only_the_persistent_segment_is_left(&prefix);
}

#[test]
fn rust_log_overrides_the_level_and_iceoryx2_logs_through_tracing() {
    let out = run_child(
        ENTRY,
        "tracing-auto",
        &[
            (CHILD_PREFIX, &unique_prefix()),
            ("RUST_LOG", "debug"),
            // Run as a unit (stderr a pipe, not a TTY): "auto" picks the journal. There is
            // no journal on this machine.
            ("INVOCATION_ID", "0123456789abcdef"),
        ],
    );
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert_eq!(out.status.code(), Some(0), "{stdout}\n{stderr}");
    // Chose the journal, found none: says so and logs to stderr.
    assert!(stdout.contains("OUTPUT Terminal"), "{stdout}");
    assert!(
        stderr.contains("cannot reach the systemd journal"),
        "{stderr}"
    );
    // RUST_LOG=debug beats logging.level = "warn".
    for line in ["debug-line", "info-line", "warn-line"] {
        assert!(stderr.contains(line), "{line} missing:\n{stderr}");
    }
    // iceoryx2's own (debug-level) failure message came through tracing, under its target.
    assert!(
        stderr
            .lines()
            .any(|l| l.contains("DEBUG") && l.contains("iceoryx2:")),
        "no iceoryx2 record:\n{stderr}"
    );
}

#[test]
fn without_rust_log_the_configured_level_applies_and_a_bad_rust_log_is_named() {
    let out = run_child(
        ENTRY,
        "tracing-terminal",
        &[(CHILD_PREFIX, &unique_prefix())],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    assert!(stderr.contains("warn-line"), "{stderr}");
    assert!(!stderr.contains("info-line"), "{stderr}");
    assert!(!stderr.contains("debug-line"), "{stderr}");
    assert!(
        !stderr.contains("iceoryx2:"),
        "iceoryx2 debug output at warn:\n{stderr}"
    );

    let out = run_child(
        ENTRY,
        "tracing-terminal",
        &[(CHILD_PREFIX, &unique_prefix()), ("RUST_LOG", "husky=loud")],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    assert!(
        stderr.contains("ignoring RUST_LOG=\"husky=loud\""),
        "{stderr}"
    );
    assert!(
        stderr.contains("warn-line") && !stderr.contains("info-line"),
        "{stderr}"
    );
}

#[test]
fn status_publisher_publishes_at_the_configured_rate_with_the_loop_statistics() {
    let prefix = unique_prefix();
    let mut cfg = config(&prefix);
    cfg.ipc.status_rate_hz = 10.0;
    {
        let node = create_node(&cfg, "controller").expect("node");
        let LoopStats {
            mut recorder,
            mut collector,
            reader,
        } = LoopStats::with_capacity("controller", 4096);
        for i in 0..100u64 {
            recorder.record_sample(if i == 0 { 0 } else { 500_000 + i }, 8_000 + i, 1);
        }
        let snap = collector.collect();
        let mut status = StatusPublisher::new(
            &node,
            &cfg,
            "controller",
            Source::Software,
            77,
            Some(reader),
        )
        .expect("status publisher");
        assert_eq!(status.interval_ns(), 100_000_000);
        let ch = ipc_types::node_status(&node, "controller").expect("channel");
        let sub = ipc_types::subscriber(&ch, 16).expect("subscriber");

        let counters = [Counter::new("rejected", 5), Counter::new("stale", 2)];
        let update = StatusUpdate {
            health: Health::Warning,
            mode: 4,
            detail: "joint_state stale",
            counters: &counters,
        };
        let t0 = 1_000_000_000u64;
        let ms = 1_000_000u64;
        let published: Vec<u64> = [0, 50, 100, 150, 250, 1000, 1001]
            .iter()
            .filter(|&&t| status.publish_if_due(t0 + t * ms, &update))
            .copied()
            .collect();
        assert_eq!(published, vec![0, 100, 250, 1000]);
        assert_eq!(status.send_failures(), 0);

        let mut got = Vec::new();
        while let Some(s) = sub.receive().expect("receive") {
            got.push(*s.payload());
        }
        assert_eq!(got.len(), 4);
        for (i, m) in got.iter().enumerate() {
            m.validate().expect("valid NodeStatus");
            assert_eq!(m.header.seq, i as u64);
            assert_eq!(m.header.stamp_ns, t0 + published[i] * ms);
            assert_eq!(m.header.epoch, 77);
            assert_eq!(m.header.source(), Some(Source::Software));
            assert_eq!(m.node(), "controller");
            assert_eq!(m.health(), Some(Health::Warning));
            assert_eq!(m.mode, 4);
            assert_eq!(m.detail(), "joint_state stale");
            assert_eq!(m.period_ns, snap.period_ns);
            assert_eq!(m.compute_ns, snap.compute_ns);
            assert_eq!((m.ticks, m.overruns), (100, 1));
            assert_eq!(m.counters[0].name(), "rejected");
            assert_eq!(m.counters[1].value, 2);
            // Then every node's count of dropped log lines (none here), then nothing.
            assert_eq!(m.counters[2].name(), husky_runtime::LOG_DROPPED_COUNTER);
            assert_eq!(m.counters[2].value, 0);
            assert_eq!(m.counters[3], Counter::default());
        }
    }
    assert_only_the_persistent_segment_is_left(&prefix);
}
