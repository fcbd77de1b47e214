//! Without the `#[global_allocator]` the count would always be 0: `allocations_in` refuses.

#[test]
#[should_panic(expected = "the counting allocator does not count")]
fn a_binary_without_the_allocator_cannot_pass_a_no_allocation_test() {
    let _ = husky_test_support::allocations_in(|| drop(std::hint::black_box(Box::new(1u8))));
}
