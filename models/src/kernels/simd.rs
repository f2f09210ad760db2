//! The vector kernels, written once over a few per-path vector helpers and expanded per ISA
//! (the `vector_kernels!` macro): in `avx512.rs` and `avx2.rs` on x86-64, in `neon.rs` on
//! aarch64, every function compiled with that path's `#[target_feature]`. A macro rather than
//! generics over a vector trait: each function must carry its path's target features itself, or
//! the intrinsics it calls are not inlined. Callers go through `kernels` (mod.rs), which checks
//! the path with `crate::cpu` first; each function here is `unsafe` only because of that
//! requirement.
//!
//! What the expanding module provides: `V` (the vector), `M` (a lane mask), `L` lanes, the
//! micro-kernel tile `MR` rows by `NP` panels and a taller `MR_TALL`, and `splat`, `ld`, `st`,
//! `add`, `sub`, `mul`, `div`, `max`, `min`, `fma`, `abs`, `hsum`, `hmax`, `round`, `pow2`,
//! `frexp`, `lt`, `select`. A micro-kernel holds at most 8 vectors per row (`NP * NR / L <= 8`).
//!
//! Matrix products read the weights packed at load (`Linear::packed`, `layers::pack`): column
//! panels of `NR` = 32 floats, each `(1 + K, 32)`, the bias first, zero-padded past `N`. A
//! micro-kernel keeps `MR` rows by `NP` panels of outputs in registers while it walks `K` once.
//!
//! Transcendentals: `exp` is Cephes' `expf` (range reduction by `ln 2` in two parts and a
//! degree-5 polynomial, about 1 ulp), `ln` Cephes' `logf`, `erf` Abramowitz-Stegun 7.1.26
//! (absolute error 1.5e-7 by the formula, under 5e-7 in float32); tests hold each to libm.
//!
//! In order: element helpers, transcendentals, the elementwise kernels (`activate`,
//! `silu_inplace`, `softplus_inplace`, `mul_silu`), `dot` and `axpy`, `attend`, `mul_add`,
//! `softmax`, `layer_norm`, the matrix product (`micro`, `bias_tile`, `store_tile`, `linear`),
//! `scan`.

macro_rules! vector_kernels {
    ($feat:literal) => {
        use crate::kernels::reference::{Attend, Scan};
        use crate::layers::{LayerNorm, Linear, NR};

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
                *a *= crate::kernels::reference::silu(b);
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
        pub unsafe fn attend(a: Attend<'_>) {
            let Attend {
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
        pub unsafe fn scan(s: Scan<'_>) {
            let Scan {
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

pub(super) use vector_kernels;
