//! SIGINT and SIGTERM (and SIGHUP) to a clean stop, through `ctrlc` with its `termination` feature.
//!
//! The handler runs on ctrlc's own thread (the signal handler only posts a semaphore), sets a
//! flag and returns; the loop polls the flag once per tick. The second signal does the same:
//! a process that does not stop is for systemd's `TimeoutStopSec` to kill.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::RuntimeError;

/// A shared stop request. Cheap to clone and to poll (one relaxed atomic load).
#[derive(Debug, Clone, Default)]
pub struct Shutdown {
    flag: Arc<AtomicBool>,
}

impl Shutdown {
    /// A request that only [`Shutdown::request`] sets (for tests and for in-process stops).
    pub fn new() -> Self {
        Self::default()
    }
    /// True once a stop was requested.
    pub fn requested(&self) -> bool {
        self.flag.load(Ordering::Relaxed)
    }
    /// Requests a stop.
    pub fn request(&self) {
        self.flag.store(true, Ordering::Relaxed);
    }
    /// The underlying flag, for code that wants an `Arc<AtomicBool>`.
    pub fn flag(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.flag)
    }
}

/// Installs the process's SIGINT/SIGTERM/SIGHUP handler. Call once, early in `main` (before
/// any real-time set-up, so that ctrlc's thread keeps normal scheduling).
pub fn install_shutdown_handler() -> Result<Shutdown, RuntimeError> {
    let shutdown = Shutdown::new();
    let s = shutdown.clone();
    ctrlc::set_handler(move || s.request()).map_err(|e| RuntimeError::Signals {
        reason: e.to_string(),
    })?;
    Ok(shutdown)
}
