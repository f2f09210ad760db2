//! Layers and the one place where reference tensors become them.
//!
//! All matrices are kept `[in, out]` row-major so that one kernel serves every layer: HF GPT-2
//! `Conv1D` weights are stored that way already, `nn.Linear` weights (`[out, in]`) are transposed
//! here, once, at load.

use alloc::format;
use alloc::string::String;
use alloc::vec::Vec;

use crate::format::{Activation, LoadError, PolicyFile};
use crate::kernels::{Ops, add_assign};

/// Tensor lookup under a dotted prefix, as `VarBuilder::pp` in candle: one `pp` per nesting
/// level, e.g. `vb.pp("transformer").pp("h.0").pp("attn")`.
#[derive(Debug, Clone)]
pub struct Vb<'f, 'a> {
    file: &'f PolicyFile<'a>,
    prefix: String,
}

impl<'f, 'a> Vb<'f, 'a> {
    pub fn root(file: &'f PolicyFile<'a>) -> Self {
        Vb {
            file,
            prefix: String::new(),
        }
    }

    /// The scope `prefix.name`.
    pub fn pp(&self, name: &str) -> Vb<'f, 'a> {
        Vb {
            file: self.file,
            prefix: self.full(name),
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
    /// `weight` is stored as bf16 and the bf16 path was chosen before the load (elsewhere the
    /// panels would only take memory).
    fn layer(&self, w: Vec<f32>, b: Vec<f32>, n_in: usize, n_out: usize) -> Linear {
        let l = Linear::new(w, b, n_in, n_out);
        if self.is_bf16("weight") && crate::cpu::path() == crate::cpu::Path::Avx512Bf16 {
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

/// `y = x W + b` with `W` `[in, out]`.
#[derive(Debug, Clone)]
pub struct Linear {
    pub w: Vec<f32>, // (in, out)
    pub b: Vec<f32>, // (out)
    pub n_in: usize,
    pub n_out: usize,
    /// `W` and `b` in the SIMD kernels' panel layout (`simd::pack`), made once here; empty
    /// where no SIMD path can run (no_std, other targets).
    pub packed: Vec<f32>,
    /// `W` as bf16 pair panels (`simd::pack_bf16`) for the AVX512-BF16 product: made only for
    /// layers stored as bf16 (where rounding `W` to bf16 loses nothing), loaded on that path,
    /// with `K` up to `simd::avx512::BF16_K_MAX`; empty otherwise.
    pub bf16: Vec<u32>,
}

impl Linear {
    /// A layer from `w (in, out)` and `b (out)`, packed for the SIMD kernels.
    pub fn new(w: Vec<f32>, b: Vec<f32>, n_in: usize, n_out: usize) -> Linear {
        assert!(w.len() == n_in * n_out && b.len() == n_out);
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        let packed = crate::simd::pack(&w, &b, n_in, n_out);
        #[cfg(not(all(feature = "std", target_arch = "x86_64")))]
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
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if self.n_in <= crate::simd::avx512::BF16_K_MAX {
            let bf16 = crate::simd::pack_bf16(&self.w, self.n_in, self.n_out);
            return Linear { bf16, ..self };
        }
        self
    }
}

impl Linear {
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
#[derive(Debug, Clone)]
pub struct ActionHead {
    pub ln_f: LayerNorm,
    pub linear: Linear, // (C, A)
}

impl ActionHead {
    /// `transformer.ln_f` (under `backbone`) and `predict_action.0` (under the root).
    pub fn load(
        root: &Vb<'_, '_>,
        backbone: &Vb<'_, '_>,
        c: usize,
        a: usize,
    ) -> Result<Self, LoadError> {
        Ok(ActionHead {
            ln_f: backbone.layer_norm("ln_f", c)?,
            linear: root.pp("predict_action").linear("0", c, a)?,
        })
    }

    /// The action `(A)` from the final hidden row `(C)`, which is normed in place.
    pub fn act(&self, ops: Ops, row: &mut [f32], action: &mut [f32]) {
        ops.layer_norm(row, 1, &self.ln_f);
        ops.linear(row, 1, &self.linear, action); // (A)
        action.iter_mut().for_each(|v| *v = libm::tanhf(*v));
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
    /// The embeddings as the policy's config sizes them.
    pub fn from_config(vb: &Vb<'_, '_>, cfg: &crate::PolicyConfig) -> Result<Self, LoadError> {
        let c = cfg.hidden_size;
        Ok(TokenEmbedding {
            timestep: vb.get("embed_timestep.weight", &[cfg.max_ep_len, c])?,
            ret: vb.linear("embed_return", crate::cond_dim(cfg), c)?,
            state: vb.linear("embed_state", cfg.state_dim, c)?,
            action: vb.linear("embed_action", cfg.act_dim, c)?,
            ln: vb.layer_norm("embed_ln", c)?,
            hidden: c,
        })
    }

    /// The window as DC and DMamba see it: left-padded to `k` steps with zero steps (timestep
    /// 0), the first `rows` tokens embedded and normed into `out (rows, C)`.
    pub fn embed_padded(
        &self,
        ops: Ops,
        ctx: &cedm_runtime::Context,
        k: usize,
        rows: usize,
        out: &mut [f32],
    ) {
        let c = self.hidden;
        let pads = core::iter::repeat_n(&cedm_runtime::Slot::ZERO, k - ctx.len());
        for (i, slot) in pads.chain(ctx.steps()).enumerate() {
            for kind in 0..3 {
                let row = 3 * i + kind;
                if row < rows {
                    self.embed(ops, slot, kind, &mut out[row * c..(row + 1) * c]);
                }
            }
        }
        ops.layer_norm(out, rows, &self.ln);
    }

    /// Token `kind` (0 conditioning, 1 state, 2 action) of `slot`, before the LayerNorm.
    pub fn embed(&self, ops: Ops, slot: &cedm_runtime::Slot, kind: usize, out: &mut [f32]) {
        let c = self.hidden;
        let (x, lin): (&[f32], &Linear) = match kind {
            0 => (&slot.cond[..self.ret.n_in], &self.ret),
            1 => (&slot.state[..self.state.n_in], &self.state),
            _ => (&slot.action[..self.action.n_in], &self.action),
        };
        ops.linear(x, 1, lin, &mut out[..c]);
        let ts = slot.timestep as usize;
        add_assign(&mut out[..c], &self.timestep[ts * c..(ts + 1) * c]);
    }
}
