//! x86-64 kernels for AVX-512F and AVX2 + FMA, written once (the `kernels!` macro) over a few
//! per-path vector helpers and expanded in [`avx512`] and [`avx2`], every function compiled with
//! that path's `#[target_feature]`. Callers go through `crate::kernels`, which checks the path
//! with `crate::cpu` first; each function here is `unsafe` only because of that requirement.
//!
//! Matrix products read the weights packed at load (`Linear::packed`): column panels of
//! [`NR`] = 32 floats, each `(1 + K, 32)`, the bias first, zero-padded past `N`. A micro-kernel
//! keeps `MR` rows by `NP` panels of outputs in registers while it walks `K` once.
//!
//! Transcendentals: `exp` is Cephes' `expf` (range reduction by `ln 2` in two parts and a
//! degree-5 polynomial, about 1 ulp), `ln` Cephes' `logf`, `erf` Abramowitz-Stegun 7.1.26
//! (absolute error 1.5e-7 by the formula, under 5e-7 in float32); tests hold each to libm.

/// Columns per packed weight panel.
pub const NR: usize = 32;

/// `w (K, N)` row-major and `b (N)` into panels of [`NR`] columns: `(ceil(N/32), 1 + K, 32)`.
pub fn pack(w: &[f32], b: &[f32], k: usize, n: usize) -> alloc::vec::Vec<f32> {
    let panels = n.div_ceil(NR);
    let mut p = alloc::vec![0.0f32; panels * (k + 1) * NR];
    for pi in 0..panels {
        let base = pi * (k + 1) * NR;
        for c in 0..NR.min(n - pi * NR) {
            let j = pi * NR + c;
            p[base + c] = b[j];
            for i in 0..k {
                p[base + (i + 1) * NR + c] = w[i * n + j];
            }
        }
    }
    p
}

/// `w (K, N)` row-major into bf16 pair panels for `avx512::linear_bf16`:
/// `(ceil(N/32), ceil(K/2), 32)` `u32`s, each the bf16 (round to nearest even) of `W[2p, j]` in
/// its low half and `W[2p + 1, j]` in its high half, zero past `K` and `N`. The bias stays in
/// the f32 panels of [`pack`].
pub fn pack_bf16(w: &[f32], k: usize, n: usize) -> alloc::vec::Vec<u32> {
    let (panels, kp) = (n.div_ceil(NR), k.div_ceil(2));
    let bf = |i: usize, j: usize| -> u32 {
        if i < k {
            u32::from(half::bf16::from_f32(w[i * n + j]).to_bits())
        } else {
            0
        }
    };
    let mut p = alloc::vec![0u32; panels * kp * NR];
    for pi in 0..panels {
        for c in 0..NR.min(n - pi * NR) {
            let j = pi * NR + c;
            for q in 0..kp {
                p[(pi * kp + q) * NR + c] = bf(2 * q, j) | (bf(2 * q + 1, j) << 16);
            }
        }
    }
    p
}

macro_rules! kernels {
    ($feat:literal) => {
        use crate::nn::{LayerNorm, Linear};
        use crate::simd::NR;

        /// Vectors per packed panel.
        const NV: usize = NR / L;

        #[inline]
        #[target_feature(enable = $feat)]
        fn ldv(s: &[f32]) -> V {
            assert!(s.len() >= L);
            // SAFETY: `s` holds at least `L` floats (checked above).
            unsafe { ld(s.as_ptr()) }
        }

        #[inline]
        #[target_feature(enable = $feat)]
        fn stv(s: &mut [f32], v: V) {
            assert!(s.len() >= L);
            // SAFETY: `s` holds at least `L` writable floats (checked above).
            unsafe { st(s.as_mut_ptr(), v) }
        }

        /// `e^x`, Cephes `expf`; inputs clamped to `[-87.3, 88.3]` so `2^n` stays normal (below,
        /// the result is 1e-38 where libm gives a denormal or 0).
        ///
        /// # Safety
        /// The CPU supports this module's target features.
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn exp(x: V) -> V {
            let x = min(max(x, splat(-87.3)), splat(88.3));
            let n = round(mul(x, splat(core::f32::consts::LOG2_E)));
            let r = fma(n, splat(-0.693_359_4), x);
            let r = fma(n, splat(2.121_944_4e-4), r);
            let mut p = splat(1.987_569_1e-4);
            p = fma(p, r, splat(1.398_199_9e-3));
            p = fma(p, r, splat(8.333_452e-3));
            p = fma(p, r, splat(4.166_579_6e-2));
            p = fma(p, r, splat(1.666_666_5e-1));
            p = fma(p, r, splat(0.5));
            let y = fma(mul(p, r), r, add(r, splat(1.0)));
            mul(y, pow2(n))
        }

        /// `ln x` for positive normal `x`, Cephes `logf`.
        ///
        /// # Safety
        /// The CPU supports this module's target features.
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn ln(x: V) -> V {
            let (e, m) = frexp(x); // x = m 2^e, m in [0.5, 1)
            let small = lt(m, splat(core::f32::consts::FRAC_1_SQRT_2));
            let e = select(small, sub(e, splat(1.0)), e);
            let m = select(small, sub(add(m, m), splat(1.0)), sub(m, splat(1.0)));
            let z = mul(m, m);
            let mut y = splat(7.037_683_6e-2);
            for c in [
                -1.151_461e-1,
                1.167_699_9e-1,
                -1.242_014_1e-1,
                1.424_932_3e-1,
                -1.666_805_8e-1,
                2.000_071_4e-1,
                -2.499_999_4e-1,
                3.333_333e-1,
            ] {
                y = fma(y, m, splat(c));
            }
            let y = mul(mul(y, m), z);
            let y = fma(e, splat(-2.121_944_4e-4), y);
            let y = fma(z, splat(-0.5), y);
            fma(e, splat(0.693_359_4), add(m, y))
        }

        #[inline]
        #[target_feature(enable = $feat)]
        fn erf(x: V) -> V {
            let ax = abs(x);
            let t = div(splat(1.0), fma(ax, splat(0.327_591_1), splat(1.0)));
            let mut p = splat(1.061_405_4);
            for c in [-1.453_152, 1.421_413_7, -0.284_496_72, 0.254_829_6] {
                p = fma(p, t, splat(c));
            }
            p = mul(p, t);
            let e = exp(mul(sub(splat(0.0), ax), ax));
            let r = sub(splat(1.0), mul(p, e));
            select(lt(x, splat(0.0)), sub(splat(0.0), r), r)
        }

        #[inline]
        #[target_feature(enable = $feat)]
        fn gelu_erf(x: V) -> V {
            let half = mul(splat(0.5), x);
            fma(
                half,
                erf(mul(x, splat(core::f32::consts::FRAC_1_SQRT_2))),
                half,
            )
        }

        /// `tanh y = 1 - 2 / (e^{2y} + 1)`.
        #[inline]
        #[target_feature(enable = $feat)]
        fn tanh(y: V) -> V {
            let e = exp(add(y, y));
            sub(splat(1.0), div(splat(2.0), add(e, splat(1.0))))
        }

        #[inline]
        #[target_feature(enable = $feat)]
        fn gelu_tanh(x: V) -> V {
            let x3 = mul(mul(x, x), x);
            let inner = mul(splat(0.797_884_6), fma(x3, splat(0.044715), x));
            let half = mul(splat(0.5), x);
            fma(half, tanh(inner), half)
        }

        #[inline]
        #[target_feature(enable = $feat)]
        fn silu(x: V) -> V {
            div(x, add(splat(1.0), exp(sub(splat(0.0), x))))
        }

        /// torch's softplus (threshold 20): `log1p(e^v)`, with `log1p(u) = ln(w) u / (w - 1)`,
        /// `w = 1 + u` (Kahan), exact to rounding where `u` is tiny.
        #[inline]
        #[target_feature(enable = $feat)]
        fn softplus(v: V) -> V {
            let u = exp(v);
            let w = add(u, splat(1.0));
            let wm1 = sub(w, splat(1.0));
            let tiny = lt(wm1, splat(f32::MIN_POSITIVE));
            let l = mul(ln(w), div(u, select(tiny, splat(1.0), wm1)));
            let l = select(tiny, u, l);
            select(lt(splat(20.0), v), v, l)
        }

        /// `f` over `x` in place, the tail through a padded copy so every value takes the same
        /// formula.
        #[inline]
        #[target_feature(enable = $feat)]
        fn map(x: &mut [f32], f: impl Fn(V) -> V) {
            let mut ch = x.chunks_exact_mut(L);
            for c in &mut ch {
                stv(c, f(ldv(c)));
            }
            let rest = ch.into_remainder();
            if !rest.is_empty() {
                let mut tmp = [0.0f32; L];
                tmp[..rest.len()].copy_from_slice(rest);
                let v = f(ldv(&tmp));
                stv(&mut tmp, v);
                let n = rest.len();
                rest.copy_from_slice(&tmp[..n]);
            }
        }

        /// ReLU, GELU (erf) or GELU (tanh) in place.
        ///
        /// # Safety
        /// The CPU supports this module's target features.
        #[target_feature(enable = $feat)]
        pub unsafe fn activate(x: &mut [f32], act: crate::format::Activation) {
            use crate::format::Activation;
            match act {
                Activation::Relu => map(x, |v| max(v, splat(0.0))),
                Activation::Gelu => map(x, |v| gelu_erf(v)),
                Activation::GeluNew => map(x, |v| gelu_tanh(v)),
            }
        }

        /// SiLU in place.
        ///
        /// # Safety
        /// The CPU supports this module's target features.
        #[target_feature(enable = $feat)]
        pub unsafe fn silu_inplace(x: &mut [f32]) {
            map(x, |v| silu(v))
        }

        /// Softplus in place.
        ///
        /// # Safety
        /// The CPU supports this module's target features.
        #[target_feature(enable = $feat)]
        pub unsafe fn softplus_inplace(x: &mut [f32]) {
            map(x, |v| softplus(v))
        }

        /// `y *= silu(z)`.
        ///
        /// # Safety
        /// The CPU supports this module's target features.
        #[target_feature(enable = $feat)]
        pub unsafe fn mul_silu(y: &mut [f32], z: &[f32]) {
            let n = y.len().min(z.len());
            let (mut yc, mut zc) = (y[..n].chunks_exact_mut(L), z[..n].chunks_exact(L));
            for (a, b) in (&mut yc).zip(&mut zc) {
                stv(a, mul(ldv(a), silu(ldv(b))));
            }
            for (a, &b) in yc.into_remainder().iter_mut().zip(zc.remainder()) {
                *a *= crate::kernels::silu(b);
            }
        }

        /// `sum_i a_i b_i`.
        ///
        /// # Safety
        /// The CPU supports this module's target features.
        #[target_feature(enable = $feat)]
        pub unsafe fn dot(a: &[f32], b: &[f32]) -> f32 {
            let n = a.len().min(b.len());
            let (mut ac, mut bc) = (a[..n].chunks_exact(L), b[..n].chunks_exact(L));
            let (mut s0, mut s1) = (splat(0.0), splat(0.0));
            loop {
                match (ac.next(), bc.next(), ac.next(), bc.next()) {
                    (Some(a0), Some(b0), Some(a1), Some(b1)) => {
                        s0 = fma(ldv(a0), ldv(b0), s0);
                        s1 = fma(ldv(a1), ldv(b1), s1);
                    }
                    (Some(a0), Some(b0), _, _) => {
                        s0 = fma(ldv(a0), ldv(b0), s0);
                        break;
                    }
                    _ => break,
                }
            }
            let tail: f32 = a[n / L * L..n]
                .iter()
                .zip(&b[n / L * L..n])
                .map(|(x, y)| x * y)
                .sum();
            hsum(add(s0, s1)) + tail
        }

        /// `y += alpha x`.
        ///
        /// # Safety
        /// The CPU supports this module's target features.
        #[target_feature(enable = $feat)]
        pub unsafe fn axpy(y: &mut [f32], alpha: f32, x: &[f32]) {
            let n = y.len().min(x.len());
            let av = splat(alpha);
            let (mut yc, mut xc) = (y[..n].chunks_exact_mut(L), x[..n].chunks_exact(L));
            for (a, b) in (&mut yc).zip(&mut xc) {
                stv(a, fma(av, ldv(b), ldv(a)));
            }
            for (a, &b) in yc.into_remainder().iter_mut().zip(xc.remainder()) {
                *a += alpha * b;
            }
        }

        /// One query row's attention (see `kernels::Attend`): the dot products, softmax and
        /// weighted sum of this module, in one call.
        ///
        /// # Safety
        /// The CPU supports this module's target features.
        #[target_feature(enable = $feat)]
        pub unsafe fn attend(a: crate::kernels::Attend<'_>) {
            let crate::kernels::Attend {
                q,
                kv,
                stride,
                k_off,
                v_off,
                d,
                n,
                scale,
                scores,
                out,
            } = a;
            let sc = &mut scores[..n];
            let out = &mut out[..d];
            let (k, v) = (&kv[k_off..], &kv[v_off..]);
            assert!(n == 0 || k.len().min(v.len()) >= (n - 1) * stride + d);
            // SAFETY: the callees need this function's target features, which it has; the
            // keys and values they read are in bounds (asserted above).
            unsafe {
                match (d % L, d / L) {
                    (0, 1) => attend_regs::<1>(q, k, v, stride, scale, sc, out),
                    (0, 2) => attend_regs::<2>(q, k, v, stride, scale, sc, out),
                    (0, 4) => attend_regs::<4>(q, k, v, stride, scale, sc, out),
                    (0, 8) => attend_regs::<8>(q, k, v, stride, scale, sc, out),
                    (0, 16) => attend_regs::<16>(q, k, v, stride, scale, sc, out),
                    _ => {
                        for (j, w) in sc.iter_mut().enumerate() {
                            *w = dot(&q[..d], &k[j * stride..][..d]) / scale;
                        }
                        softmax(sc);
                        out.fill(0.0);
                        for (j, &p) in sc.iter().enumerate() {
                            axpy(out, p, &v[j * stride..][..d]);
                        }
                    }
                }
            }
        }

        /// [`attend`] for a head of `W` vectors, query and sums in registers (AVX2's 16 for a
        /// head of 128 spill some to the stack, still ahead of the generic loop). Scores: four keys
        /// at a time, four independent chains of fma then one horizontal sum per key. Weighted
        /// sum: even and odd keys in two sets of accumulators, added at the end.
        ///
        /// # Safety
        /// The CPU supports this module's target features; `q` holds `W L` floats, `k` and `v`
        /// `(sc.len() - 1) stride + W L`, `out` `W L`.
        #[inline]
        #[target_feature(enable = $feat)]
        unsafe fn attend_regs<const W: usize>(
            q: &[f32],
            k: &[f32],
            v: &[f32],
            stride: usize,
            scale: f32,
            sc: &mut [f32],
            out: &mut [f32],
        ) {
            // SAFETY: every read is inside the extents the caller guarantees.
            unsafe {
                let (kp, vp) = (k.as_ptr(), v.as_ptr());
                let mut qv = [splat(0.0); W];
                for (i, x) in qv.iter_mut().enumerate() {
                    *x = ldv(&q[i * L..]);
                }
                let mut keys = sc.chunks_exact_mut(4);
                let mut j = 0;
                for w in &mut keys {
                    let mut a = [splat(0.0); 4];
                    for (i, &qi) in qv.iter().enumerate() {
                        for (u, au) in a.iter_mut().enumerate() {
                            *au = fma(qi, ld(kp.add((j + u) * stride + i * L)), *au);
                        }
                    }
                    for (wu, au) in w.iter_mut().zip(a) {
                        *wu = hsum(au) / scale;
                    }
                    j += 4;
                }
                for w in keys.into_remainder() {
                    let mut a = splat(0.0);
                    for (i, &qi) in qv.iter().enumerate() {
                        a = fma(qi, ld(kp.add(j * stride + i * L)), a);
                    }
                    *w = hsum(a) / scale;
                    j += 1;
                }
                softmax(sc);
                let (mut even, mut odd) = ([splat(0.0); W], [splat(0.0); W]);
                let mut pairs = sc.chunks_exact(2);
                let mut j = 0;
                for p in &mut pairs {
                    let (p0, p1) = (splat(p[0]), splat(p[1]));
                    for i in 0..W {
                        even[i] = fma(p0, ld(vp.add(j * stride + i * L)), even[i]);
                        odd[i] = fma(p1, ld(vp.add((j + 1) * stride + i * L)), odd[i]);
                    }
                    j += 2;
                }
                if let [p] = pairs.remainder() {
                    let p0 = splat(*p);
                    for (i, e) in even.iter_mut().enumerate() {
                        *e = fma(p0, ld(vp.add(j * stride + i * L)), *e);
                    }
                }
                for i in 0..W {
                    stv(&mut out[i * L..], add(even[i], odd[i]));
                }
            }
        }

        /// `y += w * u` elementwise (one fused multiply-add per element): a convolution tap.
        ///
        /// # Safety
        /// The CPU supports this module's target features.
        #[target_feature(enable = $feat)]
        pub unsafe fn mul_add(y: &mut [f32], w: &[f32], u: &[f32]) {
            let n = y.len().min(w.len()).min(u.len());
            let (mut yc, mut wc, mut uc) = (
                y[..n].chunks_exact_mut(L),
                w[..n].chunks_exact(L),
                u[..n].chunks_exact(L),
            );
            for ((a, b), c) in (&mut yc).zip(&mut wc).zip(&mut uc) {
                stv(a, fma(ldv(b), ldv(c), ldv(a)));
            }
            let rest = yc
                .into_remainder()
                .iter_mut()
                .zip(wc.remainder())
                .zip(uc.remainder());
            for ((a, &b), &c) in rest {
                *a = b.mul_add(c, *a);
            }
        }

        /// Softmax of one row in place.
        ///
        /// # Safety
        /// The CPU supports this module's target features.
        #[target_feature(enable = $feat)]
        pub unsafe fn softmax(row: &mut [f32]) {
            let mut m = splat(f32::NEG_INFINITY);
            let mut ch = row.chunks_exact(L);
            for c in &mut ch {
                m = max(m, ldv(c));
            }
            let mx = ch.remainder().iter().copied().fold(hmax(m), f32::max);
            let mv = splat(mx);
            let mut s = splat(0.0);
            let mut ch = row.chunks_exact_mut(L);
            for c in &mut ch {
                let e = exp(sub(ldv(c), mv));
                s = add(s, e);
                stv(c, e);
            }
            let rest = ch.into_remainder();
            let mut sum = hsum(s);
            if !rest.is_empty() {
                let mut tmp = [mx; L];
                tmp[..rest.len()].copy_from_slice(rest);
                let v = exp(sub(ldv(&tmp), mv));
                stv(&mut tmp, v);
                let n = rest.len();
                rest.copy_from_slice(&tmp[..n]);
                sum += rest.iter().sum::<f32>();
            }
            let inv = splat(sum);
            let mut ch = row.chunks_exact_mut(L);
            for c in &mut ch {
                stv(c, div(ldv(c), inv));
            }
            ch.into_remainder().iter_mut().for_each(|v| *v /= sum);
        }

        /// LayerNorm of `rows` rows of width `C` in place.
        ///
        /// # Safety
        /// The CPU supports this module's target features.
        #[target_feature(enable = $feat)]
        pub unsafe fn layer_norm(x: &mut [f32], rows: usize, ln: &LayerNorm) {
            let c = ln.w.len();
            let cv = c / L * L;
            for row in x[..rows * c].chunks_exact_mut(c) {
                let mut s = splat(0.0);
                for ch in row[..cv].chunks_exact(L) {
                    s = add(s, ldv(ch));
                }
                let mean = (hsum(s) + row[cv..].iter().sum::<f32>()) / c as f32;
                let mv = splat(mean);
                let mut q = splat(0.0);
                for ch in row[..cv].chunks_exact(L) {
                    let d = sub(ldv(ch), mv);
                    q = fma(d, d, q);
                }
                let tail: f32 = row[cv..].iter().map(|v| (v - mean) * (v - mean)).sum();
                let var = (hsum(q) + tail) / c as f32;
                // std's sqrt, VEX-encoded here: libm's is an inline-asm legacy-SSE `sqrtss`,
                // and mixing it into AVX-512 code stalled every row (3/4 of this kernel's time)
                let inv = 1.0 / (var + ln.eps).sqrt();
                let iv = splat(inv);
                let (w, b) = (&ln.w[..c], &ln.b[..c]);
                for ((ch, wc), bc) in row[..cv]
                    .chunks_exact_mut(L)
                    .zip(w.chunks_exact(L))
                    .zip(b.chunks_exact(L))
                {
                    let y = mul(mul(sub(ldv(ch), mv), iv), ldv(wc));
                    stv(ch, add(y, ldv(bc)));
                }
                for ((v, wv), bv) in row[cv..].iter_mut().zip(&w[cv..]).zip(&b[cv..]) {
                    *v = (*v - mean) * inv * wv + bv;
                }
            }
        }

        /// `M` rows by `P` panels of outputs. `x` points at the first row (stride `ldx`), `w` at
        /// the first panel (stride `ps` floats between panels), `out` at the first output
        /// (stride `ldo`); `ncols` outputs are valid from the first panel's first column.
        ///
        /// # Safety
        /// The CPU supports this module's target features; `x` holds `M` rows of `k`, `w`
        /// `P` panels of `(k + 1) NR`, `out` `M` rows of `ncols.min(P NR)` writable floats.
        #[inline]
        #[allow(clippy::too_many_arguments)]
        #[target_feature(enable = $feat)]
        unsafe fn micro<const M: usize, const P: usize>(
            x: *const f32,
            ldx: usize,
            k: usize,
            w: *const f32,
            ps: usize,
            out: *mut f32,
            ldo: usize,
            ncols: usize,
        ) {
            // SAFETY: every offset is inside the extents the caller guarantees.
            unsafe {
                let mut acc = bias_tile::<{ M }, P>(w, ps);
                for kk in 0..k {
                    let mut wv = [splat(0.0); 8];
                    for pp in 0..P {
                        for v in 0..NV {
                            wv[pp * NV + v] = ld(w.add(pp * ps + (kk + 1) * NR + v * L));
                        }
                    }
                    for (m, row) in acc.iter_mut().enumerate() {
                        let xb = splat(*x.add(m * ldx + kk));
                        for j in 0..P * NV {
                            row[j] = fma(xb, wv[j], row[j]);
                        }
                    }
                }
                store_tile::<{ M }, P>(&acc, out, ldo, ncols);
            }
        }

        /// `M` rows by `P` panels of accumulators (each row starting with panel 0's `NV`
        /// vectors, the bias loaded) from the first panel of `w` (stride `ps`).
        ///
        /// # Safety
        /// The CPU supports this module's target features; `w` holds `P` panels of `ps` floats.
        #[inline]
        #[target_feature(enable = $feat)]
        unsafe fn bias_tile<const M: usize, const P: usize>(
            w: *const f32,
            ps: usize,
        ) -> [[V; 8]; M] {
            let mut acc = [[splat(0.0); 8]; M];
            for row in acc.iter_mut() {
                for pp in 0..P {
                    for v in 0..NV {
                        // SAFETY: panel `pp` is in bounds (the caller's contract).
                        row[pp * NV + v] = unsafe { ld(w.add(pp * ps + v * L)) };
                    }
                }
            }
            acc
        }

        /// Store `M` rows by `P` panels of accumulators at `out` (row stride `ldo`), `ncols`
        /// of them valid from the first panel's first column.
        ///
        /// # Safety
        /// The CPU supports this module's target features; `out` holds `M` rows of
        /// `ncols.min(P NR)` writable floats.
        #[inline]
        #[target_feature(enable = $feat)]
        unsafe fn store_tile<const M: usize, const P: usize>(
            acc: &[[V; 8]; M],
            out: *mut f32,
            ldo: usize,
            ncols: usize,
        ) {
            // SAFETY: every offset is inside the extents the caller guarantees.
            unsafe {
                for (m, row) in acc.iter().enumerate() {
                    for pp in 0..P {
                        let cols = ncols.saturating_sub(pp * NR).min(NR);
                        let o = out.add(m * ldo + pp * NR);
                        if cols == NR {
                            for v in 0..NV {
                                st(o.add(v * L), row[pp * NV + v]);
                            }
                        } else {
                            let mut tmp = [0.0f32; NR];
                            for v in 0..NV {
                                st(tmp.as_mut_ptr().add(v * L), row[pp * NV + v]);
                            }
                            core::ptr::copy_nonoverlapping(tmp.as_ptr(), o, cols);
                        }
                    }
                }
            }
        }

        /// `out (R, N) = x (R, K) W (K, N) + b` from the packed panels.
        ///
        /// # Safety
        /// The CPU supports this module's target features.
        #[target_feature(enable = $feat)]
        pub unsafe fn linear(x: &[f32], rows: usize, l: &Linear, out: &mut [f32]) {
            let (k, n) = (l.n_in, l.n_out);
            let panels = n.div_ceil(NR);
            let ps = (k + 1) * NR;
            assert!(x.len() >= rows * k && out.len() >= rows * n && l.packed.len() >= panels * ps);
            let (xp, wp, op) = (x.as_ptr(), l.packed.as_ptr(), out.as_mut_ptr());
            let mut r = 0;
            while r < rows {
                if MR_TALL > MR && rows - r > MR {
                    let mt = (rows - r).min(MR_TALL);
                    for p in 0..panels {
                        let ncols = n - p * NR;
                        // SAFETY: rows r..r+mt of x and out and panel p are in bounds (asserted
                        // above); the CPU supports the features (the caller's contract).
                        unsafe {
                            let (xr, w, o) =
                                (xp.add(r * k), wp.add(p * ps), op.add(r * n + p * NR));
                            match mt {
                                5 => micro::<5, 1>(xr, k, k, w, ps, o, n, ncols),
                                6 => micro::<6, 1>(xr, k, k, w, ps, o, n, ncols),
                                7 => micro::<7, 1>(xr, k, k, w, ps, o, n, ncols),
                                _ => micro::<8, 1>(xr, k, k, w, ps, o, n, ncols),
                            }
                        }
                    }
                    r += mt;
                    continue;
                }
                let mr = (rows - r).min(MR);
                let mut p = 0;
                while p < panels {
                    let np = (panels - p).min(NP);
                    let ncols = n - p * NR;
                    // SAFETY: rows r..r+mr of x and out and panels p..p+np are in bounds
                    // (asserted above); the CPU supports the features (the caller's contract).
                    unsafe {
                        let (xr, w, o) = (xp.add(r * k), wp.add(p * ps), op.add(r * n + p * NR));
                        match (mr, np) {
                            (1, 1) => micro::<1, 1>(xr, k, k, w, ps, o, n, ncols),
                            (2, 1) => micro::<2, 1>(xr, k, k, w, ps, o, n, ncols),
                            (3, 1) => micro::<3, 1>(xr, k, k, w, ps, o, n, ncols),
                            (4, 1) => micro::<4, 1>(xr, k, k, w, ps, o, n, ncols),
                            (1, _) => micro::<1, 2>(xr, k, k, w, ps, o, n, ncols),
                            (2, _) => micro::<2, 2>(xr, k, k, w, ps, o, n, ncols),
                            (3, _) => micro::<3, 2>(xr, k, k, w, ps, o, n, ncols),
                            _ => micro::<4, 2>(xr, k, k, w, ps, o, n, ncols),
                        }
                    }
                    p += np;
                }
                r += mr;
            }
        }

        /// DMamba's selective scan from the state in `h`, vectorised over channels:
        /// `h_l = exp(delta_l A) h_{l-1} + delta_l B_l x_l`, `y_l = C_l h_l + D x_l`.
        /// `a_t` and `h` are `(N, E)`; `bc` holds, per token, `B (N)` then `C (N)` at
        /// `bc[p * stride..]`.
        ///
        /// # Safety
        /// The CPU supports this module's target features.
        #[target_feature(enable = $feat)]
        pub unsafe fn scan(s: crate::kernels::Scan<'_>) {
            let crate::kernels::Scan {
                t,
                e,
                n,
                delta,
                x,
                bc,
                stride,
                a_t,
                d,
                h,
                y,
            } = s;
            let ev = e / L * L;
            for p in 0..t {
                let (bv, cv) = (&bc[p * stride..][..n], &bc[p * stride + n..][..n]);
                let (dp, xp) = (&delta[p * e..(p + 1) * e], &x[p * e..(p + 1) * e]);
                let yp = &mut y[p * e..(p + 1) * e];
                for ch in (0..ev).step_by(L) {
                    let (dl, xl) = (ldv(&dp[ch..]), ldv(&xp[ch..]));
                    let dx = mul(dl, xl);
                    let mut acc = splat(0.0);
                    for j in 0..n {
                        let hj = &mut h[j * e + ch..j * e + ch + L];
                        let da = exp(mul(dl, ldv(&a_t[j * e + ch..])));
                        let hn = fma(da, ldv(hj), mul(dx, splat(bv[j])));
                        stv(hj, hn);
                        acc = fma(hn, splat(cv[j]), acc);
                    }
                    stv(&mut yp[ch..], fma(ldv(&d[ch..]), xl, acc));
                }
                for ch in ev..e {
                    let (dl, xl) = (dp[ch], xp[ch]);
                    let mut acc = 0.0f32;
                    for j in 0..n {
                        let hj = &mut h[j * e + ch];
                        *hj = libm::expf(dl * a_t[j * e + ch]) * *hj + dl * bv[j] * xl;
                        acc += *hj * cv[j];
                    }
                    yp[ch] = acc + d[ch] * xl;
                }
            }
        }

        #[cfg(test)]
        pub(crate) mod probe {
            use super::*;
            /// The vector `exp`, `ln`, `erf` of one value (lane 0), for tests.
            ///
            /// # Safety
            /// The CPU supports this module's target features.
            #[target_feature(enable = $feat)]
            pub unsafe fn f(which: u8, v: f32) -> f32 {
                let mut o = [0.0f32; L];
                let x = splat(v);
                let r = match which {
                    0 => exp(x),
                    1 => ln(x),
                    2 => erf(x),
                    3 => softplus(x),
                    _ => tanh(x),
                };
                stv(&mut o, r);
                o[0]
            }
        }
    };
}

/// AVX-512F: 16 lanes, 4 rows by 2 panels (16 accumulators) per micro-kernel.
pub mod avx512 {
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

    kernels!("avx512f");

    /// Widest `K` the bf16 product takes (its converted rows live on the stack); wider layers
    /// keep the f32 product.
    pub const BF16_K_MAX: usize = 1024;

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
}

/// AVX2 + FMA: 8 lanes, 3 rows by 1 panel (12 accumulators) per micro-kernel.
pub mod avx2 {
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

    kernels!("avx2,fma");
}
