//! Which kernel path runs: chosen once, at the first kernel call, from what the CPU supports.
//!
//! Detection uses `std::is_x86_feature_detected!` (CPUID plus the OS's XSAVE state, so AVX-512
//! is used only where the kernel saves the ZMM registers) on x86-64 and
//! `std::arch::is_aarch64_feature_detected!` (the kernel's HWCAPs) on aarch64, so it lives
//! behind the `std` feature: a `no_std` build always runs the portable path.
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
    /// aarch64 NEON (Advanced SIMD), 4 lanes: every Cortex-A and Neoverse core (Raspberry Pi,
    /// Jetson, Graviton).
    Neon,
    /// NEON kernels, and `BFDOT` matrix products for layers stored as bf16, where the CPU
    /// reports `bf16` (Neoverse V1 and later): as [`Path::Avx512Bf16`] is to [`Path::Avx512`],
    /// the activations of those layers are rounded to bf16; everything else runs as on
    /// [`Path::Neon`].
    NeonBf16,
}

impl Path {
    pub const ALL: [Path; 6] = [
        Path::Portable,
        Path::Avx2,
        Path::Avx512,
        Path::Avx512Bf16,
        Path::Neon,
        Path::NeonBf16,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Path::Portable => "portable",
            Path::Avx2 => "avx2",
            Path::Avx512 => "avx512",
            Path::Avx512Bf16 => "avx512-bf16",
            Path::Neon => "neon",
            Path::NeonBf16 => "neon-bf16",
        }
    }

    /// Whether the path runs bf16-stored layers through a bf16 product (chosen only by
    /// [`set_path`], as it changes their numbers).
    pub fn has_bf16_products(self) -> bool {
        matches!(self, Path::Avx512Bf16 | Path::NeonBf16)
    }

    /// The f32 path this one runs for every layer without bf16 panels: itself, or the path a
    /// bf16 path extends.
    pub fn f32_products(self) -> Path {
        match self {
            Path::Avx512Bf16 => Path::Avx512,
            Path::NeonBf16 => Path::Neon,
            p => p,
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
            #[cfg(all(feature = "std", target_arch = "aarch64"))]
            Path::Neon => std::arch::is_aarch64_feature_detected!("neon"),
            #[cfg(all(feature = "std", target_arch = "aarch64"))]
            Path::NeonBf16 => {
                std::arch::is_aarch64_feature_detected!("neon")
                    && std::arch::is_aarch64_feature_detected!("bf16")
            }
            _ => false,
        }
    }

    fn code(self) -> u8 {
        match self {
            Path::Portable => 1,
            Path::Avx2 => 2,
            Path::Avx512 => 3,
            Path::Avx512Bf16 => 4,
            Path::Neon => 5,
            Path::NeonBf16 => 6,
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
        5 => Path::Neon,
        6 => Path::NeonBf16,
        _ => {
            let best = detect();
            CHOSEN.store(best.code(), Ordering::Relaxed);
            best
        }
    }
}

/// The widest available f32 path. [`Path::Avx512Bf16`] and [`Path::NeonBf16`] are only ever
/// chosen by [`set_path`]: they change a bf16-stored policy's numbers, and on the Sapphire Rapids Xeon it was measured on
/// `vdpbf16ps` ran fewer multiply-adds per cycle than the f32 FMA kernels (docs/benchmarks.md).
pub fn detect() -> Path {
    [Path::Avx512, Path::Avx2, Path::Neon]
        .into_iter()
        .find(|p| p.is_available())
        .unwrap_or(Path::Portable)
}

/// Choose the path (for benchmarks and comparisons); refused, with the path unchanged, when the
/// CPU cannot run it. A bf16 path ([`Path::has_bf16_products`]) takes effect for models loaded
/// after the call (their bf16-stored layers are packed for it at load).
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
