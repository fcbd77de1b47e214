//! One-way latency of a channel hop over the real ipc-types channels, between two threads and
//! between two processes.
//!
//! A ping goes out on `husky/cmd/joints` (stamped with `CLOCK_MONOTONIC` just before the send);
//! the echo side busy-polls `receive()` as the real-time loops do, stamps the receive time into
//! its reply on `husky/plant/joint_state`, and the bench busy-polls the reply. Both sides share
//! `CLOCK_MONOTONIC`, so `reply.stamp - ping.stamp` is the true one-way time of one hop,
//! send() to receive() returning the sample. criterion measures half the round trip per
//! iteration; the p50/p99/p99.9/max of the exact one-way samples are printed at the end.
//!
//! `cargo bench -p husky-runtime --bench channel_latency`. The process variant re-runs this
//! binary as the echo process.

use std::process::{Child, Command};
use std::time::{Duration, Instant};

use criterion::{Criterion, criterion_group};
use husky_runtime::{create_node, monotonic_ns, percentiles};
use ipc_types::{Ipc, JointCommand, JointState, Message, Pub, Sub};

const ECHO_ENV: &str = "HUSKY_BENCH_ECHO_PREFIX";
/// `seq` of the ping that tells the echo side to stop.
const STOP: u64 = u64::MAX;

fn config(prefix: &str) -> husky_config::Config {
    let mut c = husky_config::Config::defaults();
    c.ipc.prefix = prefix.to_string();
    c
}

/// Busy-polls `sub` for a sample accepted by `want`; panics if nothing comes for 10 s (the peer died).
fn poll<T: Message>(sub: &Sub<T>, want: impl Fn(&T) -> bool) -> T {
    let start = Instant::now();
    let mut spins = 0u32;
    loop {
        match sub.receive() {
            Ok(Some(s)) if want(s.payload()) => return *s.payload(),
            Ok(_) => {}
            Err(e) => panic!("receive: {e:?}"),
        }
        spins = spins.wrapping_add(1);
        if spins.is_multiple_of(1 << 20) && start.elapsed() > Duration::from_secs(10) {
            panic!("no sample for 10 s: the echo side is gone");
        }
        std::hint::spin_loop();
    }
}

/// The echo side: reply to every ping with its receive time, until STOP.
fn echo(prefix: &str) {
    let node = create_node(&config(prefix), "bench-echo").expect("echo node");
    let ping_ch = ipc_types::joint_command(&node).expect("ping channel");
    let pong_ch = ipc_types::joint_state(&node).expect("pong channel");
    let sub = ipc_types::subscriber(&ping_ch, ipc_types::REALTIME_BUFFER).expect("subscriber");
    let publisher = ipc_types::publisher(&pong_ch).expect("publisher");
    let mut pong = JointState::zeroed();
    loop {
        let ping = poll(&sub, |_| true);
        let received = monotonic_ns();
        if ping.header.seq == STOP {
            return;
        }
        pong.header.seq = ping.header.seq;
        pong.header.stamp_ns = received;
        ipc_types::send(&publisher, &pong).expect("send pong");
    }
}

struct Pinger {
    publisher: Pub<JointCommand>,
    sub: Sub<JointState>,
    seq: u64,
    one_way_ns: Vec<u32>,
    // Declared last: dropped after its ports.
    _node: iceoryx2::prelude::Node<Ipc>,
}

impl Pinger {
    fn new(prefix: &str) -> Self {
        let node = create_node(&config(prefix), "bench-ping").expect("ping node");
        let ping_ch = ipc_types::joint_command(&node).expect("ping channel");
        let pong_ch = ipc_types::joint_state(&node).expect("pong channel");
        let publisher = ipc_types::publisher(&ping_ch).expect("publisher");
        let sub = ipc_types::subscriber(&pong_ch, ipc_types::REALTIME_BUFFER).expect("subscriber");
        let mut p = Self {
            publisher,
            sub,
            seq: 0,
            one_way_ns: Vec::with_capacity(1 << 22),
            _node: node,
        };
        p.wait_for_echo();
        p
    }

    /// The echo side may not be subscribed yet: ping until a reply comes.
    fn wait_for_echo(&mut self) {
        let start = Instant::now();
        loop {
            self.seq += 1;
            let mut ping = JointCommand::zeroed();
            ping.header.seq = self.seq;
            ipc_types::send(&self.publisher, &ping).expect("send ping");
            let t = Instant::now();
            while t.elapsed() < Duration::from_millis(50) {
                if let Ok(Some(s)) = self.sub.receive()
                    && s.payload().header.seq == self.seq
                {
                    return;
                }
            }
            assert!(
                start.elapsed() < Duration::from_secs(30),
                "echo never answered"
            );
        }
    }

    /// One round trip; returns (one-way ns, half round trip ns).
    fn round_trip(&mut self) -> (u64, u64) {
        self.seq += 1;
        let seq = self.seq;
        let mut ping = JointCommand::zeroed();
        ping.header.seq = seq;
        let t0 = monotonic_ns();
        ping.header.stamp_ns = t0;
        ipc_types::send(&self.publisher, &ping).expect("send ping");
        let pong = poll(&self.sub, |m| m.header.seq == seq);
        let t2 = monotonic_ns();
        let one_way = pong.header.stamp_ns.saturating_sub(t0);
        (one_way, (t2 - t0) / 2)
    }

    fn stop(&self) {
        let mut ping = JointCommand::zeroed();
        ping.header.seq = STOP;
        ipc_types::send(&self.publisher, &ping).expect("send stop");
    }
}

fn bench_hop(c: &mut Criterion, label: &str, pinger: &mut Pinger) {
    c.bench_function(&format!("channel_hop/{label}"), |b| {
        b.iter_custom(|iters| {
            let mut total = 0u64;
            for _ in 0..iters {
                let (one_way, half_rtt) = pinger.round_trip();
                pinger
                    .one_way_ns
                    .push(one_way.min(u64::from(u32::MAX)) as u32);
                total += half_rtt;
            }
            Duration::from_nanos(total)
        })
    });
}

fn summary(label: &str, samples: &mut [u32]) -> String {
    let n = samples.len();
    let [p50, p99, p999, max] = percentiles(samples);
    let us = |v: u64| v as f64 / 1000.0;
    format!(
        "one-way {label}: p50 {:.2} us, p99 {:.2} us, p99.9 {:.2} us, max {:.1} us ({n} hops)",
        us(p50),
        us(p99),
        us(p999),
        us(max)
    )
}

fn remove_management_segment(prefix: &str) {
    if let Ok(entries) = std::fs::read_dir("/dev/shm") {
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with(prefix) && name.ends_with(".global_mgmt") {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

fn threads(c: &mut Criterion) -> String {
    let prefix = format!("husky_bench_{}_t_", std::process::id());
    let p = prefix.clone();
    let echo_thread = std::thread::spawn(move || echo(&p));
    let mut pinger = Pinger::new(&prefix);
    bench_hop(c, "threads", &mut pinger);
    pinger.stop();
    echo_thread.join().expect("echo thread");
    let mut samples = std::mem::take(&mut pinger.one_way_ns);
    drop(pinger);
    remove_management_segment(&prefix);
    summary("threads", &mut samples)
}

struct EchoProcess(Child);
impl Drop for EchoProcess {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn processes(c: &mut Criterion) -> String {
    let prefix = format!("husky_bench_{}_p_", std::process::id());
    let exe = std::env::current_exe().expect("bench binary");
    let child = Command::new(exe)
        .env(ECHO_ENV, &prefix)
        .spawn()
        .expect("echo process");
    let mut echo = EchoProcess(child);
    let mut pinger = Pinger::new(&prefix);
    bench_hop(c, "processes", &mut pinger);
    pinger.stop();
    let status = echo.0.wait().expect("echo process");
    assert!(status.success(), "echo process: {status}");
    let mut samples = std::mem::take(&mut pinger.one_way_ns);
    drop(pinger);
    remove_management_segment(&prefix);
    summary("processes", &mut samples)
}

fn benches(c: &mut Criterion) {
    let t = threads(c);
    let p = processes(c);
    println!("\n{t}\n{p}");
}

criterion_group! {
    name = channel_latency;
    config = Criterion::default()
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(5))
        .sample_size(50);
    targets = benches
}

fn main() {
    if let Ok(prefix) = std::env::var(ECHO_ENV) {
        echo(&prefix);
        return;
    }
    channel_latency();
    Criterion::default().configure_from_args().final_summary();
}
