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

use crate::common::{Common, Dims};
use crate::format::{Activation, LoadError, PolicyConfig, PolicyFile, required};
use crate::kernels::{Ops, Scan, add_assign};
use crate::layers::{LayerNorm, Linear};
use crate::nn::{ActionHead, DepthwiseConv, Mlp, ROWS, RowBufs, TokenEmbedding, Vb};

/// The sizes of a DMamba/CEDMamba, made once from the policy config (mamba-ssm's names in
/// brackets).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DmambaConfig {
    pub dims: Dims,
    /// `E` inner channels (`d_inner = expand * C`).
    pub e: usize,
    /// `N` SSM state size (`d_state`).
    pub n: usize,
    /// `R` rank of the step projection (`dt_rank`).
    pub r: usize,
    /// The causal convolution's width (`d_conv`).
    pub d_conv: usize,
}

impl DmambaConfig {
    pub fn new(c: &PolicyConfig) -> Result<DmambaConfig, LoadError> {
        Ok(DmambaConfig {
            dims: Dims::new(c),
            e: required(c.d_inner, "d_inner")?,
            n: required(c.d_state, "d_state")?,
            r: required(c.dt_rank, "dt_rank")?,
            d_conv: required(c.d_conv, "d_conv")?,
        })
    }

    /// The width of `x_proj`'s output per token: `dt (R)`, `B (N)`, `C (N)`.
    pub fn x_proj_width(&self) -> usize {
        self.r + 2 * self.n
    }
}

#[derive(Debug, Clone)]
struct Block {
    norm_mamba: LayerNorm,
    x_in: Linear,        // (C, E): the x half of in_proj, no bias
    z_in: Linear,        // (C, E): its gate half
    conv: DepthwiseConv, // (d_conv, E)
    x_proj: Linear,      // (E, R + 2N), no bias
    dt_proj: Linear,     // (R, E)
    a_t: Vec<f32>,       // (N, E) = -exp(A_log), transposed so the scan runs over channels
    d: Vec<f32>,         // (E)
    out_proj: Linear,    // (E, C), no bias
    mlp: Mlp,            // ln_2, (C, inner), GELU, (inner, C)
}

/// An immutable DMamba/CEDMamba.
#[derive(Debug)]
pub struct Dmamba {
    common: Common,
    cfg: DmambaConfig,
    embed: TokenEmbedding,
    blocks: Vec<Block>,
    head: ActionHead,
}

/// Per-episode buffers of a [`Dmamba`]: the residual stream of the window and [`ROWS`] rows of
/// every intermediate, the scan's state carried from one row chunk to the next.
#[derive(Debug)]
pub struct DmambaScratch {
    x: Vec<f32>,     // (T, C) residual stream
    u: Vec<f32>,     // (ROWS, C)
    xh: Vec<f32>,    // (d_conv - 1 + ROWS, E): the conv's past rows, then the chunk's x half
    z: Vec<f32>,     // (ROWS, E)
    xc: Vec<f32>,    // (ROWS, E)
    xdbl: Vec<f32>,  // (ROWS, R + 2N)
    delta: Vec<f32>, // (ROWS, E)
    y: Vec<f32>,     // (ROWS, E)
    state: Vec<f32>, // (N, E)
    m: Vec<f32>,     // (ROWS, inner)
    o: Vec<f32>,     // (ROWS, C)
}

impl DmambaScratch {
    /// Bytes of the buffers on the heap (`Vec` capacities).
    pub fn heap_bytes(&self) -> usize {
        crate::nn::heap_bytes(&[
            &self.x,
            &self.u,
            &self.xh,
            &self.z,
            &self.xc,
            &self.xdbl,
            &self.delta,
            &self.y,
            &self.state,
            &self.m,
            &self.o,
        ])
    }
}

impl Dmamba {
    pub fn new(common: Common, file: &PolicyFile<'_>) -> Result<Dmamba, LoadError> {
        let cfg = DmambaConfig::new(&common.config)?;
        let dims = cfg.dims;
        let (c, e, n, r) = (dims.hidden, cfg.e, cfg.n, cfg.r);
        let vb = Vb::root(file, common.bf16_products);
        let tf = vb.pp("transformer");
        let mut blocks = Vec::with_capacity(dims.n_layer);
        for i in 0..dims.n_layer {
            let b = tf.pp(&alloc::format!("h.{i}"));
            let m = b.pp("mamba");
            let a_log = m.get("A_log", &[e, n])?;
            let in_proj = m.linear_no_bias("in_proj", c, 2 * e)?;
            blocks.push(Block {
                norm_mamba: b.layer_norm("norm_mamba", c)?,
                x_in: in_proj.columns(0, e),
                z_in: in_proj.columns(e, 2 * e),
                conv: m.depthwise_conv("conv1d", e, cfg.d_conv)?,
                x_proj: m.linear_no_bias("x_proj", e, cfg.x_proj_width())?,
                dt_proj: m.linear("dt_proj", r, e)?,
                a_t: (0..n * e)
                    .map(|i| -libm::expf(a_log[(i % e) * n + i / e]))
                    .collect(),
                d: m.get("D", &[e])?,
                out_proj: m.linear_no_bias("out_proj", e, c)?,
                mlp: Mlp {
                    ln: b.layer_norm("ln_2", c)?,
                    fc1: b.linear("mlp_channels.0", c, dims.n_inner)?,
                    fc2: b.linear("mlp_channels.2", dims.n_inner, c)?,
                    act: Activation::Gelu,
                },
            });
        }
        Ok(Dmamba {
            embed: TokenEmbedding::load(&vb, &dims)?,
            head: ActionHead::load(&vb, &tf, c, dims.act_dim)?,
            blocks,
            common,
            cfg,
        })
    }

    pub fn common(&self) -> &Common {
        &self.common
    }

    pub fn config(&self) -> &DmambaConfig {
        &self.cfg
    }

    pub fn scratch(&self) -> DmambaScratch {
        let cfg = &self.cfg;
        let (c, e) = (cfg.dims.hidden, cfg.e);
        DmambaScratch {
            x: vec![0.0; cfg.dims.step_tokens() * c],
            u: vec![0.0; ROWS * c],
            xh: vec![0.0; (cfg.d_conv - 1 + ROWS) * e],
            z: vec![0.0; ROWS * e],
            xc: vec![0.0; ROWS * e],
            xdbl: vec![0.0; ROWS * cfg.x_proj_width()],
            delta: vec![0.0; ROWS * e],
            y: vec![0.0; ROWS * e],
            state: vec![0.0; cfg.n * e],
            m: vec![0.0; ROWS * cfg.dims.n_inner],
            o: vec![0.0; ROWS * c],
        }
    }

    /// The action for the newest step: the padded window from a zero state, as the reference.
    pub fn forward(&self, ctx: &Context, s: &mut DmambaScratch, action: &mut [f32]) {
        self.forward_with(Ops::Fast, ctx, s, action)
    }

    /// [`Dmamba::forward`] with the plain reference kernels: the oracle. Allocates.
    pub fn forward_reference(&self, ctx: &Context, action: &mut [f32]) {
        let mut s = self.scratch();
        self.forward_with(Ops::Reference, ctx, &mut s, action)
    }

    /// Every block runs the window's rows in order, [`ROWS`] at a time: the convolution is
    /// causal (the chunk's x half follows the last `d_conv - 1` rows of the one before) and the
    /// scan carries its state from chunk to chunk, so each row sees exactly what the
    /// whole-window form gives it.
    ///
    /// # Shapes
    /// `T = 3K - 1` tokens of `C` channels; `E` inner channels, `N` state size.
    fn forward_with(&self, ops: Ops, ctx: &Context, s: &mut DmambaScratch, action: &mut [f32]) {
        let cfg = &self.cfg;
        let (c, e, n, r) = (cfg.dims.hidden, cfg.e, cfg.n, cfg.r);
        let (t, rn, w1) = (cfg.dims.step_tokens(), cfg.x_proj_width(), cfg.d_conv - 1);
        let DmambaScratch {
            x,
            u,
            xh,
            z,
            xc,
            xdbl,
            delta,
            y,
            state,
            m,
            o,
        } = s;
        self.embed
            .embed_padded(ops, ctx, cfg.dims.context_len, t, x); // (T, C)
        let last = self.blocks.len() - 1;
        for (li, blk) in self.blocks.iter().enumerate() {
            // the last block only needs the newest state token's row past its scan
            let q_from = if li == last { t - 1 } else { 0 };
            state.fill(0.0); // the reference's zero SSM state
            xh[..w1 * e].fill(0.0); // and the conv's zero rows before the first token
            for r0 in (0..t).step_by(ROWS) {
                let r1 = (r0 + ROWS).min(t);
                let rows = r1 - r0;
                ops.layer_norm_to(&x[r0 * c..], rows, &blk.norm_mamba, u); // (rows, C)
                ops.linear(u, rows, &blk.x_in, &mut xh[w1 * e..]); // (rows, E)
                // causal depthwise conv over tokens on the x half, then SiLU
                for i in 0..rows {
                    let out = &mut xc[i * e..(i + 1) * e];
                    let xh = &*xh;
                    blk.conv
                        .apply(ops, out, |kk| Some(&xh[(i + kk) * e..(i + kk + 1) * e]));
                    ops.silu(out);
                }
                ops.linear(xc, rows, &blk.x_proj, xdbl); // (rows, R + 2N)
                for i in 0..rows {
                    let dt = &xdbl[i * rn..i * rn + r];
                    ops.linear(dt, 1, &blk.dt_proj, &mut delta[i * e..(i + 1) * e]);
                }
                ops.softplus(&mut delta[..rows * e]);
                ops.scan(Scan {
                    t: rows,
                    e,
                    n,
                    delta,
                    x: xc,
                    bc: &xdbl[r..],
                    stride: rn,
                    a_t: &blk.a_t,
                    d: &blk.d,
                    h: state,
                    y,
                });
                xh.copy_within(rows * e..(rows + w1) * e, 0); // the next chunk's past rows
                if r1 <= q_from {
                    continue;
                }
                // gate and project only the rows the next stage needs
                let q0 = r0.max(q_from);
                let qr = r1 - q0;
                ops.linear(&u[(q0 - r0) * c..], qr, &blk.z_in, z); // (qr, E)
                let yq = &mut y[(q0 - r0) * e..rows * e];
                for (yp, zp) in yq.chunks_exact_mut(e).zip(z.chunks_exact(e)) {
                    ops.mul_silu(yp, zp);
                }
                ops.linear(yq, qr, &blk.out_proj, o); // (qr, C)
                let xr = &mut x[q0 * c..r1 * c];
                add_assign(xr, &o[..qr * c]);
                let bufs = RowBufs {
                    u: &mut *u,
                    m: &mut *m,
                    o: &mut *o,
                };
                blk.mlp.add_to(ops, xr, qr, bufs);
            }
        }
        self.head.act(ops, &mut x[(t - 1) * c..t * c], action);
    }
}
