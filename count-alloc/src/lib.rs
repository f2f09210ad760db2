//! A global allocator that counts allocations and forwards every call to [`System`].
//!
//! One definition for the two places that prove a policy step allocates nothing: `cedm bench`
//! (its `allocations_per_step`) and `tests/tests/alloc.rs`. A crate of its own, with no
//! dependencies, because those two share no other crate that could hold it: the binary must
//! not depend on the test crate, and the run-time crates (`runtime/`, `models/`) are `no_std`
//! and know nothing of a process's allocator.
//!
//! Install it in a binary or a test executable, then read [`allocations`] around the code
//! measured:
//!
//! ```ignore
//! #[global_allocator]
//! static GLOBAL: cedm_count_alloc::Counting = cedm_count_alloc::Counting;
//! let before = cedm_count_alloc::allocations();
//! // ... the steps ...
//! let during = cedm_count_alloc::allocations() - before;
//! ```
//!
//! Every `alloc`, `alloc_zeroed` and `realloc` counts one; `dealloc` counts nothing. The count
//! is process-wide (every thread's allocations), so a measurement must keep other threads from
//! allocating meanwhile (the tests run one at a time).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

/// The counting allocator; forwards everything to the system allocator.
#[derive(Debug, Clone, Copy, Default)]
pub struct Counting;

static ALLOCS: AtomicU64 = AtomicU64::new(0);

/// Allocations (and reallocations) made through [`Counting`] since the process started; 0
/// where it is not the global allocator.
pub fn allocations() -> u64 {
    ALLOCS.load(Ordering::Relaxed)
}

// SAFETY: every call is forwarded unchanged to `System`, which upholds the contract; the counter
// is an atomic, so the allocator stays thread-safe.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: forwarded unchanged to the system allocator
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: forwarded unchanged to the system allocator
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded unchanged to the system allocator
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: forwarded unchanged to the system allocator
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}
