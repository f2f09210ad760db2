//! Decision ConvFormer (Kim et al., ICLR 2024, beanie00/Decision-ConvFormer `gym/`) and CEDC,
//! the same network conditioned on a distribution-to-go histogram row.
//!
//! Blocks are MetaFormers: `h += ConvMixer(LN_1(h))`, `h += W_2 gelu(W_1 LN_2(h))`. The mixer
//! applies, at token `p`, the depthwise causal convolution of the token's modality (`p mod 3`:
//! return, observation, action) over the window's LN_1 outputs, zero rows before the first.
//! There is no mask: the reference pads the window to `K` steps with real zero tokens
//! (timestep 0), and the padding reaches the first real tokens' outputs.
//!
//! Exact streaming. A `W`-wide causal convolution in each of `L` blocks gives the newest state
//! token a receptive field of `L (W - 1) + 1` tokens (16 for the defaults), much less than the
//! `3K - 1` tokens of the window. Every token's hidden state is a function of its own step and
//! the tokens just before it, never of its place in the window, except for the first `L (W-1)`
//! positions, which see the zero rows, and those never reach the newest state token. So a step
//! only computes the new tokens (the previous action, now known, then the new return and state
//! tokens), each layer keeping the LN_1 outputs of its last `W - 1` tokens. The padded start is
//! reproduced by starting every episode from the stream state after `K - 1` padding steps,
//! computed once at load. [`Dc::forward_window`] keeps the reference's full-window form.

use alloc::vec;
use alloc::vec::Vec;

use cedm_runtime::{Context, Slot};

use crate::format::{LoadError, PolicyFile};
use crate::kernels::{activate, add_assign, layer_norm, layer_norm_to, linear, linear_row};
use crate::nn::{DepthwiseConv, LayerNorm, Linear, TokenEmbedding, Vb};
use crate::{Common, StepMode};

#[derive(Debug, Clone)]
struct Block {
    ln_1: LayerNorm,
    conv: [DepthwiseConv; 3], // rtg, obs, act: (W, C) each
    ln_2: LayerNorm,
    fc1: Linear, // (C, 4C)
    fc2: Linear, // (4C, C)
}

/// An immutable DC/CEDC.
#[derive(Debug)]
pub struct Dc {
    common: Common,
    hidden: usize,
    window: usize,
    context_len: usize,
    embed: TokenEmbedding,
    blocks: Vec<Block>,
    ln_f: LayerNorm,
    predict_action: Linear,
    /// Per layer, the LN_1 outputs of the last `W - 1` tokens after `K - 1` padding steps,
    /// oldest first: `(L, W - 1, C)`.
    pad_history: Vec<f32>,
}

/// Per-episode buffers of a [`Dc`].
#[derive(Debug)]
pub struct DcScratch {
    mode: StepMode,
    // window mode, (T, C) and (T, 4C)
    x: Vec<f32>,
    u: Vec<f32>,
    m: Vec<f32>,
    o: Vec<f32>,
    // stream mode
    stream: Stream,
}

#[derive(Debug, Clone)]
struct Stream {
    history: Vec<f32>, // (L, W - 1, C) ring, oldest at `head`
    head: usize,
    last_t: Option<u32>,
    tok: Vec<f32>, // (C)
    tu: Vec<f32>,  // (C)
    tc: Vec<f32>,  // (C)
    tm: Vec<f32>,  // (4C)
}

impl DcScratch {
    /// Bytes of the buffers on the heap (`Vec` capacities), window and stream parts.
    pub fn heap_bytes(&self) -> usize {
        let s = &self.stream;
        [
            &self.x, &self.u, &self.m, &self.o, &s.history, &s.tok, &s.tu, &s.tc, &s.tm,
        ]
        .iter()
        .map(|v| v.capacity() * size_of::<f32>())
        .sum()
    }
}

impl Dc {
    pub fn new(common: Common, file: &PolicyFile<'_>) -> Result<Dc, LoadError> {
        let c = &common.config;
        let (h, s, a) = (c.hidden_size, c.state_dim, c.act_dim);
        let cond = if c.arch.is_histogram() {
            c.n_bins.unwrap_or(1)
        } else {
            1
        };
        let window = c.conv_window.unwrap_or(6);
        let vb = Vb::root(file);
        let tf = vb.pp("transformer");
        let tf = tf.vb();
        let mut blocks = Vec::with_capacity(c.n_layer);
        for i in 0..c.n_layer {
            let scope = tf.pp(&alloc::format!("h.{i}"));
            let b = scope.vb();
            let conv = b.pp("conv");
            let cv = conv.vb();
            blocks.push(Block {
                ln_1: b.layer_norm("ln_1", h)?,
                conv: [
                    cv.depthwise_conv("rtg_conv1d", h, window)?,
                    cv.depthwise_conv("obs_conv1d", h, window)?,
                    cv.depthwise_conv("act_conv1d", h, window)?,
                ],
                ln_2: b.layer_norm("ln_2", h)?,
                fc1: b.linear("mlp.0", h, 4 * h)?,
                fc2: b.linear("mlp.2", 4 * h, h)?,
            });
        }
        let pa = vb.pp("predict_action");
        let mut dc = Dc {
            embed: TokenEmbedding::load(&vb, h, cond, s, a, c.max_ep_len)?,
            ln_f: tf.layer_norm("ln_f", h)?,
            predict_action: pa.vb().linear("0", h, a)?,
            hidden: h,
            window,
            context_len: c.context_len,
            pad_history: vec![0.0; c.n_layer * (window - 1) * h],
            blocks,
            common,
        };
        // the stream state after K - 1 padding steps, from the window's zero rows
        let mut st = dc.new_stream();
        for _ in 0..dc.context_len - 1 {
            for kind in 0..3 {
                dc.stream_token(&mut st, &Slot::ZERO, kind);
            }
        }
        let (w1, l) = (window - 1, dc.blocks.len());
        for layer in 0..l {
            for j in 0..w1 {
                let from = (layer * w1 + (st.head + j) % w1) * h;
                let to = (layer * w1 + j) * h;
                dc.pad_history[to..to + h].copy_from_slice(&st.history[from..from + h]);
            }
        }
        Ok(dc)
    }

    pub fn common(&self) -> &Common {
        &self.common
    }

    fn new_stream(&self) -> Stream {
        let h = self.hidden;
        Stream {
            history: vec![0.0; self.blocks.len() * (self.window - 1) * h],
            head: 0,
            last_t: None,
            tok: vec![0.0; h],
            tu: vec![0.0; h],
            tc: vec![0.0; h],
            tm: vec![0.0; 4 * h],
        }
    }

    pub fn scratch(&self, mode: StepMode) -> DcScratch {
        let t = 3 * self.context_len;
        let h = self.hidden;
        DcScratch {
            mode,
            x: vec![0.0; t * h],
            u: vec![0.0; t * h],
            m: vec![0.0; t * 4 * h],
            o: vec![0.0; t * h],
            stream: self.new_stream(),
        }
    }

    pub fn forward(&self, ctx: &Context, s: &mut DcScratch, action: &mut [f32]) {
        match s.mode {
            StepMode::Window => self.forward_window(ctx, s, action),
            StepMode::Stream => self.forward_stream(ctx, &mut s.stream, action),
        }
    }

    fn head(&self, row: &mut [f32], action: &mut [f32]) {
        layer_norm(row, 1, &self.ln_f);
        linear_row(row, &self.predict_action, action); // (A)
        action.iter_mut().for_each(|v| *v = libm::tanhf(*v));
    }

    /// The reference's form: the window left-padded to `K` steps, every token through every
    /// block (the last block only on the newest state token, which is all the head reads).
    ///
    /// # Shapes
    /// `T = 3K - 1` tokens (the newest action placeholder is read by nothing) of `C` channels.
    pub fn forward_window(&self, ctx: &Context, s: &mut DcScratch, action: &mut [f32]) {
        let (h, k) = (self.hidden, self.context_len);
        let t = 3 * k - 1;
        self.embed.embed_padded(ctx, k, t, &mut s.x); // (T, C)
        let last = self.blocks.len() - 1;
        for (li, blk) in self.blocks.iter().enumerate() {
            let q0 = if li == last { t - 1 } else { 0 };
            let rows = t - q0;
            layer_norm_to(&s.x, t, &blk.ln_1, &mut s.u); // (T, C)
            for p in q0..t {
                let conv = &blk.conv[p % 3];
                let out = &mut s.o[(p - q0) * h..(p - q0 + 1) * h];
                out.copy_from_slice(&conv.b);
                for kk in 0..self.window {
                    let Some(src) = (p + kk + 1).checked_sub(self.window) else {
                        continue;
                    };
                    let (w, u) = (&conv.w[kk * h..(kk + 1) * h], &s.u[src * h..(src + 1) * h]);
                    for ((o, &wv), &uv) in out.iter_mut().zip(w).zip(u) {
                        *o += wv * uv;
                    }
                }
            }
            add_assign(&mut s.x[q0 * h..t * h], &s.o[..rows * h]);
            layer_norm_to(&s.x[q0 * h..], rows, &blk.ln_2, &mut s.u);
            linear(&s.u, rows, &blk.fc1, &mut s.m); // (rows, 4C)
            activate(&mut s.m[..rows * 4 * h], crate::format::Activation::Gelu);
            linear(&s.m, rows, &blk.fc2, &mut s.o); // (rows, C)
            add_assign(&mut s.x[q0 * h..t * h], &s.o[..rows * h]);
        }
        let (x, _) = s.x.split_at_mut(t * h);
        self.head(&mut x[(t - 1) * h..], action);
    }

    /// One new token through every block, each layer's convolution reading its last `W - 1`
    /// LN_1 outputs; the token's final hidden state is left in `st.tok`.
    fn stream_token(&self, st: &mut Stream, slot: &Slot, kind: usize) {
        let h = self.hidden;
        let w1 = self.window - 1;
        self.embed.embed(slot, kind, &mut st.tok);
        layer_norm(&mut st.tok, 1, &self.embed.ln);
        for (l, blk) in self.blocks.iter().enumerate() {
            layer_norm_to(&st.tok, 1, &blk.ln_1, &mut st.tu);
            let conv = &blk.conv[kind];
            st.tc.copy_from_slice(&conv.b);
            let hist = &mut st.history[l * w1 * h..(l + 1) * w1 * h];
            for kk in 0..self.window {
                let u = if kk < w1 {
                    let r = (st.head + kk) % w1;
                    &hist[r * h..(r + 1) * h]
                } else {
                    &st.tu[..]
                };
                for ((o, &wv), &uv) in st.tc.iter_mut().zip(&conv.w[kk * h..(kk + 1) * h]).zip(u) {
                    *o += wv * uv;
                }
            }
            hist[st.head * h..(st.head + 1) * h].copy_from_slice(&st.tu); // replaces the oldest
            add_assign(&mut st.tok, &st.tc);
            layer_norm_to(&st.tok, 1, &blk.ln_2, &mut st.tu);
            linear_row(&st.tu, &blk.fc1, &mut st.tm);
            activate(&mut st.tm, crate::format::Activation::Gelu);
            linear_row(&st.tm, &blk.fc2, &mut st.tc);
            add_assign(&mut st.tok, &st.tc);
        }
        st.head = (st.head + 1) % w1;
    }

    /// The streaming step: only the tokens that are new since the last step.
    fn forward_stream(&self, ctx: &Context, st: &mut Stream, action: &mut [f32]) {
        let Some(cur) = ctx.current() else { return };
        let t = cur.timestep;
        let n = ctx.len();
        if t > 0 && st.last_t == Some(t - 1) && n >= 2 {
            if let Some(prev) = ctx.steps().nth(n - 2) {
                self.stream_token(st, prev, 2); // the previous action, now known
            }
        } else {
            // a new episode, or a context the stream has not followed: restart from the padding
            // state and replay the window (exact: the window is longer than the receptive field)
            st.history.copy_from_slice(&self.pad_history);
            st.head = 0;
            for slot in ctx.steps().take(n - 1) {
                for kind in 0..3 {
                    self.stream_token(st, slot, kind);
                }
            }
        }
        self.stream_token(st, cur, 0);
        self.stream_token(st, cur, 1);
        st.last_t = Some(t);
        self.head(&mut st.tok, action);
    }
}
