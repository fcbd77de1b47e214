//! The counting allocator counts what the calling thread allocates, and only that.

use husky_test_support::{CountingAlloc, allocations_in};

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

#[test]
fn one_box_is_one_allocation_and_nothing_is_nothing() {
    let (v, n) = allocations_in(|| *std::hint::black_box(Box::new(7u64)));
    assert_eq!((v, n), (7, 1));
    let (_, n) = allocations_in(|| std::hint::black_box(3u64) + 4);
    assert_eq!(n, 0);
}

#[test]
fn zeroed_and_grown_blocks_count_too() {
    let (v, n) = allocations_in(|| std::hint::black_box(vec![0u8; 4096]));
    assert_eq!((v.len(), n), (4096, 1));
    let mut v: Vec<u64> = Vec::with_capacity(1);
    v.push(1);
    let (_, n) = allocations_in(|| v.reserve_exact(1 << 16));
    assert_eq!(n, 1, "a realloc");
}

#[test]
fn other_threads_are_not_counted() {
    let (_, n) = allocations_in(|| {
        std::thread::scope(|s| {
            s.spawn(|| drop(std::hint::black_box(vec![1u8; 64])));
        })
    });
    // Spawning a thread allocates on this thread (its handle); the thread's own vector is not
    // here: compare with the same spawn around nothing.
    let (_, empty) = allocations_in(|| std::thread::scope(|s| drop(s.spawn(|| ()))));
    assert_eq!(n, empty);
}

#[test]
fn nested_counts_add_up_without_the_probes() {
    let ((_, inner), outer) = allocations_in(|| {
        let a = std::hint::black_box(Box::new(1u8));
        let r = allocations_in(|| drop(std::hint::black_box(Box::new(2u8))));
        drop(a);
        r
    });
    assert_eq!((inner, outer), (1, 2));
}
