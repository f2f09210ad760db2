//! Zero heap allocations per step after construction, counted by a global allocator.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use cedm_runtime::SequenceModel;
use cedm_tests::Golden;

struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::SeqCst);
        // SAFETY: forwarded unchanged to the system allocator
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded unchanged to the system allocator
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::SeqCst);
        // SAFETY: forwarded unchanged to the system allocator
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn steps_allocate_nothing_after_construction() {
    for stem in [
        "dt_hopper",
        "cedt_walker2d",
        "dc_hopper",
        "cedc_walker2d",
        "dmamba_hopper",
    ] {
        let g = Golden::load(stem, "f32");
        let (model, (obs, act, rew)) = (&g.model, g.episode());
        let spec = model.spec();
        let (s, a) = (spec.state_dim, spec.act_dim);
        let mut policy = model.policy();
        let mut checksum = 0.0f32;
        let before = ALLOCS.load(Ordering::SeqCst);
        for episode in 0..2 {
            policy.reset();
            for t in 0..rew.len() {
                let r = if t == 0 { 0.0 } else { rew[t - 1] as f64 };
                let out = policy.step(&obs[t * s..(t + 1) * s], r).expect("step");
                checksum += out[0];
                if episode == 0 {
                    policy.feed_action(&act[t * a..(t + 1) * a]).expect("feed");
                }
            }
        }
        let during = ALLOCS.load(Ordering::SeqCst) - before;
        assert!(checksum.is_finite());
        assert_eq!(
            during,
            0,
            "{stem}: {during} heap allocations in {} steps",
            2 * rew.len()
        );
    }
}
