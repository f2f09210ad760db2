//! A `#![no_std]` build of the runtime: a policy embedded with `include_bytes!` is loaded from
//! bytes and stepped. The heap is a bump allocator over a static arena, as on a board without an
//! operating system; after loading, stepping allocates nothing (the arena's high-water mark is
//! returned so the C driver can check it did not move).
#![no_std]

extern crate alloc;

use core::alloc::{GlobalAlloc, Layout};
use core::cell::UnsafeCell;
use core::sync::atomic::{AtomicUsize, Ordering};

use cedm_models::Model;
use cedm_runtime::SequenceModel;

static POLICY: &[u8] = include_bytes!("../../target/golden/dt_hopper.f16.policy.safetensors");

const ARENA: usize = 32 << 20;

struct Bump {
    heap: UnsafeCell<[u8; ARENA]>,
    next: AtomicUsize,
}

// SAFETY: the arena is handed out in disjoint pieces through an atomic cursor.
unsafe impl Sync for Bump {}

unsafe impl GlobalAlloc for Bump {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let mut cur = self.next.load(Ordering::Relaxed);
        loop {
            let start = (cur + layout.align() - 1) & !(layout.align() - 1);
            let end = start + layout.size();
            if end > ARENA {
                return core::ptr::null_mut();
            }
            match self
                .next
                .compare_exchange(cur, end, Ordering::Relaxed, Ordering::Relaxed)
            {
                // SAFETY: start..end lies inside the arena and is handed out once
                Ok(_) => return unsafe { (self.heap.get() as *mut u8).add(start) },
                Err(seen) => cur = seen,
            }
        }
    }
    unsafe fn dealloc(&self, _: *mut u8, _: Layout) {}
}

#[global_allocator]
static HEAP: Bump = Bump {
    heap: UnsafeCell::new([0; ARENA]),
    next: AtomicUsize::new(0),
};

#[panic_handler]
fn panic(_: &core::panic::PanicInfo<'_>) -> ! {
    loop {}
}

/// Load the embedded policy and step it `steps` times on a fixed observation sequence; the last
/// action goes to `out` (`cap` floats). Returns the number of action values written, or a
/// negative code: -1 the policy did not load, -2 a step failed, -3 a step allocated.
///
/// # Safety
/// `out` must point to `cap` writable floats.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn cedm_nostd_check(steps: u32, out: *mut f32, cap: u32) -> i32 {
    let Ok(model) = Model::from_bytes(POLICY) else {
        return -1;
    };
    let spec = model.spec();
    let mut policy = model.policy();
    let mut obs = [0.0f32; cedm_runtime::S_MAX];
    let high_water = HEAP.next.load(Ordering::SeqCst);
    let mut last = [0.0f32; cedm_runtime::A_MAX];
    for t in 0..steps {
        for (i, o) in obs[..spec.state_dim].iter_mut().enumerate() {
            *o = libm_free_sin(t as f32 * 0.1 + i as f32);
        }
        match policy.step(&obs[..spec.state_dim], 1.0) {
            Ok(a) => last[..a.len()].copy_from_slice(a),
            Err(_) => return -2,
        }
    }
    if HEAP.next.load(Ordering::SeqCst) != high_water {
        return -3;
    }
    let n = spec.act_dim.min(cap as usize);
    // SAFETY: the caller gives `cap` writable floats at `out`
    unsafe { core::ptr::copy_nonoverlapping(last.as_ptr(), out, n) };
    n as i32
}

/// A bounded smooth test signal without libm (a parabola per half period).
fn libm_free_sin(x: f32) -> f32 {
    use core::f32::consts::{PI, TAU};
    let p = x - TAU * ((x / TAU) as i32 as f32);
    let p = if p < 0.0 { p + TAU } else { p };
    if p < PI {
        4.0 * p * (PI - p) / (PI * PI)
    } else {
        -4.0 * (p - PI) * (TAU - p) / (PI * PI)
    }
}

/// The prebuilt `core`/`alloc` were compiled for unwinding and name this symbol; with
/// `panic = "abort"` nothing ever calls it.
// SAFETY: no other symbol of the link is named `rust_eh_personality` (this crate is the only
// Rust staticlib in the C driver), and the function, never called, does nothing.
#[unsafe(no_mangle)]
pub extern "C" fn rust_eh_personality() {}
