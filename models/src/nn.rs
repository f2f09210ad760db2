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
        let mut wt = alloc::vec![0.0f32; n_in * n_out];
        for o in 0..n_out {
            for i in 0..n_in {
                wt[i * n_out + o] = w[o * n_in + i];
            }
        }
        Ok(Linear {
            w: wt,
            b,
            n_in,
            n_out,
        })
    }

    /// HF `Conv1D(nf=n_out, nx=n_in)`: weight stored `[in, out]`, kept as is.
    pub fn conv1d_hf(&self, name: &str, n_in: usize, n_out: usize) -> Result<Linear, LoadError> {
        let s = self.pp(name);
        let v = s.vb();
        Ok(Linear {
            w: v.get("weight", &[n_in, n_out])?,
            b: v.get("bias", &[n_out])?,
            n_in,
            n_out,
        })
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

/// `y = x W + b` with `W` `[in, out]`.
#[derive(Debug, Clone)]
pub struct Linear {
    pub w: Vec<f32>, // (in, out)
    pub b: Vec<f32>, // (out)
    pub n_in: usize,
    pub n_out: usize,
}

/// LayerNorm over the last axis: `(x - mean) / sqrt(var + eps) * w + b`, biased variance.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    pub w: Vec<f32>,
    pub b: Vec<f32>,
    pub eps: f32,
}
