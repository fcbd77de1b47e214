//! The node lifecycle every Husky Carbon process goes through (docs/architecture.md, "The node
//! lifecycle"): a process declares what it is ([`NodeSpec`]: name, source, period, real-time
//! settings), opens its ports on [`NodeShell::node`], and hands its loop to the shell; the shell
//! owns the rest.
//!
//! 1. [`NodeShell::start`]: SIGINT/SIGTERM/SIGHUP to a stop request, the iceoryx2 node under
//!    `ipc.prefix` (dead nodes cleaned up), a new epoch, the loop statistics (logged once a
//!    second by their collector thread), the NodeStatus publisher and the log forwarder (the
//!    process's log lines on `husky/log`, [`crate::log_forward`]).
//! 2. The process opens its ports and its devices.
//! 3. [`NodeShell::ready`]: the systemd watchdog (pinged only while the loop makes progress), the
//!    real-time settings of the spec (or normal scheduling), `READY=1`. Helper threads (the
//!    watchdog, the statistics) are spawned before the real-time settings, so they keep normal
//!    scheduling; a process whose own threads should inherit them calls
//!    [`NodeShell::enter_realtime`] before spawning those.
//! 4. The loop: [`NodeShell::run_cycle`] (the absolute-deadline cycle at the spec's period, a
//!    [`CycleTask`] per tick, statistics and NodeStatus) or [`NodeShell::run_lockstep`] (woken by
//!    the other side's lockstep event), or the process's own event loop, polling
//!    [`NodeShell::stop_requested`].
//! 5. [`NodeShell::stopping`]: a last NodeStatus (Stopping, with the node's counters) and
//!    `STOPPING=1`. What the node must leave stopped (drives, fans) it stops itself, on every way
//!    out of its loop, before or after this.
//!
//! Inside the loop the shell only waits, records statistics and publishes NodeStatus when it is
//! due: none of it allocates, logs or blocks other than the wait.

use std::time::Duration;

use husky_config::{Config, RtProcess};
use iceoryx2::node::Node;
use iceoryx2::prelude::CallbackProgression;
use ipc_types::{Health, Ipc, NodeStatus, Source};

use crate::log_forward::LogForwarder;
use crate::{
    Cycle, HelperThread, RtReport, RuntimeError, SdNotify, Shutdown, StatsReader, StatusPublisher,
    StatusUpdate, Tick, TickRecorder, apply_realtime, create_node, create_waitset,
    install_shutdown_handler, monotonic_ns, new_epoch, spawn_watchdog, start_loop_stats,
    use_normal_scheduling, watchdog_interval,
};

/// What a process declares about itself.
#[derive(Debug, Clone, Copy)]
pub struct NodeSpec<'a> {
    /// The node's name: the iceoryx2 node, `husky/status/<name>`, the log lines.
    pub name: &'static str,
    /// Where its data comes from (the header of its NodeStatus).
    pub source: Source,
    /// The period of its loop (the cycle of [`NodeShell::run_cycle`] and the nominal period of
    /// the loop statistics); `None` for a process without a periodic loop (no statistics).
    pub period: Option<Duration>,
    /// Its thread's real-time settings (`realtime.<process>` of the config); `None`: normal
    /// scheduling (lockstep, the recorder).
    pub realtime: Option<&'a RtProcess>,
}

/// A process's loop, one tick at a time, for [`NodeShell::run_cycle`].
pub trait CycleTask {
    /// What ends the loop with an error.
    type Error: From<RuntimeError>;
    /// Once, just before the first tick, at `now_ns`.
    fn start(&mut self, _now_ns: u64) -> Result<(), Self::Error> {
        Ok(())
    }
    /// One tick: take the inputs, step, publish. Must not allocate, log or block. An error ends
    /// the loop (after which the shell's caller stops what the node drives).
    fn tick(&mut self, tick: &Tick) -> Result<(), Self::Error>;
    /// After the tick's outputs are out and its statistics recorded: what may log (rate-limited
    /// warnings). Nothing by default.
    fn after_tick(&mut self, _tick: &Tick) {}
    /// The NodeStatus to publish now (called every tick; published at `ipc.status_rate_hz`).
    fn status(&mut self) -> StatusUpdate<'_>;
}

/// A started process: its stop request, node, epoch, statistics, NodeStatus, sd_notify and
/// watchdog (module docs).
#[allow(missing_debug_implementations)]
pub struct NodeShell {
    name: &'static str,
    shutdown: Shutdown,
    node: Node<Ipc>,
    epoch: u64,
    period: Option<Duration>,
    recorder: Option<TickRecorder>,
    reader: Option<StatsReader>,
    _stats_thread: Option<HelperThread>,
    status: StatusPublisher,
    notify: SdNotify,
    watchdog: Option<HelperThread>,
    progress: Option<Box<dyn Fn() -> u64 + Send + 'static>>,
    lock_memory: bool,
    realtime: Option<RtProcess>,
    rt_report: Option<RtReport>,
    /// Sends this process's log lines on `husky/log` (`None` without `init_tracing`).
    _log: Option<LogForwarder>,
}

impl NodeShell {
    /// Step 1 of the lifecycle (module docs). Call once per process, early in `main` (the
    /// signal handler can be installed only once).
    pub fn start(config: &Config, spec: NodeSpec<'_>) -> Result<Self, RuntimeError> {
        let shutdown = install_shutdown_handler()?;
        Self::start_with(config, spec, shutdown)
    }

    /// [`NodeShell::start`] with a stop request of the caller's (tests, in-process nodes).
    pub fn start_with(
        config: &Config,
        spec: NodeSpec<'_>,
        shutdown: Shutdown,
    ) -> Result<Self, RuntimeError> {
        let node = create_node(config, spec.name)?;
        let epoch = new_epoch();
        let (recorder, reader, stats_thread) = match spec.period {
            Some(period) => {
                let s = start_loop_stats(spec.name, period)?;
                (Some(s.recorder), Some(s.reader), Some(s.thread))
            }
            None => (None, None, None),
        };
        let status =
            StatusPublisher::new(&node, config, spec.name, spec.source, epoch, reader.clone())?;
        let log = crate::log_forward::start_forwarder(config, spec.name, spec.source, epoch)?;
        Ok(Self {
            name: spec.name,
            shutdown,
            node,
            epoch,
            period: spec.period,
            recorder,
            reader,
            _stats_thread: stats_thread,
            status,
            notify: SdNotify::from_env(),
            watchdog: None,
            progress: None,
            lock_memory: config.realtime.lock_memory,
            realtime: spec.realtime.cloned(),
            rt_report: None,
            _log: log,
        })
    }

    /// The node's name.
    pub fn name(&self) -> &'static str {
        self.name
    }
    /// The iceoryx2 node, to open the process's ports on.
    pub fn node(&self) -> &Node<Ipc> {
        &self.node
    }
    /// This start's epoch (new for every start of the process).
    pub fn epoch(&self) -> u64 {
        self.epoch
    }
    /// The stop request (SIGINT/SIGTERM/SIGHUP, or [`Shutdown::request`]).
    pub fn shutdown(&self) -> &Shutdown {
        &self.shutdown
    }
    /// True once a stop was requested (one relaxed atomic load).
    pub fn stop_requested(&self) -> bool {
        self.shutdown.requested()
    }
    /// The NodeStatus publisher, for a process that publishes from its own loop.
    pub fn status(&mut self) -> &mut StatusPublisher {
        &mut self.status
    }
    /// The loop statistics' tick side, for a process with its own loop (`None` without a period).
    pub fn recorder(&mut self) -> Option<&mut TickRecorder> {
        self.recorder.as_mut()
    }

    /// What the systemd watchdog watches for progress instead of the loop statistics' tick count
    /// (a process without a periodic loop). Call before [`NodeShell::ready`].
    pub fn watch_progress(&mut self, progress: impl Fn() -> u64 + Send + 'static) {
        self.progress = Some(Box::new(progress));
    }

    fn spawn_watchdog(&mut self) -> Result<(), RuntimeError> {
        if self.watchdog.is_some() {
            return Ok(());
        }
        let Some(every) = watchdog_interval() else {
            return Ok(());
        };
        let progress = match (self.progress.take(), &self.reader) {
            (Some(p), _) => p,
            (None, Some(r)) => {
                let r = r.clone();
                Box::new(move || r.ticks())
            }
            // Nothing to watch: no pings (a unit without WatchdogSec= is not affected).
            (None, None) => return Ok(()),
        };
        self.watchdog = Some(spawn_watchdog(self.notify.clone(), every, progress)?);
        Ok(())
    }

    /// The spec's real-time settings on the calling thread, once (later calls return the first
    /// report), after the helper threads are spawned. Without settings: normal scheduling.
    pub fn enter_realtime(&mut self) -> Result<&RtReport, RuntimeError> {
        self.spawn_watchdog()?;
        if self.rt_report.is_none() {
            let report = match &self.realtime {
                Some(rt) => apply_realtime(self.lock_memory, rt),
                None => {
                    use_normal_scheduling();
                    RtReport::normal()
                }
            };
            self.rt_report = Some(report);
        }
        Ok(self.rt_report.get_or_insert_with(RtReport::normal))
    }

    /// Step 3 of the lifecycle: the watchdog, the real-time settings, `READY=1`; logs
    /// "`<name>` ready (`how`); `<real-time report>`" with the epoch.
    pub fn ready(&mut self, how: &str) -> Result<(), RuntimeError> {
        let epoch = self.epoch;
        let name = self.name;
        let rt = self.enter_realtime()?;
        tracing::info!(epoch, "{name} ready ({how}); {rt}");
        self.notify.ready()
    }

    /// Steps 3 and 4 on the absolute-deadline cycle of the spec's period: `task` every tick
    /// until a stop is requested or a tick fails. Returns the tick's error, if any.
    pub fn run_cycle<T: CycleTask>(&mut self, task: &mut T) -> Result<(), T::Error> {
        let period = self.period.ok_or(RuntimeError::Period { period_ns: 0 })?;
        self.ready(&format!("real-time, {period:?}"))?;
        let mut cycle = Cycle::new(period)?;
        task.start(monotonic_ns())?;
        while !self.shutdown.requested() {
            let tick = cycle.wait();
            task.tick(&tick)?;
            if let Some(r) = self.recorder.as_mut() {
                r.record(&tick, monotonic_ns().saturating_sub(tick.wake_ns));
            }
            task.after_tick(&tick);
            self.status.publish_if_due(tick.wake_ns, &task.status());
        }
        Ok(())
    }

    /// Steps 3 and 4 in lockstep: opens the lockstep event ports (listening on `listen_on`,
    /// notifying on `notify_on`, ipc-types' `LOCKSTEP_*_EVENT`), says ready, and calls `wake`
    /// until a stop is requested or it fails. `wake` waits on the other side with
    /// [`Lockstep::wait`] and steps when its inputs are new.
    pub fn run_lockstep<E: From<RuntimeError>>(
        &mut self,
        listen_on: &str,
        notify_on: &str,
        mut wake: impl FnMut(&mut Lockstep<'_>) -> Result<(), E>,
    ) -> Result<(), E> {
        let ipc_types::LockstepPorts { listener, notifier } =
            ipc_types::lockstep_ports(&self.node, listen_on, notify_on)
                .map_err(RuntimeError::from)?;
        let waitset = create_waitset()?;
        let _guard = waitset
            .attach_notification(&listener)
            .map_err(|e| RuntimeError::Lockstep(format!("attach: {e:?}")))?;
        self.ready("lockstep")?;
        let mut ctx = Lockstep {
            waitset: &waitset,
            listener: &listener,
            notifier: &notifier,
            shutdown: &self.shutdown,
            recorder: self.recorder.as_mut(),
            status: &mut self.status,
            last_step_ns: 0,
        };
        while !ctx.stop_requested() {
            wake(&mut ctx)?;
        }
        Ok(())
    }

    /// Step 5: a last NodeStatus (Stopping, `mode` and `counters` as the node's last) and
    /// `STOPPING=1` (a failure to tell systemd is logged, not returned: the process stops anyway).
    pub fn stopping(&mut self, mode: u32, counters: &[ipc_types::Counter]) {
        let update = StatusUpdate {
            health: Health::Stopping,
            mode,
            detail: "stopping",
            counters,
        };
        self.status.publish_now(monotonic_ns(), &update);
        if let Err(e) = self.notify.stopping() {
            tracing::warn!("{e}");
        }
    }

    /// [`NodeShell::stopping`] with a NodeStatus the node filled itself (its health is set to
    /// Stopping here).
    pub fn stopping_with(&mut self, msg: &NodeStatus) {
        let mut msg = *msg;
        msg.health = Health::Stopping as u32;
        self.status.publish_message(&msg);
        if let Err(e) = self.notify.stopping() {
            tracing::warn!("{e}");
        }
    }
}

/// What [`NodeShell::run_lockstep`] lends the node's wake-up.
#[allow(missing_debug_implementations)]
pub struct Lockstep<'a> {
    waitset: &'a iceoryx2::prelude::WaitSet<Ipc>,
    listener: &'a ipc_types::Listen,
    notifier: &'a ipc_types::Notify,
    shutdown: &'a Shutdown,
    recorder: Option<&'a mut TickRecorder>,
    status: &'a mut StatusPublisher,
    last_step_ns: u64,
}

impl Lockstep<'_> {
    /// Waits until the other side notifies or `timeout` has passed (consuming the wake-ups:
    /// the samples say what is new).
    pub fn wait(&self, timeout: Duration) -> Result<(), RuntimeError> {
        let listener = self.listener;
        self.waitset
            .wait_and_process_once_with_timeout(
                |_| {
                    let _ = listener.try_wait(|_| {});
                    CallbackProgression::Continue
                },
                timeout,
            )
            .map(|_| ())
            .map_err(|e| RuntimeError::Lockstep(format!("wait: {e:?}")))
    }

    /// Wakes the other side. A failed notify means it is gone; it re-reads the samples when it
    /// comes back, so the failure is not an error.
    pub fn notify(&self) {
        let _ = self.notifier.notify();
    }

    /// True once a stop was requested.
    pub fn stop_requested(&self) -> bool {
        self.shutdown.requested()
    }

    /// The loop statistics of one step: started at `started_ns`, done now (the period is the
    /// time since the previous step's start; 0 for the first).
    pub fn record_step(&mut self, started_ns: u64) {
        let period_ns = if self.last_step_ns == 0 {
            0
        } else {
            started_ns.saturating_sub(self.last_step_ns)
        };
        self.last_step_ns = started_ns;
        if let Some(r) = self.recorder.as_mut() {
            r.record_sample(period_ns, monotonic_ns().saturating_sub(started_ns), 0);
        }
    }

    /// NodeStatus, when due at `now_ns`.
    pub fn publish_status(&mut self, now_ns: u64, update: &StatusUpdate<'_>) {
        self.status.publish_if_due(now_ns, update);
    }
}
