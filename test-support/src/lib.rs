//! What the tests of several crates share (a dev-dependency only, never in a shipped binary).
//!
//! - [`alloc`]: the counting global allocator of the no-allocation tests
//!   (docs/architecture.md, "Performance budget"). A test binary installs it itself:
//!
//!   ```ignore
//!   #[global_allocator]
//!   static GLOBAL: husky_test_support::CountingAlloc = husky_test_support::CountingAlloc;
//!   ```
//!
//!   then counts with [`allocations_in`].
//! - `process` (feature `process`): the harness of the tests that run the `husky` binary as child
//!   processes, each test under an iceoryx2 prefix of its own.

#![warn(missing_docs)]

pub mod alloc;
#[cfg(feature = "process")]
pub mod process;

pub use alloc::{CountingAlloc, allocations_in};
