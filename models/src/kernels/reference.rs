//! The plain twin of every kernel: the oracle the fast paths are tested against, and what
//! `Ops::Reference` (so `Model::predict_reference`) runs. Plain loops in the order the
//! definitions read, no unsafe code. The operand structs of the multi-input kernels
//! ([`Attend`], [`Scan`]) live here with the definition they are the operands of.
#![forbid(unsafe_code)]

use crate::format::Activation;
use crate::layers::{LayerNorm, Linear};

/// Reference `out (R, N) = x (R, K) W (K, N) + b`, one dot product per output.
pub fn linear_ref(x: &[f32], rows: usize, l: &Linear, out: &mut [f32]) {
    let (k, n) = (l.n_in, l.n_out);
    for r in 0..rows {
        for j in 0..n {
            let mut acc = 0.0f32;
            for i in 0..k {
                acc += x[r * k + i] * l.w[i * n + j];
            }
            out[r * n + j] = l.b[j] + acc;
        }
    }
}

/// Reference for the bf16 product of `Path::Avx512Bf16`: `x` and `W` rounded to bf16 (round
/// to nearest even), the exact products summed in f64, then the bias added.
pub fn linear_bf16_ref(x: &[f32], rows: usize, l: &Linear, out: &mut [f32]) {
    let (k, n) = (l.n_in, l.n_out);
    let bf = |v: f32| f64::from(half::bf16::from_f32(v).to_f32());
    for r in 0..rows {
        for j in 0..n {
            let acc: f64 = (0..k).map(|i| bf(x[r * k + i]) * bf(l.w[i * n + j])).sum();
            out[r * n + j] = (f64::from(l.b[j]) + acc) as f32;
        }
    }
}

/// Reference LayerNorm of each of `rows` rows of width `C`, in place.
pub fn layer_norm_ref(x: &mut [f32], rows: usize, ln: &LayerNorm) {
    let c = ln.w.len();
    for row in x[..rows * c].chunks_exact_mut(c) {
        let mean = row.iter().sum::<f32>() / c as f32;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / c as f32;
        let inv = 1.0 / libm::sqrtf(var + ln.eps);
        for ((v, w), b) in row.iter_mut().zip(&ln.w).zip(&ln.b) {
            *v = (*v - mean) * inv * w + b;
        }
    }
}

/// Reference softmax of one row in place, the row maximum subtracted first.
pub fn softmax_ref(row: &mut [f32]) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0f32;
    for v in row.iter_mut() {
        *v = libm::expf(*v - max);
        sum += *v;
    }
    for v in row.iter_mut() {
        *v /= sum;
    }
}

/// Reference activation in place.
pub fn activate_ref(x: &mut [f32], act: Activation) {
    match act {
        Activation::Relu => x.iter_mut().for_each(|v| *v = v.max(0.0)),
        Activation::Gelu => x.iter_mut().for_each(|v| *v = gelu_erf(*v)),
        Activation::GeluNew => x.iter_mut().for_each(|v| *v = gelu_tanh(*v)),
    }
}

/// `0.5 x (1 + erf(x / sqrt 2))`, torch's exact GELU.
pub fn gelu_erf(x: f32) -> f32 {
    0.5 * x * (1.0 + libm::erff(x * core::f32::consts::FRAC_1_SQRT_2))
}

/// `0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3)))`, HF `gelu_new`.
pub fn gelu_tanh(x: f32) -> f32 {
    const C: f32 = 0.797_884_6; // sqrt(2 / pi)
    0.5 * x * (1.0 + libm::tanhf(C * (x + 0.044715 * x * x * x)))
}

/// `x sigmoid(x)`.
pub fn silu(v: f32) -> f32 {
    v / (1.0 + libm::expf(-v))
}

/// torch's softplus (beta 1, threshold 20).
pub fn softplus(v: f32) -> f32 {
    if v > 20.0 {
        v
    } else {
        libm::log1pf(libm::expf(v))
    }
}

/// Reference SiLU in place.
pub fn silu_ref(x: &mut [f32]) {
    x.iter_mut().for_each(|v| *v = silu(*v));
}

/// Reference softplus in place.
pub fn softplus_ref(x: &mut [f32]) {
    x.iter_mut().for_each(|v| *v = softplus(*v));
}

/// Reference `y *= silu(z)` elementwise: Mamba's gate.
pub fn mul_silu_ref(y: &mut [f32], z: &[f32]) {
    y.iter_mut().zip(z).for_each(|(a, &b)| *a *= silu(b));
}

/// Reference `sum_i a_i b_i`.
pub fn dot_ref(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Reference `y += alpha x`.
pub fn axpy_ref(y: &mut [f32], alpha: f32, x: &[f32]) {
    y.iter_mut().zip(x).for_each(|(o, &v)| *o += alpha * v);
}

/// Reference `y += w * u` elementwise: one tap of a depthwise convolution.
pub fn mul_add_ref(y: &mut [f32], w: &[f32], u: &[f32]) {
    for ((o, &wv), &uv) in y.iter_mut().zip(w).zip(u) {
        *o += wv * uv;
    }
}

/// One query row's attention over the first `n` key/value rows of `kv`: `scores_j = q . k_j /
/// scale`, a softmax, then `out = sum_j p_j v_j`. Row `j`'s key starts at `kv[j * stride + k_off]`
/// and its value at `kv[j * stride + v_off]`, both `d` wide; `scores` holds at least `n`.
#[derive(Debug)]
pub struct Attend<'a> {
    pub q: &'a [f32],
    pub kv: &'a [f32],
    pub stride: usize,
    pub k_off: usize,
    pub v_off: usize,
    pub d: usize,
    pub n: usize,
    pub scale: f32,
    pub scores: &'a mut [f32],
    pub out: &'a mut [f32],
}

/// Reference [`Attend`]: one plain dot product per key, the reference softmax, one plain
/// weighted sum per value.
pub fn attend_ref(a: Attend<'_>) {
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
    for (j, w) in sc.iter_mut().enumerate() {
        let k = &kv[j * stride + k_off..][..d];
        *w = q[..d].iter().zip(k).map(|(x, y)| x * y).sum::<f32>() / scale;
    }
    softmax_ref(sc);
    let out = &mut out[..d];
    out.fill(0.0);
    for (j, &p) in sc.iter().enumerate() {
        let v = &kv[j * stride + v_off..][..d];
        out.iter_mut().zip(v).for_each(|(o, &x)| *o += p * x);
    }
}

/// The operands of DMamba's selective scan over `t` tokens, `e` channels, state size `n`.
#[derive(Debug)]
pub struct Scan<'a> {
    pub t: usize,
    pub e: usize,
    pub n: usize,
    pub delta: &'a [f32], // (T, E)
    pub x: &'a [f32],     // (T, E)
    /// per token, `B (N)` then `C (N)` at `bc[p * stride..]`
    pub bc: &'a [f32],
    pub stride: usize,
    pub a_t: &'a [f32], // (N, E) = -exp(A_log) transposed
    pub d: &'a [f32],   // (E)
    /// `(N, E)`: the state before the first token on entry (zero for a fresh window), after the
    /// last on return, so a window can be scanned in pieces.
    pub h: &'a mut [f32],
    pub y: &'a mut [f32], // (T, E)
}

/// Reference selective scan from the state in `h`: `h_l = exp(delta_l A) h_{l-1} + delta_l B_l x_l`,
/// `y_l = C_l h_l + D x_l`, one channel and one state at a time.
pub fn scan_ref(s: Scan<'_>) {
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
    for p in 0..t {
        let (bv, cv) = (&bc[p * stride..][..n], &bc[p * stride + n..][..n]);
        for ch in 0..e {
            let (dl, xl) = (delta[p * e + ch], x[p * e + ch]);
            let mut acc = 0.0f32;
            for j in 0..n {
                let hj = &mut h[j * e + ch];
                *hj = libm::expf(dl * a_t[j * e + ch]) * *hj + dl * bv[j] * xl;
                acc += *hj * cv[j];
            }
            y[p * e + ch] = acc + d[ch] * xl;
        }
    }
}
