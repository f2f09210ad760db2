//! The three forward passes on candle-core tensors, written from the references (kzl's GPT-2
//! copy for DT, `beanie00/Decision-ConvFormer`'s `Convolution`, mamba-ssm 1.2's `Mamba` with the
//! sequential selective scan) and `exporter/cedm_export/{dt,dc,dmamba}.py`, in their literal
//! padded form: the window is left-padded to `K` steps, DT masks the padding with `-1e4`, DC and
//! DMamba run the padding as real tokens.
//!
//! Nothing here is taken from `cedm-models`: no "real tokens only", no row blocking, no packed
//! panels, no streaming. Shapes: `K` steps, `T = 3K` tokens, `C` channels, `E` Mamba's inner
//! channels, `N` its state size, `R` its step rank.

use std::collections::HashMap;

use candle_core::{D, DType, Device, Result, Tensor};

/// Which of the three networks (each has a return-to-go and a histogram-conditioned kind; only
/// the width of `embed_return` differs, and that comes from the weights).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    Dt,
    Dc,
    Dmamba,
}

/// DT's MLP activation (transformers 4.5.1 `ACT2FN`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Act {
    Relu,
    /// `F.gelu`: the exact erf form.
    Gelu,
    /// `gelu_new`: `0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3)))`.
    GeluNew,
}

/// The sizes the oracle needs beyond what the weights' shapes say.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sizes {
    pub family: Family,
    pub state_dim: usize,
    pub act_dim: usize,
    /// 1 for return-to-go, `B` for a histogram row.
    pub cond_dim: usize,
    pub hidden: usize,
    pub n_layer: usize,
    /// `K`.
    pub context_len: usize,
    /// DT only.
    pub n_head: usize,
    pub act: Act,
}

/// Named float32 weights, as a state dict: the name is the PyTorch one.
#[derive(Debug, Default)]
pub struct Weights {
    map: HashMap<String, Tensor>,
}

impl Weights {
    pub fn insert(&mut self, name: &str, shape: &[usize], data: Vec<f32>) -> Result<()> {
        let t = Tensor::from_vec(data, shape, &Device::Cpu)?;
        self.map.insert(name.to_string(), t);
        Ok(())
    }

    fn get(&self, name: &str) -> Result<&Tensor> {
        self.map
            .get(name)
            .ok_or_else(|| candle_core::Error::Msg(format!("oracle: no weight '{name}'")))
    }
}

/// One window of real steps, oldest first (at most `K`; the newest is the step predicted).
#[derive(Debug, Clone, Default)]
pub struct Window {
    /// `(n, S)`, normalised.
    pub states: Vec<f32>,
    /// `(n, A)`; the newest is the zero placeholder.
    pub actions: Vec<f32>,
    /// `(n, cond_dim)`.
    pub cond: Vec<f32>,
    pub timesteps: Vec<u32>,
}

/// A network of any family on candle tensors.
#[derive(Debug)]
pub struct Oracle {
    pub sizes: Sizes,
    w: Weights,
    /// Round every matrix product's input to bf16 first (the AVX512-BF16 products of a
    /// bf16-stored policy, docs/format.md); attention's own products and the convolutions stay
    /// float32.
    bf16_products: bool,
}

impl Oracle {
    pub fn new(sizes: Sizes, w: Weights) -> Oracle {
        Oracle {
            sizes,
            w,
            bf16_products: false,
        }
    }

    /// The same network with its layers' products on bf16 inputs.
    pub fn with_bf16_products(self) -> Oracle {
        Oracle {
            bf16_products: true,
            ..self
        }
    }

    /// A layer's input as its product sees it.
    fn product_input(&self, x: &Tensor) -> Result<Tensor> {
        if self.bf16_products {
            x.to_dtype(DType::BF16)?.to_dtype(DType::F32)
        } else {
            Ok(x.clone())
        }
    }

    /// The references' `get_action`: keep the last `K` steps, left-pad to `K` (zeros,
    /// timestep 0; DT also builds the `[0]*(K-n) + [1]*n` mask), run the forward, return the
    /// newest step's action `(A)`.
    pub fn get_action(&self, win: &Window) -> Result<Vec<f32>> {
        let z = &self.sizes;
        let (s, a, cd, k) = (z.state_dim, z.act_dim, z.cond_dim, z.context_len);
        let n_all = win.timesteps.len();
        let n = n_all.min(k);
        let skip = n_all - n;
        let pad = k - n;
        let padded = |v: &[f32], w: usize| {
            let mut out = vec![0.0f32; pad * w];
            out.extend_from_slice(&v[skip * w..]);
            out
        };
        let dev = &Device::Cpu;
        let states = Tensor::from_vec(padded(&win.states, s), (k, s), dev)?;
        let actions = Tensor::from_vec(padded(&win.actions, a), (k, a), dev)?;
        let cond = Tensor::from_vec(padded(&win.cond, cd), (k, cd), dev)?;
        let mut ts = vec![0u32; pad];
        ts.extend_from_slice(&win.timesteps[skip..]);
        let ts = Tensor::from_vec(ts, k, dev)?;
        let mut mask = vec![0.0f32; pad];
        mask.extend(std::iter::repeat_n(1.0f32, n));
        let out = self.forward(&states, &actions, &cond, &ts, &mask)?; // (K, A)
        out.get(k - 1)?.to_vec1()
    }

    /// The action of every step's state token, `(K, A)`.
    fn forward(
        &self,
        states: &Tensor,
        actions: &Tensor,
        cond: &Tensor,
        ts: &Tensor,
        mask: &[f32],
    ) -> Result<Tensor> {
        let z = &self.sizes;
        let (k, c) = (z.context_len, z.hidden);
        let time = self.w.get("embed_timestep.weight")?.index_select(ts, 0)?; // (K, C)
        let r = (self.linear("embed_return", cond)? + &time)?;
        let st = (self.linear("embed_state", states)? + &time)?;
        let ac = (self.linear("embed_action", actions)? + &time)?;
        // torch.stack((r, s, a), dim=1) then reshape: token 3i is R_i, 3i+1 s_i, 3i+2 a_i
        let x = Tensor::stack(&[r, st, ac], 1)?.reshape((3 * k, c))?; // (T, C)
        let mut h = self.layer_norm("embed_ln", &x)?;
        for i in 0..z.n_layer {
            let p = format!("transformer.h.{i}");
            h = match z.family {
                Family::Dt => self.dt_block(&p, &h, mask)?,
                Family::Dc => self.dc_block(&p, &h)?,
                Family::Dmamba => self.dmamba_block(&p, &h)?,
            };
        }
        let h = self.layer_norm("transformer.ln_f", &h)?;
        let state_tokens = h.reshape((k, 3, c))?.narrow(1, 1, 1)?.reshape((k, c))?; // (K, C)
        self.linear("predict_action.0", &state_tokens)?.tanh()
    }

    // ---- layers -------------------------------------------------------------------------

    /// `nn.Linear`: `x W^T + b`, weight `[out, in]`.
    fn linear(&self, name: &str, x: &Tensor) -> Result<Tensor> {
        let y = self
            .product_input(x)?
            .matmul(&self.w.get(&format!("{name}.weight"))?.t()?)?;
        y.broadcast_add(self.w.get(&format!("{name}.bias"))?)
    }

    fn linear_no_bias(&self, name: &str, x: &Tensor) -> Result<Tensor> {
        self.product_input(x)?
            .matmul(&self.w.get(&format!("{name}.weight"))?.t()?)
    }

    /// HF `Conv1D`: `bias + x W`, weight `[in, out]`.
    fn conv1d_hf(&self, name: &str, x: &Tensor) -> Result<Tensor> {
        let y = self
            .product_input(x)?
            .matmul(self.w.get(&format!("{name}.weight"))?)?;
        y.broadcast_add(self.w.get(&format!("{name}.bias"))?)
    }

    /// `nn.LayerNorm(C, eps=1e-5)`: biased variance, `(x - mean) / sqrt(var + eps) * w + b`.
    fn layer_norm(&self, name: &str, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let y = xc.broadcast_div(&(var + 1e-5)?.sqrt()?)?;
        let y = y.broadcast_mul(self.w.get(&format!("{name}.weight"))?)?;
        y.broadcast_add(self.w.get(&format!("{name}.bias"))?)
    }

    fn activate(&self, x: &Tensor) -> Result<Tensor> {
        match self.sizes.act {
            Act::Relu => x.relu(),
            Act::Gelu => x.gelu_erf(),
            Act::GeluNew => x.gelu(),
        }
    }

    // ---- DT -----------------------------------------------------------------------------

    /// GPT-2 block: `h + attn(ln_1(h))`, then `h + mlp(ln_2(h))`.
    fn dt_block(&self, p: &str, h: &Tensor, mask: &[f32]) -> Result<Tensor> {
        let z = &self.sizes;
        let (c, heads) = (z.hidden, z.n_head);
        let t = 3 * z.context_len;
        let d = c / heads;
        let a = self.layer_norm(&format!("{p}.ln_1"), h)?;
        let qkv = self.conv1d_hf(&format!("{p}.attn.c_attn"), &a)?; // (T, 3C)
        let (q, k, v) = (
            qkv.narrow(1, 0, c)?,
            qkv.narrow(1, c, c)?,
            qkv.narrow(1, 2 * c, c)?,
        );
        let dev = &Device::Cpu;
        // the causal mask buffer: key j visible to query i when j <= i; else -1e4 (not -inf)
        let causal: Vec<u8> = (0..t * t).map(|ij| u8::from(ij % t <= ij / t)).collect();
        let causal = Tensor::from_vec(causal, (t, t), dev)?;
        let masked = Tensor::full(-10000.0f32, (t, t), dev)?;
        // the padding mask, per key: (1 - mask) * -10000, each step's mask on its 3 tokens
        let key_add: Vec<f32> = (0..t).map(|j| (1.0 - mask[j / 3]) * -10000.0).collect();
        let key_add = Tensor::from_vec(key_add, (1, t), dev)?;
        // w / float(v.size(-1)) ** 0.5: a division by the f32 square root
        let scale = Tensor::new(&[(d as f32).sqrt()], dev)?;
        let mut outs = Vec::with_capacity(heads);
        for j in 0..heads {
            let (qj, kj, vj) = (
                q.narrow(1, j * d, d)?,
                k.narrow(1, j * d, d)?,
                v.narrow(1, j * d, d)?,
            );
            let w = qj.matmul(&kj.t()?)?.broadcast_div(&scale)?; // (T, T)
            let w = causal.where_cond(&w, &masked)?.broadcast_add(&key_add)?;
            let w = w.broadcast_sub(&w.max_keepdim(D::Minus1)?)?.exp()?;
            let pr = w.broadcast_div(&w.sum_keepdim(D::Minus1)?)?;
            outs.push(pr.matmul(&vj.contiguous()?)?); // (T, d)
        }
        let o = Tensor::cat(&outs, 1)?; // heads merged in order, (T, C)
        let h = (h + self.conv1d_hf(&format!("{p}.attn.c_proj"), &o)?)?;
        let m = self.conv1d_hf(
            &format!("{p}.mlp.c_fc"),
            &self.layer_norm(&format!("{p}.ln_2"), &h)?,
        )?;
        let m = self.conv1d_hf(&format!("{p}.mlp.c_proj"), &self.activate(&m)?)?;
        h + m
    }

    // ---- DC and DMamba ------------------------------------------------------------------

    /// `Linear(C, inner)`, exact GELU, `Linear(inner, C)` (`nn.Sequential` names `.0`, `.2`).
    fn channel_mlp(&self, name: &str, x: &Tensor) -> Result<Tensor> {
        let m = self.linear(&format!("{name}.0"), x)?.gelu_erf()?;
        self.linear(&format!("{name}.2"), &m)
    }

    /// Depthwise `nn.Conv1d(ch, ch, W, groups=ch)` of `x (L, ch)` along the token axis, with
    /// `left` zero rows prepended and `padding` zeros on both sides; the first `keep` outputs.
    fn depthwise(
        &self,
        name: &str,
        x: &Tensor,
        left: usize,
        padding: usize,
        keep: usize,
    ) -> Result<Tensor> {
        let ch = x.dim(1)?;
        let xt = x
            .pad_with_zeros(0, left, 0)?
            .t()?
            .unsqueeze(0)?
            .contiguous()?; // (1, ch, L')
        let w = self.w.get(&format!("{name}.weight"))?; // (ch, 1, W)
        let y = xt.conv1d(w, padding, 1, 1, ch)?.squeeze(0)?; // (ch, L'')
        let y = y.narrow(1, 0, keep)?.t()?; // (keep, ch)
        y.broadcast_add(self.w.get(&format!("{name}.bias"))?)
    }

    /// MetaFormer block: `h + conv(ln_1(h))`, then `h + mlp(ln_2(h))`. The mixer runs the
    /// three convolutions over the whole interleaved sequence, `W - 1` zero rows in front, and
    /// keeps at token `p` the output of conv `p mod 3`.
    fn dc_block(&self, p: &str, h: &Tensor) -> Result<Tensor> {
        let t = h.dim(0)?;
        let u = self.layer_norm(&format!("{p}.ln_1"), h)?;
        let w = self.w.get(&format!("{p}.conv.rtg_conv1d.weight"))?.dim(2)?;
        let mut mixed: Option<Tensor> = None;
        for (m, name) in ["rtg_conv1d", "obs_conv1d", "act_conv1d"]
            .iter()
            .enumerate()
        {
            let out = self.depthwise(&format!("{p}.conv.{name}"), &u, w - 1, 0, t)?; // (T, C)
            let sel: Vec<u8> = (0..t).map(|i| u8::from(i % 3 == m)).collect();
            let sel = Tensor::from_vec(sel, (t, 1), &Device::Cpu)?.broadcast_as(out.shape())?;
            mixed = Some(match mixed {
                None => sel.where_cond(&out, &out.zeros_like()?)?,
                Some(acc) => sel.where_cond(&out, &acc)?,
            });
        }
        let mixed = mixed.ok_or_else(|| candle_core::Error::Msg("no convolution".into()))?;
        let h = (h + mixed)?;
        let m = self.channel_mlp(
            &format!("{p}.mlp"),
            &self.layer_norm(&format!("{p}.ln_2"), &h)?,
        )?;
        h + m
    }

    /// `x + Mamba(norm_mamba(x))`, then `x + mlp_channels(ln_2(x))`.
    fn dmamba_block(&self, p: &str, h: &Tensor) -> Result<Tensor> {
        let u = self.layer_norm(&format!("{p}.norm_mamba"), h)?;
        let y = self.mamba(&format!("{p}.mamba"), &u)?;
        let h = (h + y)?;
        let m = self.channel_mlp(
            &format!("{p}.mlp_channels"),
            &self.layer_norm(&format!("{p}.ln_2"), &h)?,
        )?;
        h + m
    }

    /// mamba-ssm 1.2's `Mamba.forward` on the CPU reference math, from a zero state.
    fn mamba(&self, p: &str, u: &Tensor) -> Result<Tensor> {
        let l = u.dim(0)?;
        let a_log = self.w.get(&format!("{p}.A_log"))?; // (E, N)
        let (e, n) = a_log.dims2()?;
        let d_conv = self.w.get(&format!("{p}.conv1d.weight"))?.dim(2)?;
        let r = self.w.get(&format!("{p}.dt_proj.weight"))?.dim(1)?;
        let xz = self.linear_no_bias(&format!("{p}.in_proj"), u)?; // (T, 2E)
        let (x, zg) = (xz.narrow(1, 0, e)?, xz.narrow(1, e, e)?);
        // Conv1d(padding = d_conv - 1), truncated to the first L outputs, then SiLU
        let x = self
            .depthwise(&format!("{p}.conv1d"), &x, 0, d_conv - 1, l)?
            .silu()?; // (T, E)
        let x_dbl = self.linear_no_bias(&format!("{p}.x_proj"), &x)?; // (T, R + 2N)
        let (dt, b, cm) = (
            x_dbl.narrow(1, 0, r)?,
            x_dbl.narrow(1, r, n)?,
            x_dbl.narrow(1, r + n, n)?,
        );
        let delta = softplus(&self.linear(&format!("{p}.dt_proj"), &dt)?)?; // (T, E)
        let a = a_log.exp()?.neg()?; // (E, N)
        let d = self.w.get(&format!("{p}.D"))?; // (E)
        let mut state = Tensor::zeros((e, n), DType::F32, &Device::Cpu)?;
        let mut ys = Vec::with_capacity(l);
        for t in 0..l {
            let (d_t, x_t) = (delta.get(t)?.unsqueeze(1)?, x.get(t)?); // (E, 1), (E)
            let (b_t, c_t) = (b.get(t)?.unsqueeze(0)?, cm.get(t)?.unsqueeze(0)?); // (1, N)
            let d_a = d_t.broadcast_mul(&a)?.exp()?; // exp(delta A), (E, N)
            // delta[:, t, :, None] * B[:, t, None, :] * x[:, t, :, None], in that order
            let d_bx = d_t.broadcast_mul(&b_t)?.broadcast_mul(&x_t.unsqueeze(1)?)?;
            state = ((d_a * &state)? + d_bx)?;
            let y_t = (state.broadcast_mul(&c_t)?.sum(1)? + (d * &x_t)?)?; // (E)
            ys.push(y_t);
        }
        let y = Tensor::stack(&ys, 0)?; // (T, E)
        self.linear_no_bias(&format!("{p}.out_proj"), &(y * zg.silu()?)?)
    }
}

/// `F.softplus` (beta 1, threshold 20): `v` above 20, else `log1p(exp(v))`, element by element.
fn softplus(v: &Tensor) -> Result<Tensor> {
    let (rows, cols) = v.dims2()?;
    let out: Vec<f32> = v
        .flatten_all()?
        .to_vec1::<f32>()?
        .into_iter()
        .map(|x| if x > 20.0 { x } else { x.exp().ln_1p() })
        .collect();
    Tensor::from_vec(out, (rows, cols), &Device::Cpu)
}

impl Oracle {
    /// The oracle of a policy file's float32 weights (every tensor but `cedm.*`), with its
    /// sizes from the JSON config; also returns the config.
    pub fn from_policy_file(
        bytes: &[u8],
    ) -> std::result::Result<(Oracle, serde_json::Value), String> {
        let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| format!("{e}"))?;
        let (_, meta) =
            safetensors::SafeTensors::read_metadata(bytes).map_err(|e| format!("{e}"))?;
        let json = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get("config"))
            .ok_or("no config in __metadata__")?;
        let cfg: serde_json::Value = serde_json::from_str(json).map_err(|e| format!("{e}"))?;
        let num = |k: &str| {
            cfg[k]
                .as_u64()
                .map(|v| v as usize)
                .ok_or(format!("config has no {k}"))
        };
        let arch = cfg["arch"].as_str().ok_or("config has no arch")?;
        let family = match arch.trim_start_matches("ce") {
            "dt" => Family::Dt,
            "dc" => Family::Dc,
            "dmamba" => Family::Dmamba,
            other => return Err(format!("unknown arch {other}")),
        };
        let act = match cfg["activation"].as_str() {
            Some("relu") => Act::Relu,
            Some("gelu") => Act::Gelu,
            Some("gelu_new") => Act::GeluNew,
            other => return Err(format!("unknown activation {other:?}")),
        };
        let mut w = Weights::default();
        let mut cond_dim = 0;
        for (name, t) in st.tensors() {
            if name.starts_with("cedm.") {
                continue;
            }
            let v: Vec<f32> = match t.dtype() {
                safetensors::Dtype::F32 => t
                    .data()
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
                other => return Err(format!("{name}: {other:?}, the oracle reads F32 files")),
            };
            if name == "embed_return.weight" {
                cond_dim = t.shape()[1];
            }
            w.insert(&name, t.shape(), v).map_err(|e| format!("{e}"))?;
        }
        let sizes = Sizes {
            family,
            state_dim: num("state_dim")?,
            act_dim: num("act_dim")?,
            cond_dim,
            hidden: num("hidden_size")?,
            n_layer: num("n_layer")?,
            context_len: num("context_len")?,
            n_head: num("n_head")?,
            act,
        };
        Ok((Oracle::new(sizes, w), cfg))
    }
}
