//! AVX2 + FMA: 8 lanes, 3 rows by 1 panel (12 accumulators) per micro-kernel; the vector
//! helpers and the shared kernels of `simd.rs` expanded for them.

use core::arch::x86_64::*;

type V = __m256;
const L: usize = 8;
const MR: usize = 3;
const NP: usize = 1;
/// No taller tile: 3 rows of 4 vectors already hold 12 of the 16 registers.
const MR_TALL: usize = MR;

#[inline]
#[target_feature(enable = "avx2,fma")]
fn splat(x: f32) -> V {
    _mm256_set1_ps(x)
}
/// # Safety
/// `p` is valid for reading 8 floats.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn ld(p: *const f32) -> V {
    // SAFETY: the caller's contract.
    unsafe { _mm256_loadu_ps(p) }
}
/// # Safety
/// `p` is valid for writing 8 floats.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn st(p: *mut f32, v: V) {
    // SAFETY: the caller's contract.
    unsafe { _mm256_storeu_ps(p, v) }
}
#[inline]
#[target_feature(enable = "avx2,fma")]
fn add(a: V, b: V) -> V {
    _mm256_add_ps(a, b)
}
#[inline]
#[target_feature(enable = "avx2,fma")]
fn sub(a: V, b: V) -> V {
    _mm256_sub_ps(a, b)
}
#[inline]
#[target_feature(enable = "avx2,fma")]
fn mul(a: V, b: V) -> V {
    _mm256_mul_ps(a, b)
}
#[inline]
#[target_feature(enable = "avx2,fma")]
fn div(a: V, b: V) -> V {
    _mm256_div_ps(a, b)
}
#[inline]
#[target_feature(enable = "avx2,fma")]
fn max(a: V, b: V) -> V {
    _mm256_max_ps(a, b)
}
#[inline]
#[target_feature(enable = "avx2,fma")]
fn min(a: V, b: V) -> V {
    _mm256_min_ps(a, b)
}
/// `a b + c`.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn fma(a: V, b: V, c: V) -> V {
    _mm256_fmadd_ps(a, b, c)
}
#[inline]
#[target_feature(enable = "avx2,fma")]
fn abs(a: V) -> V {
    _mm256_and_ps(a, _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff)))
}
#[inline]
#[target_feature(enable = "avx2,fma")]
fn hsum(a: V) -> f32 {
    let s = _mm_add_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps::<1>(a));
    let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps::<0x55>(s, s)))
}
#[inline]
#[target_feature(enable = "avx2,fma")]
fn hmax(a: V) -> f32 {
    let s = _mm_max_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps::<1>(a));
    let s = _mm_max_ps(s, _mm_movehl_ps(s, s));
    _mm_cvtss_f32(_mm_max_ss(s, _mm_shuffle_ps::<0x55>(s, s)))
}
#[inline]
#[target_feature(enable = "avx2,fma")]
fn round(a: V) -> V {
    _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(a)
}
/// `2^n` for integral `n` in `[-126, 127]`.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn pow2(n: V) -> V {
    let i = _mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127));
    _mm256_castsi256_ps(_mm256_slli_epi32::<23>(i))
}
/// `(e, m)` with `x = m 2^e`, `m` in `[0.5, 1)`, for positive normal `x`.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn frexp(x: V) -> (V, V) {
    let bits = _mm256_castps_si256(x);
    let e = _mm256_sub_epi32(_mm256_srli_epi32::<23>(bits), _mm256_set1_epi32(126));
    let m = _mm256_or_si256(
        _mm256_and_si256(bits, _mm256_set1_epi32(0x807f_ffff_u32 as i32)),
        _mm256_set1_epi32(0x3f00_0000),
    );
    (_mm256_cvtepi32_ps(e), _mm256_castsi256_ps(m))
}
type M = __m256;
#[inline]
#[target_feature(enable = "avx2,fma")]
fn lt(a: V, b: V) -> M {
    _mm256_cmp_ps::<_CMP_LT_OQ>(a, b)
}
/// `m ? x : y` lane by lane.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn select(m: M, x: V, y: V) -> V {
    _mm256_blendv_ps(y, x, m)
}

super::simd::vector_kernels!("avx2,fma");
