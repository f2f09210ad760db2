//! The policy file: one `.safetensors` with the reference's weights, normalisation, bins and
//! target rows, and a JSON config in `__metadata__` (docs/format.md). Every tensor is looked up
//! through [`PolicyFile`], which checks dtype, shape and finiteness and names the tensor in its
//! error.

use alloc::format;
use alloc::string::{String, ToString};
use alloc::vec::Vec;
use cedm_runtime::{BINS_MAX, Spec};
use cedm_tensorfile::{Dtype, File, Tensor};
use serde::Deserialize;

/// The format version this runtime reads.
pub const FORMAT_VERSION: &str = "1";

const HINT: &str =
    "re-export the policy with `python -m cedm_export export ...` (see docs/format.md)";

/// Architecture of a policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Arch {
    /// Decision Transformer, return-to-go conditioned (kzl/decision-transformer).
    Dt,
    /// DT conditioned on distribution-to-go histograms (frt03/generalized_dt layout).
    Cedt,
    /// Decision ConvFormer (beanie00/Decision-ConvFormer).
    Dc,
    /// DC conditioned on histograms.
    Cedc,
    /// Decision Mamba (Toshihiro-Ota/decision-mamba, 'dmamba').
    Dmamba,
    /// DMamba conditioned on histograms.
    Cedmamba,
}

impl Arch {
    pub fn name(self) -> &'static str {
        match self {
            Arch::Dt => "dt",
            Arch::Cedt => "cedt",
            Arch::Dc => "dc",
            Arch::Cedc => "cedc",
            Arch::Dmamba => "dmamba",
            Arch::Cedmamba => "cedmamba",
        }
    }

    /// Whether the conditioning token is a histogram row.
    pub fn is_histogram(self) -> bool {
        matches!(self, Arch::Cedt | Arch::Cedc | Arch::Cedmamba)
    }
}

/// The activation of the MLPs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    Relu,
    /// Exact (erf) GELU.
    Gelu,
    /// The tanh approximation (HF `gelu_new`).
    GeluNew,
}

impl Activation {
    /// The name in the policy config (and the exporter's `--activation`).
    pub fn name(self) -> &'static str {
        match self {
            Activation::Relu => "relu",
            Activation::Gelu => "gelu",
            Activation::GeluNew => "gelu_new",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ConditioningKind {
    ReturnToGo,
    Histogram,
}

impl ConditioningKind {
    /// The name in the policy config.
    pub fn name(self) -> &'static str {
        match self {
            ConditioningKind::ReturnToGo => "return_to_go",
            ConditioningKind::Histogram => "histogram",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HistModeCfg {
    Cdt,
    Normalized,
}

impl HistModeCfg {
    /// The name in the policy config (and the exporter's `--hist-mode`).
    pub fn name(self) -> &'static str {
        match self {
            HistModeCfg::Cdt => "cdt",
            HistModeCfg::Normalized => "normalized",
        }
    }
}

/// Where a policy came from.
#[derive(Debug, Clone, Default, Deserialize)]
pub struct Provenance {
    #[serde(default)]
    pub dataset: String,
    #[serde(default)]
    pub checkpoint: String,
    #[serde(default)]
    pub exporter_commit: String,
    /// The tool that trained it, for an imported policy (`import-hf`, `import-corl`): e.g.
    /// "transformers 5.23.0 DecisionTransformerModel"; empty for cedm's own exports.
    #[serde(default)]
    pub source: String,
    /// Where `cedm.state_mean` / `cedm.state_std` came from, for an imported policy.
    #[serde(default)]
    pub normalisation: String,
}

/// One held-out target episode in the config (`cedm_export train`).
#[derive(Debug, Clone, Deserialize)]
pub struct HeldOutCfg {
    pub episode: usize,
    pub rank: String,
    pub ret: f64,
    pub len: usize,
}

/// The JSON config in `__metadata__["config"]`.
#[derive(Debug, Clone, Deserialize)]
pub struct PolicyConfig {
    pub arch: Arch,
    pub conditioning: ConditioningKind,
    pub state_dim: usize,
    pub act_dim: usize,
    pub hidden_size: usize,
    pub n_layer: usize,
    pub n_head: usize,
    pub n_inner: usize,
    pub context_len: usize,
    pub max_ep_len: usize,
    pub activation: Activation,
    pub env: String,
    /// DT: initial return; CEDT: the target episode's return (informational).
    #[serde(default)]
    pub target_return: Option<f64>,
    #[serde(default)]
    pub return_scale: Option<f64>,
    #[serde(default)]
    pub feature_index: Option<usize>,
    #[serde(default)]
    pub n_bins: Option<usize>,
    #[serde(default)]
    pub hist_mode: Option<HistModeCfg>,
    #[serde(default)]
    pub target_episode: Option<usize>,
    #[serde(default)]
    pub target_len: Option<usize>,
    /// DC: the convolution window `W`.
    #[serde(default)]
    pub conv_window: Option<usize>,
    /// DMamba: `E = expand * C`, `N`, the conv width and `R`.
    #[serde(default)]
    pub d_inner: Option<usize>,
    #[serde(default)]
    pub d_state: Option<usize>,
    #[serde(default)]
    pub d_conv: Option<usize>,
    #[serde(default)]
    pub dt_rank: Option<usize>,
    /// DT family: whether the action head ends in tanh (HF `action_tanh`; default true).
    #[serde(default)]
    pub action_tanh: Option<bool>,
    /// DT family: the head's output times this (CORL's `max_action`; default 1).
    #[serde(default)]
    pub max_action: Option<f64>,
    /// The held-out targets, in the order of `cedm.heldout_features` (5 best, 5 median).
    #[serde(default)]
    pub heldout: Vec<HeldOutCfg>,
    #[serde(default)]
    pub provenance: Provenance,
}

/// Why a policy file was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LoadError {
    #[error("cannot read policy {path}: {message}")]
    Io { path: String, message: String },
    /// Not a safetensors file, or a truncated one.
    #[error(
        "not a readable safetensors policy ({message}); the file may be truncated or not a \
         policy: {HINT}"
    )]
    Safetensors { message: String },
    /// `__metadata__` or one of its keys is missing.
    #[error("the policy has no __metadata__ key '{key}': {HINT}")]
    Metadata { key: &'static str },
    #[error(
        "policy format version {found:?}, but this runtime reads version {FORMAT_VERSION:?}: {HINT}"
    )]
    Version { found: String },
    #[error("policy config field '{field}': {problem}: {HINT}")]
    Config {
        field: &'static str,
        problem: String,
    },
    #[error("the policy has no tensor '{name}': {HINT}")]
    MissingTensor { name: String },
    #[error("tensor '{name}' has shape {found:?} but the config implies {expected:?}: {HINT}")]
    Shape {
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("tensor '{name}' is stored as {found}; allowed: {allowed}: {HINT}")]
    Dtype {
        name: String,
        found: String,
        allowed: &'static str,
    },
    #[error(
        "tensor '{name}' holds NaN or Inf at flat index {index}; the checkpoint is broken \
         (re-train, or export an earlier checkpoint)"
    )]
    NonFinite { name: String, index: usize },
}

/// Name, dtype and shape of one stored tensor (for `cedm inspect`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorInfo {
    pub name: String,
    pub dtype: String,
    pub shape: Vec<usize>,
}

/// A parsed policy file: its tensors, borrowed from the bytes, and its config.
#[derive(Debug)]
pub struct PolicyFile<'a> {
    st: File<'a>,
    pub config: PolicyConfig,
}

/// A [`LoadError::Config`] for `field`.
pub(crate) fn cfg_err(field: &'static str, problem: impl ToString) -> LoadError {
    LoadError::Config {
        field,
        problem: problem.to_string(),
    }
}

impl<'a> PolicyFile<'a> {
    pub fn parse(bytes: &'a [u8]) -> Result<Self, LoadError> {
        let st = File::parse(bytes).map_err(|e| LoadError::Safetensors {
            message: format!("{e}"),
        })?;
        let version = st.meta("format_version").ok_or(LoadError::Metadata {
            key: "format_version",
        })?;
        if version != FORMAT_VERSION {
            return Err(LoadError::Version {
                found: version.to_string(),
            });
        }
        let json = st
            .meta("config")
            .ok_or(LoadError::Metadata { key: "config" })?;
        let config: PolicyConfig =
            serde_json::from_str(json).map_err(|e| cfg_err("config", format!("{e}")))?;
        let file = PolicyFile { st, config };
        file.check_config()?;
        Ok(file)
    }

    /// The `__metadata__` entry `key` (the raw JSON config is `config`).
    pub fn meta(&self, key: &str) -> Option<&str> {
        self.st.meta(key)
    }

    fn check_config(&self) -> Result<(), LoadError> {
        let c = &self.config;
        if c.hidden_size == 0 || c.n_head == 0 || !c.hidden_size.is_multiple_of(c.n_head) {
            return Err(cfg_err(
                "n_head",
                format!(
                    "{} heads do not divide hidden_size {}",
                    c.n_head, c.hidden_size
                ),
            ));
        }
        if c.n_layer == 0 || c.n_inner == 0 {
            return Err(cfg_err("n_layer", "n_layer and n_inner must be positive"));
        }
        // each capacity checked on its own, so the error names the field that is out of range
        for (field, value, max) in [
            ("state_dim", c.state_dim, cedm_runtime::S_MAX),
            ("act_dim", c.act_dim, cedm_runtime::A_MAX),
            ("context_len", c.context_len, cedm_runtime::K_MAX),
        ] {
            if !(1..=max).contains(&value) {
                return Err(cfg_err(
                    field,
                    format!("{value} is outside this runtime's capacity 1..={max}"),
                ));
            }
        }
        if c.max_ep_len == 0 {
            return Err(cfg_err("max_ep_len", "0; an episode has at least one step"));
        }
        let need = |field: &'static str, v: Option<usize>| match v {
            Some(n) if n > 0 => Ok(()),
            _ => Err(cfg_err(field, "missing or zero for this architecture")),
        };
        match c.arch {
            Arch::Dc | Arch::Cedc => {
                need("conv_window", c.conv_window)?;
                if c.conv_window.is_some_and(|w| w < 2) {
                    return Err(cfg_err(
                        "conv_window",
                        "1 is below 2: the streaming step keeps W - 1 past tokens, and DC's \
                         references use windows of 2 or more",
                    ));
                }
            }
            Arch::Dmamba | Arch::Cedmamba => {
                need("d_inner", c.d_inner)?;
                need("d_state", c.d_state)?;
                need("d_conv", c.d_conv)?;
                need("dt_rank", c.dt_rank)?;
            }
            Arch::Dt | Arch::Cedt => {
                if let Some(m) = c.max_action
                    && !(m.is_finite() && m > 0.0 && (m as f32).is_finite())
                {
                    return Err(cfg_err(
                        "max_action",
                        format!("{m} is not a positive float32 number"),
                    ));
                }
            }
        }
        if !matches!(c.arch, Arch::Dt | Arch::Cedt) {
            if c.action_tanh.is_some() {
                return Err(cfg_err(
                    "action_tanh",
                    format!(
                        "only the DT family (dt, cedt) reads it, not {}",
                        c.arch.name()
                    ),
                ));
            }
            if c.max_action.is_some() {
                return Err(cfg_err(
                    "max_action",
                    format!(
                        "only the DT family (dt, cedt) reads it, not {}",
                        c.arch.name()
                    ),
                ));
            }
        }
        let want_hist = c.arch.is_histogram();
        let is_hist = c.conditioning == ConditioningKind::Histogram;
        if want_hist != is_hist {
            return Err(cfg_err(
                "conditioning",
                format!(
                    "{} does not fit arch {}",
                    c.conditioning.name(),
                    c.arch.name()
                ),
            ));
        }
        if is_hist {
            let n = c.n_bins.ok_or(cfg_err(
                "n_bins",
                "missing for a histogram-conditioned policy",
            ))?;
            if n == 0 || n > BINS_MAX {
                return Err(cfg_err("n_bins", format!("{n} is outside 1..={BINS_MAX}")));
            }
        } else {
            let scale = c.return_scale.ok_or(cfg_err("return_scale", "missing"))?;
            if !(scale.is_finite() && scale > 0.0) {
                return Err(cfg_err(
                    "return_scale",
                    format!("{scale} is not a positive number"),
                ));
            }
            let target = c.target_return.ok_or(cfg_err("target_return", "missing"))?;
            if !target.is_finite() {
                return Err(cfg_err("target_return", "is not finite"));
            }
        }
        Ok(())
    }

    pub fn spec(&self) -> Spec {
        let c = &self.config;
        Spec {
            state_dim: c.state_dim,
            act_dim: c.act_dim,
            context_len: c.context_len,
            max_ep_len: c.max_ep_len,
        }
    }

    /// Every stored tensor, sorted by name.
    pub fn tensors(&self) -> Vec<TensorInfo> {
        self.st
            .tensors()
            .into_iter()
            .map(|(name, t)| TensorInfo {
                name,
                dtype: format!("{:?}", t.dtype()),
                shape: t.shape().to_vec(),
            })
            .collect()
    }

    fn tensor(&self, name: &str) -> Result<Tensor<'a>, LoadError> {
        self.st
            .tensor(name)
            .ok_or_else(|| LoadError::MissingTensor {
                name: name.to_string(),
            })
    }

    fn view(&self, name: &str, shape: &[usize]) -> Result<Tensor<'a>, LoadError> {
        let t = self.tensor(name)?;
        if t.shape() != shape {
            return Err(LoadError::Shape {
                name: name.to_string(),
                expected: shape.to_vec(),
                found: t.shape().to_vec(),
            });
        }
        Ok(t)
    }

    /// A tensor as float32, converted once from f32, f16 or bf16, and checked finite.
    pub fn f32(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>, LoadError> {
        let t = self.view(name, shape)?;
        let v = t.to_f32().ok_or_else(|| LoadError::Dtype {
            name: name.to_string(),
            found: format!("{:?}", t.dtype()),
            allowed: "F32, F16, BF16",
        })?;
        check_finite(name, v.iter().map(|x| x.is_finite()))?;
        Ok(v)
    }

    /// Whether tensor `name` is stored as bf16 (false where it is absent).
    pub fn is_bf16(&self, name: &str) -> bool {
        self.st
            .tensor(name)
            .is_some_and(|t| t.dtype() == Dtype::BF16)
    }

    /// A float64 tensor (bin edges, target histogram), checked finite.
    pub fn f64(&self, name: &str, shape: &[usize]) -> Result<Vec<f64>, LoadError> {
        let t = self.view(name, shape)?;
        let v = match t.dtype() {
            Dtype::F64 => t.to_f64(),
            _ => None,
        }
        .ok_or_else(|| LoadError::Dtype {
            name: name.to_string(),
            found: format!("{:?}", t.dtype()),
            allowed: "F64",
        })?;
        check_finite(name, v.iter().map(|x| x.is_finite()))?;
        Ok(v)
    }

    /// The leading dimension of a 2-D tensor (the target length of `cedm.target_rows`).
    pub fn rows_of(&self, name: &str) -> Result<usize, LoadError> {
        let t = self.tensor(name)?;
        t.shape().first().copied().ok_or(LoadError::Shape {
            name: name.to_string(),
            expected: Vec::from([0, 0]),
            found: t.shape().to_vec(),
        })
    }

    /// Whether the file holds tensor `name`.
    pub fn has(&self, name: &str) -> bool {
        self.st.has(name)
    }

    /// Whether any tensor of the file is stored as bf16.
    pub fn has_bf16(&self) -> bool {
        self.st
            .tensors()
            .iter()
            .any(|(_, t)| t.dtype() == Dtype::BF16)
    }
}

fn check_finite(name: &str, mut ok: impl Iterator<Item = bool>) -> Result<(), LoadError> {
    match ok.position(|f| !f) {
        Some(index) => Err(LoadError::NonFinite {
            name: name.to_string(),
            index,
        }),
        None => Ok(()),
    }
}

/// A field this architecture needs; `PolicyFile::parse` has checked it is there, so this error
/// only names it should a caller skip that check.
pub(crate) fn required(v: Option<usize>, field: &'static str) -> Result<usize, LoadError> {
    v.ok_or(LoadError::Config {
        field,
        problem: String::from("missing for this architecture"),
    })
}
