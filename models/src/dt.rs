//! Decision Transformer (Chen et al. 2021, kzl/decision-transformer `gym/`) and CEDT, the same
//! network conditioned on a distribution-to-go histogram row instead of a return
//! (frt03/generalized_dt `GeneralizedDecisionTransformer`: `embed_return = Linear(B, C)`).
//!
//! Per step the tokens are `(R_t, s_t, a_t)`, each `Linear(x) + E_time[t]`, then one LayerNorm,
//! then GPT-2 blocks without position embeddings, then `ln_f`; the action is
//! `tanh(W h + b)` of the newest state token.
//!
//! The reference left-pads the window to `K` and masks the padding with `-1e4`. After the
//! row-max subtraction `exp(-1e4 + O(100))` is exactly 0 in float32, so real tokens never see
//! padding or future tokens: the fast path runs the `3n - 1` real tokens up to the newest state
//! token and nothing else (the newest action token is a placeholder nothing reads), and in the
//! last block only the newest state token's row is computed past the key/value projection.
//! [`Dt::forward_reference`] keeps the literal padded, masked form as the oracle.

use alloc::vec;
use alloc::vec::Vec;

use cedm_runtime::{Context, Slot};

use crate::Common;
use crate::format::{Activation, LoadError, PolicyFile};
use crate::kernels::{
    activate, add_assign, layer_norm, layer_norm_to, linear, linear_ref, linear_row, softmax,
};
use crate::nn::{LayerNorm, Linear, TokenEmbedding, Vb};

/// Dimensions of a DT/CEDT.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DtConfig {
    pub state_dim: usize,
    pub act_dim: usize,
    /// 1 for return-to-go, `B` for a histogram row.
    pub cond_dim: usize,
    pub hidden: usize,
    pub n_layer: usize,
    pub n_head: usize,
    pub n_inner: usize,
    pub context_len: usize,
    pub max_ep_len: usize,
    pub activation: Activation,
}

#[derive(Debug, Clone)]
struct Block {
    ln_1: LayerNorm,
    c_attn: Linear, // (C, 3C)
    c_proj: Linear, // (C, C)
    ln_2: LayerNorm,
    c_fc: Linear,    // (C, inner)
    c_proj2: Linear, // (inner, C)
}

/// An immutable DT/CEDT.
#[derive(Debug)]
pub struct Dt {
    common: Common,
    cfg: DtConfig,
    embed: TokenEmbedding,
    blocks: Vec<Block>,
    ln_f: LayerNorm,
    predict_action: Linear, // (C, A)
}

/// Per-episode buffers of a [`Dt`], sized for `3K` tokens.
#[derive(Debug)]
pub struct DtScratch {
    x: Vec<f32>,      // (T, C) residual stream
    a: Vec<f32>,      // (T, C) normed input / attention output
    qkv: Vec<f32>,    // (T, 3C)
    scores: Vec<f32>, // (T)
    o: Vec<f32>,      // (T, C)
    m: Vec<f32>,      // (T, inner)
}

impl Dt {
    pub fn new(common: Common, file: &PolicyFile<'_>) -> Result<Dt, LoadError> {
        let c = &common.config;
        let cfg = DtConfig {
            state_dim: c.state_dim,
            act_dim: c.act_dim,
            cond_dim: if c.arch.is_histogram() {
                c.n_bins.unwrap_or(1)
            } else {
                1
            },
            hidden: c.hidden_size,
            n_layer: c.n_layer,
            n_head: c.n_head,
            n_inner: c.n_inner,
            context_len: c.context_len,
            max_ep_len: c.max_ep_len,
            activation: c.activation,
        };
        let (h, s, a) = (cfg.hidden, cfg.state_dim, cfg.act_dim);
        let vb = Vb::root(file);
        let tf = vb.pp("transformer");
        let tf = tf.vb();
        // present in every reference checkpoint though inference never reads them
        tf.get("wte.weight", &[1, h])?;
        vb.linear("predict_state", h, s)?;
        vb.linear("predict_return", h, 1)?;
        let mut blocks = Vec::with_capacity(cfg.n_layer);
        for i in 0..cfg.n_layer {
            let scope = tf.pp(&alloc::format!("h.{i}"));
            let b = scope.vb();
            let attn = b.pp("attn");
            let mlp = b.pp("mlp");
            blocks.push(Block {
                ln_1: b.layer_norm("ln_1", h)?,
                c_attn: attn.vb().conv1d_hf("c_attn", h, 3 * h)?,
                c_proj: attn.vb().conv1d_hf("c_proj", h, h)?,
                ln_2: b.layer_norm("ln_2", h)?,
                c_fc: mlp.vb().conv1d_hf("c_fc", h, cfg.n_inner)?,
                c_proj2: mlp.vb().conv1d_hf("c_proj", cfg.n_inner, h)?,
            });
        }
        let pa = vb.pp("predict_action");
        Ok(Dt {
            embed: TokenEmbedding::load(&vb, h, cfg.cond_dim, s, a, cfg.max_ep_len)?,
            ln_f: tf.layer_norm("ln_f", h)?,
            predict_action: pa.vb().linear("0", h, a)?,
            blocks,
            common,
            cfg,
        })
    }

    pub fn common(&self) -> &Common {
        &self.common
    }

    pub fn config(&self) -> &DtConfig {
        &self.cfg
    }

    pub fn scratch(&self) -> DtScratch {
        let t = 3 * self.cfg.context_len;
        let h = self.cfg.hidden;
        DtScratch {
            x: vec![0.0; t * h],
            a: vec![0.0; t * h],
            qkv: vec![0.0; t * 3 * h],
            scores: vec![0.0; t],
            o: vec![0.0; t * h],
            m: vec![0.0; t * self.cfg.n_inner],
        }
    }

    /// The action `(A)` for the newest step of `ctx`.
    ///
    /// # Shapes
    /// `n = ctx.len()` real steps give `T = 3n - 1` tokens of `C` channels; the output is the
    /// newest state token's action, `(A)`.
    pub fn forward(&self, ctx: &Context, s: &mut DtScratch, action: &mut [f32]) {
        let c = &self.cfg;
        let h = c.hidden;
        let n = ctx.len();
        debug_assert!(n >= 1);
        let t = 3 * n - 1;
        for (i, slot) in ctx.steps().enumerate() {
            for kind in 0..3 {
                let row = 3 * i + kind;
                if row < t {
                    self.embed
                        .embed(slot, kind, &mut s.x[row * h..(row + 1) * h]); // (C)
                }
            }
        }
        layer_norm(&mut s.x, t, &self.embed.ln); // (T, C)
        let last = self.blocks.len() - 1;
        for (li, blk) in self.blocks.iter().enumerate() {
            // the last block only needs the newest state token's row past its keys and values
            let q0 = if li == last { t - 1 } else { 0 };
            self.block(blk, t, q0, s);
        }
        let row = &mut s.x[(t - 1) * h..t * h];
        layer_norm(row, 1, &self.ln_f);
        linear_row(row, &self.predict_action, action); // (A)
        action.iter_mut().for_each(|v| *v = libm::tanhf(*v));
    }

    /// One GPT-2 block over `t` tokens whose outputs are needed from row `q0` on.
    fn block(&self, blk: &Block, t: usize, q0: usize, s: &mut DtScratch) {
        let c = &self.cfg;
        let (h, nh) = (c.hidden, c.n_head);
        let d = h / nh;
        let scale = libm::sqrt(d as f64) as f32;
        let rows = t - q0;
        layer_norm_to(&s.x, t, &blk.ln_1, &mut s.a);
        linear(&s.a, t, &blk.c_attn, &mut s.qkv); // (T, 3C)
        for i in q0..t {
            for head in 0..nh {
                let q = &s.qkv[i * 3 * h + head * d..][..d];
                let sc = &mut s.scores[..=i];
                for (j, w) in sc.iter_mut().enumerate() {
                    let k = &s.qkv[j * 3 * h + h + head * d..][..d];
                    *w = q.iter().zip(k).map(|(a, b)| a * b).sum::<f32>() / scale;
                }
                softmax(sc);
                let out = &mut s.a[(i - q0) * h + head * d..][..d];
                out.fill(0.0);
                for (j, &p) in sc.iter().enumerate() {
                    let v = &s.qkv[j * 3 * h + 2 * h + head * d..][..d];
                    for (o, &vv) in out.iter_mut().zip(v) {
                        *o += p * vv;
                    }
                }
            }
        }
        linear(&s.a, rows, &blk.c_proj, &mut s.o); // (rows, C)
        add_assign(&mut s.x[q0 * h..t * h], &s.o[..rows * h]);
        layer_norm_to(&s.x[q0 * h..], rows, &blk.ln_2, &mut s.a);
        linear(&s.a, rows, &blk.c_fc, &mut s.m); // (rows, inner)
        activate(&mut s.m[..rows * c.n_inner], c.activation);
        linear(&s.m, rows, &blk.c_proj2, &mut s.o); // (rows, C)
        add_assign(&mut s.x[q0 * h..t * h], &s.o[..rows * h]);
    }

    /// The reference's literal forward: the window left-padded to `K` steps (zeros, timestep 0),
    /// all `3K` tokens, causal mask `-1e4` and padding mask `(1 - m) * -1e4`, plain kernels.
    /// Allocates; the oracle for [`Dt::forward`].
    pub fn forward_reference(&self, ctx: &Context, action: &mut [f32]) {
        let c = &self.cfg;
        let (h, k) = (c.hidden, c.context_len);
        let n = ctx.len();
        let t = 3 * k;
        let pad = Slot::ZERO;
        let slots: Vec<(&Slot, bool)> = core::iter::repeat_n((&pad, false), k - n)
            .chain(ctx.steps().map(|s| (s, true)))
            .collect();
        let mut x = vec![0.0f32; t * h];
        let mut mask = vec![0.0f32; t];
        for (i, (slot, real)) in slots.iter().enumerate() {
            for kind in 0..3 {
                let row = 3 * i + kind;
                self.embed.embed(slot, kind, &mut x[row * h..(row + 1) * h]);
                mask[row] = if *real { 1.0 } else { 0.0 };
            }
        }
        layer_norm(&mut x, t, &self.embed.ln);
        let (nh, d) = (c.n_head, h / c.n_head);
        let scale = libm::sqrt(d as f64) as f32;
        for blk in &self.blocks {
            let mut a = x.clone();
            layer_norm(&mut a, t, &blk.ln_1);
            let mut qkv = vec![0.0f32; t * 3 * h];
            linear_ref(&a, t, &blk.c_attn, &mut qkv);
            let mut att = vec![0.0f32; t * h];
            for head in 0..nh {
                for i in 0..t {
                    let mut w: Vec<f32> = (0..t)
                        .map(|j| {
                            let q = &qkv[i * 3 * h + head * d..][..d];
                            let kk = &qkv[j * 3 * h + h + head * d..][..d];
                            let s = q.iter().zip(kk).map(|(a, b)| a * b).sum::<f32>() / scale;
                            let causal = if j <= i { s } else { -10000.0 };
                            causal + (1.0 - mask[j]) * -10000.0
                        })
                        .collect();
                    softmax(&mut w);
                    for (j, p) in w.iter().enumerate() {
                        for e in 0..d {
                            att[i * h + head * d + e] += p * qkv[j * 3 * h + 2 * h + head * d + e];
                        }
                    }
                }
            }
            let mut o = vec![0.0f32; t * h];
            linear_ref(&att, t, &blk.c_proj, &mut o);
            add_assign(&mut x, &o);
            let mut a2 = x.clone();
            layer_norm(&mut a2, t, &blk.ln_2);
            let mut m = vec![0.0f32; t * c.n_inner];
            linear_ref(&a2, t, &blk.c_fc, &mut m);
            activate(&mut m, c.activation);
            linear_ref(&m, t, &blk.c_proj2, &mut o);
            add_assign(&mut x, &o);
        }
        layer_norm(&mut x, t, &self.ln_f);
        let row = 3 * (k - 1) + 1;
        linear_ref(&x[row * h..(row + 1) * h], 1, &self.predict_action, action);
        action.iter_mut().for_each(|v| *v = libm::tanhf(*v));
    }
}
