//! What the architectures share: the one place where reference tensors become layers ([`Vb`]),
//! and the blocks built from them ([`TokenEmbedding`], [`Mlp`], [`DepthwiseConv`],
//! [`ActionHead`]), each written once over [`Ops`].
//!
//! All matrices are kept `[in, out]` row-major so that one kernel serves every layer: HF GPT-2
//! `Conv1D` weights are stored that way already, `nn.Linear` weights (`[out, in]`) are transposed
//! here, once, at load.

use alloc::format;
use alloc::string::String;
use alloc::vec::Vec;

use cedm_runtime::{Context, Slot};

use crate::common::Dims;
use crate::format::{Activation, LoadError, PolicyFile};
use crate::kernels::{Ops, add_assign};
use crate::layers::{LayerNorm, Linear};

/// Tensor lookup under a dotted prefix, as `VarBuilder::pp` in candle: one `pp` per nesting
/// level, e.g. `vb.pp("transformer").pp("h.0").pp("attn")`.
#[derive(Debug, Clone)]
pub struct Vb<'f, 'a> {
    file: &'f PolicyFile<'a>,
    prefix: String,
    /// Pack bf16-stored weights for the bf16 products too (`Common::bf16_products`).
    bf16_products: bool,
}

impl<'f, 'a> Vb<'f, 'a> {
    /// The root scope of `file`; `bf16_products` is the load's decision (`Model::from_bytes`)
    /// whether bf16-stored layers also get bf16 panels.
    pub fn root(file: &'f PolicyFile<'a>, bf16_products: bool) -> Self {
        Vb {
            file,
            prefix: String::new(),
            bf16_products,
        }
    }

    /// The scope `prefix.name`.
    pub fn pp(&self, name: &str) -> Vb<'f, 'a> {
        Vb {
            file: self.file,
            prefix: self.full(name),
            bf16_products: self.bf16_products,
        }
    }

    fn full(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            String::from(name)
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    /// A float32 tensor of the given shape.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>, LoadError> {
        self.file.f32(&self.full(name), shape)
    }

    /// Whether tensor `name` is stored as bf16.
    fn is_bf16(&self, name: &str) -> bool {
        self.file.is_bf16(&self.full(name))
    }

    /// A layer from `w [in, out]` and `b`, also packed for the bf16 product when its weight
    /// `weight` is stored as bf16 and the load chose the bf16 products (elsewhere the panels
    /// would only take memory).
    fn layer(&self, w: Vec<f32>, b: Vec<f32>, n_in: usize, n_out: usize) -> Linear {
        let l = Linear::new(w, b, n_in, n_out);
        if self.bf16_products && self.is_bf16("weight") {
            l.with_bf16()
        } else {
            l
        }
    }

    /// `nn.Linear(n_in, n_out)`: weight `[out, in]`, transposed here to `[in, out]`.
    pub fn linear(&self, name: &str, n_in: usize, n_out: usize) -> Result<Linear, LoadError> {
        let v = self.pp(name);
        let w = v.get("weight", &[n_out, n_in])?;
        let b = v.get("bias", &[n_out])?;
        Ok(v.layer(transpose(&w, n_out, n_in), b, n_in, n_out))
    }

    /// `nn.Linear(n_in, n_out, bias=False)`; the bias is kept as zeros so one kernel serves.
    pub fn linear_no_bias(
        &self,
        name: &str,
        n_in: usize,
        n_out: usize,
    ) -> Result<Linear, LoadError> {
        let v = self.pp(name);
        let w = v.get("weight", &[n_out, n_in])?;
        let wt = transpose(&w, n_out, n_in);
        Ok(v.layer(wt, alloc::vec![0.0; n_out], n_in, n_out))
    }

    /// HF `Conv1D(nf=n_out, nx=n_in)`: weight stored `[in, out]`, kept as is.
    pub fn conv1d_hf(&self, name: &str, n_in: usize, n_out: usize) -> Result<Linear, LoadError> {
        let v = self.pp(name);
        let (w, b) = (v.get("weight", &[n_in, n_out])?, v.get("bias", &[n_out])?);
        Ok(v.layer(w, b, n_in, n_out))
    }

    /// `nn.LayerNorm(c)` with eps 1e-5.
    pub fn layer_norm(&self, name: &str, c: usize) -> Result<LayerNorm, LoadError> {
        let v = self.pp(name);
        Ok(LayerNorm {
            w: v.get("weight", &[c])?,
            b: v.get("bias", &[c])?,
            eps: 1e-5,
        })
    }

    /// `nn.Conv1d(c, c, width, groups=c)`: weight `[C, 1, W]`, kept as `[W, C]`.
    pub fn depthwise_conv(
        &self,
        name: &str,
        c: usize,
        width: usize,
    ) -> Result<DepthwiseConv, LoadError> {
        let v = self.pp(name);
        let w = v.get("weight", &[c, 1, width])?;
        Ok(DepthwiseConv {
            w: transpose(&w, c, width),
            b: v.get("bias", &[c])?,
            width,
        })
    }
}

/// `(rows, cols)` row-major to `(cols, rows)`: the one transpose every layout change goes through.
fn transpose(w: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = alloc::vec![0.0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = w[r * cols + c];
        }
    }
    t
}

/// Depthwise 1-D convolution over the token axis (`nn.Conv1d(C, C, W, groups=C)`): weight
/// stored `[C, 1, W]`, kept here as `[W, C]` so the channel loop is contiguous.
#[derive(Debug, Clone)]
pub struct DepthwiseConv {
    pub w: Vec<f32>, // (W, C)
    pub b: Vec<f32>, // (C)
    pub width: usize,
}

impl DepthwiseConv {
    /// One output row of the causal convolution: `out = b + sum_k w[k] * input(k)` over the `W`
    /// taps, oldest first; `input(k)` is the row tap `k` reads, `None` for the zero rows
    /// before the first token.
    pub fn apply<'u>(&self, ops: Ops, out: &mut [f32], input: impl Fn(usize) -> Option<&'u [f32]>) {
        let c = self.b.len();
        out[..c].copy_from_slice(&self.b);
        for k in 0..self.width {
            if let Some(u) = input(k) {
                ops.mul_add(&mut out[..c], &self.w[k * c..(k + 1) * c], &u[..c]);
            }
        }
    }
}

/// Bytes of scratch buffers on the heap (their capacities): what [`crate::Scratch::heap_bytes`]
/// reports for each architecture.
pub fn heap_bytes(bufs: &[&Vec<f32>]) -> usize {
    bufs.iter().map(|v| v.capacity() * size_of::<f32>()).sum()
}

/// Rows per pass through the row-wise layers (norms, projections, MLPs): the per-episode
/// scratch holds this many rows of each intermediate rather than the whole window. A multiple
/// of the SIMD kernels' four-row tile; no row's result depends on it.
pub const ROWS: usize = 8;

/// A block's channel MLP with its pre-norm: `x += W_2 act(W_1 LN(x) + b_1) + b_2`.
#[derive(Debug, Clone)]
pub struct Mlp {
    pub ln: LayerNorm,
    pub fc1: Linear, // (C, inner)
    pub fc2: Linear, // (inner, C)
    pub act: Activation,
}

impl Mlp {
    /// The residual MLP on each of `rows` rows of `x (rows, C)`, [`ROWS`] rows at a time through
    /// `u (ROWS, C)`, `m (ROWS, inner)` and `o (ROWS, C)`.
    pub fn add_to(&self, ops: Ops, x: &mut [f32], rows: usize, buf: RowBufs<'_>) {
        let (c, inner) = (self.fc2.n_out, self.fc1.n_out);
        let RowBufs { u, m, o } = buf;
        for r0 in (0..rows).step_by(ROWS) {
            let r = (rows - r0).min(ROWS);
            let xr = &mut x[r0 * c..(r0 + r) * c];
            ops.layer_norm_to(xr, r, &self.ln, u);
            ops.linear(u, r, &self.fc1, m); // (r, inner)
            ops.activate(&mut m[..r * inner], self.act);
            ops.linear(m, r, &self.fc2, o); // (r, C)
            add_assign(xr, &o[..r * c]);
        }
    }
}

/// The row buffers an [`Mlp`] works in: `u (ROWS, C)`, `m (ROWS, inner)`, `o (ROWS, C)`.
#[derive(Debug)]
pub struct RowBufs<'s> {
    pub u: &'s mut [f32],
    pub m: &'s mut [f32],
    pub o: &'s mut [f32],
}

/// The output head every architecture shares: `tanh(W LN_f(h) + b)` of the newest state token.
/// The DT family may drop the tanh (HF `action_tanh = False`) or scale the output (CORL's
/// `max_action`): [`ActionHead::with_output`].
#[derive(Debug, Clone)]
pub struct ActionHead {
    pub ln_f: LayerNorm,
    pub linear: Linear, // (C, A)
    /// Whether the output goes through tanh.
    pub tanh: bool,
    /// The output times this, in float32 (CORL: `tanh(.) * max_action`); 1 is exact.
    pub scale: f32,
}

impl ActionHead {
    /// `transformer.ln_f` (under `backbone`) and `predict_action.0` (under the root); tanh, scale 1.
    pub fn load(
        root: &Vb<'_, '_>,
        backbone: &Vb<'_, '_>,
        c: usize,
        a: usize,
    ) -> Result<Self, LoadError> {
        Ok(ActionHead {
            ln_f: backbone.layer_norm("ln_f", c)?,
            linear: root.pp("predict_action").linear("0", c, a)?,
            tanh: true,
            scale: 1.0,
        })
    }

    /// The head with tanh on or off and its output scaled by `scale`.
    pub fn with_output(self, tanh: bool, scale: f32) -> Self {
        ActionHead {
            tanh,
            scale,
            ..self
        }
    }

    /// The action `(A)` from the final hidden row `(C)`, which is normed in place.
    pub fn act(&self, ops: Ops, row: &mut [f32], action: &mut [f32]) {
        ops.layer_norm(row, 1, &self.ln_f);
        ops.linear(row, 1, &self.linear, action); // (A)
        if self.tanh {
            action.iter_mut().for_each(|v| *v = libm::tanhf(*v));
        }
        action.iter_mut().for_each(|v| *v *= self.scale);
    }
}

/// The three tokens of a step, in the order they enter the window: token `3 i + kind` of a
/// window is step `i`'s `kind`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TokenKind {
    /// The return-to-go or the histogram row.
    Conditioning = 0,
    State = 1,
    Action = 2,
}

impl TokenKind {
    /// A step's tokens, in window order.
    pub const ALL: [TokenKind; 3] = [TokenKind::Conditioning, TokenKind::State, TokenKind::Action];

    /// The kind of window token `row`: `row mod 3`.
    pub fn of_row(row: usize) -> TokenKind {
        TokenKind::ALL[row % 3]
    }

    /// The token's place within its step, 0, 1 or 2.
    pub fn index(self) -> usize {
        self as usize
    }
}

/// The per-step token embeddings every architecture shares: `Linear(x) + E_time[t]` for the
/// conditioning, state and action of a step, then one LayerNorm over all tokens.
#[derive(Debug, Clone)]
pub struct TokenEmbedding {
    pub timestep: Vec<f32>, // (T_ep, C)
    pub ret: Linear,        // (B or 1, C)
    pub state: Linear,      // (S, C)
    pub action: Linear,     // (A, C)
    pub ln: LayerNorm,
    pub hidden: usize,
}

impl TokenEmbedding {
    /// The embeddings as the policy's sizes give them.
    pub fn load(vb: &Vb<'_, '_>, dims: &Dims) -> Result<Self, LoadError> {
        let c = dims.hidden;
        Ok(TokenEmbedding {
            timestep: vb.get("embed_timestep.weight", &[dims.max_ep_len, c])?,
            ret: vb.linear("embed_return", dims.cond_dim, c)?,
            state: vb.linear("embed_state", dims.state_dim, c)?,
            action: vb.linear("embed_action", dims.act_dim, c)?,
            ln: vb.layer_norm("embed_ln", c)?,
            hidden: c,
        })
    }

    /// The window as DC and DMamba see it: left-padded to `k` steps with zero steps (timestep
    /// 0), the first `rows` tokens embedded and normed into `out (rows, C)`.
    pub fn embed_padded(&self, ops: Ops, ctx: &Context, k: usize, rows: usize, out: &mut [f32]) {
        let c = self.hidden;
        let pads = core::iter::repeat_n(&Slot::ZERO, k - ctx.len());
        for (i, slot) in pads.chain(ctx.steps()).enumerate() {
            for kind in TokenKind::ALL {
                let row = 3 * i + kind.index();
                if row < rows {
                    self.embed(ops, slot, kind, &mut out[row * c..(row + 1) * c]);
                }
            }
        }
        ops.layer_norm(out, rows, &self.ln);
    }

    /// Token `kind` of `slot`, before the LayerNorm.
    pub fn embed(&self, ops: Ops, slot: &Slot, kind: TokenKind, out: &mut [f32]) {
        let c = self.hidden;
        let (x, lin): (&[f32], &Linear) = match kind {
            TokenKind::Conditioning => (&slot.cond[..self.ret.n_in], &self.ret),
            TokenKind::State => (&slot.state[..self.state.n_in], &self.state),
            TokenKind::Action => (&slot.action[..self.action.n_in], &self.action),
        };
        ops.linear(x, 1, lin, &mut out[..c]);
        let ts = slot.timestep as usize;
        add_assign(&mut out[..c], &self.timestep[ts * c..(ts + 1) * c]);
    }
}
