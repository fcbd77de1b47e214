//! What every Husky Carbon process shares: iceoryx2 node set-up, the absolute-deadline cycle, real-time set-up, tracing, sd_notify, signals, loop statistics.
//!
//! Not built yet: this crate is a placeholder in the workspace layout.
