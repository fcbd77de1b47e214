//! Benchmarks of the running processes (not timed tests; numbers printed for the record):
//!
//! 1. The real-time loop's period jitter: `husky controller` alone (it ticks in Idle) for
//!    10 s, with the configured SCHED_FIFO priority and with normal scheduling
//!    (`realtime.controller.priority = 0`); the periods come from its telemetry stamps (the
//!    tick's wake time). Histogram of |period - 500 us| and percentiles.
//! 2. Plant -> controller -> plant in lockstep: `husky plant-sim --lockstep` and
//!    `husky controller --lockstep` for 5 s; one round trip per tick (publish state, notify,
//!    controller wakes, steps, publishes, notifies, plant wakes and steps).
//!
//! The one-way latency of a single channel hop across processes is husky-runtime's bench:
//! `cargo bench -p husky-runtime --bench channel_latency`.
//!
//! Run: `cargo bench -p husky --bench loops` (needs the release binary:
//! `cargo build --release -p husky` first).

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use ipc_types::{ControllerTelemetry, Sub};

fn exe() -> std::path::PathBuf {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/release/husky");
    if !p.exists() {
        eprintln!("build the release binary first: cargo build --release -p husky");
        std::process::exit(1);
    }
    p
}

struct Kill(Child);
impl Drop for Kill {
    fn drop(&mut self) {
        // SAFETY: kill(2) on our own child.
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        let _ = self.0.wait();
    }
}

fn spawn(args: &[&str], prefix: &str, config: Option<&std::path::Path>) -> Kill {
    let mut c = Command::new(exe());
    c.args(args)
        .args(["--prefix", prefix])
        .env("RUST_LOG", "warn");
    if let Some(f) = config {
        c.arg("--config").arg(f);
    }
    Kill(c.stdout(Stdio::null()).spawn().expect("spawn husky"))
}

fn pct(sorted: &[u64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize] as f64 / 1e3
}

fn collect(sub: &Sub<ControllerTelemetry>, for_: Duration) -> Vec<u64> {
    let mut stamps = Vec::with_capacity(40_000);
    let until = Instant::now() + for_;
    while Instant::now() < until {
        while let Ok(Some(s)) = sub.receive() {
            stamps.push(s.payload().header.stamp_ns);
        }
        std::thread::sleep(Duration::from_micros(500));
    }
    stamps
}

fn report(name: &str, periods: &mut [u64], nominal_ns: u64) {
    periods.sort_unstable();
    println!(
        "{name}: {} periods, p50 {:.1} us, p99 {:.1} us, p99.9 {:.1} us, max {:.1} us",
        periods.len(),
        pct(periods, 0.5),
        pct(periods, 0.99),
        pct(periods, 0.999),
        pct(periods, 1.0)
    );
    if nominal_ns > 0 {
        let edges = [5_000u64, 10_000, 25_000, 50_000, 100_000, 250_000, 500_000];
        let mut counts = [0usize; 8];
        for p in periods.iter() {
            let dev = p.abs_diff(nominal_ns);
            let i = edges.iter().position(|e| dev < *e).unwrap_or(edges.len());
            counts[i] += 1;
        }
        let mut lo = 0;
        for (i, c) in counts.iter().enumerate() {
            let hi = edges
                .get(i)
                .map_or("inf".to_string(), |e| format!("{}", e / 1000));
            println!(
                "  |period - {} us| in [{lo}, {hi}) us: {c}",
                nominal_ns / 1000
            );
            lo = edges.get(i).map_or(0, |e| e / 1000);
        }
    }
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        println!("loops: bench");
        return;
    }
    let base = format!("husky_bench_{}_", std::process::id());
    for (label, prio) in [("SCHED_FIFO 80", 80u32), ("normal scheduling", 0)] {
        let prefix = format!("{base}{prio}_");
        let cfg = std::env::temp_dir().join(format!("{prefix}config.toml"));
        std::fs::write(
            &cfg,
            format!("[realtime]\ncontroller = {{ priority = {prio}, cpus = [] }}\n"),
        )
        .expect("config");
        let mut c = husky_config::Config::defaults();
        c.ipc.prefix = prefix.clone();
        let node = husky_runtime::create_node(&c, "bench").expect("node");
        let sub = ipc_types::subscriber(
            &ipc_types::controller_telemetry(&node).expect("channel"),
            ipc_types::SUBSCRIBER_MAX_BUFFER,
        )
        .expect("sub");
        let ctrl = spawn(&["controller"], &prefix, Some(&cfg));
        let stamps = collect(&sub, Duration::from_secs(11));
        drop(ctrl);
        let mut periods: Vec<u64> = stamps.windows(2).map(|w| w[1] - w[0]).skip(2000).collect();
        periods.truncate(20_000);
        report(&format!("real-time loop, {label}"), &mut periods, 500_000);
        drop((sub, node));
        let _ = std::fs::remove_file(&cfg);
        let _ = husky_runtime::release_prefix(&c);
    }
    {
        let prefix = format!("{base}lockstep_");
        let mut c = husky_config::Config::defaults();
        c.ipc.prefix = prefix.clone();
        let node = husky_runtime::create_node(&c, "bench").expect("node");
        let sub = ipc_types::subscriber(
            &ipc_types::controller_telemetry(&node).expect("channel"),
            ipc_types::SUBSCRIBER_MAX_BUFFER,
        )
        .expect("sub");
        let ctrl = spawn(&["controller", "--lockstep"], &prefix, None);
        std::thread::sleep(Duration::from_millis(300));
        let plant = spawn(&["plant-sim", "--lockstep"], &prefix, None);
        // Wall-clock arrival of telemetry is one per round trip; measure by arrival times.
        let mut arrivals = Vec::with_capacity(200_000);
        let until = Instant::now() + Duration::from_secs(5);
        let t0 = Instant::now();
        while Instant::now() < until {
            while let Ok(Some(_)) = sub.receive() {
                arrivals.push(t0.elapsed().as_nanos() as u64);
            }
            std::hint::spin_loop();
        }
        drop(plant);
        drop(ctrl);
        // The bench drains in batches, so inter-arrival percentiles say nothing: the mean does.
        let n = arrivals.len().max(1);
        println!(
            "lockstep plant -> controller -> plant: {} round trips in 5 s, mean {:.1} us per round trip",
            arrivals.len(),
            5e6 / n as f64
        );
        drop((sub, node));
        let _ = husky_runtime::release_prefix(&c);
    }
}
