//! The layers the kernels compute, as they are kept in memory: [`Linear`] (with its weights
//! packed once, at load, for the SIMD matrix products) and [`LayerNorm`]. A leaf: it imports
//! nothing else of this crate, so the kernels, the shared blocks (`nn`) and every architecture
//! can all depend on it.
//!
//! All matrices are kept `[in, out]` row-major so that one kernel serves every layer (`nn::Vb`
//! transposes `nn.Linear` weights once, at load).

use alloc::vec::Vec;

/// Columns per packed weight panel of the SIMD matrix products.
pub const NR: usize = 32;

/// Widest `K` the bf16 products (AVX512-BF16, NEON `BFDOT`) take (its converted rows live on the stack); wider
/// layers keep the f32 product.
pub const BF16_K_MAX: usize = 1024;

/// `y = x W + b` with `W` `[in, out]`.
#[derive(Debug, Clone)]
pub struct Linear {
    pub w: Vec<f32>, // (in, out)
    pub b: Vec<f32>, // (out)
    pub n_in: usize,
    pub n_out: usize,
    /// `W` and `b` in the SIMD kernels' panel layout ([`pack`]), made once here; empty where no
    /// SIMD path can run (no_std, other targets).
    pub packed: Vec<f32>,
    /// `W` as bf16 pair panels ([`pack_bf16`]) for the AVX512-BF16 product: made only for
    /// layers stored as bf16 (where rounding `W` to bf16 loses nothing), loaded on that path,
    /// with `K` up to [`BF16_K_MAX`]; empty otherwise.
    pub bf16: Vec<u32>,
}

impl Linear {
    /// A layer from `w (in, out)` and `b (out)`, packed for the SIMD kernels.
    pub fn new(w: Vec<f32>, b: Vec<f32>, n_in: usize, n_out: usize) -> Linear {
        assert!(w.len() == n_in * n_out && b.len() == n_out);
        #[cfg(all(feature = "std", any(target_arch = "x86_64", target_arch = "aarch64")))]
        let packed = pack(&w, &b, n_in, n_out);
        #[cfg(not(all(feature = "std", any(target_arch = "x86_64", target_arch = "aarch64"))))]
        let packed = Vec::new();
        Linear {
            w,
            b,
            n_in,
            n_out,
            packed,
            bf16: Vec::new(),
        }
    }

    /// Also pack `W` for the bf16 product (a no-op where no SIMD path can run, or `K` is wider
    /// than it takes).
    pub fn with_bf16(self) -> Linear {
        #[cfg(all(feature = "std", any(target_arch = "x86_64", target_arch = "aarch64")))]
        if self.n_in <= BF16_K_MAX {
            let bf16 = pack_bf16(&self.w, self.n_in, self.n_out);
            return Linear { bf16, ..self };
        }
        self
    }

    /// Output columns `from..to` as a layer of their own (the query and key/value parts of a
    /// fused `c_attn`): each output is computed exactly as in the whole layer.
    pub fn columns(&self, from: usize, to: usize) -> Linear {
        let n = to - from;
        let mut w = Vec::with_capacity(self.n_in * n);
        for row in self.w.chunks_exact(self.n_out) {
            w.extend_from_slice(&row[from..to]);
        }
        let l = Linear::new(w, self.b[from..to].to_vec(), self.n_in, n);
        if self.bf16.is_empty() {
            l
        } else {
            l.with_bf16()
        }
    }
}

/// LayerNorm over the last axis: `(x - mean) / sqrt(var + eps) * w + b`, biased variance.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    pub w: Vec<f32>,
    pub b: Vec<f32>,
    pub eps: f32,
}

/// `w (K, N)` row-major and `b (N)` into panels of [`NR`] columns: `(ceil(N/32), 1 + K, 32)`,
/// the bias first, zero-padded past `N`.
pub fn pack(w: &[f32], b: &[f32], k: usize, n: usize) -> Vec<f32> {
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

/// `w (K, N)` row-major into bf16 pair panels for the AVX512-BF16 product:
/// `(ceil(N/32), ceil(K/2), 32)` `u32`s, each the bf16 (round to nearest even) of `W[2p, j]` in
/// its low half and `W[2p + 1, j]` in its high half, zero past `K` and `N`. The bias stays in
/// the f32 panels of [`pack`].
pub fn pack_bf16(w: &[f32], k: usize, n: usize) -> Vec<u32> {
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
