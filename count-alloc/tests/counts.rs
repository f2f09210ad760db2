//! The allocator counts what the step tests rely on it to count: each allocation, zeroed
//! allocation and reallocation once, and nothing for a free.

use cedm_count_alloc::{Counting, allocations};

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn each_allocation_counts_once_and_a_free_not_at_all() {
    let before = allocations();
    let mut v: Vec<u8> = Vec::with_capacity(16);
    assert_eq!(allocations() - before, 1, "alloc");
    v.reserve_exact(4096);
    assert_eq!(allocations() - before, 2, "realloc");
    let z = vec![0u64; 1024];
    assert_eq!(allocations() - before, 3, "alloc_zeroed");
    drop((v, z));
    assert_eq!(allocations() - before, 3, "dealloc");
    let sum: u64 = (0..100u64).sum();
    std::hint::black_box(sum);
    assert_eq!(allocations() - before, 3, "no allocation, no count");
}
