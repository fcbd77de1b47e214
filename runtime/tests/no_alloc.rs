//! The tick allocates nothing and logs nothing (docs/architecture.md, "Performance budget").
//!
//! A counting global allocator counts the allocations of the test's own thread while a loop runs
//! what a process runs inside its tick: the cycle's wait, a drain of an iceoryx2 subscriber,
//! validation, the statistics recorder, a snapshot read and the status message. The collector
//! thread runs alongside, swapping snapshots, as in a process (its allocations are on its own
//! thread and not counted). A tracing layer counts events on the same thread: a log line from
//! the tick would show there.
//!
//! One thing in a tick does allocate, and it is not ours: iceoryx2 0.10 heap-allocates one small
//! `Arc` for every sample a publisher loans (`Publisher::loan_uninit` -> `SampleMutUninit::new`
//! -> `ChunkMutSharedState::new`), freed when the sample is sent. The second test pins that
//! down: a full tick allocates exactly one block per publish and nothing else.

mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use husky_runtime::*;
use husky_test_support::CountingAlloc;
use ipc_types::{Counter, Health, JointState, Message, REALTIME_BUFFER, Source};
use tracing_subscriber::layer::SubscriberExt;

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

/// Allocations made by `f` on this thread.
fn allocations_in(f: impl FnOnce()) -> u64 {
    husky_test_support::allocations_in(f).1
}

struct CountEvents(Arc<AtomicU64>);
impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for CountEvents {
    fn on_event(&self, _: &tracing::Event<'_>, _: tracing_subscriber::layer::Context<'_, S>) {
        self.0.fetch_add(1, Ordering::Relaxed);
    }
}

/// The state of a loop as a process has it after start-up (which allocates freely).
struct Loop {
    _node: iceoryx2::prelude::Node<ipc_types::Ipc>,
    publisher: ipc_types::Pub<JointState>,
    sub: ipc_types::Sub<JointState>,
    recorder: TickRecorder,
    reader: StatsReader,
    _collector: HelperThread,
    status: StatusPublisher,
    status_sub: ipc_types::Sub<ipc_types::NodeStatus>,
    cycle: Cycle,
    msg: JointState,
    newest: Option<JointState>,
    received: u64,
    published: u64,
}

impl Loop {
    fn new(cfg: &husky_config::Config) -> Self {
        let node = create_node(cfg, "noalloc").expect("node");
        let ch = ipc_types::joint_state(&node).expect("channel");
        let publisher = ipc_types::publisher(&ch).expect("publisher");
        let sub = ipc_types::subscriber(&ch, REALTIME_BUFFER).expect("subscriber");
        let period = Duration::from_millis(1);
        let LoopStats {
            recorder,
            collector,
            reader,
        } = LoopStats::new("noalloc", period);
        let collector = collector
            .spawn(Duration::from_millis(20))
            .expect("collector");
        let status = StatusPublisher::new(
            &node,
            cfg,
            "noalloc",
            Source::Sim,
            new_epoch(),
            Some(reader.clone()),
        )
        .expect("status");
        let status_ch = ipc_types::node_status(&node, "noalloc").expect("status channel");
        let status_sub = ipc_types::subscriber(&status_ch, 1024).expect("status subscriber");
        let mut msg = JointState::zeroed();
        msg.header = ipc_types::Header::new(Source::Sim, 1, 0, 0);
        Self {
            _node: node,
            publisher,
            sub,
            recorder,
            reader,
            _collector: collector,
            status,
            status_sub,
            cycle: Cycle::new(period).expect("cycle"),
            msg,
            newest: None,
            received: 0,
            published: 0,
        }
    }

    /// Publishes the next JointState (what a plant does each tick).
    fn publish(&mut self, n: u64) {
        self.msg.header.seq = n;
        self.msg.header.stamp_ns = monotonic_ns();
        self.msg.position[0] = 0.001 * n as f64;
        ipc_types::send(&self.publisher, &self.msg).expect("send");
    }

    /// Everything else of a tick: wait, drain, validate, record, read statistics, build the
    /// status message (and, with `publish_status`, send it when due).
    fn tick(&mut self, publish_status: bool) {
        let t = self.cycle.wait();
        let (d, err) = ipc_types::drain_newest(&self.sub, &mut self.newest);
        assert!(err.is_none());
        self.received += u64::from(d.received);
        if let Some(m) = &self.newest {
            m.validate().expect("valid");
        }
        std::hint::black_box(self.reader.try_latest());
        let counters = [Counter::new("received", self.received)];
        let update = StatusUpdate {
            health: Health::Ok,
            mode: 0,
            detail: "running",
            counters: &counters,
        };
        if publish_status {
            if self.status.publish_if_due(t.wake_ns, &update) {
                self.published += 1;
            }
        } else {
            std::hint::black_box(self.status.fill(t.wake_ns, &update));
        }
        self.recorder
            .record(&t, monotonic_ns().saturating_sub(t.wake_ns));
    }
}

/// A loop after start-up and 20 warm-up ticks (the first sends connect the ports).
fn started(prefix: &str, publish_status: bool) -> Loop {
    let mut cfg = common::config(prefix);
    cfg.ipc.status_rate_hz = 100.0;
    let mut l = Loop::new(&cfg);
    for n in 0..20 {
        l.publish(n);
        l.tick(publish_status);
    }
    l
}

/// Counts tracing events of this thread from here on.
fn count_events() -> (Arc<AtomicU64>, tracing::subscriber::DefaultGuard) {
    let events = Arc::new(AtomicU64::new(0));
    let subscriber = tracing_subscriber::registry()
        .with(tracing_subscriber::filter::LevelFilter::TRACE)
        .with(CountEvents(Arc::clone(&events)));
    let guard = tracing::subscriber::set_default(subscriber);
    tracing::trace!("the event counter works");
    assert_eq!(events.swap(0, Ordering::Relaxed), 1);
    (events, guard)
}

#[test]
fn the_tick_side_allocates_nothing_and_logs_nothing() {
    // The counter works: one Box is one allocation.
    assert_eq!(
        allocations_in(|| drop(std::hint::black_box(Box::new(7u64)))),
        1
    );
    let (events, _guard) = count_events();
    let prefix = common::unique_prefix();
    {
        let mut l = started(&prefix, false);
        // Start-up logs (the dead-node scan); from here on nothing may.
        events.store(0, Ordering::Relaxed);
        let mut during = 0;
        for n in 20..520 {
            // The publish (another process's work, and iceoryx2's allocation) is not counted.
            l.publish(n);
            during += allocations_in(|| l.tick(false));
        }
        assert_eq!(during, 0, "allocations inside 500 ticks");
        assert_eq!(
            events.load(Ordering::Relaxed),
            0,
            "log events inside the ticks"
        );
        // And the loop really ran: every sample arrived and was recorded.
        assert_eq!(l.received, 520);
        assert_eq!(l.newest.map(|m| m.header.seq), Some(519));
        assert_eq!(l.reader.ticks(), 520);
    }
    common::assert_only_the_persistent_segment_is_left(&prefix);
}

#[test]
fn a_full_tick_allocates_exactly_one_block_per_iceoryx2_publish_and_nothing_else() {
    let (events, _guard) = count_events();
    let prefix = common::unique_prefix();
    {
        let mut l = started(&prefix, true);
        let published_before = l.published;
        events.store(0, Ordering::Relaxed);
        let during = allocations_in(|| {
            for n in 20..520 {
                l.publish(n);
                l.tick(true);
            }
        });
        let status_sends = l.published - published_before;
        assert!(status_sends >= 2, "status published {status_sends} times");
        let sends = 500 + status_sends;
        assert_eq!(
            during, sends,
            "expected exactly one allocation per publish (iceoryx2 0.10's per-loan Arc):              {sends} publishes"
        );
        assert_eq!(
            events.load(Ordering::Relaxed),
            0,
            "log events inside the ticks"
        );
        assert_eq!(l.status.send_failures(), 0);
        let mut last = None;
        while let Some(s) = l.status_sub.receive().expect("receive") {
            last = Some(*s.payload());
        }
        let last = last.expect("a status message");
        assert!(last.ticks > 0 && last.ticks <= 520, "{}", last.ticks);
        assert_eq!(last.node(), "noalloc");
        assert_eq!(last.counters[0].name(), "received");
    }
    common::assert_only_the_persistent_segment_is_left(&prefix);
}
