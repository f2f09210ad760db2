//! Kernels, by operation: each takes its output buffer and allocates nothing.
//!
//! - here (mod.rs): [`Ops`], which a forward pass is written over once (the fast kernels or
//!   the reference), and the fast entry points: `linear`, `layer_norm`, ... dispatch on
//!   [`cpu::path`] (chosen once); `*_on(path, ..)` runs a given path (tests compare every
//!   available path with the reference);
//! - [`reference`]: the plain twin of every kernel, the oracle (`forbid(unsafe_code)`);
//! - [`portable`]: what runs where no SIMD path can (`no_std` builds, other targets, or
//!   `--kernels portable`);
//! - `simd.rs`: the vector kernels, written once and expanded per ISA in `avx512.rs`
//!   (AVX-512F, and the AVX512-BF16 product) and `avx2.rs` (AVX2 + FMA) on x86-64, and in
//!   `neon.rs` (NEON) on aarch64.
//!
//! Files import down this list only: mod.rs the others, the ISA files `simd.rs`, and all of
//! them `reference` and `crate::layers`; nothing here imports `nn` or an architecture.

use crate::cpu::{self, Path};
use crate::format::Activation;
use crate::layers::{LayerNorm, Linear};

#[cfg(all(feature = "std", target_arch = "x86_64"))]
pub mod avx2;
#[cfg(all(feature = "std", target_arch = "x86_64"))]
pub mod avx512;
#[cfg(all(feature = "std", target_arch = "aarch64"))]
pub mod neon;
pub mod portable;
pub mod reference;
#[cfg(all(feature = "std", any(target_arch = "x86_64", target_arch = "aarch64")))]
mod simd;

pub use reference::{Attend, Scan};

/// Runs `$simd` (an `avx512::*`, `avx2::*` or `neon::*` call, written with `$m` for the module)
/// on the SIMD paths, `$portable` otherwise.
macro_rules! dispatch {
    ($path:expr, $m:ident => $simd:expr, $portable:expr) => {
        match $path {
            #[cfg(all(feature = "std", target_arch = "x86_64"))]
            Path::Avx512 | Path::Avx512Bf16 if Path::Avx512.is_available() => {
                use avx512 as $m;
                // SAFETY: the CPU supports AVX-512F (checked by `is_available`).
                unsafe { $simd }
            }
            #[cfg(all(feature = "std", target_arch = "x86_64"))]
            Path::Avx2 if Path::Avx2.is_available() => {
                use avx2 as $m;
                // SAFETY: the CPU supports AVX2 and FMA (checked by `is_available`).
                unsafe { $simd }
            }
            #[cfg(all(feature = "std", target_arch = "aarch64"))]
            Path::Neon | Path::NeonBf16 if Path::Neon.is_available() => {
                use neon as $m;
                // SAFETY: the CPU supports NEON (checked by `is_available`).
                unsafe { $simd }
            }
            _ => $portable,
        }
    };
}

/// Which kernels a forward pass runs: the fast ones (dispatched on [`cpu::path`]) or the plain
/// twins of [`reference`], the oracle. One forward pass written once serves both, so
/// `Model::predict_reference` runs no fast kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ops {
    Fast,
    Reference,
}

impl Ops {
    #[inline]
    pub fn linear(self, x: &[f32], rows: usize, l: &Linear, out: &mut [f32]) {
        match self {
            Ops::Fast => linear(x, rows, l, out),
            Ops::Reference => reference::linear_ref(x, rows, l, out),
        }
    }

    /// LayerNorm of `rows` rows of `x` into `out`.
    #[inline]
    pub fn layer_norm_to(self, x: &[f32], rows: usize, ln: &LayerNorm, out: &mut [f32]) {
        let c = ln.w.len();
        out[..rows * c].copy_from_slice(&x[..rows * c]);
        self.layer_norm(out, rows, ln);
    }

    #[inline]
    pub fn layer_norm(self, x: &mut [f32], rows: usize, ln: &LayerNorm) {
        match self {
            Ops::Fast => layer_norm(x, rows, ln),
            Ops::Reference => reference::layer_norm_ref(x, rows, ln),
        }
    }

    #[inline]
    pub fn activate(self, x: &mut [f32], act: Activation) {
        match self {
            Ops::Fast => activate(x, act),
            Ops::Reference => reference::activate_ref(x, act),
        }
    }

    #[inline]
    pub fn softmax(self, row: &mut [f32]) {
        match self {
            Ops::Fast => softmax(row),
            Ops::Reference => reference::softmax_ref(row),
        }
    }

    #[inline]
    pub fn mul_add(self, y: &mut [f32], w: &[f32], u: &[f32]) {
        match self {
            Ops::Fast => mul_add(y, w, u),
            Ops::Reference => reference::mul_add_ref(y, w, u),
        }
    }

    #[inline]
    pub fn silu(self, x: &mut [f32]) {
        match self {
            Ops::Fast => silu_inplace(x),
            Ops::Reference => reference::silu_ref(x),
        }
    }

    #[inline]
    pub fn softplus(self, x: &mut [f32]) {
        match self {
            Ops::Fast => softplus_inplace(x),
            Ops::Reference => reference::softplus_ref(x),
        }
    }

    /// `y *= silu(z)`.
    #[inline]
    pub fn mul_silu(self, y: &mut [f32], z: &[f32]) {
        match self {
            Ops::Fast => mul_silu(y, z),
            Ops::Reference => reference::mul_silu_ref(y, z),
        }
    }

    #[inline]
    pub fn attend(self, a: Attend<'_>) {
        match self {
            Ops::Fast => attend(a),
            Ops::Reference => reference::attend_ref(a),
        }
    }

    #[inline]
    pub fn scan(self, s: Scan<'_>) {
        match self {
            Ops::Fast => scan(s),
            Ops::Reference => reference::scan_ref(s),
        }
    }
}

/// Fast `out (R, N) = x (R, K) W (K, N) + b`.
#[inline]
pub fn linear(x: &[f32], rows: usize, l: &Linear, out: &mut [f32]) {
    linear_on(cpu::path(), x, rows, l, out)
}

/// [`linear`] on a given path (the portable one where `path` cannot run here or `l` was not
/// packed); the bf16 product where the path is [`Path::Avx512Bf16`] or [`Path::NeonBf16`] and
/// `l` has bf16 panels.
pub fn linear_on(path: Path, x: &[f32], rows: usize, l: &Linear, out: &mut [f32]) {
    if l.packed.is_empty() {
        return portable::linear(x, rows, l, out);
    }
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if path == Path::Avx512Bf16 && !l.bf16.is_empty() && path.is_available() {
        // SAFETY: the CPU supports AVX-512F and AVX512-BF16 (checked by `is_available`).
        return unsafe { avx512::linear_bf16(x, rows, l, out) };
    }
    #[cfg(all(feature = "std", target_arch = "aarch64"))]
    if path == Path::NeonBf16 && !l.bf16.is_empty() && path.is_available() {
        // SAFETY: the CPU supports NEON and bf16 (checked by `is_available`).
        return unsafe { neon::linear_bf16(x, rows, l, out) };
    }
    dispatch!(path, m => m::linear(x, rows, l, out), portable::linear(x, rows, l, out))
}

/// LayerNorm of each of `rows` rows of width `C`, in place.
#[inline]
pub fn layer_norm(x: &mut [f32], rows: usize, ln: &LayerNorm) {
    layer_norm_on(cpu::path(), x, rows, ln)
}

pub fn layer_norm_on(path: Path, x: &mut [f32], rows: usize, ln: &LayerNorm) {
    dispatch!(path, m => m::layer_norm(x, rows, ln), reference::layer_norm_ref(x, rows, ln))
}

/// Softmax of one row in place, the row maximum subtracted first.
#[inline]
pub fn softmax(row: &mut [f32]) {
    softmax_on(cpu::path(), row)
}

pub fn softmax_on(path: Path, row: &mut [f32]) {
    dispatch!(path, m => m::softmax(row), reference::softmax_ref(row))
}

/// The activation in place.
#[inline]
pub fn activate(x: &mut [f32], act: Activation) {
    activate_on(cpu::path(), x, act)
}

pub fn activate_on(path: Path, x: &mut [f32], act: Activation) {
    dispatch!(path, m => m::activate(x, act), reference::activate_ref(x, act))
}

/// SiLU in place.
#[inline]
pub fn silu_inplace(x: &mut [f32]) {
    silu_inplace_on(cpu::path(), x)
}

pub fn silu_inplace_on(path: Path, x: &mut [f32]) {
    dispatch!(path, m => m::silu_inplace(x), reference::silu_ref(x))
}

/// Softplus in place.
#[inline]
pub fn softplus_inplace(x: &mut [f32]) {
    softplus_inplace_on(cpu::path(), x)
}

pub fn softplus_inplace_on(path: Path, x: &mut [f32]) {
    dispatch!(path, m => m::softplus_inplace(x), reference::softplus_ref(x))
}

/// `y *= silu(z)` elementwise.
#[inline]
pub fn mul_silu(y: &mut [f32], z: &[f32]) {
    mul_silu_on(cpu::path(), y, z)
}

pub fn mul_silu_on(path: Path, y: &mut [f32], z: &[f32]) {
    dispatch!(path, m => m::mul_silu(y, z), reference::mul_silu_ref(y, z))
}

/// `sum_i a_i b_i`.
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    dot_on(cpu::path(), a, b)
}

pub fn dot_on(path: Path, a: &[f32], b: &[f32]) -> f32 {
    dispatch!(path, m => m::dot(a, b), reference::dot_ref(a, b))
}

/// `y += alpha x`.
#[inline]
pub fn axpy(y: &mut [f32], alpha: f32, x: &[f32]) {
    axpy_on(cpu::path(), y, alpha, x)
}

pub fn axpy_on(path: Path, y: &mut [f32], alpha: f32, x: &[f32]) {
    dispatch!(path, m => m::axpy(y, alpha, x), reference::axpy_ref(y, alpha, x))
}

/// `y += w * u` elementwise: one tap of a depthwise convolution.
#[inline]
pub fn mul_add(y: &mut [f32], w: &[f32], u: &[f32]) {
    mul_add_on(cpu::path(), y, w, u)
}

pub fn mul_add_on(path: Path, y: &mut [f32], w: &[f32], u: &[f32]) {
    dispatch!(path, m => m::mul_add(y, w, u), reference::mul_add_ref(y, w, u))
}

/// [`Attend`]: DT's attention for one row and head, in one call (one dispatch per row, not
/// one per key).
#[inline]
pub fn attend(a: Attend<'_>) {
    attend_on(cpu::path(), a)
}

pub fn attend_on(path: Path, a: Attend<'_>) {
    dispatch!(path, m => m::attend(a), reference::attend_ref(a))
}

/// The selective scan (see [`Scan`]).
#[inline]
pub fn scan(s: Scan<'_>) {
    scan_on(cpu::path(), s)
}

pub fn scan_on(path: Path, s: Scan<'_>) {
    dispatch!(path, m => m::scan(s), reference::scan_ref(s))
}

/// `x + y` elementwise into `x`: the residual add, the same in every path.
pub fn add_assign(x: &mut [f32], y: &[f32]) {
    for (a, b) in x.iter_mut().zip(y) {
        *a += b;
    }
}

#[cfg(test)]
mod tests {
    use super::reference::*;
    use super::*;
    use alloc::vec;
    use alloc::vec::Vec;

    fn lcg(seed: &mut u64) -> f32 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    /// `detect()` picks the widest f32 path the CPU has, read here from the CPU's features at
    /// run time (not through `Path::is_available`): AVX-512F where it exists (the Sapphire
    /// Rapids Xeon), AVX2 + FMA where that is the widest, the portable path otherwise; never
    /// AVX512-BF16, which only `set_path` chooses.
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    #[test]
    fn detect_picks_the_widest_path_the_cpu_has() {
        let want = if std::arch::is_x86_feature_detected!("avx512f") {
            Path::Avx512
        } else if std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
        {
            Path::Avx2
        } else {
            Path::Portable
        };
        std::eprintln!("this CPU: {}", want.name());
        assert_eq!(cpu::detect(), want);
    }

    /// On aarch64, `detect()` picks NEON wherever the CPU reports it (every Cortex-A and
    /// Neoverse core; under qemu, every `-cpu` model), read here from the CPU's features.
    #[cfg(all(feature = "std", target_arch = "aarch64"))]
    #[test]
    fn detect_picks_neon_where_the_cpu_has_it() {
        let want = if std::arch::is_aarch64_feature_detected!("neon") {
            Path::Neon
        } else {
            Path::Portable
        };
        std::eprintln!("this CPU: {}", want.name());
        assert_eq!(cpu::detect(), want);
        assert!(cpu::available().any(|p| p == want));
    }

    #[test]
    fn fast_linear_matches_reference() {
        let mut s = 7u64;
        for &(rows, k, n) in &[
            (1, 3, 5),
            (4, 8, 8),
            (5, 9, 40),
            (6, 16, 64),
            (7, 17, 33),
            (8, 128, 512),
            (59, 128, 384),
        ] {
            let l = Linear::new(
                (0..k * n).map(|_| lcg(&mut s)).collect(),
                (0..n).map(|_| lcg(&mut s)).collect(),
                k,
                n,
            );
            let x: Vec<f32> = (0..rows * k).map(|_| lcg(&mut s)).collect();
            let (mut a, mut b) = (vec![0.0; rows * n], vec![0.0; rows * n]);
            linear_ref(&x, rows, &l, &mut a);
            linear(&x, rows, &l, &mut b);
            let worst = a
                .iter()
                .zip(&b)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0, f32::max);
            assert!(worst < 1e-4, "rows {rows} k {k} n {n}: max diff {worst}");
        }
    }

    fn rand_vec(s: &mut u64, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| scale * lcg(s)).collect()
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(p, q)| (p - q).abs())
            // f32::max drops a NaN: count one as an infinite difference
            .fold(
                0.0,
                |m, d| if d.is_nan() { f32::INFINITY } else { m.max(d) },
            )
    }

    /// Every path this CPU has; the test names them so a failure says which.
    fn paths() -> Vec<Path> {
        cpu::available().collect()
    }

    /// The shapes a step uses (1, 3 or 59 rows against 128x128 .. 512x128, DMamba's 256x40 and
    /// 8x256, a head's 128x3) and odd ones: rows not a multiple of the micro-kernel's, columns
    /// not a multiple of a panel or a vector, K of 1.
    #[test]
    fn linear_matches_reference_on_every_path() {
        let mut s = 11u64;
        let shapes = [
            (1, 128, 128),
            (3, 128, 512),
            (59, 128, 384),
            (59, 512, 128),
            (59, 256, 40),
            (1, 8, 256),
            (1, 128, 3),
            (1, 1, 1),
            (2, 1, 33),
            (5, 7, 31),
            (6, 13, 65),
            (7, 17, 97),
            (8, 128, 512),
            (9, 3, 16),
        ];
        for path in paths() {
            for &(rows, k, n) in &shapes {
                let l = Linear::new(rand_vec(&mut s, k * n, 1.0), rand_vec(&mut s, n, 1.0), k, n);
                let x = rand_vec(&mut s, rows * k, 1.0);
                // a sentinel past the output: the kernel must not write beyond rows * n
                let (mut a, mut b) = (vec![0.0; rows * n], vec![7.0; rows * n + 1]);
                linear_ref(&x, rows, &l, &mut a);
                linear_on(path, &x, rows, &l, &mut b);
                let worst = max_diff(&a, &b[..rows * n]);
                let tol = 1e-6 * (k as f32).sqrt() * 4.0;
                assert!(
                    worst < tol,
                    "{path:?} rows {rows} k {k} n {n}: max diff {worst}"
                );
                assert_eq!(
                    b[rows * n],
                    7.0,
                    "{path:?} rows {rows} k {k} n {n}: wrote past"
                );
            }
        }
    }

    /// The bf16 product against its reference on the shapes above (odd `K` leaves a half
    /// pair; 1025 is past what it takes, so the f32 product runs); an f32-stored layer (no
    /// bf16 panels) takes the f32 product, exact to the f32 bound.
    #[test]
    fn bf16_linear_matches_its_reference() {
        let bf16_paths: Vec<Path> = paths()
            .into_iter()
            .filter(|p| p.has_bf16_products())
            .collect();
        if bf16_paths.is_empty() {
            eprintln!("skipped: this CPU has no AVX512-BF16 and no NEON bf16");
            return;
        }
        for path in bf16_paths {
            let mut s = 13u64;
            let mut worst_rel = 0.0f32;
            for &(rows, k, n) in &[
                (1, 128, 128),
                (3, 128, 512),
                (59, 128, 384),
                (59, 512, 128),
                (8, 256, 40),
                (1, 1, 1),
                (5, 7, 31),
                (6, 13, 65),
                (7, 17, 97),
                (9, 3, 16),
                (2, 1025, 17),
            ] {
                let l = Linear::new(rand_vec(&mut s, k * n, 1.0), rand_vec(&mut s, n, 1.0), k, n);
                let lb = l.clone().with_bf16();
                assert_eq!(lb.bf16.is_empty(), k > crate::layers::BF16_K_MAX);
                let x = rand_vec(&mut s, rows * k, 1.0);
                let (mut a, mut b) = (vec![0.0; rows * n], vec![7.0; rows * n + 1]);
                if lb.bf16.is_empty() {
                    linear_ref(&x, rows, &lb, &mut a);
                } else {
                    linear_bf16_ref(&x, rows, &lb, &mut a);
                }
                linear_on(path, &x, rows, &lb, &mut b);
                // f32 sums of k exact products: a few ulps of the sum of magnitudes
                let scale = (k as f32) * 0.25 + 1.0;
                let rel = max_diff(&a, &b[..rows * n]) / scale;
                worst_rel = worst_rel.max(rel);
                assert!(
                    rel < 4e-7,
                    "{path:?} rows {rows} k {k} n {n}: {rel:e} of the scale"
                );
                assert_eq!(
                    b[rows * n],
                    7.0,
                    "{path:?} rows {rows} k {k} n {n}: wrote past"
                );
                // no bf16 panels: the f32 product, as on the path's f32 twin
                linear_on(path, &x, rows, &l, &mut b);
                linear_ref(&x, rows, &l, &mut a);
                assert!(max_diff(&a, &b[..rows * n]) < 1e-6 * (k as f32).sqrt() * 4.0);
            }
            eprintln!("{path:?} bf16 product: worst difference {worst_rel:e} of the scale");
        }
    }

    #[test]
    fn layer_norm_softmax_activations_match_reference_on_every_path() {
        let mut s = 5u64;
        for path in paths() {
            for &(rows, c) in &[(1, 128), (59, 128), (3, 7), (2, 33), (1, 1), (4, 200)] {
                let ln = LayerNorm {
                    w: rand_vec(&mut s, c, 1.0),
                    b: rand_vec(&mut s, c, 1.0),
                    eps: 1e-5,
                };
                let x = rand_vec(&mut s, rows * c, 3.0);
                let (mut a, mut b) = (x.clone(), x.clone());
                layer_norm_ref(&mut a, rows, &ln);
                layer_norm_on(path, &mut b, rows, &ln);
                let worst = max_diff(&a, &b);
                assert!(worst < 1e-5, "{path:?} layer_norm {rows}x{c}: {worst}");
            }
            for n in [1, 2, 7, 16, 17, 31, 59, 150] {
                let x = rand_vec(&mut s, n, 20.0);
                let (mut a, mut b) = (x.clone(), x.clone());
                softmax_ref(&mut a);
                softmax_on(path, &mut b);
                let worst = max_diff(&a, &b);
                assert!(worst < 1e-6, "{path:?} softmax {n}: {worst}");
                let y = rand_vec(&mut s, n, 1.0);
                let d = (dot_on(path, &x, &y) - dot_on(Path::Portable, &x, &y)).abs();
                assert!(d < 1e-4, "{path:?} dot {n}: {d}");
                let (mut a, mut b) = (y.clone(), y.clone());
                axpy_on(Path::Portable, &mut a, 0.3, &x);
                axpy_on(path, &mut b, 0.3, &x);
                assert!(max_diff(&a, &b) < 1e-5, "{path:?} axpy {n}");
                let w = rand_vec(&mut s, n, 1.0);
                let (mut a, mut b) = (y.clone(), y.clone());
                mul_add_ref(&mut a, &w, &x);
                mul_add_on(path, &mut b, &w, &x);
                assert!(max_diff(&a, &b) < 1e-5, "{path:?} mul_add {n}");
            }
            for act in [Activation::Relu, Activation::Gelu, Activation::GeluNew] {
                // -10..10 in fine steps, then a ragged tail
                let x: Vec<f32> = (0..2003).map(|i| -10.0 + i as f32 * 0.01).collect();
                let (mut a, mut b) = (x.clone(), x.clone());
                activate_ref(&mut a, act);
                activate_on(path, &mut b, act);
                let worst = max_diff(&a, &b);
                assert!(worst < 2e-6, "{path:?} {act:?}: {worst}");
            }
            let x: Vec<f32> = (0..1001).map(|i| -30.0 + i as f32 * 0.06).collect();
            let (mut a, mut b) = (x.clone(), x.clone());
            a.iter_mut().for_each(|v| *v = softplus(*v));
            softplus_inplace_on(path, &mut b);
            for ((p, q), v) in a.iter().zip(&b).zip(&x) {
                assert!(
                    (p - q).abs() <= 2e-6 * p.abs().max(1e-6),
                    "{path:?} softplus({v}): {p} vs {q}"
                );
            }
        }
    }

    /// SiLU and the Mamba gate `y *= silu(z)` against their reference twins on every path, over
    /// -30..30 and a ragged tail (the vector loop and the scalar remainder both run).
    #[test]
    fn silu_and_mul_silu_match_reference_on_every_path() {
        let mut s = 17u64;
        let z: Vec<f32> = (0..1003).map(|i| -30.0 + i as f32 * 0.06).collect();
        let mut worst = 0.0f32;
        for path in paths() {
            let (mut a, mut b) = (z.clone(), z.clone());
            silu_ref(&mut a);
            silu_inplace_on(path, &mut b);
            for ((p, q), v) in a.iter().zip(&b).zip(&z) {
                let rel = (p - q).abs() / p.abs().max(1e-6);
                worst = worst.max(rel);
                assert!(rel <= 1e-6, "{path:?} silu({v}): {p} vs {q}");
            }
            let y = rand_vec(&mut s, z.len(), 2.0);
            let (mut a, mut b) = (y.clone(), y.clone());
            mul_silu_ref(&mut a, &z);
            mul_silu_on(path, &mut b, &z);
            for (((p, q), v), w) in a.iter().zip(&b).zip(&z).zip(&y) {
                let rel = (p - q).abs() / p.abs().max(1e-6);
                worst = worst.max(rel);
                assert!(rel <= 1e-6, "{path:?} {w} * silu({v}): {p} vs {q}");
            }
        }
        eprintln!("silu, mul_silu: worst relative difference {worst:e}");
    }

    #[test]
    fn vector_exp_ln_erf_hold_to_libm() {
        #[cfg(all(feature = "std", any(target_arch = "x86_64", target_arch = "aarch64")))]
        for path in paths() {
            // SAFETY: each probe runs only on a path the CPU has.
            let f = |w: u8, v: f32| unsafe {
                match path {
                    #[cfg(target_arch = "x86_64")]
                    Path::Avx512 | Path::Avx512Bf16 => avx512::probe::f(w, v),
                    #[cfg(target_arch = "x86_64")]
                    Path::Avx2 => avx2::probe::f(w, v),
                    #[cfg(target_arch = "aarch64")]
                    Path::Neon | Path::NeonBf16 => neon::probe::f(w, v),
                    _ => f32::NAN,
                }
            };
            if path == Path::Portable {
                continue;
            }
            for i in 0..4000 {
                let v = -87.0 + i as f32 * 0.0437;
                let (e, r) = (f(0, v), libm::expf(v));
                assert!((e - r).abs() <= 3e-7 * r, "{path:?} exp({v}): {e} vs {r}");
                let u = 1e-30 + (i as f32 * 0.37).exp2() * 1e-3;
                let (l, r) = (f(1, u), libm::logf(u));
                assert!(
                    (l - r).abs() <= 3e-7 * r.abs().max(1.0),
                    "{path:?} ln({u}): {l} vs {r}"
                );
                let x = -5.0 + i as f32 * 0.0025;
                let (a, r) = (f(2, x), libm::erff(x));
                assert!((a - r).abs() <= 5e-7, "{path:?} erf({x}): {a} vs {r}");
            }
            assert_eq!(f(0, -1e4), f(0, -87.3), "{path:?}: exp clamps below");
        }
    }

    #[test]
    fn attend_matches_reference_on_every_path() {
        let mut s = 5u64;
        for path in paths() {
            // heads of 1, 2, 4 and 8 vectors (in registers) and others; key counts that leave
            // every remainder of the four-key and two-key loops
            for &(n, d, stride) in &[
                (1, 128, 256),
                (59, 128, 256),
                (60, 128, 256),
                (7, 128, 256),
                (2, 64, 128),
                (3, 32, 64),
                (6, 16, 40),
                (5, 48, 96),
                (17, 33, 70),
                (5, 7, 14),
            ] {
                let q = rand_vec(&mut s, d, 1.0);
                let kv = rand_vec(&mut s, n * stride, 1.0);
                let (mut s1, mut s2) = (vec![0.0; n], vec![0.0; n]);
                let (mut o1, mut o2) = (vec![0.0; d], vec![0.0; d]);
                let op = |scores, out| Attend {
                    q: &q,
                    kv: &kv,
                    stride,
                    k_off: 0,
                    v_off: stride - d,
                    d,
                    n,
                    scale: (d as f32).sqrt(),
                    scores,
                    out,
                };
                attend_ref(op(&mut s1, &mut o1));
                attend_on(path, op(&mut s2, &mut o2));
                let worst = max_diff(&o1, &o2);
                assert!(worst < 1e-5, "{path:?} attend n {n} d {d}: {worst}");
            }
        }
    }

    #[test]
    fn scan_matches_reference_on_every_path() {
        let mut s = 3u64;
        for path in paths() {
            for &(t, e, n, r) in &[
                (59, 256, 16, 8),
                (5, 19, 3, 2),
                (4, 33, 16, 1),
                (1, 8, 1, 1),
            ] {
                let stride = r + 2 * n;
                let delta: Vec<f32> = rand_vec(&mut s, t * e, 1.0)
                    .iter()
                    .map(|v| softplus(*v))
                    .collect();
                let x = rand_vec(&mut s, t * e, 1.0);
                let bc = rand_vec(&mut s, t * stride, 1.0);
                let a_t: Vec<f32> = rand_vec(&mut s, n * e, 1.0)
                    .iter()
                    .map(|v| -libm::expf(2.0 * v))
                    .collect();
                let d = rand_vec(&mut s, e, 1.0);
                let (mut h1, mut h2) = (vec![1.0; n * e], vec![1.0; n * e]);
                let (mut y1, mut y2) = (vec![0.0; t * e], vec![0.0; t * e]);
                let op = |h, y| Scan {
                    t,
                    e,
                    n,
                    delta: &delta,
                    x: &x,
                    bc: &bc[r..],
                    stride,
                    a_t: &a_t,
                    d: &d,
                    h,
                    y,
                };
                scan_ref(op(&mut h1, &mut y1));
                scan_on(path, op(&mut h2, &mut y2));
                let worst = max_diff(&y1, &y2);
                assert!(worst < 1e-5, "{path:?} scan t {t} e {e} n {n}: {worst}");
            }
        }
    }

    #[test]
    fn layer_norm_softmax_and_activations_by_hand() {
        let ln = LayerNorm {
            w: vec![1.0, 2.0],
            b: vec![0.0, 1.0],
            eps: 0.0,
        };
        let mut x = [1.0f32, 3.0];
        layer_norm(&mut x, 1, &ln);
        assert_eq!(x, [-1.0, 3.0]);
        let mut p = [0.0f32, 0.0, f32::ln(2.0)];
        softmax(&mut p);
        assert!((p[0] - 0.25).abs() < 1e-7 && (p[2] - 0.5).abs() < 1e-7);
        assert_eq!(gelu_erf(0.0), 0.0);
        assert!((gelu_erf(1.0) - 0.841_344_7).abs() < 1e-6);
        assert!((gelu_tanh(1.0) - 0.841_192).abs() < 1e-5);
        let mut r = [-1.0f32, 2.0];
        activate(&mut r, Activation::Relu);
        assert_eq!(r, [0.0, 2.0]);
    }
}
