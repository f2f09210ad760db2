//! AVX-512F: 16 lanes, 4 rows by 2 panels (16 accumulators) per micro-kernel; the vector
//! helpers, the shared kernels of `simd.rs` expanded for them, and the AVX512-BF16 matrix
//! product (`vdpbf16ps`, `linear_bf16`), which only this path has.

use core::arch::x86_64::*;

type V = __m512;
const L: usize = 16;
const MR: usize = 4;
const NP: usize = 2;
/// Five to eight rows go through one panel at a time (up to 16 accumulators), so a panel
/// is read once for eight rows rather than twice.
const MR_TALL: usize = 8;

#[inline]
#[target_feature(enable = "avx512f")]
fn splat(x: f32) -> V {
    _mm512_set1_ps(x)
}
/// # Safety
/// `p` is valid for reading 16 floats.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn ld(p: *const f32) -> V {
    // SAFETY: the caller's contract.
    unsafe { _mm512_loadu_ps(p) }
}
/// # Safety
/// `p` is valid for writing 16 floats.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn st(p: *mut f32, v: V) {
    // SAFETY: the caller's contract.
    unsafe { _mm512_storeu_ps(p, v) }
}
#[inline]
#[target_feature(enable = "avx512f")]
fn add(a: V, b: V) -> V {
    _mm512_add_ps(a, b)
}
#[inline]
#[target_feature(enable = "avx512f")]
fn sub(a: V, b: V) -> V {
    _mm512_sub_ps(a, b)
}
#[inline]
#[target_feature(enable = "avx512f")]
fn mul(a: V, b: V) -> V {
    _mm512_mul_ps(a, b)
}
#[inline]
#[target_feature(enable = "avx512f")]
fn div(a: V, b: V) -> V {
    _mm512_div_ps(a, b)
}
#[inline]
#[target_feature(enable = "avx512f")]
fn max(a: V, b: V) -> V {
    _mm512_max_ps(a, b)
}
#[inline]
#[target_feature(enable = "avx512f")]
fn min(a: V, b: V) -> V {
    _mm512_min_ps(a, b)
}
/// `a b + c`.
#[inline]
#[target_feature(enable = "avx512f")]
fn fma(a: V, b: V, c: V) -> V {
    _mm512_fmadd_ps(a, b, c)
}
#[inline]
#[target_feature(enable = "avx512f")]
fn abs(a: V) -> V {
    _mm512_abs_ps(a)
}
#[inline]
#[target_feature(enable = "avx512f")]
fn hsum(a: V) -> f32 {
    _mm512_reduce_add_ps(a)
}
#[inline]
#[target_feature(enable = "avx512f")]
fn hmax(a: V) -> f32 {
    _mm512_reduce_max_ps(a)
}
#[inline]
#[target_feature(enable = "avx512f")]
fn round(a: V) -> V {
    _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(a)
}
/// `2^n` for integral `n` in `[-126, 127]`.
#[inline]
#[target_feature(enable = "avx512f")]
fn pow2(n: V) -> V {
    let i = _mm512_add_epi32(_mm512_cvtps_epi32(n), _mm512_set1_epi32(127));
    _mm512_castsi512_ps(_mm512_slli_epi32::<23>(i))
}
/// `(e, m)` with `x = m 2^e`, `m` in `[0.5, 1)`, for positive normal `x`.
#[inline]
#[target_feature(enable = "avx512f")]
fn frexp(x: V) -> (V, V) {
    let bits = _mm512_castps_si512(x);
    let e = _mm512_sub_epi32(_mm512_srli_epi32::<23>(bits), _mm512_set1_epi32(126));
    let m = _mm512_or_si512(
        _mm512_and_si512(bits, _mm512_set1_epi32(0x807f_ffff_u32 as i32)),
        _mm512_set1_epi32(0x3f00_0000),
    );
    (_mm512_cvtepi32_ps(e), _mm512_castsi512_ps(m))
}
type M = __mmask16;
#[inline]
#[target_feature(enable = "avx512f")]
fn lt(a: V, b: V) -> M {
    _mm512_cmp_ps_mask::<_CMP_LT_OQ>(a, b)
}
/// `m ? x : y` lane by lane.
#[inline]
#[target_feature(enable = "avx512f")]
fn select(m: M, x: V, y: V) -> V {
    _mm512_mask_blend_ps(m, y, x)
}

super::simd::vector_kernels!("avx512f");

use crate::layers::BF16_K_MAX;

/// 32 bf16 values seen as 16 pairs.
#[inline]
#[target_feature(enable = "avx512f,avx512bf16")]
fn bh(v: __m512i) -> __m512bh {
    // SAFETY: both are 64 plain bytes.
    unsafe { core::mem::transmute::<__m512i, __m512bh>(v) }
}

/// `M` rows by `P` panels of `out = x W + b` with `vdpbf16ps`: each instruction multiplies
/// 16 columns by two `K` at once. `xb` holds the rows as bf16 pairs (stride `ldx` pairs),
/// `w` the pair panels (stride `ps2` pairs), `bias` the f32 panels whose first row is the
/// bias (stride `ps`).
///
/// # Safety
/// The CPU supports AVX-512F and AVX512-BF16; the pointers hold the extents above for `M`
/// rows, `P` panels and `kp` pairs, and `out` `M` rows of `ncols.min(P NR)` floats.
#[inline]
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn micro_bf16<const R: usize, const P: usize>(
    xb: *const u32,
    ldx: usize,
    kp: usize,
    w: *const u32,
    ps2: usize,
    bias: *const f32,
    ps: usize,
    out: *mut f32,
    ldo: usize,
    ncols: usize,
) {
    // SAFETY: every offset is inside the extents the caller guarantees.
    unsafe {
        let mut acc = bias_tile::<R, P>(bias, ps);
        for kk in 0..kp {
            let mut wv = [bh(_mm512_setzero_si512()); 4];
            for pp in 0..P {
                for v in 0..NV {
                    let p = w.add(pp * ps2 + kk * NR + v * L);
                    wv[pp * NV + v] = bh(_mm512_loadu_si512(p.cast()));
                }
            }
            for (m, row) in acc.iter_mut().enumerate() {
                let xv = bh(_mm512_set1_epi32(*xb.add(m * ldx + kk) as i32));
                for j in 0..P * NV {
                    row[j] = _mm512_dpbf16_ps(row[j], xv, wv[j]);
                }
            }
        }
        store_tile::<R, P>(&acc, out, ldo, ncols);
    }
}

/// Row `x` (`k` floats) as bf16, round to nearest even, two to a `u32` (the lower `K`
/// first), zero-padded to `dst.len()` pairs.
#[target_feature(enable = "avx512f,avx512bf16")]
fn to_bf16_pairs(x: &[f32], dst: &mut [u32]) {
    let k = x.len();
    assert!(dst.len() * 2 >= k);
    for (i, d) in dst.chunks_mut(NR / 2).enumerate() {
        let from = i * NR;
        let mut tmp = [0.0f32; NR];
        let src: &[f32] = if from + NR <= k {
            &x[from..from + NR]
        } else {
            let m = k.saturating_sub(from);
            tmp[..m].copy_from_slice(&x[from..from + m]);
            &tmp
        };
        // SAFETY: `src` holds NR = 32 floats; the 32 bf16 results are stored to a local.
        let pairs: [u32; NR / 2] = unsafe {
            let lo = _mm512_loadu_ps(src.as_ptr());
            let hi = _mm512_loadu_ps(src.as_ptr().add(L));
            core::mem::transmute::<__m512bh, [u32; NR / 2]>(_mm512_cvtne2ps_pbh(hi, lo))
        };
        d.copy_from_slice(&pairs[..d.len()]);
    }
}

/// `out (R, N) = x (R, K) W (K, N) + b` with the bf16 pair panels (`Linear::bf16`): the
/// rows are rounded to bf16 once per call, products are exact and sums f32.
///
/// # Safety
/// The CPU supports AVX-512F and AVX512-BF16.
#[target_feature(enable = "avx512f,avx512bf16")]
pub unsafe fn linear_bf16(x: &[f32], rows: usize, l: &Linear, out: &mut [f32]) {
    let (k, n) = (l.n_in, l.n_out);
    let (kp, panels) = (k.div_ceil(2), n.div_ceil(NR));
    let (ps, ps2) = ((k + 1) * NR, kp * NR);
    assert!(k <= BF16_K_MAX && x.len() >= rows * k && out.len() >= rows * n);
    assert!(l.packed.len() >= panels * ps && l.bf16.len() >= panels * ps2);
    let mut xb = [0u32; MR_TALL * BF16_K_MAX / 2];
    let (wp, bp, op) = (l.bf16.as_ptr(), l.packed.as_ptr(), out.as_mut_ptr());
    let mut r = 0;
    while r < rows {
        let mt = (rows - r).min(MR_TALL);
        for m in 0..mt {
            to_bf16_pairs(
                &x[(r + m) * k..(r + m + 1) * k],
                &mut xb[m * kp..(m + 1) * kp],
            );
        }
        let xp = xb.as_ptr();
        // five to eight rows: one panel at a time; up to four: two
        let step = if mt > MR { 1 } else { NP };
        let mut p = 0;
        while p < panels {
            let ncols = n - p * NR;
            // SAFETY: rows r..r+mt of out, the converted rows in xb and panels p..p+step
            // (or the last) are in bounds (asserted above); the CPU supports the features.
            unsafe {
                let (w, b, o) = (wp.add(p * ps2), bp.add(p * ps), op.add(r * n + p * NR));
                let two = step == 2 && p + 1 < panels;
                match (mt, two) {
                    (1, false) => micro_bf16::<1, 1>(xp, kp, kp, w, ps2, b, ps, o, n, ncols),
                    (2, false) => micro_bf16::<2, 1>(xp, kp, kp, w, ps2, b, ps, o, n, ncols),
                    (3, false) => micro_bf16::<3, 1>(xp, kp, kp, w, ps2, b, ps, o, n, ncols),
                    (4, false) => micro_bf16::<4, 1>(xp, kp, kp, w, ps2, b, ps, o, n, ncols),
                    (5, _) => micro_bf16::<5, 1>(xp, kp, kp, w, ps2, b, ps, o, n, ncols),
                    (6, _) => micro_bf16::<6, 1>(xp, kp, kp, w, ps2, b, ps, o, n, ncols),
                    (7, _) => micro_bf16::<7, 1>(xp, kp, kp, w, ps2, b, ps, o, n, ncols),
                    (8, _) => micro_bf16::<8, 1>(xp, kp, kp, w, ps2, b, ps, o, n, ncols),
                    (1, true) => micro_bf16::<1, 2>(xp, kp, kp, w, ps2, b, ps, o, n, ncols),
                    (2, true) => micro_bf16::<2, 2>(xp, kp, kp, w, ps2, b, ps, o, n, ncols),
                    (3, true) => micro_bf16::<3, 2>(xp, kp, kp, w, ps2, b, ps, o, n, ncols),
                    _ => micro_bf16::<4, 2>(xp, kp, kp, w, ps2, b, ps, o, n, ncols),
                }
                p += if two { 2 } else { 1 };
            }
        }
        r += mt;
    }
}
