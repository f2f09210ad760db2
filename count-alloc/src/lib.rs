//! A global allocator that counts allocations and the bytes they hold, and forwards every call
//! to [`System`].
//!
//! One definition for the two places that prove a policy step allocates nothing: `cedm bench`
//! (its `allocations_per_step`) and `tests/tests/alloc.rs`; `cedm run` reads [`live_bytes`]
//! around loading a policy to report what the loaded model holds. A crate of its own, with no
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
//! Every `alloc`, `alloc_zeroed` and `realloc` counts one; `dealloc` counts nothing. The live
//! bytes are the sizes asked for (not the system allocator's rounding) of the blocks not yet
//! freed. Both are counted per thread, and read for the calling thread: what another thread
//! does meanwhile (a test harness printing a sibling test's result, a thread ending and freeing
//! its name) does not disturb a measurement. CI once read a reallocation of 5000 bytes as 4592
//! when the counts were process-wide. So measure on the thread that does the work: a policy step
//! and a load spawn no threads.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// The counting allocator; forwards everything to the system allocator.
#[derive(Debug, Clone, Copy, Default)]
pub struct Counting;

// Const-initialised and without a destructor, so reading them never allocates and works
// while a thread ends.
thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
    static LIVE: Cell<isize> = const { Cell::new(0) };
}

/// Allocations (and reallocations) the calling thread made through [`Counting`] since it
/// started; 0 where it is not the global allocator.
pub fn allocations() -> u64 {
    ALLOCS.with(Cell::get)
}

/// Bytes the calling thread allocated through [`Counting`] less those it freed; 0 where it is
/// not the global allocator. The difference across a load is what the loaded value holds on the
/// heap. Signed: a block freed on another thread than the one that allocated it moves each
/// thread's count (libtest frees on a test's thread what it allocated for it elsewhere), so a
/// thread's figure can be below 0, and only differences on one thread mean anything.
pub fn live_bytes() -> isize {
    LIVE.with(Cell::get)
}

fn counted() {
    let _ = ALLOCS.try_with(|n| n.set(n.get() + 1));
}

fn freed(size: usize) {
    let _ = LIVE.try_with(|b| b.set(b.get().wrapping_sub_unsigned(size)));
}

/// Count a block of `size` bytes that the system allocator returned (not a failed one).
fn held(ptr: *mut u8, size: usize) -> *mut u8 {
    if !ptr.is_null() {
        let _ = LIVE.try_with(|b| b.set(b.get().wrapping_add_unsigned(size)));
    }
    ptr
}

// SAFETY: every call is forwarded unchanged to `System`, which upholds the contract; the counters
// are the calling thread's own, so the allocator stays thread-safe.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        counted();
        // SAFETY: forwarded unchanged to the system allocator
        held(unsafe { System.alloc(layout) }, layout.size())
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        counted();
        // SAFETY: forwarded unchanged to the system allocator
        held(unsafe { System.alloc_zeroed(layout) }, layout.size())
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        freed(layout.size());
        // SAFETY: forwarded unchanged to the system allocator
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        counted();
        // SAFETY: forwarded unchanged to the system allocator
        let moved = unsafe { System.realloc(ptr, layout, new_size) };
        // a failed realloc leaves the old block as it was, still held
        if !moved.is_null() {
            freed(layout.size());
        }
        held(moved, new_size)
    }
}
