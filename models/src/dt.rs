//! Decision Transformer (Chen et al. 2021, kzl/decision-transformer `gym/`) and CEDT, the same
//! network conditioned on a distribution-to-go histogram row instead of a return
//! (frt03/generalized_dt `GeneralizedDecisionTransformer`: `embed_return = Linear(B, C)`).
//!
//! Per step the tokens are `(R_t, s_t, a_t)`, each `Linear(x) + E_time[t]`, then one LayerNorm,
//! then GPT-2 blocks without position embeddings, then `ln_f`; the action is
//! `tanh(W h + b)` of the newest state token.
//!
//! Policies trained elsewhere run on the same forward (docs/format.md, "Imported policies"):
//! Hugging Face's `DecisionTransformerModel` adds `wpe[0]` to every token after `embed_ln` (its
//! position ids are all zero), which the importer folds into `embed_ln.bias`, and may drop the
//! head's tanh (`action_tanh`); CORL's DT (pre-LN `nn.MultiheadAttention` blocks, renamed and
//! transposed to this layout by the importer) scales the head's output by `max_action`, and
//! feeds a growing, unpadded window, which is what [`Dt::forward`] computes anyway.
//!
//! The reference left-pads the window to `K` and masks the padding with `-1e4`. After the
//! row-max subtraction `exp(-1e4 + O(100))` is exactly 0 in float32, so real tokens never see
//! padding or future tokens: the fast path runs the `3n - 1` real tokens up to the newest state
//! token and nothing else (the newest action token is a placeholder nothing reads), and in the
//! last block only the newest state token's row is computed past the key/value projection.
//!
//! Attention is causal, so a block can run its rows in order, [`ROWS`] at a time: a row's
//! output needs only the keys and values of the rows up to it, which are computed first. The
//! per-episode scratch is then the residual stream and the keys and values, `(T, C)` and
//! `(T, 2C)`, plus a few rows of everything else.
//!
//! [`Dt::forward_reference`] keeps the literal padded, masked form as the oracle.

use alloc::vec;
use alloc::vec::Vec;

use cedm_runtime::{Context, Slot};

use crate::common::{Common, Dims, StepMode};
use crate::format::{Activation, LoadError, PolicyConfig, PolicyFile};
use crate::kernels::{Attend, Ops, add_assign};
use crate::layers::{LayerNorm, Linear};
use crate::nn::{ActionHead, Mlp, ROWS, RowBufs, TokenEmbedding, TokenKind, Vb};

/// The sizes of a DT/CEDT, made once from the policy config.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DtConfig {
    pub dims: Dims,
    pub n_head: usize,
    /// The width of one head, `C / heads`.
    pub head_dim: usize,
    pub activation: Activation,
    /// The head's tanh (HF `action_tanh`) and output scale (CORL's `max_action`).
    pub action_tanh: bool,
    pub max_action: f32,
}

impl DtConfig {
    pub fn new(c: &PolicyConfig) -> DtConfig {
        DtConfig {
            dims: Dims::new(c),
            n_head: c.n_head,
            head_dim: c.hidden_size / c.n_head,
            activation: c.activation,
            action_tanh: c.action_tanh.unwrap_or(true),
            max_action: c.max_action.unwrap_or(1.0) as f32,
        }
    }
}

#[derive(Debug, Clone)]
struct Block {
    ln_1: LayerNorm,
    q: Linear,      // (C, C): the query columns of `c_attn`
    kv: Linear,     // (C, 2C): its key and value columns
    c_proj: Linear, // (C, C)
    mlp: Mlp,       // ln_2, c_fc (C, inner), c_proj (inner, C)
}

/// An immutable DT/CEDT.
#[derive(Debug)]
pub struct Dt {
    common: Common,
    cfg: DtConfig,
    embed: TokenEmbedding,
    blocks: Vec<Block>,
    head: ActionHead,
}

/// Per-episode buffers of a [`Dt`].
#[derive(Debug)]
pub struct DtScratch {
    mode: StepMode,
    x: Vec<f32>,      // (T, C) residual stream
    kv0: Vec<f32>,    // (T, 2C) the first block's keys | values; kept across steps in Stream
    kv: Vec<f32>,     // (T, 2C) the other blocks' (all blocks' in Window)
    a: Vec<f32>,      // (ROWS, C) normed rows
    q: Vec<f32>,      // (ROWS, C)
    att: Vec<f32>,    // (ROWS, C) attention output
    o: Vec<f32>,      // (ROWS, C) projections
    m: Vec<f32>,      // (ROWS, inner)
    scores: Vec<f32>, // (T)
    /// The step and window length `kv0` was last computed for.
    valid: Option<(u32, usize)>,
}

impl DtScratch {
    /// Bytes of the buffers on the heap (`Vec` capacities).
    pub fn heap_bytes(&self) -> usize {
        crate::nn::heap_bytes(&[
            &self.x,
            &self.kv0,
            &self.kv,
            &self.a,
            &self.q,
            &self.att,
            &self.o,
            &self.m,
            &self.scores,
        ])
    }
}

/// The row buffers a block borrows from the scratch.
struct Rows<'s> {
    a: &'s mut [f32],
    q: &'s mut [f32],
    att: &'s mut [f32],
    o: &'s mut [f32],
    m: &'s mut [f32],
    scores: &'s mut [f32],
}

impl Dt {
    pub fn new(common: Common, file: &PolicyFile<'_>) -> Result<Dt, LoadError> {
        let cfg = DtConfig::new(&common.config);
        let dims = cfg.dims;
        let (c, s, a) = (dims.hidden, dims.state_dim, dims.act_dim);
        let vb = Vb::root(file, common.bf16_products);
        let tf = vb.pp("transformer");
        // in every kzl and HF checkpoint though inference never reads them (CORL's has none):
        // shape-checked where present
        if file.has("transformer.wte.weight") {
            tf.get("wte.weight", &[1, c])?;
        }
        if file.has("predict_state.weight") {
            vb.linear("predict_state", c, s)?;
        }
        if file.has("predict_return.weight") {
            vb.linear("predict_return", c, 1)?;
        }
        let mut blocks = Vec::with_capacity(dims.n_layer);
        for i in 0..dims.n_layer {
            let b = tf.pp(&alloc::format!("h.{i}"));
            let (attn, mlp) = (b.pp("attn"), b.pp("mlp"));
            let c_attn = attn.conv1d_hf("c_attn", c, 3 * c)?;
            blocks.push(Block {
                ln_1: b.layer_norm("ln_1", c)?,
                q: c_attn.columns(0, c),
                kv: c_attn.columns(c, 3 * c),
                c_proj: attn.conv1d_hf("c_proj", c, c)?,
                mlp: Mlp {
                    ln: b.layer_norm("ln_2", c)?,
                    fc1: mlp.conv1d_hf("c_fc", c, dims.n_inner)?,
                    fc2: mlp.conv1d_hf("c_proj", dims.n_inner, c)?,
                    act: cfg.activation,
                },
            });
        }
        Ok(Dt {
            embed: TokenEmbedding::load(&vb, &dims)?,
            head: ActionHead::load(&vb, &tf, c, a)?.with_output(cfg.action_tanh, cfg.max_action),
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
        // the padded window's 3K rows, though a step computes at most 3K - 1
        let (t, c) = (self.cfg.dims.window_tokens(), self.cfg.dims.hidden);
        DtScratch {
            mode,
            valid: None,
            x: vec![0.0; t * c],
            kv0: vec![
                0.0;
                if mode == StepMode::Stream {
                    t * 2 * c
                } else {
                    0
                }
            ],
            kv: vec![0.0; t * 2 * c],
            a: vec![0.0; ROWS * c],
            q: vec![0.0; ROWS * c],
            att: vec![0.0; ROWS * c],
            o: vec![0.0; ROWS * c],
            m: vec![0.0; ROWS * self.cfg.dims.n_inner],
            scores: vec![0.0; t],
        }
    }

    /// The action `(A)` for the newest step of `ctx`.
    ///
    /// In [`StepMode::Stream`] the scratch keeps the first block's keys and values across
    /// steps: they depend on nothing but their own token, so only the three new tokens' are
    /// computed, whether the window grows or slides. Every later block sees its inputs change
    /// when the window slides (each token loses the dropped step from its attention) and runs
    /// every row.
    ///
    /// # Shapes
    /// `n = ctx.len()` real steps give `T = 3n - 1` tokens of `C` channels; the output is the
    /// newest state token's action, `(A)`.
    pub fn forward(&self, ctx: &Context, s: &mut DtScratch, action: &mut [f32]) {
        let cfg = &self.cfg;
        let (c, n) = (cfg.dims.hidden, ctx.len());
        let Some(cur) = ctx.current() else { return };
        let t = 3 * n - 1;
        let step = cur.timestep;
        let stream = s.mode == StepMode::Stream;
        // the first block's key/value rows [0, kv_new) are still exact from the last step
        let follows = stream && step > 0 && s.valid.is_some_and(|(pt, _)| pt == step - 1);
        let kv_new = match s.valid {
            Some((_, pn)) if follows && pn + 1 == n => t - 3, // growing: rows keep their places
            // (a one-step window keeps nothing when it slides)
            Some((_, pn)) if follows && pn == n && n == cfg.dims.context_len && n >= 2 => {
                s.kv0.copy_within(3 * 2 * c..t * 2 * c, 0); // sliding: one step older
                t - 3
            }
            _ => 0,
        };
        let DtScratch {
            x,
            kv0,
            kv,
            a,
            q,
            att,
            o,
            m,
            scores,
            ..
        } = s;
        for (i, slot) in ctx.steps().enumerate() {
            for kind in TokenKind::ALL {
                let row = 3 * i + kind.index();
                if row < t {
                    self.embed
                        .embed(Ops::Fast, slot, kind, &mut x[row * c..(row + 1) * c]);
                }
            }
        }
        Ops::Fast.layer_norm(x, t, &self.embed.ln); // (T, C)
        let last = self.blocks.len() - 1;
        for (li, blk) in self.blocks.iter().enumerate() {
            let (keys, kv_from) = if li == 0 && stream {
                (&mut *kv0, kv_new)
            } else {
                (&mut *kv, 0)
            };
            // the last block only needs the newest state token's row past its keys and values
            let q_from = if li == last { t - 1 } else { 0 };
            let rows = Rows {
                a,
                q,
                att,
                o,
                m,
                scores,
            };
            self.block(Ops::Fast, blk, t, kv_from, q_from, x, keys, rows);
        }
        s.valid = Some((step, n));
        self.head
            .act(Ops::Fast, &mut s.x[(t - 1) * c..t * c], action);
    }

    /// One GPT-2 block over `t` tokens of `x (T, C)`, in place, in row chunks: keys and values
    /// computed from row `kv_from` on (earlier rows are in `kv (T, 2C)` already), outputs for
    /// rows `q_from..t`.
    #[allow(clippy::too_many_arguments)]
    fn block(
        &self,
        ops: Ops,
        blk: &Block,
        t: usize,
        kv_from: usize,
        q_from: usize,
        x: &mut [f32],
        kv: &mut [f32],
        b: Rows<'_>,
    ) {
        let cfg = &self.cfg;
        let (c, d) = (cfg.dims.hidden, cfg.head_dim);
        let scale = libm::sqrt(d as f64) as f32;
        for r0 in (kv_from.min(q_from)..t).step_by(ROWS) {
            let r1 = (r0 + ROWS).min(t);
            ops.layer_norm_to(&x[r0 * c..], r1 - r0, &blk.ln_1, b.a); // (rows, C)
            if r1 > kv_from {
                let k0 = r0.max(kv_from);
                ops.linear(
                    &b.a[(k0 - r0) * c..],
                    r1 - k0,
                    &blk.kv,
                    &mut kv[k0 * 2 * c..],
                );
            }
            if r1 <= q_from {
                continue;
            }
            let q0 = r0.max(q_from);
            let rows = r1 - q0;
            ops.linear(&b.a[(q0 - r0) * c..], rows, &blk.q, b.q); // (rows, C)
            for i in q0..r1 {
                for head in 0..cfg.n_head {
                    ops.attend(Attend {
                        q: &b.q[(i - q0) * c + head * d..][..d],
                        kv,
                        stride: 2 * c,
                        k_off: head * d,
                        v_off: c + head * d,
                        d,
                        n: i + 1, // causal: the keys up to row i
                        scale,
                        scores: b.scores,
                        out: &mut b.att[(i - q0) * c + head * d..][..d],
                    });
                }
            }
            ops.linear(b.att, rows, &blk.c_proj, b.o); // (rows, C)
            let xr = &mut x[q0 * c..r1 * c];
            add_assign(xr, &b.o[..rows * c]);
            let bufs = RowBufs {
                u: &mut *b.a,
                m: &mut *b.m,
                o: &mut *b.o,
            };
            blk.mlp.add_to(ops, xr, rows, bufs);
        }
    }

    /// The reference's literal forward: the window left-padded to `K` steps (zeros, timestep 0),
    /// all `3K` tokens, causal mask `-1e4` and padding mask `(1 - m) * -1e4`, plain kernels.
    /// Allocates; the oracle for [`Dt::forward`].
    pub fn forward_reference(&self, ctx: &Context, action: &mut [f32]) {
        let ops = Ops::Reference;
        let cfg = &self.cfg;
        let (c, k) = (cfg.dims.hidden, cfg.dims.context_len);
        let n = ctx.len();
        let t = cfg.dims.window_tokens();
        let pad = Slot::ZERO;
        let slots: Vec<(&Slot, bool)> = core::iter::repeat_n((&pad, false), k - n)
            .chain(ctx.steps().map(|s| (s, true)))
            .collect();
        let mut x = vec![0.0f32; t * c];
        let mut mask = vec![0.0f32; t];
        for (i, (slot, real)) in slots.iter().enumerate() {
            for kind in TokenKind::ALL {
                let row = 3 * i + kind.index();
                self.embed
                    .embed(ops, slot, kind, &mut x[row * c..(row + 1) * c]);
                mask[row] = if *real { 1.0 } else { 0.0 };
            }
        }
        ops.layer_norm(&mut x, t, &self.embed.ln);
        let (nh, d) = (cfg.n_head, cfg.head_dim);
        let scale = libm::sqrt(d as f64) as f32;
        for blk in &self.blocks {
            let mut a = x.clone();
            ops.layer_norm(&mut a, t, &blk.ln_1);
            let mut q = vec![0.0f32; t * c];
            let mut kv = vec![0.0f32; t * 2 * c];
            ops.linear(&a, t, &blk.q, &mut q);
            ops.linear(&a, t, &blk.kv, &mut kv);
            let mut att = vec![0.0f32; t * c];
            for head in 0..nh {
                for i in 0..t {
                    let mut w: Vec<f32> = (0..t)
                        .map(|j| {
                            let qi = &q[i * c + head * d..][..d];
                            let kj = &kv[j * 2 * c + head * d..][..d];
                            let s = qi.iter().zip(kj).map(|(a, b)| a * b).sum::<f32>() / scale;
                            let causal = if j <= i { s } else { -10000.0 };
                            causal + (1.0 - mask[j]) * -10000.0
                        })
                        .collect();
                    ops.softmax(&mut w);
                    for (j, p) in w.iter().enumerate() {
                        for e in 0..d {
                            att[i * c + head * d + e] += p * kv[j * 2 * c + c + head * d + e];
                        }
                    }
                }
            }
            let mut o = vec![0.0f32; t * c];
            ops.linear(&att, t, &blk.c_proj, &mut o);
            add_assign(&mut x, &o);
            let mut a2 = x.clone();
            ops.layer_norm(&mut a2, t, &blk.mlp.ln);
            let mut m = vec![0.0f32; t * cfg.dims.n_inner];
            ops.linear(&a2, t, &blk.mlp.fc1, &mut m);
            ops.activate(&mut m, cfg.activation);
            ops.linear(&m, t, &blk.mlp.fc2, &mut o);
            add_assign(&mut x, &o);
        }
        let row = 3 * (k - 1) + 1;
        self.head.act(ops, &mut x[row * c..(row + 1) * c], action);
    }
}
