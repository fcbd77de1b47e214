//! Loop statistics: period and compute time of every tick, summarised once per second.
//!
//! The tick side ([`TickRecorder::record`]) writes one packed 64-bit word into a fixed ring
//! (single producer, single consumer, atomics only: no lock, no allocation, no syscall) and
//! updates the tick and overrun counters. A thread at normal priority ([`StatsCollector::spawn`]) drains the
//! ring once per second, computes p50, p99, p99.9 and max (nearest rank) of the second's samples,
//! logs one line, and stores the result in a seqlock that any thread can read without blocking
//! the writer ([`StatsReader`]): the status publisher reads it to fill `NodeStatus`.
//!
//! The ring holds three seconds of ticks, so the collector may be late by two seconds before
//! samples are dropped (and counted: `dropped`).

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering, fence};
use std::time::Duration;

use crate::periodic::{HelperThread, spawn_periodic};
use crate::{RuntimeError, Tick, monotonic_ns};

/// A summary of one window (normally one second) of ticks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LoopSnapshot {
    /// Tick period p50, p99, p99.9, max in the window, ns (`NodeStatus::period_ns`).
    pub period_ns: [u64; 4],
    /// Compute time p50, p99, p99.9, max in the window, ns (`NodeStatus::compute_ns`).
    pub compute_ns: [u64; 4],
    /// Ticks in the window.
    pub samples: u64,
    /// Ticks since start.
    pub ticks: u64,
    /// Overruns since start.
    pub overruns: u64,
    /// Overruns in the window.
    pub window_overruns: u64,
    /// Samples lost since start because the collector fell behind (the ring was full).
    pub dropped: u64,
    /// When the window closed, ns of `CLOCK_MONOTONIC` (0: no window closed yet).
    pub stamp_ns: u64,
}

const SNAPSHOT_WORDS: usize = 14;

impl LoopSnapshot {
    fn to_words(self) -> [u64; SNAPSHOT_WORDS] {
        let p = self.period_ns;
        let c = self.compute_ns;
        [
            p[0],
            p[1],
            p[2],
            p[3],
            c[0],
            c[1],
            c[2],
            c[3],
            self.samples,
            self.ticks,
            self.overruns,
            self.window_overruns,
            self.dropped,
            self.stamp_ns,
        ]
    }
    fn from_words(w: [u64; SNAPSHOT_WORDS]) -> Self {
        Self {
            period_ns: [w[0], w[1], w[2], w[3]],
            compute_ns: [w[4], w[5], w[6], w[7]],
            samples: w[8],
            ticks: w[9],
            overruns: w[10],
            window_overruns: w[11],
            dropped: w[12],
            stamp_ns: w[13],
        }
    }
}

/// p50, p99, p99.9 and max of `samples` by the nearest-rank method (the smallest sample with at
/// least that fraction of samples at or below it). Sorts `samples` in place. Zeros when empty.
///
/// ```
/// let mut s: Vec<u32> = (1..=1000).rev().collect();
/// assert_eq!(husky_runtime::percentiles(&mut s), [500, 990, 999, 1000]);
/// ```
pub fn percentiles(samples: &mut [u32]) -> [u64; 4] {
    let n = samples.len();
    if n == 0 {
        return [0; 4];
    }
    samples.sort_unstable();
    // rank = ceil(n * q) for q = num / den, as integers; ranks are 1-based.
    let at = |num: usize, den: usize| u64::from(samples[(n * num).div_ceil(den).max(1) - 1]);
    [
        at(1, 2),
        at(99, 100),
        at(999, 1000),
        u64::from(samples[n - 1]),
    ]
}

/// Keeps a hot atomic on a cache line of its own (producer and consumer write different ones).
#[derive(Debug, Default)]
#[repr(align(64))]
struct Padded(AtomicU64);

/// A snapshot behind a sequence lock: one writer (the collector), readers that never block it.
#[derive(Debug, Default)]
struct SeqLock {
    seq: AtomicU64,
    words: [AtomicU64; SNAPSHOT_WORDS],
}

impl SeqLock {
    fn store(&self, s: LoopSnapshot) {
        let seq = self.seq.load(Ordering::Relaxed);
        self.seq.store(seq.wrapping_add(1), Ordering::Relaxed);
        fence(Ordering::Release);
        for (slot, w) in self.words.iter().zip(s.to_words()) {
            slot.store(w, Ordering::Relaxed);
        }
        self.seq.store(seq.wrapping_add(2), Ordering::Release);
    }

    fn try_load(&self) -> Option<LoopSnapshot> {
        let s1 = self.seq.load(Ordering::Acquire);
        if s1 & 1 == 1 {
            return None;
        }
        let mut w = [0u64; SNAPSHOT_WORDS];
        for (d, slot) in w.iter_mut().zip(&self.words) {
            *d = slot.load(Ordering::Relaxed);
        }
        fence(Ordering::Acquire);
        (self.seq.load(Ordering::Relaxed) == s1).then(|| LoopSnapshot::from_words(w))
    }
}

#[derive(Debug)]
struct Shared {
    node: String,
    slots: Box<[AtomicU64]>,
    mask: u64,
    head: Padded,
    tail: Padded,
    ticks: Padded,
    overruns: AtomicU64,
    dropped: AtomicU64,
    snapshot: SeqLock,
}

/// Packs a sample: period in the high 32 bits (0 = unknown, the first tick), compute in the low.
fn pack(period_ns: u64, compute_ns: u64) -> u64 {
    let clamp = |v: u64| v.min(u64::from(u32::MAX));
    (clamp(period_ns) << 32) | clamp(compute_ns)
}

/// The tick side: records one sample per tick. One per loop (it is the ring's only producer).
#[derive(Debug)]
pub struct TickRecorder {
    shared: Arc<Shared>,
    ticks: u64,
}

impl TickRecorder {
    /// Records a tick of the cycle and the time it took to compute, ns.
    /// Lock-free and allocation-free; never blocks, never logs.
    #[inline]
    pub fn record(&mut self, tick: &Tick, compute_ns: u64) {
        self.record_sample(tick.period_ns, compute_ns, tick.overruns);
    }

    /// Records a raw sample: `period_ns` since the previous tick (0 = unknown), `compute_ns`, and
    /// the total overrun count (for loops not driven by [`crate::Cycle`], e.g. lockstep).
    #[inline]
    pub fn record_sample(&mut self, period_ns: u64, compute_ns: u64, overruns_total: u64) {
        let s = &*self.shared;
        self.ticks += 1;
        s.ticks.0.store(self.ticks, Ordering::Relaxed);
        s.overruns.store(overruns_total, Ordering::Relaxed);
        let head = s.head.0.load(Ordering::Relaxed);
        let tail = s.tail.0.load(Ordering::Acquire);
        if head.wrapping_sub(tail) > s.mask {
            s.dropped.fetch_add(1, Ordering::Relaxed);
            return;
        }
        s.slots[(head & s.mask) as usize].store(pack(period_ns, compute_ns), Ordering::Relaxed);
        s.head.0.store(head.wrapping_add(1), Ordering::Release);
    }
}

/// Read access to the statistics from any thread; cheap to clone.
#[derive(Debug, Clone)]
pub struct StatsReader {
    shared: Arc<Shared>,
}

impl StatsReader {
    /// The latest snapshot, or `None` if the collector was writing it just now (retries a few
    /// times first). Wait-free: safe on the tick thread, which must never spin on a
    /// lower-priority writer.
    pub fn try_latest(&self) -> Option<LoopSnapshot> {
        (0..4).find_map(|_| self.shared.snapshot.try_load())
    }
    /// The latest snapshot, waiting out a concurrent write. Not for the tick thread.
    pub fn latest(&self) -> LoopSnapshot {
        loop {
            if let Some(s) = self.shared.snapshot.try_load() {
                return s;
            }
            std::thread::yield_now();
        }
    }
    /// Ticks recorded so far (live, not per window).
    pub fn ticks(&self) -> u64 {
        self.shared.ticks.0.load(Ordering::Relaxed)
    }
    /// Overruns so far (live).
    pub fn overruns(&self) -> u64 {
        self.shared.overruns.load(Ordering::Relaxed)
    }
}

/// The summarising side: drains the ring and computes a snapshot. Runs on its own thread
/// ([`StatsCollector::spawn`]); used directly by tests and by loops that summarise on their own
/// schedule.
#[derive(Debug)]
pub struct StatsCollector {
    shared: Arc<Shared>,
    periods: Vec<u32>,
    computes: Vec<u32>,
    last_overruns: u64,
}

impl StatsCollector {
    /// Drains every sample recorded since the last call, summarises them, publishes the
    /// snapshot to the readers and returns it.
    pub fn collect(&mut self) -> LoopSnapshot {
        let s = &*self.shared;
        self.periods.clear();
        self.computes.clear();
        let tail = s.tail.0.load(Ordering::Relaxed);
        let head = s.head.0.load(Ordering::Acquire);
        let mut i = tail;
        while i != head {
            let w = s.slots[(i & s.mask) as usize].load(Ordering::Relaxed);
            let period = (w >> 32) as u32;
            if period != 0 {
                self.periods.push(period);
            }
            self.computes.push(w as u32);
            i = i.wrapping_add(1);
        }
        s.tail.0.store(head, Ordering::Release);
        let overruns = s.overruns.load(Ordering::Relaxed);
        let snap = LoopSnapshot {
            period_ns: percentiles(&mut self.periods),
            compute_ns: percentiles(&mut self.computes),
            samples: self.computes.len() as u64,
            ticks: s.ticks.0.load(Ordering::Relaxed),
            overruns,
            window_overruns: overruns.saturating_sub(self.last_overruns),
            dropped: s.dropped.load(Ordering::Relaxed),
            stamp_ns: monotonic_ns(),
        };
        self.last_overruns = overruns;
        s.snapshot.store(snap);
        snap
    }

    /// The node name the statistics are for.
    pub fn node(&self) -> &str {
        &self.shared.node
    }

    /// Logs `snap` as the one-line 1 Hz summary.
    pub fn log(&self, snap: &LoopSnapshot) {
        let us = |ns: u64| ns as f64 / 1000.0;
        let (p, c) = (snap.period_ns, snap.compute_ns);
        tracing::info!(
            target: "husky::loop",
            node = %self.shared.node,
            ticks = snap.ticks,
            overruns = snap.overruns,
            "period p50 {:.1} p99 {:.1} p99.9 {:.1} max {:.1} us | compute p50 {:.1} p99 {:.1} \
             p99.9 {:.1} max {:.1} us | {} ticks, overruns {} (+{}), dropped {}",
            us(p[0]), us(p[1]), us(p[2]), us(p[3]),
            us(c[0]), us(c[1]), us(c[2]), us(c[3]),
            snap.samples, snap.overruns, snap.window_overruns, snap.dropped,
        );
    }

    /// Runs the collector on its own thread (normal scheduling), once per `interval`, logging each
    /// snapshot. The thread stops when the returned handle is dropped.
    pub fn spawn(mut self, interval: Duration) -> Result<HelperThread, RuntimeError> {
        spawn_periodic("husky-loop-stats", interval, move || {
            let snap = self.collect();
            self.log(&snap);
        })
    }
}

/// The three parts of a loop's statistics. Allocates the ring (three seconds of ticks at
/// `period`, at least 1024) up front.
#[derive(Debug)]
pub struct LoopStats {
    /// The tick side.
    pub recorder: TickRecorder,
    /// The summarising side.
    pub collector: StatsCollector,
    /// Readers.
    pub reader: StatsReader,
}

impl LoopStats {
    /// Statistics for the loop of `node` ticking every `period`.
    pub fn new(node: &str, period: Duration) -> Self {
        let per_s = (1_000_000_000u128 / period.as_nanos().max(1)) as usize;
        let capacity = (3 * per_s).clamp(1024, 1 << 20).next_power_of_two();
        Self::with_capacity(node, capacity)
    }

    /// Statistics with a ring of `capacity` samples (rounded up to a power of two).
    pub fn with_capacity(node: &str, capacity: usize) -> Self {
        let capacity = capacity.max(2).next_power_of_two();
        let shared = Arc::new(Shared {
            node: node.to_string(),
            slots: (0..capacity).map(|_| AtomicU64::new(0)).collect(),
            mask: capacity as u64 - 1,
            head: Padded::default(),
            tail: Padded::default(),
            ticks: Padded::default(),
            overruns: AtomicU64::new(0),
            dropped: AtomicU64::new(0),
            snapshot: SeqLock::default(),
        });
        Self {
            recorder: TickRecorder {
                shared: Arc::clone(&shared),
                ticks: 0,
            },
            collector: StatsCollector {
                shared: Arc::clone(&shared),
                periods: Vec::with_capacity(capacity),
                computes: Vec::with_capacity(capacity),
                last_overruns: 0,
            },
            reader: StatsReader { shared },
        }
    }
}

/// What a process keeps of its loop statistics once the 1 Hz collector runs.
#[derive(Debug)]
pub struct RunningStats {
    /// The tick side.
    pub recorder: TickRecorder,
    /// Readers.
    pub reader: StatsReader,
    /// The collector thread (stops when dropped).
    pub thread: HelperThread,
}

/// Loop statistics for `node` at `period`, with the collector logging once per second.
pub fn start_loop_stats(node: &str, period: Duration) -> Result<RunningStats, RuntimeError> {
    let LoopStats {
        recorder,
        collector,
        reader,
    } = LoopStats::new(node, period);
    let thread = collector.spawn(Duration::from_secs(1))?;
    Ok(RunningStats {
        recorder,
        reader,
        thread,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_of_known_data() {
        // 1..=1000 in any order: nearest rank gives exact values.
        let mut v: Vec<u32> = (1..=1000).map(|i| (i * 7919) % 1000 + 1).collect();
        assert_eq!(percentiles(&mut v), [500, 990, 999, 1000]);
        // 1..=100_000: p99.9 is the 99_900th.
        let mut v: Vec<u32> = (1..=100_000).rev().collect();
        assert_eq!(percentiles(&mut v), [50_000, 99_000, 99_900, 100_000]);
        // Few samples: every rank rounds up to a real sample.
        assert_eq!(percentiles(&mut [42]), [42, 42, 42, 42]);
        assert_eq!(percentiles(&mut [10, 20]), [10, 20, 20, 20]);
        assert_eq!(percentiles(&mut []), [0, 0, 0, 0]);
        // One outlier in 1001 samples is above the p99.9 rank (1000): only max shows it.
        let mut v = vec![500u32; 1000];
        v.push(9000);
        assert_eq!(percentiles(&mut v), [500, 500, 500, 9000]);
    }

    #[test]
    fn collector_summarises_exactly_what_the_recorder_recorded() {
        let LoopStats {
            mut recorder,
            mut collector,
            reader,
        } = LoopStats::with_capacity("test", 4096);
        assert_eq!(reader.latest(), LoopSnapshot::default());
        // First tick: period unknown. Then periods 1..=1000 us, compute = period / 10.
        recorder.record_sample(0, 5_000, 0);
        for i in 1..=1000u64 {
            recorder.record_sample(i * 1000, i * 100, if i > 900 { 2 } else { 0 });
        }
        let s = collector.collect();
        assert_eq!(s.samples, 1001);
        assert_eq!(s.ticks, 1001);
        assert_eq!(s.period_ns, [500_000, 990_000, 999_000, 1_000_000]);
        // computes: 100..=100_000 step 100 plus 5000: rank 501 of 1001 is 50_000 (5000 shifts it).
        assert_eq!(s.compute_ns[3], 100_000);
        assert_eq!(s.compute_ns[0], 50_000);
        assert_eq!((s.overruns, s.window_overruns, s.dropped), (2, 2, 0));
        assert_eq!(reader.latest(), s);
        assert_eq!(reader.try_latest(), Some(s));
        assert_eq!(reader.ticks(), 1001);
        // The next window only has the new samples, and counts overruns since the last window.
        recorder.record_sample(2_000, 300, 3);
        let s2 = collector.collect();
        assert_eq!(s2.samples, 1);
        assert_eq!(s2.period_ns, [2_000; 4]);
        assert_eq!(s2.compute_ns, [300; 4]);
        assert_eq!((s2.ticks, s2.overruns, s2.window_overruns), (1002, 3, 1));
        // An empty window gives zeros, not the old values.
        let s3 = collector.collect();
        assert_eq!((s3.samples, s3.period_ns, s3.ticks), (0, [0; 4], 1002));
    }

    #[test]
    fn a_full_ring_drops_and_counts_instead_of_overwriting() {
        let LoopStats {
            mut recorder,
            mut collector,
            ..
        } = LoopStats::with_capacity("test", 8);
        for i in 1..=20u64 {
            recorder.record_sample(i, i, 0);
        }
        let s = collector.collect();
        assert_eq!(s.samples, 8);
        assert_eq!(s.dropped, 12);
        assert_eq!(s.ticks, 20);
        // The oldest eight were kept (the ring never overwrites unread samples).
        assert_eq!(s.period_ns[3], 8);
        // Room again after the drain.
        recorder.record_sample(100, 100, 0);
        assert_eq!(collector.collect().samples, 1);
    }

    #[test]
    fn values_beyond_u32_saturate() {
        let LoopStats {
            mut recorder,
            mut collector,
            ..
        } = LoopStats::with_capacity("test", 8);
        recorder.record_sample(10_000_000_000, 9_000_000_000, 0);
        let s = collector.collect();
        assert_eq!(s.period_ns[3], u64::from(u32::MAX));
        assert_eq!(s.compute_ns[3], u64::from(u32::MAX));
    }

    #[test]
    fn concurrent_recording_loses_nothing_and_tears_nothing() {
        let LoopStats {
            mut recorder,
            mut collector,
            reader,
        } = LoopStats::with_capacity("test", 1 << 16);
        const N: u64 = 50_000;
        let producer = std::thread::spawn(move || {
            for i in 1..=N {
                // period == compute == i: a torn or misplaced word would break the equality.
                recorder.record_sample(i, i, 0);
            }
        });
        let mut seen = 0u64;
        let mut max_seen = 0u64;
        while seen < N {
            let s = collector.collect();
            seen += s.samples;
            if s.samples > 0 {
                assert_eq!(s.period_ns, s.compute_ns);
                assert!(s.period_ns[3] > max_seen, "samples out of order");
                max_seen = s.period_ns[3];
            }
            let r = reader.latest();
            assert_eq!(r.period_ns, r.compute_ns, "torn snapshot");
        }
        producer.join().expect("producer");
        assert_eq!(seen, N);
        assert_eq!(max_seen, N);
        assert_eq!(collector.collect().dropped, 0);
    }

    #[test]
    fn ring_capacity_covers_three_seconds() {
        let s = LoopStats::new("c", Duration::from_micros(500));
        assert_eq!(s.collector.periods.capacity(), 8192);
        let s = LoopStats::new("c", Duration::from_millis(100));
        assert_eq!(s.collector.periods.capacity(), 1024);
    }
}
