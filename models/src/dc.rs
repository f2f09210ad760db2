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
//!
//! That holds only where the newest state token (window position `3K - 2`) reaches no further
//! back than the window's start: `3K - 2 >= L (W - 1)`, or `K = 1` (where a step replays the
//! whole one-step window). A shorter window shows the newest token the window's zero rows, which
//! a stream that remembers the tokens before the window does not; there
//! [`Dc::streams_exactly`] is false and [`Dc::scratch`] gives the window form for either mode
//! (found by the candle oracle, `oracle/tests/oracle.rs`: 1.2e-2 off at K 2, W 3, 3 layers).

use alloc::vec;
use alloc::vec::Vec;

use cedm_runtime::{Context, Slot};

use crate::common::{Common, Dims, StepMode};
use crate::format::{Activation, LoadError, PolicyConfig, PolicyFile, required};
use crate::kernels::{Ops, add_assign};
use crate::layers::LayerNorm;
use crate::nn::{ActionHead, DepthwiseConv, Mlp, ROWS, RowBufs, TokenEmbedding, TokenKind, Vb};

/// The sizes of a DC/CEDC, made once from the policy config (the MLP width `n_inner` is `4C`
/// in the references).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DcConfig {
    pub dims: Dims,
    /// The convolution window `W`.
    pub window: usize,
}

impl DcConfig {
    pub fn new(c: &PolicyConfig) -> Result<DcConfig, LoadError> {
        Ok(DcConfig {
            dims: Dims::new(c),
            window: required(c.conv_window, "conv_window")?,
        })
    }
}

#[derive(Debug, Clone)]
struct Block {
    ln_1: LayerNorm,
    conv: [DepthwiseConv; 3], // by `TokenKind`: rtg, obs, act, (W, C) each
    mlp: Mlp,                 // ln_2, (C, 4C), GELU, (4C, C)
}

/// An immutable DC/CEDC.
#[derive(Debug)]
pub struct Dc {
    common: Common,
    cfg: DcConfig,
    embed: TokenEmbedding,
    blocks: Vec<Block>,
    head: ActionHead,
    /// Per layer, the LN_1 outputs of the last `W - 1` tokens after `K - 1` padding steps,
    /// oldest first: `(L, W - 1, C)`.
    pad_history: Vec<f32>,
}

/// Per-episode buffers of a [`Dc`]: those of its step mode (the other mode's are empty).
#[derive(Debug)]
pub struct DcScratch {
    mode: StepMode,
    window: WindowBufs,
    stream: Stream,
}

#[derive(Debug, Clone, Default)]
struct WindowBufs {
    x: Vec<f32>, // (T, C) residual stream
    u: Vec<f32>, // (T, C) LN_1 outputs, which the convolutions read
    a: Vec<f32>, // (ROWS, C)
    o: Vec<f32>, // (ROWS, C)
    m: Vec<f32>, // (ROWS, inner)
}

#[derive(Debug, Clone, Default)]
struct Stream {
    history: Vec<f32>, // (L, W - 1, C) ring, oldest at `head`
    head: usize,
    last_t: Option<u32>,
    // up to 3 new tokens at a time
    tok: Vec<f32>, // (3, C)
    tu: Vec<f32>,  // (3, C)
    tc: Vec<f32>,  // (3, C)
    tm: Vec<f32>,  // (3, inner)
}

impl DcScratch {
    /// Bytes of the buffers on the heap (`Vec` capacities).
    pub fn heap_bytes(&self) -> usize {
        let (w, s) = (&self.window, &self.stream);
        crate::nn::heap_bytes(&[
            &w.x, &w.u, &w.a, &w.o, &w.m, &s.history, &s.tok, &s.tu, &s.tc, &s.tm,
        ])
    }
}

impl Dc {
    pub fn new(common: Common, file: &PolicyFile<'_>) -> Result<Dc, LoadError> {
        let cfg = DcConfig::new(&common.config)?;
        let dims = cfg.dims;
        let (c, w) = (dims.hidden, cfg.window);
        let vb = Vb::root(file, common.bf16_products);
        let tf = vb.pp("transformer");
        let mut blocks = Vec::with_capacity(dims.n_layer);
        for i in 0..dims.n_layer {
            let b = tf.pp(&alloc::format!("h.{i}"));
            let conv = b.pp("conv");
            blocks.push(Block {
                ln_1: b.layer_norm("ln_1", c)?,
                conv: [
                    conv.depthwise_conv("rtg_conv1d", c, w)?,
                    conv.depthwise_conv("obs_conv1d", c, w)?,
                    conv.depthwise_conv("act_conv1d", c, w)?,
                ],
                mlp: Mlp {
                    ln: b.layer_norm("ln_2", c)?,
                    fc1: b.linear("mlp.0", c, dims.n_inner)?,
                    fc2: b.linear("mlp.2", dims.n_inner, c)?,
                    act: Activation::Gelu,
                },
            });
        }
        let mut dc = Dc {
            embed: TokenEmbedding::load(&vb, &dims)?,
            head: ActionHead::load(&vb, &tf, c, dims.act_dim)?,
            pad_history: vec![0.0; dims.n_layer * (w - 1) * c],
            blocks,
            common,
            cfg,
        };
        // the stream state after K - 1 padding steps, from the window's zero rows
        let mut st = dc.new_stream();
        let pad = TokenKind::ALL.map(|kind| (&Slot::ZERO, kind));
        for _ in 0..dims.context_len - 1 {
            dc.stream_tokens(&mut st, &pad);
        }
        let w1 = w - 1;
        for layer in 0..dims.n_layer {
            for j in 0..w1 {
                let from = (layer * w1 + (st.head + j) % w1) * c;
                let to = (layer * w1 + j) * c;
                dc.pad_history[to..to + c].copy_from_slice(&st.history[from..from + c]);
            }
        }
        Ok(dc)
    }

    pub fn common(&self) -> &Common {
        &self.common
    }

    pub fn config(&self) -> &DcConfig {
        &self.cfg
    }

    fn new_stream(&self) -> Stream {
        let (dims, c) = (self.cfg.dims, self.cfg.dims.hidden);
        Stream {
            history: vec![0.0; dims.n_layer * (self.cfg.window - 1) * c],
            head: 0,
            last_t: None,
            tok: vec![0.0; 3 * c],
            tu: vec![0.0; 3 * c],
            tc: vec![0.0; 3 * c],
            tm: vec![0.0; 3 * dims.n_inner],
        }
    }

    fn window_bufs(&self, rows_t: usize) -> WindowBufs {
        let c = self.cfg.dims.hidden;
        WindowBufs {
            x: vec![0.0; rows_t * c],
            u: vec![0.0; rows_t * c],
            a: vec![0.0; ROWS * c],
            o: vec![0.0; ROWS * c],
            m: vec![0.0; ROWS * self.cfg.dims.n_inner],
        }
    }

    /// Whether the streaming step equals the window form for this config (the module's header):
    /// `3K - 2 >= L (W - 1)`, or `K = 1`.
    pub fn streams_exactly(&self) -> bool {
        let (k, l, w) = (
            self.cfg.dims.context_len,
            self.cfg.dims.n_layer,
            self.cfg.window,
        );
        k == 1 || 3 * k - 2 >= l * (w - 1)
    }

    /// Per-episode buffers for `mode`; a stream that would not be exact
    /// ([`Dc::streams_exactly`]) is the window form instead.
    pub fn scratch(&self, mode: StepMode) -> DcScratch {
        let mode = match mode {
            StepMode::Stream if !self.streams_exactly() => StepMode::Window,
            m => m,
        };
        let (window, stream) = match mode {
            StepMode::Window => (
                self.window_bufs(self.cfg.dims.step_tokens()),
                Stream::default(),
            ),
            StepMode::Stream => (WindowBufs::default(), self.new_stream()),
        };
        DcScratch {
            mode,
            window,
            stream,
        }
    }

    pub fn forward(&self, ctx: &Context, s: &mut DcScratch, action: &mut [f32]) {
        match s.mode {
            StepMode::Window => self.forward_window(Ops::Fast, ctx, &mut s.window, action),
            StepMode::Stream => self.forward_stream(ctx, &mut s.stream, action),
        }
    }

    /// The window form with the plain reference kernels: the oracle. Allocates.
    pub fn forward_reference(&self, ctx: &Context, action: &mut [f32]) {
        let mut w = self.window_bufs(self.cfg.dims.step_tokens());
        self.forward_window(Ops::Reference, ctx, &mut w, action)
    }

    /// The reference's form: the window left-padded to `K` steps, every token through every
    /// block (the last block only on the newest state token, which is all the head reads).
    /// The convolutions read the LN_1 outputs of all rows, computed first; the rest runs
    /// [`ROWS`] rows at a time.
    ///
    /// # Shapes
    /// `T = 3K - 1` tokens (the newest action placeholder is read by nothing) of `C` channels.
    fn forward_window(&self, ops: Ops, ctx: &Context, s: &mut WindowBufs, action: &mut [f32]) {
        let dims = &self.cfg.dims;
        let (c, k, w) = (dims.hidden, dims.context_len, self.cfg.window);
        let t = dims.step_tokens();
        let WindowBufs { x, u, a, o, m } = s;
        self.embed.embed_padded(ops, ctx, k, t, x); // (T, C)
        let last = self.blocks.len() - 1;
        for (li, blk) in self.blocks.iter().enumerate() {
            let q_from = if li == last { t - 1 } else { 0 };
            ops.layer_norm_to(x, t, &blk.ln_1, u); // (T, C)
            for r0 in (q_from..t).step_by(ROWS) {
                let r1 = (r0 + ROWS).min(t);
                for p in r0..r1 {
                    let out = &mut o[(p - r0) * c..(p - r0 + 1) * c];
                    let u = &*u;
                    blk.conv[TokenKind::of_row(p).index()].apply(ops, out, |kk| {
                        let src = (p + kk + 1).checked_sub(w)?;
                        Some(&u[src * c..(src + 1) * c])
                    });
                }
                let xr = &mut x[r0 * c..r1 * c];
                add_assign(xr, &o[..(r1 - r0) * c]);
                let bufs = RowBufs {
                    u: &mut *a,
                    m: &mut *m,
                    o: &mut *o,
                };
                blk.mlp.add_to(ops, xr, r1 - r0, bufs);
            }
        }
        self.head.act(ops, &mut x[(t - 1) * c..t * c], action);
    }

    /// New tokens (up to 3, oldest first) through every block together, each layer's
    /// convolution reading its last `W - 1` LN_1 outputs and the batch's earlier tokens; the
    /// newest token's final hidden state is left in the last row used of `st.tok`. Batching
    /// the three tokens of a step lets each weight matrix be read once per step, not thrice.
    fn stream_tokens(&self, st: &mut Stream, tokens: &[(&Slot, TokenKind)]) {
        let (c, w1) = (self.cfg.dims.hidden, self.cfg.window - 1);
        let nt = tokens.len();
        debug_assert!((1..=3).contains(&nt));
        let ops = Ops::Fast;
        for (j, &(slot, kind)) in tokens.iter().enumerate() {
            self.embed
                .embed(ops, slot, kind, &mut st.tok[j * c..(j + 1) * c]);
        }
        ops.layer_norm(&mut st.tok, nt, &self.embed.ln);
        for (l, blk) in self.blocks.iter().enumerate() {
            ops.layer_norm_to(&st.tok, nt, &blk.ln_1, &mut st.tu); // (nt, C)
            let hist = &mut st.history[l * w1 * c..(l + 1) * w1 * c];
            for (j, &(_, kind)) in tokens.iter().enumerate() {
                // token j's taps: the last W of (history oldest first, then batch tokens 0..=j)
                let (hist, tu, head) = (&*hist, &st.tu, st.head);
                blk.conv[kind.index()].apply(ops, &mut st.tc[j * c..(j + 1) * c], |kk| {
                    Some(if j + kk < w1 {
                        let r = (head + j + kk) % w1;
                        &hist[r * c..(r + 1) * c]
                    } else {
                        let b = j + kk - w1;
                        &tu[b * c..(b + 1) * c]
                    })
                });
            }
            for j in 0..nt {
                let r = (st.head + j) % w1; // replaces the oldest
                hist[r * c..(r + 1) * c].copy_from_slice(&st.tu[j * c..(j + 1) * c]);
            }
            add_assign(&mut st.tok[..nt * c], &st.tc[..nt * c]);
            let bufs = RowBufs {
                u: &mut st.tu,
                m: &mut st.tm,
                o: &mut st.tc,
            };
            blk.mlp.add_to(ops, &mut st.tok, nt, bufs);
        }
        st.head = (st.head + nt) % w1;
    }

    /// The streaming step: only the tokens that are new since the last step.
    fn forward_stream(&self, ctx: &Context, st: &mut Stream, action: &mut [f32]) {
        let Some(cur) = ctx.current() else { return };
        let t = cur.timestep;
        let n = ctx.len();
        let c = self.cfg.dims.hidden;
        let prev = (n >= 2).then(|| ctx.steps().nth(n - 2)).flatten();
        let newest = match prev {
            // the previous action, now known, then this step's return and state
            Some(prev) if t > 0 && st.last_t == Some(t - 1) => {
                let (a, r, s) = (TokenKind::Action, TokenKind::Conditioning, TokenKind::State);
                self.stream_tokens(st, &[(prev, a), (cur, r), (cur, s)]);
                2
            }
            _ => {
                // a new episode, or a context the stream has not followed: restart from the
                // padding state and replay the window (exact: the window is longer than the
                // receptive field)
                st.history.copy_from_slice(&self.pad_history);
                st.head = 0;
                for slot in ctx.steps().take(n - 1) {
                    self.stream_tokens(st, &TokenKind::ALL.map(|kind| (slot, kind)));
                }
                let (r, s) = (TokenKind::Conditioning, TokenKind::State);
                self.stream_tokens(st, &[(cur, r), (cur, s)]);
                1
            }
        };
        st.last_t = Some(t);
        self.head
            .act(Ops::Fast, &mut st.tok[newest * c..(newest + 1) * c], action);
    }
}
