//! A global allocator that counts, per thread, the allocations made while the thread is armed.
//!
//! Only the calling thread of [`allocations_in`] is counted: the test harness and the helper
//! threads of the code under test allocate on their own threads, and that is not what a test of
//! "no allocation inside the tick" is about. Every call that can hand out new memory counts one:
//! `alloc`, `alloc_zeroed` and `realloc` (a `realloc` may move the block); `dealloc` does not.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// The counting allocator: [`System`], counting. Install it in the test binary with
/// `#[global_allocator]`; without that, [`allocations_in`] panics instead of counting nothing.
#[derive(Debug, Clone, Copy, Default)]
pub struct CountingAlloc;

thread_local! {
    // `const` thread-locals without a destructor: reading them never allocates.
    static ARMED: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

fn count() {
    // try_with: allocations during thread teardown must not panic.
    let _ = ARMED.try_with(|armed| {
        if armed.get() {
            let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
        }
    });
}

// SAFETY: every call is forwarded to the system allocator unchanged; the counter is a
// thread-local that never allocates.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: the caller upholds `alloc`'s contract.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: the caller upholds `alloc_zeroed`'s contract.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        // SAFETY: the caller upholds `realloc`'s contract.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: the caller upholds `dealloc`'s contract.
        unsafe { System.dealloc(ptr, layout) }
    }
}

/// Runs `f` and returns its result with the allocations it made on this thread.
///
/// Checks afterwards that the counter counts (one probe allocation must show), so that a test
/// binary without the `#[global_allocator]` fails instead of passing on a count of 0. Calls may
/// nest; the inner one's allocations count in the outer one too.
pub fn allocations_in<R>(f: impl FnOnce() -> R) -> (R, u64) {
    let was_armed = ARMED.with(|a| a.replace(true));
    let before = ALLOCATIONS.with(Cell::get);
    let r = f();
    let during = ALLOCATIONS.with(Cell::get) - before;
    drop(std::hint::black_box(Box::new(0u64)));
    let probed = ALLOCATIONS.with(Cell::get) - before - during;
    // The probe is nobody's allocation, not even an outer call's.
    ALLOCATIONS.with(|n| n.set(n.get() - probed));
    ARMED.with(|a| a.set(was_armed));
    assert_eq!(
        probed, 1,
        "the counting allocator does not count: is `husky_test_support::CountingAlloc` the \
         test binary's #[global_allocator]?"
    );
    (r, during)
}
