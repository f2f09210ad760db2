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

use crate::format::{Activation, LoadError, PolicyFile};
use crate::kernels::{
    activate, add_assign, axpy, dot, layer_norm, layer_norm_to, linear, linear_ref, linear_row,
    softmax,
};
use crate::nn::{LayerNorm, Linear, TokenEmbedding, Vb};
use crate::{Common, StepMode};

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

/// The scratch buffers a block works in, borrowed apart from the per-block caches.
struct Parts<'s> {
    x: &'s mut [f32],
    a: &'s mut [f32],
    scores: &'s mut [f32],
    o: &'s mut [f32],
    m: &'s mut [f32],
}

fn s_parts<'s>(
    x: &'s mut [f32],
    a: &'s mut [f32],
    scores: &'s mut [f32],
    o: &'s mut [f32],
    m: &'s mut [f32],
) -> Parts<'s> {
    Parts { x, a, scores, o, m }
}

/// Per-episode buffers of a [`Dt`], sized for `3K` tokens.
#[derive(Debug)]
pub struct DtScratch {
    mode: StepMode,
    x: Vec<f32>,      // (T, C) residual stream
    a: Vec<f32>,      // (T, C) normed input / attention output
    qkv: Vec<f32>,    // (L, T, 3C): per block, the query/key/value rows of the window's tokens
    emb: Vec<f32>,    // (T, C): the embedded (post embed_ln) tokens of the window
    scores: Vec<f32>, // (T)
    o: Vec<f32>,      // (T, C)
    m: Vec<f32>,      // (T, inner)
    /// The step and window length the caches were last computed for.
    valid: Option<(u32, usize)>,
}

impl DtScratch {
    /// Bytes of the buffers on the heap (`Vec` capacities).
    pub fn heap_bytes(&self) -> usize {
        [
            &self.x,
            &self.a,
            &self.qkv,
            &self.emb,
            &self.scores,
            &self.o,
            &self.m,
        ]
        .iter()
        .map(|v| v.capacity() * size_of::<f32>())
        .sum()
    }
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

    pub fn scratch(&self, mode: StepMode) -> DtScratch {
        let t = 3 * self.cfg.context_len;
        let h = self.cfg.hidden;
        DtScratch {
            mode,
            valid: None,
            emb: vec![0.0; t * h],
            x: vec![0.0; t * h],
            a: vec![0.0; t * h],
            qkv: vec![0.0; self.cfg.n_layer * t * 3 * h],
            scores: vec![0.0; t],
            o: vec![0.0; t * h],
            m: vec![0.0; t * self.cfg.n_inner],
        }
    }

    /// The action `(A)` for the newest step of `ctx`.
    ///
    /// In [`StepMode::Stream`] the scratch keeps, across steps, what is exactly reusable: while
    /// the window still grows (the first `K` steps) no earlier token's hidden state changes, so
    /// only the three new tokens go through the blocks, attending to cached keys and values;
    /// once it slides, every token loses the dropped step from its attention, so only the
    /// embeddings and the first block's query/key/value rows are reused.
    ///
    /// # Shapes
    /// `n = ctx.len()` real steps give `T = 3n - 1` tokens of `C` channels; the output is the
    /// newest state token's action, `(A)`.
    pub fn forward(&self, ctx: &Context, s: &mut DtScratch, action: &mut [f32]) {
        let c = &self.cfg;
        let (h, big_t) = (c.hidden, 3 * c.context_len);
        let n = ctx.len();
        let Some(cur) = ctx.current() else { return };
        let t = 3 * n - 1;
        let step = cur.timestep;
        // rows [new..t) are new; earlier rows are cached (and shifted by a step when sliding)
        let (new, growing) = match (s.mode, s.valid) {
            (StepMode::Stream, Some((pt, pn))) if step > 0 && pt == step - 1 && pn + 1 == n => {
                (t - 3, true)
            }
            (StepMode::Stream, Some((pt, pn)))
                if step > 0 && pt == step - 1 && pn == n && n == c.context_len =>
            {
                s.emb.copy_within(3 * h..t * h, 0);
                s.qkv.copy_within(9 * h..t * 3 * h, 0); // the first block's rows
                (t - 3, false)
            }
            _ => (0, false),
        };
        for (i, slot) in ctx.steps().enumerate() {
            for kind in 0..3 {
                let row = 3 * i + kind;
                if (new..t).contains(&row) {
                    let e = &mut s.emb[row * h..(row + 1) * h];
                    self.embed.embed(slot, kind, e); // (C)
                    layer_norm(e, 1, &self.embed.ln);
                }
            }
        }
        s.x[..t * h].copy_from_slice(&s.emb[..t * h]); // (T, C)
        let last = self.blocks.len() - 1;
        for (li, blk) in self.blocks.iter().enumerate() {
            // growing: only new rows, all blocks; sliding: the first block reuses its q/k/v
            let kv0 = if growing || li == 0 { new } else { 0 };
            // the last block only needs the newest state token's row past its keys and values
            let q0 = if li == last {
                t - 1
            } else if growing {
                new
            } else {
                0
            };
            let qkv = &mut s.qkv[li * big_t * 3 * h..(li + 1) * big_t * 3 * h];
            self.block(
                blk,
                t,
                kv0,
                q0,
                qkv,
                s_parts(&mut s.x, &mut s.a, &mut s.scores, &mut s.o, &mut s.m),
            );
        }
        s.valid = Some((step, n));
        let row = &mut s.x[(t - 1) * h..t * h];
        layer_norm(row, 1, &self.ln_f);
        linear_row(row, &self.predict_action, action); // (A)
        action.iter_mut().for_each(|v| *v = libm::tanhf(*v));
    }

    /// One GPT-2 block over `t` tokens: query/key/value rows computed from `kv0` on (earlier
    /// rows are in `qkv` already), outputs computed for rows `q0..t`.
    fn block(&self, blk: &Block, t: usize, kv0: usize, q0: usize, qkv: &mut [f32], s: Parts<'_>) {
        let c = &self.cfg;
        let (h, nh) = (c.hidden, c.n_head);
        let d = h / nh;
        let scale = libm::sqrt(d as f64) as f32;
        let rows = t - q0;
        layer_norm_to(&s.x[kv0 * h..], t - kv0, &blk.ln_1, s.a);
        linear(s.a, t - kv0, &blk.c_attn, &mut qkv[kv0 * 3 * h..]); // (T, 3C)
        for i in q0..t {
            for head in 0..nh {
                let q = &qkv[i * 3 * h + head * d..][..d];
                let sc = &mut s.scores[..=i];
                for (j, w) in sc.iter_mut().enumerate() {
                    let k = &qkv[j * 3 * h + h + head * d..][..d];
                    *w = dot(q, k) / scale;
                }
                softmax(sc);
                let out = &mut s.a[(i - q0) * h + head * d..][..d];
                out.fill(0.0);
                for (j, &p) in sc.iter().enumerate() {
                    axpy(out, p, &qkv[j * 3 * h + 2 * h + head * d..][..d]);
                }
            }
        }
        linear(s.a, rows, &blk.c_proj, s.o); // (rows, C)
        add_assign(&mut s.x[q0 * h..t * h], &s.o[..rows * h]);
        layer_norm_to(&s.x[q0 * h..], rows, &blk.ln_2, s.a);
        linear(s.a, rows, &blk.c_fc, s.m); // (rows, inner)
        activate(&mut s.m[..rows * c.n_inner], c.activation);
        linear(s.m, rows, &blk.c_proj2, s.o); // (rows, C)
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
