//! The allocator counts what the step tests rely on it to count: each allocation, zeroed
//! allocation and reallocation once, and nothing for a free; the live bytes follow the blocks
//! not yet freed; and what other threads do meanwhile counts for them, not for the thread that
//! measures (the tests here run side by side, as libtest runs them).

use cedm_count_alloc::{Counting, allocations, live_bytes};
use std::sync::atomic::{AtomicUsize, Ordering};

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

/// The live bytes are the sizes of the blocks not yet freed: up by what is allocated (and what
/// a reallocation adds), back down when it is freed.
#[test]
fn live_bytes_follow_allocations_and_frees() {
    let before = live_bytes();
    let mut v: Vec<u8> = Vec::with_capacity(1000);
    assert_eq!(live_bytes() - before, 1000, "alloc");
    v.reserve_exact(5000);
    assert_eq!(live_bytes() - before, 5000, "realloc");
    let z = vec![0u64; 1024];
    assert_eq!(live_bytes() - before, 5000 + 8192, "alloc_zeroed");
    drop(v);
    assert_eq!(live_bytes() - before, 8192, "dealloc");
    drop(z);
    assert_eq!(live_bytes(), before, "all freed");
}

/// Another thread allocating between this thread's two readings moves neither count of this
/// one: the flake CI saw when the counts were process-wide (a sibling test's thread ending
/// mid-check). The two threads take turns through atomics (no allocation), so the other one
/// allocates inside every window measured here, even on one core.
#[test]
fn another_threads_allocations_do_not_count_here() {
    let (asked, done) = (AtomicUsize::new(0), AtomicUsize::new(0));
    // tells the other thread to stop however this one leaves, a failed assertion included
    struct Stop<'a>(&'a AtomicUsize);
    impl Drop for Stop<'_> {
        fn drop(&mut self) {
            self.0.store(usize::MAX, Ordering::Release);
        }
    }
    std::thread::scope(|s| {
        s.spawn(|| {
            loop {
                let round = asked.load(Ordering::Acquire);
                if round == usize::MAX {
                    return;
                }
                if round > done.load(Ordering::Relaxed) {
                    std::hint::black_box(Vec::<u8>::with_capacity(333));
                    done.store(round, Ordering::Release);
                }
                std::thread::yield_now();
            }
        });
        let _stop = Stop(&asked);
        for round in 1..=200 {
            let (calls, bytes) = (allocations(), live_bytes());
            asked.store(round, Ordering::Release);
            while done.load(Ordering::Acquire) < round {
                std::thread::yield_now();
            }
            let v: Vec<u8> = Vec::with_capacity(100);
            assert_eq!(
                allocations() - calls,
                1,
                "another thread's allocations counted here"
            );
            assert_eq!(
                live_bytes() - bytes,
                100,
                "another thread's bytes counted here"
            );
            drop(v);
        }
    });
}
