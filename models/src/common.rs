//! What every architecture shares besides its layers: the normalisation, conditioning and
//! measure read from the policy file ([`Common`]), the sizes of every network ([`Dims`]) and how
//! a step is computed ([`StepMode`]).

use alloc::format;
use alloc::vec::Vec;

use cedm_runtime::{BINS_MAX, Bins, Conditioning, Spec};

use crate::format::{ConditioningKind, LoadError, PolicyConfig, PolicyFile, cfg_err};

/// Conditioning data stored in the policy file.
#[derive(Debug, Clone)]
pub enum CondData {
    ReturnToGo {
        target: f64,
        scale: f64,
    },
    Histogram {
        rows: Vec<f32>,
        n_bins: usize,
        edges: Vec<f64>,
        target_hist: Vec<f64>,
    },
}

/// A held-out target episode of the training dataset, as the policy file carries it.
#[derive(Debug, Clone)]
pub struct HeldOut {
    /// "best" or "median" (CDT's two groups of five).
    pub rank: alloc::string::String,
    /// The episode's index in the training dataset and its return.
    pub episode: usize,
    pub ret: f64,
    /// The binned feature at every step.
    pub features: Vec<f32>,
}

/// How a policy's behaviour is measured: the feature, its bins, the target's histogram and the
/// held-out targets. Every kind trained by `cedm_export train` carries it, return-conditioned ones
/// included; older files may not.
#[derive(Debug, Clone)]
pub struct Measure {
    pub feature_index: usize,
    pub bins: Bins,
    /// The default target's whole-episode histogram, summing to 1.
    pub target_hist: Vec<f64>,
    pub heldout: Vec<HeldOut>,
}

/// What every architecture shares: dimensions, normalisation and conditioning.
#[derive(Debug, Clone)]
pub struct Common {
    pub config: PolicyConfig,
    pub spec: Spec,
    pub state_mean: Vec<f32>,
    pub state_std: Vec<f32>,
    pub cond: CondData,
    pub measure: Option<Measure>,
    /// The bf16-stored layers were packed for the bf16 products: some tensor is stored as bf16
    /// and a bf16 path ([`crate::cpu::Path::has_bf16_products`]) was the path at load (decided
    /// once, in `Model::from_bytes`, and passed to every layer's load through `nn::Vb`).
    pub bf16_products: bool,
}

/// How a step is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepMode {
    /// The whole K-step window every step, as the references do.
    Window,
    /// Reuse what is exactly reusable from the last step: DC computes only the new tokens;
    /// DT reuses its first block's keys and values (they depend on their own token only);
    /// DMamba has nothing reusable and runs the window.
    Stream,
}

/// The sizes every architecture shares, made once from the policy config; each architecture's
/// config holds one, beside what is its own.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    pub state_dim: usize,
    pub act_dim: usize,
    /// The width of the conditioning token: 1 for return-to-go, `B` for a histogram row.
    pub cond_dim: usize,
    /// `C`, the residual stream's channels.
    pub hidden: usize,
    pub n_layer: usize,
    /// The channel MLP's width.
    pub n_inner: usize,
    /// `K`, the steps of the window.
    pub context_len: usize,
    /// Rows of the timestep embedding.
    pub max_ep_len: usize,
}

impl Dims {
    pub fn new(c: &PolicyConfig) -> Dims {
        Dims {
            state_dim: c.state_dim,
            act_dim: c.act_dim,
            cond_dim: if c.arch.is_histogram() {
                c.n_bins.unwrap_or(1)
            } else {
                1
            },
            hidden: c.hidden_size,
            n_layer: c.n_layer,
            n_inner: c.n_inner,
            context_len: c.context_len,
            max_ep_len: c.max_ep_len,
        }
    }

    /// Tokens in the reference's padded window, `3K`: the conditioning, state and action
    /// tokens of every step.
    pub fn window_tokens(&self) -> usize {
        3 * self.context_len
    }

    /// Tokens a step computes, `3K - 1`: up to the newest state token (the newest action
    /// token is a placeholder nothing reads).
    pub fn step_tokens(&self) -> usize {
        3 * self.context_len - 1
    }
}

impl Common {
    pub(crate) fn conditioning(&self) -> Conditioning<'_> {
        match &self.cond {
            CondData::ReturnToGo { target, scale } => Conditioning::ReturnToGo {
                target: *target,
                scale: *scale,
            },
            CondData::Histogram { rows, n_bins, .. } => Conditioning::Histogram {
                rows,
                n_bins: *n_bins,
            },
        }
    }

    /// Normalisation and conditioning, shared by every architecture, read from `file`;
    /// `bf16_products` is the load's one decision about the bf16 products (see
    /// [`Common::bf16_products`]).
    pub fn read(file: &PolicyFile<'_>, bf16_products: bool) -> Result<Common, LoadError> {
        let c = &file.config;
        let s = c.state_dim;
        let state_mean = file.f32("cedm.state_mean", &[s])?;
        let state_std = file.f32("cedm.state_std", &[s])?;
        if let Some(i) = state_std.iter().position(|&v| v <= 0.0) {
            return Err(LoadError::Config {
                field: "cedm.state_std",
                problem: format!("entry {i} is not positive"),
            });
        }
        let cond = match c.conditioning {
            ConditioningKind::ReturnToGo => CondData::ReturnToGo {
                target: c.target_return.unwrap_or_default(),
                scale: c.return_scale.unwrap_or(1.0),
            },
            ConditioningKind::Histogram => {
                let n = c.n_bins.unwrap_or_default();
                let edges = file.f64("cedm.bin_edges", &[n + 1])?;
                Bins::from_edges(&edges).map_err(|e| cfg_err("cedm.bin_edges", format!("{e}")))?;
                let t = file.rows_of("cedm.target_rows")?;
                if t == 0 {
                    return Err(cfg_err(
                        "cedm.target_rows",
                        "the target trajectory is empty",
                    ));
                }
                let rows = file.f32("cedm.target_rows", &[t, n])?;
                let target_hist = file.f64("cedm.target_hist", &[n])?;
                CondData::Histogram {
                    rows,
                    n_bins: n,
                    edges,
                    target_hist,
                }
            }
        };
        let measure = Measure::read(file)?;
        Ok(Common {
            config: c.clone(),
            spec: file.spec(),
            state_mean,
            state_std,
            cond,
            measure,
            bf16_products,
        })
    }
}

impl Measure {
    /// The feature, bins, target histogram and held-out targets, when the file carries them.
    fn read(file: &PolicyFile<'_>) -> Result<Option<Measure>, LoadError> {
        let c = &file.config;
        if !file.has("cedm.bin_edges") {
            return Ok(None);
        }
        let n = match c.n_bins {
            Some(n) if (1..=BINS_MAX).contains(&n) => n,
            _ => {
                return Err(cfg_err(
                    "n_bins",
                    "missing or out of range beside cedm.bin_edges",
                ));
            }
        };
        let fi = c
            .feature_index
            .ok_or(cfg_err("feature_index", "missing beside cedm.bin_edges"))?;
        if fi >= c.state_dim {
            return Err(cfg_err(
                "feature_index",
                format!("{fi} is outside the observation (0..{})", c.state_dim),
            ));
        }
        let edges = file.f64("cedm.bin_edges", &[n + 1])?;
        let bins =
            Bins::from_edges(&edges).map_err(|e| cfg_err("cedm.bin_edges", format!("{e}")))?;
        let target_hist = file.f64("cedm.target_hist", &[n])?;
        let mut heldout = Vec::new();
        if !c.heldout.is_empty() {
            let t_max = c.heldout.iter().map(|h| h.len).max().unwrap_or(0);
            let all = file.f32("cedm.heldout_features", &[c.heldout.len(), t_max])?;
            for (i, h) in c.heldout.iter().enumerate() {
                if h.len == 0 {
                    return Err(cfg_err("heldout", format!("held-out target {i} is empty")));
                }
                heldout.push(HeldOut {
                    rank: h.rank.clone(),
                    episode: h.episode,
                    ret: h.ret,
                    features: all[i * t_max..i * t_max + h.len].to_vec(),
                });
            }
        }
        Ok(Some(Measure {
            feature_index: fi,
            bins,
            target_hist,
            heldout,
        }))
    }
}
