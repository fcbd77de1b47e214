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

impl HelperThread {
    /// A thread of the caller's that stops when `stop` is set (checked at least every few
    /// tens of milliseconds); set and joined on drop.
    pub(crate) fn from_parts(stop: Arc<AtomicBool>, handle: JoinHandle<()>) -> Self {
        Self {
            stop,
            handle: Some(handle),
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
                if next <= now {
                    // Starved for more than an interval (a stopped or overloaded process): one
                    // run now and the cadence from here, not a burst that catches up.
                    next = now + interval;
                }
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    /// A job that overruns many intervals (a stalled process) is not followed by a burst of
    /// catch-up runs: a watchdog would otherwise ping, or warn, dozens of times in a row.
    #[test]
    fn a_long_stall_is_followed_by_the_cadence_not_a_burst() {
        let starts = Arc::new(Mutex::new(Vec::<Instant>::new()));
        let s = Arc::clone(&starts);
        let interval = Duration::from_millis(10);
        let t = spawn_periodic("test-periodic", interval, move || {
            let mut v = s.lock().expect("lock");
            v.push(Instant::now());
            let first = v.len() == 1;
            drop(v);
            if first {
                // Ten intervals in one run.
                std::thread::sleep(interval * 10);
            }
        })
        .expect("spawn");
        while starts.lock().expect("lock").len() < 4 {
            std::thread::sleep(Duration::from_millis(5));
        }
        drop(t);
        let v = starts.lock().expect("lock").clone();
        // After the stall, consecutive runs are an interval apart (a burst would start them
        // back to back); a loaded machine only makes the gaps longer.
        for w in v[1..].windows(2) {
            assert!(
                w[1] - w[0] >= interval / 2,
                "runs {:?} apart after a stall",
                w[1] - w[0]
            );
        }
    }
}
