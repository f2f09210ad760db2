//! Layers and the one place where reference tensors become them.
//!
//! All matrices are kept `[in, out]` row-major so that one kernel serves every layer: HF GPT-2
//! `Conv1D` weights are stored that way already, `nn.Linear` weights (`[out, in]`) are transposed
//! here, once, at load.

use alloc::format;
use alloc::string::String;
use alloc::vec::Vec;

use crate::format::{LoadError, PolicyFile};

/// Tensor lookup under a dotted prefix, as `VarBuilder::pp` in candle.
#[derive(Debug, Clone, Copy)]
pub struct Vb<'f, 'a> {
    file: &'f PolicyFile<'a>,
    prefix: &'f str,
}

/// An owned prefix for nested scopes.
#[derive(Debug)]
pub struct Scope<'f, 'a> {
    file: &'f PolicyFile<'a>,
    prefix: String,
}

impl<'f, 'a> Vb<'f, 'a> {
    pub fn root(file: &'f PolicyFile<'a>) -> Self {
        Vb { file, prefix: "" }
    }

    /// The scope `prefix.name`.
    pub fn pp(&self, name: &str) -> Scope<'f, 'a> {
        let prefix = if self.prefix.is_empty() {
            String::from(name)
        } else {
            format!("{}.{name}", self.prefix)
        };
        Scope {
            file: self.file,
            prefix,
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

    /// `nn.Linear(n_in, n_out)`: weight `[out, in]`, transposed here to `[in, out]`.
    pub fn linear(&self, name: &str, n_in: usize, n_out: usize) -> Result<Linear, LoadError> {
        let s = self.pp(name);
        let v = s.vb();
        let w = v.get("weight", &[n_out, n_in])?;
        let b = v.get("bias", &[n_out])?;
        Ok(Linear::new(transpose(&w, n_out, n_in), b, n_in, n_out))
    }

    /// HF `Conv1D(nf=n_out, nx=n_in)`: weight stored `[in, out]`, kept as is.
    pub fn conv1d_hf(&self, name: &str, n_in: usize, n_out: usize) -> Result<Linear, LoadError> {
        let s = self.pp(name);
        let v = s.vb();
        Ok(Linear::new(
            v.get("weight", &[n_in, n_out])?,
            v.get("bias", &[n_out])?,
            n_in,
            n_out,
        ))
    }

    /// `nn.LayerNorm(c)` with eps 1e-5.
    pub fn layer_norm(&self, name: &str, c: usize) -> Result<LayerNorm, LoadError> {
        let s = self.pp(name);
        let v = s.vb();
        Ok(LayerNorm {
            w: v.get("weight", &[c])?,
            b: v.get("bias", &[c])?,
            eps: 1e-5,
        })
    }
}

impl<'f, 'a> Scope<'f, 'a> {
    pub fn vb(&self) -> Vb<'_, 'a> {
        Vb {
            file: self.file,
            prefix: &self.prefix,
        }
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

impl<'f, 'a> Vb<'f, 'a> {
    pub fn depthwise_conv(
        &self,
        name: &str,
        c: usize,
        width: usize,
    ) -> Result<DepthwiseConv, LoadError> {
        let s = self.pp(name);
        let v = s.vb();
        let w = v.get("weight", &[c, 1, width])?;
        let wt = transpose(&w, c, width);
        Ok(DepthwiseConv {
            w: wt,
            b: v.get("bias", &[c])?,
            width,
        })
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
    pub fn load(
        vb: &Vb<'_, '_>,
        c: usize,
        cond: usize,
        s: usize,
        a: usize,
        t_ep: usize,
    ) -> Result<Self, LoadError> {
        Ok(TokenEmbedding {
            timestep: vb.get("embed_timestep.weight", &[t_ep, c])?,
            ret: vb.linear("embed_return", cond, c)?,
            state: vb.linear("embed_state", s, c)?,
            action: vb.linear("embed_action", a, c)?,
            ln: vb.layer_norm("embed_ln", c)?,
            hidden: c,
        })
    }

    /// The window as DC and DMamba see it: left-padded to `k` steps with zero steps (timestep
    /// 0), the first `rows` tokens embedded and normed into `out (rows, C)`.
    pub fn embed_padded(
        &self,
        ctx: &cedm_runtime::Context,
        k: usize,
        rows: usize,
        out: &mut [f32],
    ) {
        let h = self.hidden;
        let pads = core::iter::repeat_n(&cedm_runtime::Slot::ZERO, k - ctx.len());
        for (i, slot) in pads.chain(ctx.steps()).enumerate() {
            for kind in 0..3 {
                let row = 3 * i + kind;
                if row < rows {
                    self.embed(slot, kind, &mut out[row * h..(row + 1) * h]);
                }
            }
        }
        crate::kernels::layer_norm(out, rows, &self.ln);
    }

    /// Token `kind` (0 conditioning, 1 state, 2 action) of `slot`, before the LayerNorm.
    pub fn embed(&self, slot: &cedm_runtime::Slot, kind: usize, out: &mut [f32]) {
        let h = self.hidden;
        let (x, lin): (&[f32], &Linear) = match kind {
            0 => (&slot.cond[..self.ret.n_in], &self.ret),
            1 => (&slot.state[..self.state.n_in], &self.state),
            _ => (&slot.action[..self.action.n_in], &self.action),
        };
        crate::kernels::linear_row(x, lin, &mut out[..h]);
        let ts = slot.timestep as usize;
        crate::kernels::add_assign(&mut out[..h], &self.timestep[ts * h..(ts + 1) * h]);
    }
}

impl<'f, 'a> Vb<'f, 'a> {
    /// `nn.Linear(n_in, n_out, bias=False)`; the bias is kept as zeros so one kernel serves.
    pub fn linear_no_bias(
        &self,
        name: &str,
        n_in: usize,
        n_out: usize,
    ) -> Result<Linear, LoadError> {
        let s = self.pp(name);
        let w = s.vb().get("weight", &[n_out, n_in])?;
        let wt = transpose(&w, n_out, n_in);
        Ok(Linear::new(wt, alloc::vec![0.0; n_out], n_in, n_out))
    }
}
