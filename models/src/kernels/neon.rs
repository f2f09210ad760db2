//! aarch64 NEON (Advanced SIMD): 4 lanes, 3 rows by 1 panel (24 accumulators of the 32
//! registers, the panel's 8 weight vectors in the rest) per micro-kernel; the vector helpers,
//! and the shared kernels of `simd.rs` expanded for them. NEON is part of the aarch64 baseline
//! (every Cortex-A and Neoverse core has it); the path is still chosen at run time, through
//! `is_aarch64_feature_detected!`, like the x86 ones. Last, the bf16 matrix product (`BFDOT`,
//! `linear_bf16`) for `Path::NeonBf16`, where the CPU reports `bf16` (Neoverse V1/N2 and later,
//! Cortex-A510/A710 and later; not the Pi 5's A76 nor the Jetson Orin's A78AE).

use core::arch::aarch64::*;

type V = float32x4_t;
const L: usize = 4;
const MR: usize = 3;
const NP: usize = 1;
/// No taller tile: 3 rows of 8 vectors and a panel's 8 hold 32 registers.
const MR_TALL: usize = MR;

#[inline]
#[target_feature(enable = "neon")]
fn splat(x: f32) -> V {
    vdupq_n_f32(x)
}
/// # Safety
/// `p` is valid for reading 4 floats.
#[inline]
#[target_feature(enable = "neon")]
unsafe fn ld(p: *const f32) -> V {
    // SAFETY: the caller's contract.
    unsafe { vld1q_f32(p) }
}
/// # Safety
/// `p` is valid for writing 4 floats.
#[inline]
#[target_feature(enable = "neon")]
unsafe fn st(p: *mut f32, v: V) {
    // SAFETY: the caller's contract.
    unsafe { vst1q_f32(p, v) }
}
#[inline]
#[target_feature(enable = "neon")]
fn add(a: V, b: V) -> V {
    vaddq_f32(a, b)
}
#[inline]
#[target_feature(enable = "neon")]
fn sub(a: V, b: V) -> V {
    vsubq_f32(a, b)
}
#[inline]
#[target_feature(enable = "neon")]
fn mul(a: V, b: V) -> V {
    vmulq_f32(a, b)
}
#[inline]
#[target_feature(enable = "neon")]
fn div(a: V, b: V) -> V {
    vdivq_f32(a, b)
}
#[inline]
#[target_feature(enable = "neon")]
fn max(a: V, b: V) -> V {
    vmaxq_f32(a, b)
}
#[inline]
#[target_feature(enable = "neon")]
fn min(a: V, b: V) -> V {
    vminq_f32(a, b)
}
/// `a b + c`, fused (`FMLA`).
#[inline]
#[target_feature(enable = "neon")]
fn fma(a: V, b: V, c: V) -> V {
    vfmaq_f32(c, a, b)
}
#[inline]
#[target_feature(enable = "neon")]
fn abs(a: V) -> V {
    vabsq_f32(a)
}
#[inline]
#[target_feature(enable = "neon")]
fn hsum(a: V) -> f32 {
    vaddvq_f32(a)
}
#[inline]
#[target_feature(enable = "neon")]
fn hmax(a: V) -> f32 {
    vmaxvq_f32(a)
}
/// To the nearest integer, ties to even (`FRINTN`), as x86's `round` with `TO_NEAREST_INT`.
#[inline]
#[target_feature(enable = "neon")]
fn round(a: V) -> V {
    vrndnq_f32(a)
}
/// `2^n` for integral `n` in `[-126, 127]`.
#[inline]
#[target_feature(enable = "neon")]
fn pow2(n: V) -> V {
    let i = vaddq_s32(vcvtq_s32_f32(n), vdupq_n_s32(127));
    vreinterpretq_f32_s32(vshlq_n_s32::<23>(i))
}
/// `(e, m)` with `x = m 2^e`, `m` in `[0.5, 1)`, for positive normal `x`.
#[inline]
#[target_feature(enable = "neon")]
fn frexp(x: V) -> (V, V) {
    let bits = vreinterpretq_u32_f32(x);
    let e = vsubq_s32(
        vreinterpretq_s32_u32(vshrq_n_u32::<23>(bits)),
        vdupq_n_s32(126),
    );
    let m = vorrq_u32(
        vandq_u32(bits, vdupq_n_u32(0x807f_ffff)),
        vdupq_n_u32(0x3f00_0000),
    );
    (vcvtq_f32_s32(e), vreinterpretq_f32_u32(m))
}
type M = uint32x4_t;
#[inline]
#[target_feature(enable = "neon")]
fn lt(a: V, b: V) -> M {
    vcltq_f32(a, b)
}
/// `m ? x : y` lane by lane.
#[inline]
#[target_feature(enable = "neon")]
fn select(m: M, x: V, y: V) -> V {
    vbslq_f32(m, x, y)
}

super::simd::vector_kernels!("neon");

use crate::layers::BF16_K_MAX;

/// `acc[c] += w[2c] x[0] + w[2c + 1] x[1]`, `w` four columns' bf16 pairs, `x` a bf16 pair in
/// lane 0: one `BFDOT` by element. Inline assembly, as Rust's bf16 NEON intrinsics are not
/// stable; the instruction's own rounding (Arm's `BFDotAdd`: no rounding of the products,
/// denormals flushed) is what `bf16_linear_matches_its_reference` holds to the f64 oracle.
#[inline]
#[target_feature(enable = "neon,bf16")]
fn bfdot(acc: V, w: uint32x4_t, x: uint32x4_t) -> V {
    let mut r = acc;
    // SAFETY: a register-only instruction of the bf16 extension, which this function's
    // target features (checked by the caller's `is_available`) promise.
    unsafe {
        core::arch::asm!(
            "bfdot {r:v}.4s, {w:v}.8h, {x:v}.2h[0]",
            r = inout(vreg) r,
            w = in(vreg) w,
            x = in(vreg) x,
            options(pure, nomem, nostack, preserves_flags)
        );
    }
    r
}

/// `M` rows by one panel of `out = x W + b` with `BFDOT`: each instruction multiplies 4
/// columns by two `K` at once. `xb` holds the rows as bf16 pairs (stride `ldx` pairs), `w` the
/// pair panel, `bias` the f32 panel whose first row is the bias.
///
/// # Safety
/// The CPU supports NEON and bf16; the pointers hold `M` rows of `kp` pairs, a panel of `kp`
/// pair rows of `NR` and an f32 panel, and `out` `M` rows of `ncols.min(NR)` floats.
#[inline]
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "neon,bf16")]
unsafe fn micro_bf16<const R: usize>(
    xb: *const u32,
    ldx: usize,
    kp: usize,
    w: *const u32,
    bias: *const f32,
    out: *mut f32,
    ldo: usize,
    ncols: usize,
) {
    // SAFETY: every offset is inside the extents the caller guarantees.
    unsafe {
        let mut acc = bias_tile::<R, 1>(bias, 0);
        for kk in 0..kp {
            let mut wv = [vdupq_n_u32(0); NV];
            for (v, wvv) in wv.iter_mut().enumerate() {
                *wvv = vld1q_u32(w.add(kk * NR + v * L));
            }
            for (m, row) in acc.iter_mut().enumerate() {
                let xv = vdupq_n_u32(*xb.add(m * ldx + kk));
                for j in 0..NV {
                    row[j] = bfdot(row[j], wv[j], xv);
                }
            }
        }
        store_tile::<R, 1>(&acc, out, ldo, ncols);
    }
}

/// Row `x` (`k` floats) as bf16, round to nearest even, two to a `u32` (the lower `K`
/// first), zero-padded to `dst.len()` pairs.
fn to_bf16_pairs(x: &[f32], dst: &mut [u32]) {
    assert!(dst.len() * 2 >= x.len());
    let bf = |i: usize| {
        x.get(i)
            .map_or(0, |&v| u32::from(half::bf16::from_f32(v).to_bits()))
    };
    for (q, d) in dst.iter_mut().enumerate() {
        *d = bf(2 * q) | (bf(2 * q + 1) << 16);
    }
}

/// `out (R, N) = x (R, K) W (K, N) + b` with the bf16 pair panels (`Linear::bf16`): the
/// rows are rounded to bf16 once per call, products are exact and sums f32.
///
/// # Safety
/// The CPU supports NEON and bf16.
#[target_feature(enable = "neon,bf16")]
pub unsafe fn linear_bf16(x: &[f32], rows: usize, l: &Linear, out: &mut [f32]) {
    let (k, n) = (l.n_in, l.n_out);
    let (kp, panels) = (k.div_ceil(2), n.div_ceil(NR));
    let (ps, ps2) = ((k + 1) * NR, kp * NR);
    assert!(k <= BF16_K_MAX && x.len() >= rows * k && out.len() >= rows * n);
    assert!(l.packed.len() >= panels * ps && l.bf16.len() >= panels * ps2);
    let mut xb = [0u32; MR * BF16_K_MAX / 2];
    let (wp, bp, op) = (l.bf16.as_ptr(), l.packed.as_ptr(), out.as_mut_ptr());
    let mut r = 0;
    while r < rows {
        let mt = (rows - r).min(MR);
        for m in 0..mt {
            to_bf16_pairs(
                &x[(r + m) * k..(r + m + 1) * k],
                &mut xb[m * kp..(m + 1) * kp],
            );
        }
        let xp = xb.as_ptr();
        for p in 0..panels {
            let ncols = n - p * NR;
            // SAFETY: rows r..r+mt of out, the converted rows in xb and panel p are in bounds
            // (asserted above); the CPU supports the features (the caller's contract).
            unsafe {
                let (w, b, o) = (wp.add(p * ps2), bp.add(p * ps), op.add(r * n + p * NR));
                match mt {
                    1 => micro_bf16::<1>(xp, kp, kp, w, b, o, n, ncols),
                    2 => micro_bf16::<2>(xp, kp, kp, w, b, o, n, ncols),
                    _ => micro_bf16::<3>(xp, kp, kp, w, b, o, n, ncols),
                }
            }
        }
        r += mt;
    }
}
