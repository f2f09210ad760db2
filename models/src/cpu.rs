//! Which kernel path runs: chosen once, at the first kernel call, from what the CPU supports.
//!
//! Detection uses `std::is_x86_feature_detected!` (CPUID plus the OS's XSAVE state, so AVX-512
//! is used only where the kernel saves the ZMM registers), so it lives behind the `std` feature:
//! a `no_std` build (the boards this crate targets are not x86) always runs the portable path.
//! A `cpufeatures`-style CPUID probe would also work without std, but it would be a dependency
//! that only x86 no_std targets gain from, and none is planned.

use core::sync::atomic::{AtomicU8, Ordering};

/// A family of kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Path {
    /// Plain Rust that the compiler vectorises for the build's baseline (SSE2 on x86-64).
    Portable,
    /// x86-64 AVX2 + FMA, 8 lanes.
    Avx2,
    /// x86-64 AVX-512F, 16 lanes.
    Avx512,
    /// AVX-512F kernels, and AVX512-BF16 matrix products (`vdpbf16ps`) for layers stored as
    /// bf16: their activations are rounded to bf16 too (about 3 significant digits), so a
    /// bf16-stored policy trades that for about twice the multiply-adds per instruction. f32-
    /// and f16-stored layers run exactly as on [`Path::Avx512`].
    Avx512Bf16,
}

impl Path {
    pub const ALL: [Path; 4] = [Path::Portable, Path::Avx2, Path::Avx512, Path::Avx512Bf16];

    pub fn name(self) -> &'static str {
        match self {
            Path::Portable => "portable",
            Path::Avx2 => "avx2",
            Path::Avx512 => "avx512",
            Path::Avx512Bf16 => "avx512-bf16",
        }
    }

    /// Whether this CPU (and this build) can run the path.
    pub fn is_available(self) -> bool {
        match self {
            Path::Portable => true,
            #[cfg(all(feature = "std", target_arch = "x86_64"))]
            Path::Avx2 => {
                std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
            }
            #[cfg(all(feature = "std", target_arch = "x86_64"))]
            Path::Avx512 => std::is_x86_feature_detected!("avx512f"),
            #[cfg(all(feature = "std", target_arch = "x86_64"))]
            Path::Avx512Bf16 => {
                std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("avx512bf16")
            }
            #[cfg(not(all(feature = "std", target_arch = "x86_64")))]
            _ => false,
        }
    }

    fn code(self) -> u8 {
        match self {
            Path::Portable => 1,
            Path::Avx2 => 2,
            Path::Avx512 => 3,
            Path::Avx512Bf16 => 4,
        }
    }
}

/// 0: not chosen yet; otherwise [`Path::code`].
static CHOSEN: AtomicU8 = AtomicU8::new(0);

/// The path every kernel call takes: [`detect`]'s, unless [`set_path`] chose another.
#[inline]
pub fn path() -> Path {
    match CHOSEN.load(Ordering::Relaxed) {
        1 => Path::Portable,
        2 => Path::Avx2,
        3 => Path::Avx512,
        4 => Path::Avx512Bf16,
        _ => {
            let best = detect();
            CHOSEN.store(best.code(), Ordering::Relaxed);
            best
        }
    }
}

/// The widest available f32 path. [`Path::Avx512Bf16`] is only ever chosen by [`set_path`]:
/// it changes a bf16-stored policy's numbers, and on the Sapphire Rapids Xeon it was measured on
/// `vdpbf16ps` ran fewer multiply-adds per cycle than the f32 FMA kernels (docs/benchmarks.md).
pub fn detect() -> Path {
    [Path::Avx512, Path::Avx2]
        .into_iter()
        .find(|p| p.is_available())
        .unwrap_or(Path::Portable)
}

/// Choose the path (for benchmarks and comparisons); refused, with the path unchanged, when the
/// CPU cannot run it. [`Path::Avx512Bf16`] takes effect for models loaded after the call (their
/// bf16-stored layers are packed for it at load).
pub fn set_path(p: Path) -> Result<(), Path> {
    if !p.is_available() {
        return Err(p);
    }
    CHOSEN.store(p.code(), Ordering::Relaxed);
    Ok(())
}

/// The available paths, portable first.
pub fn available() -> impl Iterator<Item = Path> {
    Path::ALL.into_iter().filter(|p| p.is_available())
}
