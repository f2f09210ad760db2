//! A random policy and a random episode: the sizes, a state dict of random weights under the
//! references' names, the policy file the exporter would write for it (docs/format.md: the
//! weights in F32, F16 or BF16, `cedm.*` normalisation, bins and target rows, the JSON config in
//! `__metadata__`), and the observations, rewards and actions of one episode.

use std::collections::HashMap;

use half::{bf16, f16};
use safetensors::tensor::{Dtype, TensorView};

use super::model::{Act, Family, Oracle, Sizes, Weights, Window};

/// splitmix64: a small deterministic generator, so a case is fixed by its seed alone.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed ^ 0x9e37_79b9_7f4a_7c15)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        let u = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * u
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f32 {
        let u1 = self.uniform(f32::EPSILON, 1.0);
        let u2 = self.uniform(0.0, 1.0);
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f32::consts::PI * u2).cos()
    }

    fn vec(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| self.uniform(lo, hi)).collect()
    }
}

/// How the weights are stored in the file (compute is float32 either way).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Storage {
    F32,
    F16,
    Bf16,
}

impl Storage {
    /// The value the runtime reads back: rounded to the stored type, widened to float32.
    pub fn round(self, v: f32) -> f32 {
        match self {
            Storage::F32 => v,
            Storage::F16 => f16::from_f32(v).to_f32(),
            Storage::Bf16 => bf16::from_f32(v).to_f32(),
        }
    }

    fn encode(self, v: &[f32]) -> (Dtype, Vec<u8>) {
        match self {
            Storage::F32 => (Dtype::F32, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            Storage::F16 => (
                Dtype::F16,
                v.iter()
                    .flat_map(|x| f16::from_f32(*x).to_le_bytes())
                    .collect(),
            ),
            Storage::Bf16 => (
                Dtype::BF16,
                v.iter()
                    .flat_map(|x| bf16::from_f32(*x).to_le_bytes())
                    .collect(),
            ),
        }
    }
}

/// The sizes of one random policy and the seed of its weights and episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Case {
    pub family: Family,
    pub histogram: bool,
    pub state_dim: usize,
    pub act_dim: usize,
    pub hidden: usize,
    pub n_layer: usize,
    /// DT: heads and MLP width (DC and DMamba: 1 and `4C`, hard-coded by their references).
    pub n_head: usize,
    pub n_inner: usize,
    pub act: Act,
    pub context_len: usize,
    pub n_bins: usize,
    /// DC.
    pub conv_window: usize,
    /// DMamba: `E`, `N`, the conv width and `R`.
    pub d_inner: usize,
    pub d_state: usize,
    pub d_conv: usize,
    pub dt_rank: usize,
    /// Steps of the episode (more than `K`, so the window slides).
    pub steps: usize,
    pub seed: u64,
}

/// One named tensor of the state dict, float32.
pub type Named = (String, Vec<usize>, Vec<f32>);

impl Case {
    pub fn arch(&self) -> &'static str {
        match (self.family, self.histogram) {
            (Family::Dt, false) => "dt",
            (Family::Dt, true) => "cedt",
            (Family::Dc, false) => "dc",
            (Family::Dc, true) => "cedc",
            (Family::Dmamba, false) => "dmamba",
            (Family::Dmamba, true) => "cedmamba",
        }
    }

    pub fn cond_dim(&self) -> usize {
        if self.histogram { self.n_bins } else { 1 }
    }

    /// Rows of `embed_timestep`: a few more than the episode needs.
    pub fn max_ep_len(&self) -> usize {
        self.steps + 3
    }

    fn act_name(&self) -> &'static str {
        match self.act {
            Act::Relu => "relu",
            Act::Gelu => "gelu",
            Act::GeluNew => "gelu_new",
        }
    }

    pub fn sizes(&self) -> Sizes {
        Sizes {
            family: self.family,
            state_dim: self.state_dim,
            act_dim: self.act_dim,
            cond_dim: self.cond_dim(),
            hidden: self.hidden,
            n_layer: self.n_layer,
            context_len: self.context_len,
            n_head: self.n_head,
            act: self.act,
        }
    }

    /// The random state dict, under the references' names and shapes (docs/format.md).
    pub fn state_dict(&self) -> Vec<Named> {
        let mut sd = Sd {
            rng: Rng::new(self.seed),
            out: Vec::new(),
        };
        let c = self.hidden;
        let (s, a, cd) = (self.state_dim, self.act_dim, self.cond_dim());
        for i in 0..self.n_layer {
            let p = format!("transformer.h.{i}");
            match self.family {
                Family::Dt => {
                    sd.layer_norm(&format!("{p}.ln_1"), c);
                    // queries and keys large enough that the softmax is far from uniform
                    sd.conv1d_hf(&format!("{p}.attn.c_attn"), c, 3 * c, 3.0);
                    sd.conv1d_hf(&format!("{p}.attn.c_proj"), c, c, 1.0);
                    sd.layer_norm(&format!("{p}.ln_2"), c);
                    sd.conv1d_hf(&format!("{p}.mlp.c_fc"), c, self.n_inner, 1.5);
                    sd.conv1d_hf(&format!("{p}.mlp.c_proj"), self.n_inner, c, 1.0);
                }
                Family::Dc => {
                    sd.layer_norm(&format!("{p}.ln_1"), c);
                    for m in ["rtg_conv1d", "obs_conv1d", "act_conv1d"] {
                        sd.depthwise(&format!("{p}.conv.{m}"), c, self.conv_window);
                    }
                    sd.layer_norm(&format!("{p}.ln_2"), c);
                    sd.linear(&format!("{p}.mlp.0"), c, 4 * c, true, 1.5);
                    sd.linear(&format!("{p}.mlp.2"), 4 * c, c, true, 1.0);
                }
                Family::Dmamba => {
                    let (e, n, r) = (self.d_inner, self.d_state, self.dt_rank);
                    sd.layer_norm(&format!("{p}.norm_mamba"), c);
                    let a_log = (0..e * n)
                        .map(|_| sd.rng.uniform(0.5, n as f32 + 1.0).ln())
                        .collect();
                    sd.put(&format!("{p}.mamba.A_log"), &[e, n], a_log);
                    let d = sd.rng.vec(e, -1.0, 1.0);
                    sd.put(&format!("{p}.mamba.D"), &[e], d);
                    sd.linear(&format!("{p}.mamba.in_proj"), c, 2 * e, false, 1.5);
                    sd.depthwise(&format!("{p}.mamba.conv1d"), e, self.d_conv);
                    sd.linear(&format!("{p}.mamba.x_proj"), e, r + 2 * n, false, 1.5);
                    sd.linear(&format!("{p}.mamba.dt_proj"), r, e, true, 1.0);
                    // inverse-softplus-like biases (steps of 0.007 to 1.2), and in some cases
                    // one channel past softplus' threshold of 20, where it is the identity
                    let bias: Vec<f32> = {
                        let mut b = sd.rng.vec(e, -5.0, 0.5);
                        if sd.rng.uniform(0.0, 1.0) < 0.4 {
                            b[0] = sd.rng.uniform(21.0, 24.0);
                        }
                        b
                    };
                    sd.replace(&format!("{p}.mamba.dt_proj.bias"), bias);
                    sd.linear(&format!("{p}.mamba.out_proj"), e, c, false, 1.0);
                    sd.layer_norm(&format!("{p}.ln_2"), c);
                    sd.linear(&format!("{p}.mlp_channels.0"), c, 4 * c, true, 1.5);
                    sd.linear(&format!("{p}.mlp_channels.2"), 4 * c, c, true, 1.0);
                }
            }
        }
        sd.layer_norm("transformer.ln_f", c);
        let t_ep = self.max_ep_len();
        let time = sd.rng.vec(t_ep * c, -0.5, 0.5);
        sd.put("embed_timestep.weight", &[t_ep, c], time);
        sd.linear("embed_return", cd, c, true, 1.0);
        sd.linear("embed_state", s, c, true, 1.0);
        sd.linear("embed_action", a, c, true, 1.0);
        sd.layer_norm("embed_ln", c);
        sd.linear("predict_action.0", c, a, true, 1.0);
        if self.family == Family::Dt {
            // in the reference's state dict, unused for actions
            let wte = sd.rng.vec(c, -0.1, 0.1);
            sd.put("transformer.wte.weight", &[1, c], wte);
            sd.linear("predict_state", c, s, true, 1.0);
            sd.linear("predict_return", c, 1, true, 1.0);
        }
        sd.out
    }

    /// The oracle on the weights as the runtime reads them back from `storage`.
    pub fn oracle(&self, sd: &[Named], storage: Storage) -> candle_core::Result<Oracle> {
        let mut w = Weights::default();
        for (name, shape, v) in sd {
            let v: Vec<f32> = v.iter().map(|x| storage.round(*x)).collect();
            w.insert(name, shape, v)?;
        }
        Ok(Oracle::new(self.sizes(), w))
    }

    /// The policy file, as `python -m cedm_export export` writes it (docs/format.md).
    pub fn policy_file(&self, sd: &[Named], storage: Storage, ep: &Episode) -> Vec<u8> {
        let (s, b) = (self.state_dim, self.n_bins);
        let f32_bytes = |v: &[f32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        let f64_bytes = |v: &[f64]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = sd
            .iter()
            .map(|(name, shape, v)| {
                let (dt, bytes) = storage.encode(v);
                (name.clone(), dt, shape.clone(), bytes)
            })
            .collect();
        owned.push((
            "cedm.state_mean".into(),
            Dtype::F32,
            vec![s],
            f32_bytes(&ep.mean),
        ));
        owned.push((
            "cedm.state_std".into(),
            Dtype::F32,
            vec![s],
            f32_bytes(&ep.std),
        ));
        owned.push((
            "cedm.bin_edges".into(),
            Dtype::F64,
            vec![b + 1],
            f64_bytes(&ep.edges),
        ));
        owned.push((
            "cedm.target_hist".into(),
            Dtype::F64,
            vec![b],
            f64_bytes(&ep.target_hist),
        ));
        if self.histogram {
            owned.push((
                "cedm.target_rows".into(),
                Dtype::F32,
                vec![self.steps, b],
                f32_bytes(&ep.rows),
            ));
        }
        let mut config = serde_json::json!({
            "arch": self.arch(),
            "conditioning": if self.histogram { "histogram" } else { "return_to_go" },
            "state_dim": s,
            "act_dim": self.act_dim,
            "hidden_size": self.hidden,
            "n_layer": self.n_layer,
            "n_head": self.n_head,
            "n_inner": self.n_inner,
            "context_len": self.context_len,
            "max_ep_len": self.max_ep_len(),
            "activation": self.act_name(),
            "env": "oracle",
            "feature_index": 0,
            "n_bins": b,
            "target_episode": 0,
            "target_len": self.steps,
            "target_return": ep.target_return,
            "provenance": {"dataset": "(random)", "checkpoint": "(random)", "exporter_commit": ""},
        });
        let obj = config.as_object_mut().expect("a JSON object");
        if self.histogram {
            obj.insert("hist_mode".into(), "cdt".into());
        } else {
            obj.insert("return_scale".into(), ep.return_scale.into());
        }
        match self.family {
            Family::Dt => {}
            Family::Dc => {
                obj.insert("conv_window".into(), self.conv_window.into());
            }
            Family::Dmamba => {
                obj.insert("d_inner".into(), self.d_inner.into());
                obj.insert("d_state".into(), self.d_state.into());
                obj.insert("d_conv".into(), self.d_conv.into());
                obj.insert("dt_rank".into(), self.dt_rank.into());
            }
        }
        let meta = HashMap::from([
            ("format_version".to_string(), "1".to_string()),
            ("config".to_string(), config.to_string()),
        ]);
        let views: Vec<(String, TensorView<'_>)> = owned
            .iter()
            .map(|(name, dt, shape, bytes)| {
                let view =
                    TensorView::new(*dt, shape.clone(), bytes).expect("bytes match the shape");
                (name.clone(), view)
            })
            .collect();
        safetensors::tensor::serialize(views, Some(meta)).expect("a policy file")
    }
}

/// A state dict being filled with random weights.
struct Sd {
    rng: Rng,
    out: Vec<Named>,
}

impl Sd {
    fn put(&mut self, name: &str, shape: &[usize], v: Vec<f32>) {
        self.out.push((name.to_string(), shape.to_vec(), v));
    }

    fn replace(&mut self, name: &str, v: Vec<f32>) {
        if let Some(t) = self.out.iter_mut().find(|t| t.0 == name) {
            t.2 = v;
        }
    }

    /// `nn.Linear(n_in, n_out)`: weight `[out, in]`, uniform within `gain / sqrt(in)`.
    fn linear(&mut self, name: &str, n_in: usize, n_out: usize, bias: bool, gain: f32) {
        let b = gain / (n_in as f32).sqrt();
        let w = self.rng.vec(n_out * n_in, -b, b);
        self.put(&format!("{name}.weight"), &[n_out, n_in], w);
        if bias {
            let b = self.rng.vec(n_out, -0.2, 0.2);
            self.put(&format!("{name}.bias"), &[n_out], b);
        }
    }

    /// HF `Conv1D(nf, nx)`: weight `[in, out]`.
    fn conv1d_hf(&mut self, name: &str, n_in: usize, n_out: usize, gain: f32) {
        let b = gain / (n_in as f32).sqrt();
        let w = self.rng.vec(n_in * n_out, -b, b);
        self.put(&format!("{name}.weight"), &[n_in, n_out], w);
        let b = self.rng.vec(n_out, -0.2, 0.2);
        self.put(&format!("{name}.bias"), &[n_out], b);
    }

    fn layer_norm(&mut self, name: &str, n: usize) {
        let w = self.rng.vec(n, 0.7, 1.3);
        self.put(&format!("{name}.weight"), &[n], w);
        let b = self.rng.vec(n, -0.2, 0.2);
        self.put(&format!("{name}.bias"), &[n], b);
    }

    /// `nn.Conv1d(ch, ch, w, groups=ch)`: weight `[ch, 1, w]`.
    fn depthwise(&mut self, name: &str, ch: usize, w: usize) {
        let b = 1.0 / (w as f32).sqrt();
        let k = self.rng.vec(ch * w, -b, b);
        self.put(&format!("{name}.weight"), &[ch, 1, w], k);
        let b = self.rng.vec(ch, -0.2, 0.2);
        self.put(&format!("{name}.bias"), &[ch], b);
    }
}

/// One random episode and the file's normalisation, bins and target.
#[derive(Debug, Clone)]
pub struct Episode {
    pub state_dim: usize,
    pub act_dim: usize,
    /// Histogram kinds: the conditioning rows are `B` wide; otherwise the token is the return.
    pub histogram: bool,
    pub n_bins: usize,
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub edges: Vec<f64>,
    pub target_hist: Vec<f64>,
    /// `(steps, B)`: the target's conditioning rows (histogram kinds).
    pub rows: Vec<f32>,
    pub target_return: f64,
    pub return_scale: f64,
    /// `(steps, S)` raw observations, `(steps)` rewards, `(steps, A)` the actions fed back.
    pub obs: Vec<f32>,
    pub rewards: Vec<f64>,
    pub actions: Vec<f32>,
}

impl Episode {
    pub fn random(case: &Case) -> Episode {
        let mut rng = Rng::new(case.seed.wrapping_mul(31).wrapping_add(7));
        let (s, a, b, steps) = (case.state_dim, case.act_dim, case.n_bins, case.steps);
        let mean = rng.vec(s, -1.0, 1.0);
        let std = rng.vec(s, 0.5, 2.0);
        let mut edges = vec![-1.0f64];
        for _ in 0..b {
            let last = edges[edges.len() - 1];
            edges.push(last + rng.uniform(0.1, 1.0) as f64);
        }
        let raw: Vec<f64> = (0..b).map(|_| rng.uniform(0.0, 1.0) as f64).collect();
        let sum: f64 = raw.iter().sum();
        let target_hist = raw.iter().map(|v| v / (sum + 1e-12)).collect();
        // CDT's rows: row 0 normalised, later rows raw future counts (docs/format.md)
        let rows = (0..steps * b)
            .map(|i| {
                if i < b {
                    rng.uniform(0.0, 1.0) / b as f32
                } else {
                    rng.uniform(0.0, 3.0).floor()
                }
            })
            .collect();
        let return_scale = rng.uniform(1.0, 10.0) as f64;
        let target_return = rng.uniform(-5.0, 5.0) as f64 * return_scale;
        let obs = (0..steps * s)
            .map(|i| mean[i % s] + std[i % s] * 1.5 * rng.normal())
            .collect();
        let rewards = (0..steps).map(|_| 2.0 * rng.normal() as f64).collect();
        let actions = rng.vec(steps * a, -1.0, 1.0);
        Episode {
            state_dim: s,
            act_dim: a,
            histogram: case.histogram,
            n_bins: b,
            mean,
            std,
            edges,
            target_hist,
            rows,
            target_return,
            return_scale,
            obs,
            rewards,
            actions,
        }
    }

    /// The window the references' eval loop hands `get_action` at step `t` (docs/format.md's
    /// step semantics, written from the references, not from `cedm-runtime`): states normalised
    /// in float32, `(obs - mean) / std`; `R_0 = f32(target / scale)` and `R_{t+1} =
    /// fl32(R_t - fl32(r_t / scale))`, or row `t` of the target; the actions fed back at earlier
    /// steps and a zero placeholder for the newest; timesteps `0..=t`.
    pub fn window(&self, t: usize) -> Window {
        let (s, a, b) = (self.state_dim, self.act_dim, self.n_bins);
        let mut w = Window::default();
        let mut rtg = (self.target_return / self.return_scale) as f32;
        for i in 0..=t {
            if i > 0 {
                rtg -= (self.rewards[i - 1] / self.return_scale) as f32;
            }
            for j in 0..s {
                w.states
                    .push((self.obs[i * s + j] - self.mean[j]) / self.std[j]);
            }
            if i < t {
                w.actions
                    .extend_from_slice(&self.actions[i * a..(i + 1) * a]);
            } else {
                w.actions.extend(std::iter::repeat_n(0.0, a));
            }
            if self.histogram {
                w.cond.extend_from_slice(&self.rows[i * b..(i + 1) * b]);
            } else {
                w.cond.push(rtg);
            }
            w.timesteps.push(i as u32);
        }
        w
    }
}
