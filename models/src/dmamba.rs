//! Decision Mamba (Ota, 2024, Toshihiro-Ota/decision-mamba `gym/`, model_type `dmamba`) and
//! CEDMamba, the same network conditioned on a distribution-to-go histogram row.
//!
//! Blocks: `x += Mamba(LN(x))`, `x += W_2 gelu(W_1 LN_2(x))`. Mamba is the mamba-ssm 1.2 block:
//! `x, z = split(W_in u)`, a causal depthwise conv (width 4) and SiLU on `x`,
//! `(dt, B, C) = W_x x`, `delta = softplus(W_dt dt + b)`, the selective scan
//! `h_l = exp(delta_l A) h_{l-1} + delta_l B_l x_l`, `y_l = C_l h_l + D x_l`, and
//! `W_out (y * silu(z))`, with `A = -exp(A_log)`. Computed with the sequential scan, as the
//! reference's CPU path (its CUDA kernel agrees to about 1e-6 relative).
//!
//! Why there is no streaming step: the reference recomputes its whole padded K-step window from
//! a zero SSM state at every env step. When the window slides, the oldest step leaves it, and
//! every later token's state `h_l = sum_j (prod_{i=j+1..l} exp(delta_i A)) delta_j B_j x_j`
//! loses the terms of the tokens that left. Those terms cannot be subtracted exactly: their
//! decay products are data-dependent, they are mixed through the next layer's input projection
//! and nonlinearities, and removing them by division amplifies rounding without bound as the
//! decays approach zero. Unlike DC's convolutions the receptive field is the whole window, so
//! each step runs the window again.

use alloc::vec;
use alloc::vec::Vec;

use cedm_runtime::Context;

use crate::Common;
use crate::format::{Activation, LoadError, PolicyFile};
use crate::kernels::{
    Scan, activate, add_assign, layer_norm, layer_norm_to, linear, linear_row, mul_silu, scan,
    silu_inplace, softplus_inplace,
};
use crate::nn::{DepthwiseConv, LayerNorm, Linear, TokenEmbedding, Vb};

#[derive(Debug, Clone)]
struct Block {
    norm_mamba: LayerNorm,
    in_proj: Linear,     // (C, 2E), no bias
    conv: DepthwiseConv, // (4, E)
    x_proj: Linear,      // (E, R + 2N), no bias
    dt_proj: Linear,     // (R, E)
    a_t: Vec<f32>,       // (N, E) = -exp(A_log), transposed so the scan runs over channels
    d: Vec<f32>,         // (E)
    out_proj: Linear,    // (E, C), no bias
    ln_2: LayerNorm,
    fc1: Linear, // (C, inner)
    fc2: Linear, // (inner, C)
}

/// An immutable DMamba/CEDMamba.
#[derive(Debug)]
pub struct Dmamba {
    common: Common,
    hidden: usize,
    inner: usize,
    e: usize,
    n: usize,
    r: usize,
    context_len: usize,
    embed: TokenEmbedding,
    blocks: Vec<Block>,
    ln_f: LayerNorm,
    predict_action: Linear,
}

/// Per-episode buffers of a [`Dmamba`], sized for `3K` tokens.
#[derive(Debug)]
pub struct DmambaScratch {
    x: Vec<f32>,     // (T, C)
    u: Vec<f32>,     // (T, C)
    xz: Vec<f32>,    // (T, 2E)
    xc: Vec<f32>,    // (T, E)
    xdbl: Vec<f32>,  // (T, R + 2N)
    delta: Vec<f32>, // (T, E)
    y: Vec<f32>,     // (T, E)
    h: Vec<f32>,     // (N, E)
    m: Vec<f32>,     // (T, inner)
    o: Vec<f32>,     // (T, C)
}

impl DmambaScratch {
    /// Bytes of the buffers on the heap (`Vec` capacities).
    pub fn heap_bytes(&self) -> usize {
        [
            &self.x,
            &self.u,
            &self.xz,
            &self.xc,
            &self.xdbl,
            &self.delta,
            &self.y,
            &self.h,
            &self.m,
            &self.o,
        ]
        .iter()
        .map(|v| v.capacity() * size_of::<f32>())
        .sum()
    }
}

impl Dmamba {
    pub fn new(common: Common, file: &PolicyFile<'_>) -> Result<Dmamba, LoadError> {
        let c = &common.config;
        let (h, s, a) = (c.hidden_size, c.state_dim, c.act_dim);
        let cond = if c.arch.is_histogram() {
            c.n_bins.unwrap_or(1)
        } else {
            1
        };
        let (e, n, r, dconv) = (
            c.d_inner.unwrap_or(2 * h),
            c.d_state.unwrap_or(16),
            c.dt_rank.unwrap_or(h.div_ceil(16)),
            c.d_conv.unwrap_or(4),
        );
        let vb = Vb::root(file);
        let tf = vb.pp("transformer");
        let tf = tf.vb();
        let mut blocks = Vec::with_capacity(c.n_layer);
        for i in 0..c.n_layer {
            let scope = tf.pp(&alloc::format!("h.{i}"));
            let b = scope.vb();
            let mm = b.pp("mamba");
            let m = mm.vb();
            let a_log = m.get("A_log", &[e, n])?;
            blocks.push(Block {
                norm_mamba: b.layer_norm("norm_mamba", h)?,
                in_proj: m.linear_no_bias("in_proj", h, 2 * e)?,
                conv: m.depthwise_conv("conv1d", e, dconv)?,
                x_proj: m.linear_no_bias("x_proj", e, r + 2 * n)?,
                dt_proj: m.linear("dt_proj", r, e)?,
                a_t: (0..n * e)
                    .map(|i| -libm::expf(a_log[(i % e) * n + i / e]))
                    .collect(),
                d: m.get("D", &[e])?,
                out_proj: m.linear_no_bias("out_proj", e, h)?,
                ln_2: b.layer_norm("ln_2", h)?,
                fc1: b.linear("mlp_channels.0", h, c.n_inner)?,
                fc2: b.linear("mlp_channels.2", c.n_inner, h)?,
            });
        }
        let pa = vb.pp("predict_action");
        Ok(Dmamba {
            embed: TokenEmbedding::load(&vb, h, cond, s, a, c.max_ep_len)?,
            ln_f: tf.layer_norm("ln_f", h)?,
            predict_action: pa.vb().linear("0", h, a)?,
            hidden: h,
            inner: c.n_inner,
            e,
            n,
            r,
            context_len: c.context_len,
            blocks,
            common,
        })
    }

    pub fn common(&self) -> &Common {
        &self.common
    }

    pub fn scratch(&self) -> DmambaScratch {
        let t = 3 * self.context_len;
        let (h, e) = (self.hidden, self.e);
        DmambaScratch {
            x: vec![0.0; t * h],
            u: vec![0.0; t * h],
            xz: vec![0.0; t * 2 * e],
            xc: vec![0.0; t * e],
            xdbl: vec![0.0; t * (self.r + 2 * self.n)],
            delta: vec![0.0; t * e],
            y: vec![0.0; t * e],
            h: vec![0.0; e * self.n],
            m: vec![0.0; t * self.inner],
            o: vec![0.0; t * h],
        }
    }

    /// The action for the newest step: the padded window from a zero state, as the reference.
    ///
    /// # Shapes
    /// `T = 3K - 1` tokens of `C` channels; `E` inner channels, `N` state size.
    pub fn forward(&self, ctx: &Context, s: &mut DmambaScratch, action: &mut [f32]) {
        let (h, k, e, n) = (self.hidden, self.context_len, self.e, self.n);
        let t = 3 * k - 1;
        self.embed.embed_padded(ctx, k, t, &mut s.x); // (T, C)
        let last = self.blocks.len() - 1;
        for (li, blk) in self.blocks.iter().enumerate() {
            let q0 = if li == last { t - 1 } else { 0 };
            let rows = t - q0;
            layer_norm_to(&s.x, t, &blk.norm_mamba, &mut s.u);
            linear(&s.u, t, &blk.in_proj, &mut s.xz); // (T, 2E)
            // causal depthwise conv over tokens on the x half, then SiLU
            let width = blk.conv.width;
            for p in 0..t {
                let out = &mut s.xc[p * e..(p + 1) * e];
                out.copy_from_slice(&blk.conv.b);
                for kk in 0..width {
                    let Some(src) = (p + kk + 1).checked_sub(width) else {
                        continue;
                    };
                    let (w, x) = (
                        &blk.conv.w[kk * e..(kk + 1) * e],
                        &s.xz[src * 2 * e..src * 2 * e + e],
                    );
                    for ((o, &wv), &xv) in out.iter_mut().zip(w).zip(x) {
                        *o += wv * xv;
                    }
                }
                silu_inplace(out);
            }
            linear(&s.xc, t, &blk.x_proj, &mut s.xdbl); // (T, R + 2N)
            let rn = self.r + 2 * n;
            for p in 0..t {
                linear_row(
                    &s.xdbl[p * rn..p * rn + self.r],
                    &blk.dt_proj,
                    &mut s.delta[p * e..(p + 1) * e],
                );
            }
            softplus_inplace(&mut s.delta[..t * e]);
            // the selective scan from a zero state
            scan(Scan {
                t,
                e,
                n,
                delta: &s.delta,
                x: &s.xc,
                bc: &s.xdbl[self.r..],
                stride: rn,
                a_t: &blk.a_t,
                d: &blk.d,
                h: &mut s.h,
                y: &mut s.y,
            });
            // gate and project only the rows the next stage needs
            for p in q0..t {
                let z = &s.xz[p * 2 * e + e..(p + 1) * 2 * e];
                mul_silu(&mut s.y[p * e..(p + 1) * e], z);
            }
            linear(&s.y[q0 * e..], rows, &blk.out_proj, &mut s.o); // (rows, C)
            add_assign(&mut s.x[q0 * h..t * h], &s.o[..rows * h]);
            layer_norm_to(&s.x[q0 * h..], rows, &blk.ln_2, &mut s.u);
            linear(&s.u, rows, &blk.fc1, &mut s.m); // (rows, inner)
            activate(&mut s.m[..rows * self.inner], Activation::Gelu);
            linear(&s.m, rows, &blk.fc2, &mut s.o); // (rows, C)
            add_assign(&mut s.x[q0 * h..t * h], &s.o[..rows * h]);
        }
        let row = &mut s.x[(t - 1) * h..t * h];
        layer_norm(row, 1, &self.ln_f);
        linear_row(row, &self.predict_action, action); // (A)
        action.iter_mut().for_each(|v| *v = libm::tanhf(*v));
    }
}
