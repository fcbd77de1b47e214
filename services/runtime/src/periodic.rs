//! Helper threads that run a job at a fixed interval, at normal priority, off the tick thread.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::RuntimeError;

/// A helper thread (loop statistics, watchdog); stops and is joined when dropped.
#[derive(Debug)]
pub struct HelperThread {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

impl Drop for HelperThread {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            h.thread().unpark();
            let _ = h.join();
        }
    }
}

/// Runs `job` every `interval` (first run one interval after the start) on a thread named
/// `name`, with normal scheduling even when spawned from a SCHED_FIFO thread.
pub(crate) fn spawn_periodic(
    name: &str,
    interval: Duration,
    mut job: impl FnMut() + Send + 'static,
) -> Result<HelperThread, RuntimeError> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = Arc::clone(&stop);
    let handle = std::thread::Builder::new()
        .name(name.to_string())
        .spawn(move || {
            crate::use_normal_scheduling();
            let mut next = Instant::now() + interval;
            while !s.load(Ordering::Relaxed) {
                let now = Instant::now();
                if now < next {
                    std::thread::park_timeout(next - now);
                    continue;
                }
                next += interval;
                job();
            }
        })
        .map_err(|e| RuntimeError::Thread {
            name: name.to_string(),
            reason: e.to_string(),
        })?;
    Ok(HelperThread {
        stop,
        handle: Some(handle),
    })
}
